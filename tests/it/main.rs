//! fovea's integration tests, in one binary (linking polars, arrow, candle and rapier once
//! instead of once per file): tiny pipelines run end to end through the library and the CLI,
//! and their outputs read back, from Rust and from other people's tools (Python, a browser).

mod common;
mod report_fixture;

mod cli;
mod end_to_end;
mod engine_cache;
mod engine_matrix;
mod engine_parallel;
mod engine_safety;
mod engine_shards;
mod evaluate_stage;
mod function_length;
mod inspect_outputs;
mod layering;
mod model_integrity;
mod pipeline_errors;
mod property_operations;
mod python_gym;
mod python_interop;
mod python_reads_pipeline;
mod reliability;
mod report_browser;
mod report_config;
mod report_pipeline;
mod report_stage;
mod robustness;
mod sealed_test;
mod slurm;
mod train_stage;
mod training_seeds;
