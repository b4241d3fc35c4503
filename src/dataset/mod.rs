//! fovea's Parquet datasets: the row types ([`record`]), their column layout ([`schema`]),
//! atomic buffered writers ([`StateWriter`], [`FrameWriter`]), exact readers ([`read_states`],
//! [`read_frames`]), a Polars-based summary ([`inspect`]) and the crate's one CSV path
//! ([`csv`]: training logs, the report's step table, the sweep's matrix).
//! `datasets/README.md` documents every column for the Python side.

pub mod atomic;
pub(crate) mod csv;
mod error;
pub(crate) mod inspect;
pub(crate) mod reader;
pub(crate) mod record;
pub(crate) mod schema;
pub(crate) mod writer;

pub(crate) use error::DatasetError;
pub use inspect::{inspect, inspect_files};
pub(crate) use reader::read_frames_ranges_of;
pub use reader::{read_frames, read_frames_of, read_states, read_states_of};
pub use record::*;
pub(crate) use writer::StateWriter;
pub use writer::{FrameWriter, WriteOptions};

#[cfg(test)]
mod tests;
