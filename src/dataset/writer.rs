//! Buffered Parquet writers for state and frame rows.
//!
//! Rows are buffered and written one row group at a time; a row group closes at the caller's row
//! count or at [`WriteOptions::row_group_image_bytes`] of image bytes, whichever comes first, so
//! a reader never has to hold more than one bounded row group of images in memory. Files are
//! zstd-compressed and go through [`AtomicOutput`]: they appear under their final name only once
//! [`StateWriter::finish`] / [`FrameWriter::finish`] completed.

use super::atomic::AtomicOutput;
use super::record::{DatasetMeta, FrameRecord, StateRecord};
use super::schema::{self, Access, Column, IMAGE};
use super::DatasetError;
use arrow::array::{
    ArrayRef, BinaryArray, BooleanArray, Float64Array, Int16Array, StringArray, StructArray,
    UInt32Array, UInt64Array,
};
use arrow::datatypes::SchemaRef;
use arrow::record_batch::RecordBatch;
use parquet::arrow::ArrowWriter;
use parquet::basic::{Compression, ZstdLevel};
use parquet::file::metadata::KeyValue;
use parquet::file::properties::{EnabledStatistics, WriterProperties};
use parquet::schema::types::ColumnPath;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// How a file is written.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WriteOptions {
    /// Most rows in one row group.
    pub row_group_rows: usize,
    /// A row group closes once its image bytes reach this (frames only; states have none).
    pub row_group_image_bytes: usize,
    /// Replace an existing output instead of refusing to write.
    pub overwrite: bool,
}

impl WriteOptions {
    /// 64 MiB: large enough for efficient scans, small enough that a reader decoding one row
    /// group of images stays well within a laptop's memory.
    pub(crate) const DEFAULT_ROW_GROUP_IMAGE_BYTES: usize = 64 * 1024 * 1024;
}

impl Default for WriteOptions {
    fn default() -> Self {
        WriteOptions {
            row_group_rows: 8192,
            row_group_image_bytes: Self::DEFAULT_ROW_GROUP_IMAGE_BYTES,
            overwrite: false,
        }
    }
}

/// What a finished file holds.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct WriteSummary {
    /// The final path.
    pub path: PathBuf,
    pub rows: u64,
    /// File size, bytes.
    pub bytes: u64,
    pub row_groups: usize,
}

/// Writes `states.parquet`-style files: one [`StateRecord`] per row.
pub(crate) struct StateWriter {
    inner: TableWriter<StateRecord>,
}

impl StateWriter {
    /// Opens `<path>.tmp-<host>-<pid>-<nonce>` for writing; fails if `path` exists and `opts.overwrite` is false.
    pub(crate) fn create(
        path: &Path,
        meta: &DatasetMeta,
        opts: WriteOptions,
    ) -> Result<Self, DatasetError> {
        let inner = TableWriter::create(path, meta, opts, schema::state_columns())?;
        Ok(StateWriter { inner })
    }

    /// Buffers a row, writing a row group when the buffer is full. After an error, drop the
    /// writer (which removes the temporary file).
    pub(crate) fn push(&mut self, rec: &StateRecord) -> Result<(), DatasetError> {
        self.inner.push(rec)
    }

    /// Writes the last row group and the footer, then renames the file into place.
    pub(crate) fn finish(self) -> Result<WriteSummary, DatasetError> {
        self.inner.finish()
    }
}

/// Writes frame files: one [`FrameRecord`] per row, with the image in Hugging Face's layout.
pub struct FrameWriter {
    inner: TableWriter<FrameRecord>,
}

impl FrameWriter {
    /// Opens `<path>.tmp-<host>-<pid>-<nonce>` for writing; fails if `path` exists and `opts.overwrite` is false.
    pub fn create(
        path: &Path,
        meta: &DatasetMeta,
        opts: WriteOptions,
    ) -> Result<Self, DatasetError> {
        let inner = TableWriter::create(path, meta, opts, schema::frame_columns())?;
        Ok(FrameWriter { inner })
    }

    /// Buffers a row, writing a row group when the row or image-byte bound is reached. After an
    /// error, drop the writer (which removes the temporary file).
    pub fn push(&mut self, rec: &FrameRecord) -> Result<(), DatasetError> {
        self.inner.push(rec)
    }

    /// Writes the last row group and the footer, then renames the file into place.
    pub fn finish(self) -> Result<WriteSummary, DatasetError> {
        self.inner.finish()
    }
}

/// The shared machinery of both writers, over a column table.
struct TableWriter<R> {
    columns: Vec<Column<R>>,
    schema: SchemaRef,
    writer: ArrowWriter<File>,
    output: AtomicOutput,
    buffer: Vec<R>,
    buffer_image_bytes: usize,
    rows: u64,
    row_groups: usize,
    opts: WriteOptions,
}

impl<R: Clone> TableWriter<R> {
    fn create(
        path: &Path,
        meta: &DatasetMeta,
        opts: WriteOptions,
        columns: Vec<Column<R>>,
    ) -> Result<Self, DatasetError> {
        if opts.row_group_rows == 0 || opts.row_group_image_bytes == 0 {
            return Err(DatasetError::Options {
                path: path.to_path_buf(),
                message: "row_group_rows and row_group_image_bytes must be positive".into(),
            });
        }
        let metadata = schema::file_metadata(meta, &columns);
        let arrow_schema = schema::arrow_schema(&columns, &metadata);
        let props = writer_properties(&columns, &metadata, opts);
        let (output, file) = AtomicOutput::create(path, opts.overwrite)?;
        let writer = ArrowWriter::try_new(file, arrow_schema.clone(), Some(props))
            .map_err(|e| DatasetError::parquet(output.temp(), e))?;
        Ok(TableWriter {
            columns,
            schema: arrow_schema,
            writer,
            output,
            buffer: Vec::new(),
            buffer_image_bytes: 0,
            rows: 0,
            row_groups: 0,
            opts,
        })
    }

