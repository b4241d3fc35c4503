//! fovea's Parquet datasets: the row types ([`record`]), their column layout ([`schema`]),
//! atomic buffered writers ([`StateWriter`], [`FrameWriter`]), exact readers ([`read_states`],
//! [`read_frames`]), a Polars-based summary ([`inspect`]) and the crate's one CSV path
//! ([`csv`]: training logs, the report's step table, the sweep's matrix).
//! `datasets/README.md` documents every column for the Python side.

pub mod atomic;
pub mod csv;
mod error;
pub mod inspect;
pub mod reader;
pub mod record;
pub mod schema;
pub mod writer;

pub use error::DatasetError;
pub use inspect::inspect;
pub use reader::{read_frames, read_meta, read_states, shard_files, split_file_exists};
pub use record::*;
pub use writer::{FrameWriter, StateWriter, WriteOptions, WriteSummary};

#[cfg(test)]
mod tests;
