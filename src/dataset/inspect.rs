//! A human-readable summary of a dataset file or folder (`fovea inspect`), computed with Polars:
//! schema, row counts, splits with their rows and episodes, the oracle's action balance and the
//! file metadata. Image bytes are never loaded (the `image` column is left out of the read).
//!
//! This build of Polars has no `u8`, `u16` or `i8` series (each dtype feature rebuilds Polars),
//! yet fovea's own files use `u8` (the evaluate stage's `predictions.parquet`). Columns of those
//! types are read with arrow-rs and widened to `i32` for the statistics; the schema still shows
//! their real type. A column of a type neither reads (none in fovea's files) is left out of the
//! statistics, never an error.

use super::schema::{keys, IMAGE};
use super::DatasetError;
use arrow::array::AsArray;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ProjectionMask;
use polars::prelude::{
    ArrowDataType, DataFrame, DataType, IdxSize, NamedFrom, ParquetReader, PolarsError, SerReader,
    Series,
};
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::fs::File;
use std::path::{Path, PathBuf};

/// Summarises `path`, a `.parquet` file or a folder whose `.parquet` files (not recursing) are
/// taken together as one dataset, e.g. `datasets/<pipeline>/render/`.
pub fn inspect(path: &Path) -> Result<String, DatasetError> {
    inspect_files(path, &parquet_files(path)?)
}

/// Summarises `files` taken together as the dataset named `path` (for a merged sharded stage:
/// the shard files its manifest lists, `store::dataset_files`).
pub fn inspect_files(path: &Path, files: &[PathBuf]) -> Result<String, DatasetError> {
    if files.is_empty() {
        return Err(DatasetError::Empty {
            path: path.to_path_buf(),
        });
    }
    let mut parts = Vec::with_capacity(files.len());
    for f in files {
        parts.push(FilePart::read(f)?);
    }
    Ok(report(path, &parts))
}

/// The files that make up the dataset at `path`, sorted by name.
fn parquet_files(path: &Path) -> Result<Vec<PathBuf>, DatasetError> {
    let meta = std::fs::metadata(path).map_err(|e| DatasetError::io(path, "stat", e))?;
    if !meta.is_dir() {
        return Ok(vec![path.to_path_buf()]);
    }
    let mut files = Vec::new();
    for entry in std::fs::read_dir(path).map_err(|e| DatasetError::io(path, "list", e))? {
        let entry = entry.map_err(|e| DatasetError::io(path, "list", e))?;
        let p = entry.path();
        // `<name>.parquet.tmp-<host>-<pid>-<nonce>` files are unfinished outputs and do not match.
        if p.extension().is_some_and(|e| e == "parquet") && p.is_file() {
            files.push(p);
        }
    }
    if files.is_empty() {
        return Err(DatasetError::Empty {
            path: path.to_path_buf(),
        });
    }
    files.sort();
    Ok(files)
}

/// What one file contributes to the report.
struct FilePart {
    path: PathBuf,
    bytes: u64,
    row_groups: usize,
    /// `(column, type)` in file order.
    schema: Vec<(String, String)>,
    metadata: Vec<(String, String)>,
    /// Every column except the image.
    frame: DataFrame,
}

