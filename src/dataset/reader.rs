//! Reads fovea's Parquet files back into rows, exactly: every `f64` comes back bit for bit, since
//! the render stage re-renders frames from the simulate stage's states.
//!
//! Columns are found by name, not position, so a file whose columns another tool reordered still
//! reads; columns fovea does not know are ignored, and reading only projects the columns needed
//! (so [`read_states`] on a frames file skips the image bytes).

use super::record::{
    DatasetMeta, FrameRecord, LookParams, PixelLabels, SceneParams, Split, StateRecord,
    SCHEMA_VERSION,
};
use super::schema::{self, Access, Column};
use super::DatasetError;
use arrow::array::{
    Array, BinaryArray, BooleanArray, Float64Array, Int16Array, StringArray, StructArray,
    UInt32Array, UInt64Array,
};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::arrow_reader::RowSelection;
use parquet::arrow::ProjectionMask;
use std::fs::File;
use std::ops::Range;
use std::path::{Path, PathBuf};

/// Reads every row of a states file (or the state part of a frames file) and its metadata.
/// Every `action` and `oracle_action` is checked to index the file's action set
/// (`fovea.action_names`): a file made elsewhere (`--only`, shards from other machines) must
/// not reach code that indexes by them.
pub fn read_states(path: &Path) -> Result<(Vec<StateRecord>, DatasetMeta), DatasetError> {
    let (rows, meta) = read_table(
        path,
        &schema::state_columns::<StateRecord>(),
        blank_state,
        None,
    )?;
    check_actions(path, rows.iter(), &meta)?;
    Ok((rows, meta))
}

/// Reads every row of a frames file, images included, and its metadata; actions are checked
/// as in [`read_states`].
pub fn read_frames(path: &Path) -> Result<(Vec<FrameRecord>, DatasetMeta), DatasetError> {
    read_frame_rows(path, None)
}

/// [`read_frames`] of all rows, or of only the rows in `select`: ascending, non-overlapping
/// ranges of row indices into the files read as one, of which this file's rows start at
/// `*offset` (advanced past them here). The pages of the other rows are skipped, not decoded.
fn read_frame_rows(
    path: &Path,
    select: Option<(&[Range<usize>], &mut usize)>,
) -> Result<(Vec<FrameRecord>, DatasetMeta), DatasetError> {
    let (rows, meta) = read_table(
        path,
        &schema::frame_columns(),
        || FrameRecord {
            state: blank_state(),
            png: Vec::new(),
            resolution: 0,
            pixels: PixelLabels::default(),
            look: LookParams::default(),
        },
        select,
    )?;
    check_actions(path, rows.iter().map(|f| &f.state), &meta)?;
    Ok((rows, meta))
}

/// [`read_frames_of`] of only the rows in `ranges`: ascending, non-overlapping ranges of row
/// indices into the files read as one (as [`read_states_of`] numbers its rows). This is how a
/// stage takes a few frames of a large split (an evaluation set, thumbnails) without holding
/// every image: pick the rows from the states, which read without the image column, then read
/// the images of those rows only. A range past the last row, or out of order, is an error.
pub(crate) fn read_frames_ranges_of(
    files: &[PathBuf],
    ranges: &[Range<usize>],
) -> Result<(Vec<FrameRecord>, DatasetMeta), DatasetError> {
    let first = || {
        files
            .first()
            .map_or_else(|| PathBuf::from("(no files given)"), Clone::clone)
    };
    if let Some(w) = ranges.windows(2).find(|w| w[1].start < w[0].end) {
        return Err(DatasetError::Rows {
            path: first(),
            message: format!(
                "rows {:?} then {:?}: ranges must be ascending and apart",
                w[0], w[1]
            ),
        });
    }
    let mut offset = 0usize;
    let read = read_split(files, |p| read_frame_rows(p, Some((ranges, &mut offset))))?;
    if let Some(r) = ranges.iter().find(|r| r.end > offset) {
        return Err(DatasetError::Rows {
            path: first(),
            message: format!("rows {r:?} asked of a split of {offset} rows"),
        });
    }
    Ok(read)
}

/// [`read_states`] of several files read as one: the split of a sharded stage, whose merged
/// manifest lists its shard files in shard order (`store::split_files`; shards are consecutive
/// episode slices, so rows stay in episode order).
pub fn read_states_of(files: &[PathBuf]) -> Result<(Vec<StateRecord>, DatasetMeta), DatasetError> {
    read_split(files, read_states)
}

/// [`read_frames`] of several files read as one (see [`read_states_of`]).
pub fn read_frames_of(files: &[PathBuf]) -> Result<(Vec<FrameRecord>, DatasetMeta), DatasetError> {
    read_split(files, read_frames)
}

