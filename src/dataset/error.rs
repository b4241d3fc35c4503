//! The one error type of the dataset layer's Parquet files (CSV text has its own,
//! `csv::CsvError`). Every variant names the file it concerns, because a
//! pipeline run touches many files and "invalid column" without a path is useless.

use std::path::PathBuf;

/// What can go wrong while writing, reading or inspecting a dataset file.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    /// A file system operation failed.
    #[error("{path}: {action}: {source}")]
    Io {
        path: PathBuf,
        /// What was being attempted ("create", "rename into place", ...).
        action: &'static str,
        #[source]
        source: std::io::Error,
    },
    /// The output exists and the caller did not allow overwriting it.
    #[error("{path}: already exists (pass overwrite: true to replace it)")]
    AlreadyExists { path: PathBuf },
    /// Another writer of this process is writing the same output right now.
    #[error("{path}: another writer in this process is already writing this file")]
    Busy { path: PathBuf },
    /// The Parquet encoder or decoder failed.
    #[error("{path}: parquet: {source}")]
    Parquet {
        path: PathBuf,
        #[source]
        source: parquet::errors::ParquetError,
    },
    /// Building or decoding Arrow arrays failed.
    #[error("{path}: arrow: {source}")]
    Arrow {
        path: PathBuf,
        #[source]
        source: arrow::error::ArrowError,
    },
    /// Polars failed while inspecting the file.
    #[error("{path}: polars: {source}")]
    Polars {
        path: PathBuf,
        #[source]
        source: polars::error::PolarsError,
    },
    /// A column is missing, has an unexpected type, or holds a value fovea cannot represent.
    #[error("{path}: column `{column}`: {message}")]
    Column {
        path: PathBuf,
        column: String,
        message: String,
    },
    /// A `fovea.*` metadata key is missing or malformed.
    #[error("{path}: metadata `{key}`: {message}")]
    Metadata {
        path: PathBuf,
        key: String,
        message: String,
    },
    /// The file was written with another column layout version.
    #[error("{path}: schema version {found}, this build of fovea reads version {expected}")]
    SchemaVersion {
        path: PathBuf,
        found: u32,
        expected: u32,
    },
    /// The caller passed options that cannot work (zero-sized row groups, ...).
    #[error("{path}: invalid write options: {message}")]
    Options { path: PathBuf, message: String },
    /// A folder given to `inspect` holds no `.parquet` file.
    #[error("{path}: no .parquet files found")]
    Empty { path: PathBuf },
    /// Rows asked of a file read in part that it does not have, or not in ascending order.
    #[error("{path}: {message}")]
    Rows { path: PathBuf, message: String },
}

impl DatasetError {
    pub(crate) fn io(
        path: impl Into<PathBuf>,
        action: &'static str,
        source: std::io::Error,
    ) -> Self {
        DatasetError::Io {
            path: path.into(),
            action,
            source,
        }
    }

    pub(crate) fn parquet(path: impl Into<PathBuf>, source: parquet::errors::ParquetError) -> Self {
        DatasetError::Parquet {
            path: path.into(),
            source,
        }
    }

    pub(crate) fn arrow(path: impl Into<PathBuf>, source: arrow::error::ArrowError) -> Self {
        DatasetError::Arrow {
            path: path.into(),
            source,
        }
    }

    pub(crate) fn column(
        path: impl Into<PathBuf>,
        column: impl Into<String>,
        message: impl Into<String>,
    ) -> Self {
        DatasetError::Column {
            path: path.into(),
            column: column.into(),
            message: message.into(),
        }
    }

    pub(crate) fn metadata(
        path: impl Into<PathBuf>,
        key: impl Into<String>,
        message: impl Into<String>,
    ) -> Self {
        DatasetError::Metadata {
            path: path.into(),
            key: key.into(),
            message: message.into(),
        }
    }
}
