//! fovea: simulated microscope-assisted retinal surgery, labelled microscope frames as Parquet
//! datasets, and learning controllers that keep the instrument centred. See ARCHITECTURE.md.

pub mod agent;
pub mod bench;
pub mod dataset;
pub mod engine;
pub(crate) mod env;
pub(crate) mod evaluation;
pub(crate) mod geometry;
pub mod gym;
pub mod memory;
pub mod nn;
pub mod pipeline;
pub(crate) mod progress;
pub mod render;
pub mod report;
pub(crate) mod rng;
pub(crate) mod scene;
pub mod stage;
pub mod store;