/// Checks that every action index in `states` (rows of `path`, in order) names one of the
/// file's actions.
fn check_actions<'a>(
    path: &Path,
    states: impl Iterator<Item = &'a StateRecord>,
    meta: &DatasetMeta,
) -> Result<(), DatasetError> {
    let n = meta.action_names.len();
    for (row, s) in states.enumerate() {
        let bad = [
            ("action", s.action),
            ("oracle_action", Some(s.oracle_action)),
        ]
        .into_iter()
        .find(|(_, v)| v.is_some_and(|v| v as usize >= n));
        if let Some((column, Some(v))) = bad {
            return Err(DatasetError::column(
                path,
                column,
                format!(
                    "row {row} (from 0): {v} is not an action index; the file's action set has \
                     {n} ({})",
                    meta.action_names.join(", ")
                ),
            ));
        }
    }
    Ok(())
}

/// Reads the files, concatenated in order; they must agree on their metadata, except
/// `config_hash`: it records the whole pipeline a shard's run had, which may differ in stages
/// after this one (`fovea merge` checks that the shards' own settings and inputs agree).
fn read_split<R>(
    files: &[PathBuf],
    mut read: impl FnMut(&Path) -> Result<(Vec<R>, DatasetMeta), DatasetError>,
) -> Result<(Vec<R>, DatasetMeta), DatasetError> {
    let Some((first, rest)) = files.split_first() else {
        return Err(DatasetError::Empty {
            path: PathBuf::from("(no files given)"),
        });
    };
    let (mut rows, meta) = read(first)?;
    for p in rest {
        let (more, mut m) = read(p)?;
        m.config_hash.clone_from(&meta.config_hash);
        if m != meta {
            return Err(DatasetError::metadata(
                p,
                "fovea.*",
                format!(
                    "differs from {} (shards of different pipelines)",
                    first.display()
                ),
            ));
        }
        rows.extend(more);
    }
    Ok((rows, meta))
}

/// A row whose every field is overwritten by the columns (all columns are required).
fn blank_state() -> StateRecord {
    StateRecord {
        episode: 0,
        step: 0,
        time_s: 0.0,
        split: Split::Train,
        marker_mm: [0.0; 3],
        tip_mm: [0.0; 3],
        tip_camera_mm: [0.0; 3],
        shaft_axis: [0.0; 3],
        trocar_mm: [0.0; 3],
        eye_centre_mm: [0.0; 3],
        insertion_depth_mm: 0.0,
        tip_retina_distance_mm: 0.0,
        retina_contact: false,
        camera_mm: [0.0; 3],
        camera_quat: [0.0; 4],
        arm_joints: [0.0; 4],
        fov_centre_mm: [0.0; 2],
        centring_error_mm: 0.0,
        marker_visible: false,
        action: None,
        action_random: None,
        reward: None,
        terminated: false,
        truncated: false,
        oracle_action: 0,
        params: SceneParams::default(),
    }
}

pub(super) fn meta_of(
    path: &Path,
    builder: &ParquetRecordBatchReaderBuilder<File>,
) -> Result<DatasetMeta, DatasetError> {
    let kv = builder.metadata().file_metadata().key_value_metadata();
    let lookup = |key: &str| {
        kv.and_then(|kv| kv.iter().find(|e| e.key == key))
            .and_then(|e| e.value.clone())
    };
    let (meta, version) = schema::parse_metadata(lookup)
        .map_err(|(key, message)| DatasetError::metadata(path, key, message))?;
    if version != SCHEMA_VERSION {
        return Err(DatasetError::SchemaVersion {
            path: path.to_path_buf(),
            found: version,
            expected: SCHEMA_VERSION,
        });
    }
    Ok(meta)
}

/// Reads `columns` of every row of `path`, or of the rows in `select` (see
/// [`read_frame_rows`]: ranges over several files, this one's rows starting at the offset).
fn read_table<R>(
    path: &Path,
    columns: &[Column<R>],
    blank: impl Fn() -> R,
    select: Option<(&[Range<usize>], &mut usize)>,
) -> Result<(Vec<R>, DatasetMeta), DatasetError> {
    let file = File::open(path).map_err(|e| DatasetError::io(path, "open", e))?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file)
        .map_err(|e| DatasetError::parquet(path, e))?;
    let meta = meta_of(path, &builder)?;

    let file_schema = builder.schema().clone();
    let mut roots = Vec::with_capacity(columns.len());
    for c in columns {
        let index = file_schema
            .index_of(c.name)
            .map_err(|_| DatasetError::column(path, c.name, "missing"))?;
        roots.push(index);
    }
    let mask = ProjectionMask::roots(builder.parquet_schema(), roots);
    let mut builder = builder.with_projection(mask);
    if let Some((ranges, offset)) = select {
        let n = usize::try_from(builder.metadata().file_metadata().num_rows()).map_err(|_| {
            DatasetError::Rows {
                path: path.to_path_buf(),
                message: "a negative row count in the footer".into(),
            }
        })?;
        let start = *offset;
        let local = ranges.iter().filter_map(|r| {
            let (s, e) = (r.start.max(start), r.end.min(start + n));
            (s < e).then(|| s - start..e - start)
        });
        builder = builder.with_row_selection(RowSelection::from_consecutive_ranges(local, n));
        *offset += n;
    }
    let reader = builder
        .build()
        .map_err(|e| DatasetError::parquet(path, e))?;

    let mut rows = Vec::new();
    for batch in reader {
        let batch = batch.map_err(|e| DatasetError::arrow(path, e))?;
        let start = rows.len();
        rows.extend((0..batch.num_rows()).map(|_| blank()));
        let chunk = &mut rows[start..];
        for c in columns {
            let array = batch
                .column_by_name(c.name)
                .ok_or_else(|| DatasetError::column(path, c.name, "missing from a batch"))?;
            fill(c, array.as_ref(), chunk).map_err(|m| DatasetError::column(path, c.name, m))?;
        }
    }
    Ok((rows, meta))
}