impl FilePart {
    fn read(path: &Path) -> Result<FilePart, DatasetError> {
        let polars_err = |source: PolarsError| DatasetError::Polars {
            path: path.to_path_buf(),
            source,
        };
        let file = File::open(path).map_err(|e| DatasetError::io(path, "open", e))?;
        let bytes = file
            .metadata()
            .map_err(|e| DatasetError::io(path, "stat", e))?
            .len();
        let mut reader = ParquetReader::new(file);
        let arrow_schema = reader.schema().map_err(polars_err)?;
        let schema: Vec<(String, String)> = arrow_schema
            .iter()
            .map(|(name, field)| (name.to_string(), type_name(&field.dtype)))
            .collect();
        let file_meta = reader.get_metadata().map_err(polars_err)?;
        let row_groups = file_meta.row_groups.len();
        let metadata: Vec<(String, String)> = file_meta
            .key_value_metadata()
            .iter()
            .flatten()
            .map(|kv| (kv.key.clone(), kv.value.clone().unwrap_or_default()))
            .collect();
        let mut columns = Vec::new();
        let mut small = Vec::new();
        for (name, field) in arrow_schema.iter() {
            match &field.dtype {
                _ if name.as_str() == IMAGE => {}
                ArrowDataType::UInt8 | ArrowDataType::UInt16 | ArrowDataType::Int8 => {
                    small.push(name.to_string())
                }
                dtype if polars_reads(dtype) => columns.push(name.to_string()),
                _ => {}
            }
        }
        let mut frame = reader
            .with_columns(Some(columns))
            .finish()
            .map_err(polars_err)?;
        for (name, values) in small_int_columns(path, &small)? {
            frame
                .with_column(Series::new(name.as_str().into(), values).into())
                .map_err(polars_err)?;
        }
        Ok(FilePart {
            path: path.to_path_buf(),
            bytes,
            row_groups,
            schema,
            metadata,
            frame,
        })
    }
}

/// Whether this build of Polars makes a series of `dtype` (see the module doc).
fn polars_reads(dtype: &ArrowDataType) -> bool {
    match dtype {
        ArrowDataType::Boolean
        | ArrowDataType::Int16
        | ArrowDataType::Int32
        | ArrowDataType::Int64
        | ArrowDataType::UInt32
        | ArrowDataType::UInt64
        | ArrowDataType::Float32
        | ArrowDataType::Float64
        | ArrowDataType::Utf8
        | ArrowDataType::LargeUtf8
        | ArrowDataType::Utf8View
        | ArrowDataType::Binary
        | ArrowDataType::LargeBinary
        | ArrowDataType::BinaryView => true,
        ArrowDataType::List(f) | ArrowDataType::LargeList(f) => polars_reads(&f.dtype),
        ArrowDataType::Struct(fields) => fields.iter().all(|f| polars_reads(&f.dtype)),
        _ => false,
    }
}

/// A column's name and its values widened to `i32` (None: a missing value).
type WideColumn = (String, Vec<Option<i32>>);

/// The `u8`, `u16` or `i8` columns `names` of the file at `path`, read with arrow-rs and
/// widened to `i32` (missing values kept).
fn small_int_columns(path: &Path, names: &[String]) -> Result<Vec<WideColumn>, DatasetError> {
    if names.is_empty() {
        return Ok(Vec::new());
    }
    let file = File::open(path).map_err(|e| DatasetError::io(path, "open", e))?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file)
        .map_err(|e| DatasetError::parquet(path, e))?;
    let arrow_schema = builder.schema().clone();
    let roots: Vec<usize> = names
        .iter()
        .filter_map(|n| arrow_schema.index_of(n).ok())
        .collect();
    let mask = ProjectionMask::roots(builder.parquet_schema(), roots);
    let reader = builder
        .with_projection(mask)
        .build()
        .map_err(|e| DatasetError::parquet(path, e))?;
    let mut out: Vec<WideColumn> = names.iter().map(|n| (n.clone(), Vec::new())).collect();
    for batch in reader {
        let batch = batch.map_err(|e| DatasetError::arrow(path, e))?;
        for (name, values) in out.iter_mut() {
            let Some(column) = batch.column_by_name(name) else {
                continue;
            };
            let wide = arrow::compute::cast(column, &arrow::datatypes::DataType::Int32)
                .map_err(|e| DatasetError::arrow(path, e))?;
            values.extend(wide.as_primitive::<arrow::datatypes::Int32Type>().iter());
        }
    }
    Ok(out)
}

