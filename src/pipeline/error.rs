//! The one error a pipeline file can produce, in the compiler-style form editors and terminals
//! understand: `pipelines/x.yaml:14:7: stages.render.resolution: expected an integer >= 16 ...`.

use std::path::Path;

/// What went wrong, broadly: lets a caller (the CLI, a test) tell a typo from a bad value
/// without parsing the message.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ErrorKind {
    /// The file could not be read.
    Io,
    /// The text is not valid YAML (or holds more than one document, or a duplicate key).
    Syntax,
    /// The YAML does not fit the schema: unknown key, wrong type, missing field, unknown kind.
    Schema,
    /// A value is out of its range or inconsistent with another value.
    Value,
    /// The stage graph is broken: unknown input, cycle, wrong input kind.
    Graph,
    /// The file is larger, or nested deeper, than a pipeline file may be (checked before it
    /// is parsed, see `pipeline::bounds`).
    Limit,
}

/// An error in a pipeline file, located at a line and column (both 1-based, columns counted in
/// characters) and a field path such as `stages.render.lighting.ambient[0]` (`<document>` for
/// the file as a whole).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{file}:{line}:{column}: {path}: {message}")]
pub struct ConfigError {
    /// The file as the user named it (for `parse`, the source name given).
    pub file: String,
    pub line: usize,
    pub column: usize,
    pub path: String,
    pub message: String,
    pub kind: ErrorKind,
}

impl ConfigError {
    /// The file could not be read: there is no position, so the error points at its start.
    pub(crate) fn io(file: &Path, err: &std::io::Error) -> Self {
        ConfigError {
            file: file.display().to_string(),
            line: 1,
            column: 1,
            path: "<document>".to_string(),
            message: format!("cannot read the pipeline file: {err}"),
            kind: ErrorKind::Io,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn displays_in_compiler_style() {
        let e = ConfigError {
            file: "pipelines/x.yaml".into(),
            line: 14,
            column: 7,
            path: "stages.render.resolution".into(),
            message: "expected an integer >= 16 and <= 1024, got \"big\"".into(),
            kind: ErrorKind::Schema,
        };
        assert_eq!(
            e.to_string(),
            "pipelines/x.yaml:14:7: stages.render.resolution: expected an integer >= 16 and <= 1024, got \"big\""
        );
    }
}