/// Downcasts `array` to `A`, naming both types when it is something else.
fn typed<'a, A: 'static>(array: &'a dyn Array, expected: &str) -> Result<&'a A, String> {
    array
        .as_any()
        .downcast_ref::<A>()
        .ok_or_else(|| format!("expected {expected}, found {}", array.data_type()))
}

fn no_nulls(array: &dyn Array) -> Result<(), String> {
    match array.null_count() {
        0 => Ok(()),
        n => Err(format!("{n} nulls in a column that cannot be null")),
    }
}

fn index(v: i16) -> Result<u8, String> {
    u8::try_from(v).map_err(|_| format!("action index {v} outside 0..=255"))
}

/// Writes one column's values into the rows.
fn fill<R>(col: &Column<R>, array: &dyn Array, rows: &mut [R]) -> Result<(), String> {
    match col.access {
        Access::U32(_, set) => {
            let a: &UInt32Array = typed(array, "UInt32")?;
            no_nulls(a)?;
            rows.iter_mut()
                .zip(a.values().iter())
                .for_each(|(r, &v)| set(r, v));
        }
        Access::U64(_, set) => {
            let a: &UInt64Array = typed(array, "UInt64")?;
            no_nulls(a)?;
            rows.iter_mut()
                .zip(a.values().iter())
                .for_each(|(r, &v)| set(r, v));
        }
        Access::F64(_, set) => {
            let a: &Float64Array = typed(array, "Float64")?;
            no_nulls(a)?;
            rows.iter_mut()
                .zip(a.values().iter())
                .for_each(|(r, &v)| set(r, v));
        }
        Access::OptF64(_, set) => {
            let a: &Float64Array = typed(array, "Float64")?;
            rows.iter_mut().zip(a.iter()).for_each(|(r, v)| set(r, v));
        }
        Access::Bool(_, set) => {
            let a: &BooleanArray = typed(array, "Boolean")?;
            no_nulls(a)?;
            rows.iter_mut()
                .zip(a.values().iter())
                .for_each(|(r, v)| set(r, v));
        }
        Access::OptBool(_, set) => {
            let a: &BooleanArray = typed(array, "Boolean")?;
            rows.iter_mut().zip(a.iter()).for_each(|(r, v)| set(r, v));
        }
        Access::Index(_, set) => {
            let a: &Int16Array = typed(array, "Int16")?;
            no_nulls(a)?;
            for (r, &v) in rows.iter_mut().zip(a.values().iter()) {
                set(r, index(v)?);
            }
        }
        Access::OptIndex(_, set) => {
            let a: &Int16Array = typed(array, "Int16")?;
            for (r, v) in rows.iter_mut().zip(a.iter()) {
                set(r, v.map(index).transpose()?);
            }
        }
        Access::Split(_, set) => {
            let a: &StringArray = typed(array, "Utf8")?;
            no_nulls(a)?;
            for (r, name) in rows.iter_mut().zip(a.iter().flatten()) {
                let split =
                    Split::from_name(name).ok_or_else(|| format!("unknown split `{name}`"))?;
                set(r, split);
            }
        }
        Access::Image(_, set) => {
            let s: &StructArray = typed(array, "Struct{bytes, path}")?;
            no_nulls(s)?;
            let bytes = s
                .column_by_name("bytes")
                .ok_or_else(|| "struct has no `bytes` field".to_owned())?;
            let bytes: &BinaryArray = typed(bytes.as_ref(), "Binary")?;
            no_nulls(bytes)?;
            for (r, v) in rows.iter_mut().zip(bytes.iter().flatten()) {
                set(r, v.to_vec());
            }
        }
    }
    Ok(())
}
