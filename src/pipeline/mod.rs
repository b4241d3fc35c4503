//! Pipeline files: the schema ([`config`]), loading with located errors ([`load`]), and the
//! checks of values and of the stage graph ([`graph`]) that run before any work; `-S`
//! overrides and `matrix:` sweeps ([`overrides`]); the checked [`Pipeline`].
//!
//! Inside: `load` turns YAML into a checked [`Pipeline`] (`checked`); `overrides` re-loads a
//! changed config through `load`; the entry points below join the two (a file's `matrix:` is
//! checked by expanding it), so neither imports the other's caller.

mod bounds;
mod checked;
pub(crate) mod conditions;
pub mod config;
pub(crate) mod error;
pub(crate) mod graph;
mod kind;
pub(crate) mod limits;
pub(crate) mod load;
pub mod overrides;
mod path;
mod positions;
pub(crate) mod split;
mod validate;

pub use checked::Pipeline;
pub use error::{ConfigError, ErrorKind};
pub(crate) use kind::StageKind;

use std::path::Path;

/// Reads and checks the pipeline file at `path`; errors name the file as `path` displays.
pub fn load(path: &Path) -> Result<Pipeline, ConfigError> {
    load_all_errors(path).map_err(load::first)
}

/// Checks pipeline YAML `text`; `source_name` names it in errors and in [`Pipeline::source`].
pub fn parse(text: &str, source_name: &str) -> Result<Pipeline, ConfigError> {
    parse_all_errors(text, source_name).map_err(load::first)
}

/// Like [`load`], but reports every value and graph error (sorted by position). A file that
/// does not parse or fit the schema yields one error, as there is no config to check further.
pub(crate) fn load_all_errors(path: &Path) -> Result<Pipeline, Vec<ConfigError>> {
    let text = bounds::read(path).map_err(|e| vec![e])?;
    let mut pipeline = parse_all_errors(&text, &path.display().to_string())?;
    pipeline.source = path.to_path_buf();
    Ok(pipeline)
}

/// Like [`parse`], but reports every value and graph error (sorted by position), the `matrix:`
/// block's included.
pub fn parse_all_errors(text: &str, source_name: &str) -> Result<Pipeline, Vec<ConfigError>> {
    let (pipeline, positions) = load::parse_document(text, source_name)?;
    let mut errors = overrides::check_matrix(&pipeline, &positions, source_name);
    errors.extend(conditions::check_conditions(
        &pipeline,
        &positions,
        source_name,
    ));
    match errors {
        errors if errors.is_empty() => Ok(pipeline),
        errors => Err(errors),
    }
}