/// Polars' name of an Arrow type, spelling out struct fields (`struct{bytes: binary, ...}`)
/// where Polars' own display would only say `struct[2]`.
fn type_name(dtype: &ArrowDataType) -> String {
    match dtype {
        ArrowDataType::Struct(fields) => {
            let inner: Vec<String> = fields
                .iter()
                .map(|f| format!("{}: {}", f.name, type_name(&f.dtype)))
                .collect();
            format!("struct{{{}}}", inner.join(", "))
        }
        other => DataType::from_arrow_dtype(other).to_string(),
    }
}

fn share(part: u64, whole: u64) -> f64 {
    if whole == 0 {
        0.0
    } else {
        100.0 * part as f64 / whole as f64
    }
}

/// Counts of each value of the key columns: `group_by(keys).count()` over `frame`, as a map
/// from the formatted key values to the count.
fn counts(frame: &DataFrame, keys: &[&str]) -> Result<BTreeMap<Vec<String>, u64>, PolarsError> {
    let counted = frame
        .group_by(keys.iter().copied())?
        .select([keys[0]])
        .count()?;
    let count_name = format!("{}_count", keys[0]);
    let n = counted.column(&count_name)?.idx()?.clone();
    let key_columns: Vec<_> = keys
        .iter()
        .map(|k| counted.column(k).and_then(|c| c.cast(&DataType::String)))
        .collect::<Result<_, _>>()?;
    let mut out = BTreeMap::new();
    for row in 0..counted.height() {
        let mut key = Vec::with_capacity(keys.len());
        for c in &key_columns {
            key.push(c.str()?.get(row).unwrap_or("null").to_owned());
        }
        let count: IdxSize = n.get(row).unwrap_or(0);
        out.insert(key, u64::from(count));
    }
    Ok(out)
}

/// The dataset-wide statistics, or why they could not be computed (files with different
/// columns, a file that is not a fovea dataset).
struct Stats {
    rows: u64,
    /// split -> (rows, episodes)
    splits: BTreeMap<String, (u64, u64)>,
    episodes: u64,
    /// oracle action index -> rows (index formatted; "null" for missing values)
    actions: BTreeMap<String, u64>,
}

fn stats(parts: &[FilePart]) -> Result<Stats, PolarsError> {
    let wanted = ["split", "episode", "oracle_action"];
    let mut all: Option<DataFrame> = None;
    for p in parts {
        let df = p.frame.select(wanted)?;
        match all.as_mut() {
            None => all = Some(df),
            Some(acc) => {
                acc.vstack_mut_owned(df)?;
            }
        }
    }
    let all = all.unwrap_or_default();
    let rows = all.height() as u64;
    let rows_per_split = counts(&all, &["split"])?;
    let pairs = counts(&all, &["split", "episode"])?;
    let mut splits: BTreeMap<String, (u64, u64)> = BTreeMap::new();
    for (key, n) in rows_per_split {
        splits.entry(key[0].clone()).or_default().0 = n;
    }
    for key in pairs.keys() {
        splits.entry(key[0].clone()).or_default().1 += 1;
    }
    let actions = counts(&all, &["oracle_action"])?
        .into_iter()
        .map(|(k, n)| (k[0].clone(), n))
        .collect();
    Ok(Stats {
        rows,
        splits,
        episodes: pairs.len() as u64,
        actions,
    })
}

/// Splits in their natural order (train, val, test), any others after, by name.
fn split_order(name: &str) -> (usize, &str) {
    let rank = ["train", "val", "test"]
        .iter()
        .position(|s| *s == name)
        .unwrap_or(3);
    (rank, name)
}

