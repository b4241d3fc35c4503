//! Pipeline files: the schema ([`config`]), loading with located errors ([`load`]), and the
//! checks of values and of the stage graph ([`graph`]) that run before any work.

pub mod config;
pub mod error;
pub mod graph;
pub mod load;
pub mod overrides;
mod path;
mod positions;
mod validate;

pub use error::{ConfigError, ErrorKind};
pub use load::{load, load_all_errors, parse, parse_all_errors, Pipeline};
