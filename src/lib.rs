//! fovea: simulated microscope-assisted retinal surgery, labelled microscope frames as Parquet
//! datasets, and learning controllers that keep the instrument centred. See ARCHITECTURE.md.

pub mod agent;
pub mod bench;
pub mod dataset;
pub mod engine;
pub mod env;
pub mod evaluation;
pub mod geometry;
pub mod memory;
pub mod nn;
pub mod pipeline;
pub mod progress;
pub mod render;
pub mod report;
pub mod rng;
pub mod scene;
pub mod stage;
pub mod store;