fn report(path: &Path, parts: &[FilePart]) -> String {
    let mut out = String::new();
    // Writing into a String cannot fail; `let _ =` keeps clippy and the reader calm.
    let _ = writeln!(out, "dataset: {} ({} file(s))", path.display(), parts.len());
    for p in parts {
        let _ = writeln!(
            out,
            "  {}: {} rows, {} row group(s), {:.2} MB",
            p.path.display(),
            p.frame.height(),
            p.row_groups,
            p.bytes as f64 / 1e6
        );
    }

    let first = &parts[0];
    let same_schema = parts.iter().all(|p| p.schema == first.schema);
    let _ = writeln!(out, "\nschema ({} columns):", first.schema.len());
    for (name, ty) in &first.schema {
        let _ = writeln!(out, "  {name}: {ty}");
    }
    if !same_schema {
        for p in &parts[1..] {
            if p.schema != first.schema {
                let _ = writeln!(out, "  (differs in {}:)", p.path.display());
                for (name, ty) in &p.schema {
                    let _ = writeln!(out, "    {name}: {ty}");
                }
            }
        }
    }

    let action_names: Vec<String> = first
        .metadata
        .iter()
        .find(|(k, _)| k == keys::ACTION_NAMES)
        .and_then(|(_, v)| serde_json::from_str(v).ok())
        .unwrap_or_default();

    match stats(parts) {
        Ok(s) => {
            let _ = writeln!(out, "\nrows: {}", s.rows);
            let _ = writeln!(out, "episodes: {}", s.episodes);
            let _ = writeln!(out, "splits:");
            let mut splits: Vec<_> = s.splits.iter().collect();
            splits.sort_by(|a, b| split_order(a.0).cmp(&split_order(b.0)));
            for (name, (rows, episodes)) in splits {
                let _ = writeln!(
                    out,
                    "  {name}: {rows} rows ({:.1}%), {episodes} episode(s)",
                    share(*rows, s.rows)
                );
            }
            let _ = writeln!(out, "oracle action balance:");
            // Every named action, including those that never occur (an imbalance worth
            // seeing), then any index the names do not cover.
            let mut actions: Vec<(Option<usize>, String, u64)> = (0..action_names.len())
                .map(|i| {
                    (
                        Some(i),
                        i.to_string(),
                        s.actions.get(&i.to_string()).copied().unwrap_or(0),
                    )
                })
                .collect();
            for (k, n) in &s.actions {
                let index = k.parse::<usize>().ok();
                if index.is_none_or(|i| i >= action_names.len()) {
                    actions.push((index, k.clone(), *n));
                }
            }
            actions.sort_by(|a, b| a.0.cmp(&b.0).then(a.1.cmp(&b.1)));
            for (index, key, n) in actions {
                let name = index
                    .and_then(|i| action_names.get(i))
                    .map_or("?", String::as_str);
                let _ = writeln!(out, "  {key} {name}: {n} ({:.1}%)", share(n, s.rows));
            }
        }
        Err(e) => {
            let rows: usize = parts.iter().map(|p| p.frame.height()).sum();
            let _ = writeln!(out, "\nrows: {rows}");
            let _ = writeln!(out, "(no split/episode/action statistics: {e})");
        }
    }

    let _ = writeln!(out, "\nmetadata:");
    for (key, value) in &first.metadata {
        if key == "ARROW:schema" {
            continue; // base64 of the Arrow schema printed above
        }
        let shown = if key == keys::HUGGINGFACE {
            let n = serde_json::from_str::<serde_json::Value>(value)
                .ok()
                .and_then(|v| v["info"]["features"].as_object().map(|m| m.len()));
            match n {
                Some(n) => format!("(Hugging Face features of {n} columns)"),
                None => "(unparsable Hugging Face features)".to_owned(),
            }
        } else {
            value.clone()
        };
        let _ = writeln!(out, "  {key}: {shown}");
        for p in &parts[1..] {
            let other = p.metadata.iter().find(|(k, _)| k == key).map(|(_, v)| v);
            if other != Some(value) {
                let _ = writeln!(
                    out,
                    "    but {} in {}",
                    other.map_or("absent", String::as_str),
                    p.path.display()
                );
            }
        }
    }
    out
}