    fn push(&mut self, rec: &R) -> Result<(), DatasetError> {
        self.buffer_image_bytes += image_bytes(&self.columns, rec);
        self.buffer.push(rec.clone());
        if self.buffer.len() >= self.opts.row_group_rows
            || self.buffer_image_bytes >= self.opts.row_group_image_bytes
        {
            self.write_row_group()?;
        }
        Ok(())
    }

    /// Encodes the buffer as one record batch and closes it as one row group.
    fn write_row_group(&mut self) -> Result<(), DatasetError> {
        if self.buffer.is_empty() {
            return Ok(());
        }
        let arrays: Vec<ArrayRef> = self
            .columns
            .iter()
            .map(|c| column_array(c, &self.buffer))
            .collect();
        let batch = RecordBatch::try_new(self.schema.clone(), arrays)
            .map_err(|e| DatasetError::arrow(self.output.temp(), e))?;
        self.writer
            .write(&batch)
            .and_then(|()| self.writer.flush())
            .map_err(|e| DatasetError::parquet(self.output.temp(), e))?;
        self.rows += self.buffer.len() as u64;
        self.row_groups += 1;
        self.buffer.clear();
        self.buffer_image_bytes = 0;
        Ok(())
    }

    fn finish(mut self) -> Result<WriteSummary, DatasetError> {
        self.write_row_group()?;
        let TableWriter {
            writer,
            output,
            rows,
            row_groups,
            ..
        } = self;
        let file = writer
            .into_inner()
            .map_err(|e| DatasetError::parquet(output.temp(), e))?;
        let bytes = file
            .metadata()
            .map_err(|e| DatasetError::io(output.temp(), "stat", e))?
            .len();
        let path = output.path().to_path_buf();
        output.commit(file)?;
        Ok(WriteSummary {
            path,
            rows,
            bytes,
            row_groups,
        })
    }
}

/// zstd everywhere; on the image column no statistics (min/max of PNG bytes are useless and
/// bloat the footer and page index) and no dictionary (every frame is distinct).
fn writer_properties<R>(
    columns: &[Column<R>],
    metadata: &[(String, String)],
    opts: WriteOptions,
) -> WriterProperties {
    let kv: Vec<KeyValue> = metadata
        .iter()
        .map(|(k, v)| KeyValue::new(k.clone(), v.clone()))
        .collect();
    let mut builder = WriterProperties::builder()
        .set_compression(Compression::ZSTD(ZstdLevel::default()))
        .set_max_row_group_row_count(Some(opts.row_group_rows))
        .set_key_value_metadata(Some(kv));
    if columns.iter().any(|c| c.name == IMAGE) {
        for leaf in ["bytes", "path"] {
            let path = ColumnPath::new(vec![IMAGE.to_owned(), leaf.to_owned()]);
            builder = builder
                .set_column_statistics_enabled(path.clone(), EnabledStatistics::None)
                .set_column_write_page_header_statistics(path.clone(), false)
                .set_column_dictionary_enabled(path.clone(), false)
                // PNG bytes are deflate-compressed already: zstd on them costs about half
                // of the write time and saves under 1%.
                .set_column_compression(path, Compression::UNCOMPRESSED);
        }
    }
    builder.build()
}

fn image_bytes<R>(columns: &[Column<R>], rec: &R) -> usize {
    columns
        .iter()
        .map(|c| match c.access {
            Access::Image(get, _) => get(rec).len(),
            _ => 0,
        })
        .sum()
}

/// One column of the buffer as an Arrow array of the column's type.
fn column_array<R>(col: &Column<R>, rows: &[R]) -> ArrayRef {
    match col.access {
        Access::U32(get, _) => Arc::new(UInt32Array::from_iter_values(rows.iter().map(get))),
        Access::U64(get, _) => Arc::new(UInt64Array::from_iter_values(rows.iter().map(get))),
        Access::F64(get, _) => Arc::new(Float64Array::from_iter_values(rows.iter().map(get))),
        Access::OptF64(get, _) => Arc::new(rows.iter().map(get).collect::<Float64Array>()),
        Access::Bool(get, _) => {
            Arc::new(rows.iter().map(|r| Some(get(r))).collect::<BooleanArray>())
        }
        Access::OptBool(get, _) => Arc::new(rows.iter().map(get).collect::<BooleanArray>()),
        Access::Index(get, _) => Arc::new(Int16Array::from_iter_values(
            rows.iter().map(|r| i16::from(get(r))),
        )),
        Access::OptIndex(get, _) => Arc::new(
            rows.iter()
                .map(|r| get(r).map(i16::from))
                .collect::<Int16Array>(),
        ),
        Access::Split(get, _) => Arc::new(StringArray::from_iter_values(
            rows.iter().map(|r| get(r).name()),
        )),
        Access::Image(get, _) => {
            let bytes: ArrayRef = Arc::new(BinaryArray::from_iter_values(rows.iter().map(get)));
            let paths: ArrayRef = Arc::new(StringArray::new_null(rows.len()));
            Arc::new(StructArray::new(
                schema::image_fields(),
                vec![bytes, paths],
                None,
            ))
        }
    }
}
