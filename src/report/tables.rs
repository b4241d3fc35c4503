//! The report's row-level inputs as polars DataFrames: the evaluate stage's
//! `predictions.parquet` (read with arrow-rs, which takes the contract's `u8` label and action
//! columns as they are, then handed to polars) and the train stage's `steps.csv` (read through
//! [`crate::dataset::csv`], the crate's one CSV path).
//!
//! Prediction columns: `mode`, `policy` (strings); `episode`, `step`, `label`, `action` (Int64);
//! `offset_x_mm`, `offset_y_mm`, `offset_u_px`, `offset_v_px`, `centring_error_mm` (Float64);
//! and `q_0 .. q_{n-1}` (Float64, null where the policy has no Q-values).
//! Step columns: `episode`, `step`, `action`, `oracle` (Int64) and `offset_x_mm`,
//! `offset_y_mm`, `offset_u_px`, `offset_v_px`, `reward`, `epsilon` (Float64).

use crate::dataset::csv::{CsvError, CsvTable};
use arrow::array::{Array, AsArray};
use arrow::compute::cast;
use arrow::datatypes::DataType as ArrowType;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use polars::prelude::{Column, DataFrame, PolarsError};
use std::fs::File;
use std::path::{Path, PathBuf};

/// Why an input table could not be read.
#[derive(Debug, thiserror::Error)]
pub enum TableError {
    #[error("{path}: {message}")]
    Read { path: PathBuf, message: String },
    #[error("{path} line {line}: {message}")]
    Line {
        path: PathBuf,
        line: usize,
        message: String,
    },
    #[error("{path}: {source}")]
    Polars {
        path: PathBuf,
        #[source]
        source: PolarsError,
    },
}

impl From<CsvError> for TableError {
    fn from(e: CsvError) -> Self {
        match e {
            CsvError::Line {
                path,
                line,
                message,
            } => TableError::Line {
                path,
                line,
                message,
            },
            CsvError::Header {
                path,
                found,
                expected,
            } => TableError::Read {
                path,
                message: format!("header is `{found}`, expected `{expected}`"),
            },
        }
    }
}

fn read_err(path: &Path) -> impl Fn(String) -> TableError + '_ {
    move |message| TableError::Read {
        path: path.to_path_buf(),
        message,
    }
}

const INT_COLUMNS: [&str; 4] = ["episode", "step", "label", "action"];
const FLOAT_COLUMNS: [&str; 5] = [
    "offset_x_mm",
    "offset_y_mm",
    "offset_u_px",
    "offset_v_px",
    "centring_error_mm",
];

/// Reads `predictions.parquet`; `actions` is the number of actions (the width of `q_values`).
pub(crate) fn read_predictions(path: &Path, actions: usize) -> Result<DataFrame, TableError> {
    let err = read_err(path);
    let file = File::open(path).map_err(|e| err(e.to_string()))?;
    let reader = ParquetRecordBatchReaderBuilder::try_new(file)
        .map_err(|e| err(e.to_string()))?
        .build()
        .map_err(|e| err(e.to_string()))?;
    let mut strings: [Vec<Option<String>>; 2] = [Vec::new(), Vec::new()];
    let mut ints: Vec<Vec<Option<i64>>> = vec![Vec::new(); INT_COLUMNS.len()];
    let mut floats: Vec<Vec<Option<f64>>> = vec![Vec::new(); FLOAT_COLUMNS.len()];
    let mut q: Vec<Vec<Option<f64>>> = vec![Vec::new(); actions];
    for batch in reader {
        let batch = batch.map_err(|e| err(e.to_string()))?;
        let column = |name: &str, to: &ArrowType| {
            let c = batch
                .column_by_name(name)
                .ok_or_else(|| err(format!("no column `{name}`")))?;
            cast(c, to).map_err(|e| err(format!("column `{name}`: {e}")))
        };
        for (i, name) in ["mode", "policy"].iter().enumerate() {
            let c = column(name, &ArrowType::Utf8)?;
            let c = c.as_string::<i32>();
            strings[i].extend((0..c.len()).map(|r| c.is_valid(r).then(|| c.value(r).to_string())));
        }
        for (i, name) in INT_COLUMNS.iter().enumerate() {
            let c = column(name, &ArrowType::Int64)?;
            let c = c.as_primitive::<arrow::datatypes::Int64Type>();
            ints[i].extend((0..c.len()).map(|r| c.is_valid(r).then(|| c.value(r))));
        }
        for (i, name) in FLOAT_COLUMNS.iter().enumerate() {
            let c = column(name, &ArrowType::Float64)?;
            let c = c.as_primitive::<arrow::datatypes::Float64Type>();
            floats[i].extend((0..c.len()).map(|r| c.is_valid(r).then(|| c.value(r))));
        }
        let rows = batch.num_rows();
        match batch.column_by_name("q_values") {
            None => q
                .iter_mut()
                .for_each(|c| c.extend(std::iter::repeat_n(None, rows))),
            Some(list) => {
                let list = list
                    .as_list_opt::<i32>()
                    .ok_or_else(|| err("column `q_values` is not a list".into()))?;
                for r in 0..rows {
                    let values = if list.is_valid(r) {
                        let v = cast(&list.value(r), &ArrowType::Float64)
                            .map_err(|e| err(format!("column `q_values`: {e}")))?;
                        let v = v.as_primitive::<arrow::datatypes::Float64Type>();
                        Some(v.values().to_vec())
                    } else {
                        None
                    };
                    for (a, col) in q.iter_mut().enumerate() {
                        col.push(values.as_ref().and_then(|v| v.get(a).copied()));
                    }
                }
            }
        }
    }
    let mut cols = Vec::new();
    for (i, name) in ["mode", "policy"].iter().enumerate() {
        cols.push(Column::new((*name).into(), std::mem::take(&mut strings[i])));
    }
    for (name, values) in INT_COLUMNS.iter().zip(ints) {
        cols.push(Column::new((*name).into(), values));
    }
    for (name, values) in FLOAT_COLUMNS.iter().zip(floats) {
        cols.push(Column::new((*name).into(), values));
    }
    for (a, values) in q.into_iter().enumerate() {
        cols.push(Column::new(format!("q_{a}").into(), values));
    }
    DataFrame::new_infer_height(cols).map_err(|source| TableError::Polars {
        path: path.to_path_buf(),
        source,
    })
}

/// Integer and float columns of `steps.csv`, by header name (order and extra columns free).
const STEP_INTS: [&str; 4] = ["episode", "step", "action", "oracle"];
const STEP_FLOATS: [&str; 6] = [
    "offset_x_mm",
    "offset_y_mm",
    "offset_u_px",
    "offset_v_px",
    "reward",
    "epsilon",
];

/// Parses the text of a train stage's `steps.csv` (one row per training step); `path` only
/// labels errors. Empty fields are nulls.
pub(crate) fn parse_steps(text: &str, path: &Path) -> Result<DataFrame, TableError> {
    let table = CsvTable::parse(text, path)?;
    let int_at: Vec<usize> = STEP_INTS
        .iter()
        .map(|n| table.column(n))
        .collect::<Result<_, _>>()?;
    let float_at: Vec<usize> = STEP_FLOATS
        .iter()
        .map(|n| table.column(n))
        .collect::<Result<_, _>>()?;
    let mut ints: Vec<Vec<Option<i64>>> = vec![Vec::new(); STEP_INTS.len()];
    let mut floats: Vec<Vec<Option<f64>>> = vec![Vec::new(); STEP_FLOATS.len()];
    for row in table.rows() {
        for (&at, col) in int_at.iter().zip(&mut ints) {
            col.push(row.opt(at)?);
        }
        for (&at, col) in float_at.iter().zip(&mut floats) {
            col.push(row.opt(at)?);
        }
    }
    let mut cols = Vec::new();
    for (name, values) in STEP_INTS.iter().zip(ints) {
        cols.push(Column::new((*name).into(), values));
    }
    for (name, values) in STEP_FLOATS.iter().zip(floats) {
        cols.push(Column::new((*name).into(), values));
    }
    DataFrame::new_infer_height(cols).map_err(|source| TableError::Polars {
        path: path.to_path_buf(),
        source,
    })
}

/// Reads a train stage's `steps.csv`.
pub(crate) fn read_steps(path: &Path) -> Result<DataFrame, TableError> {
    let text = std::fs::read_to_string(path).map_err(|e| read_err(path)(e.to_string()))?;
    parse_steps(&text, path)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn steps_parse_by_header_name_with_nulls() {
        let text = "episode,step,offset_x_mm,offset_y_mm,offset_u_px,offset_v_px,action,oracle,reward,epsilon\n\
                    0,0,0.5,-0.25,3,-1.5,2,1,-0.56,1\n\
                    0,1,0.4,-0.2,2.5,-1.25,,1,,0.99\n";
        let df = parse_steps(text, Path::new("steps.csv")).unwrap();
        assert_eq!(df.height(), 2);
        let action: Vec<Option<i64>> = df.column("action").unwrap().i64().unwrap().iter().collect();
        assert_eq!(action, vec![Some(2), None]);
        let x: Vec<Option<f64>> = df
            .column("offset_x_mm")
            .unwrap()
            .f64()
            .unwrap()
            .iter()
            .collect();
        assert_eq!(x, vec![Some(0.5), Some(0.4)]);
        let bad = text.replace("0,1,0.4", "0,x,0.4");
        match parse_steps(&bad, Path::new("steps.csv")) {
            Err(TableError::Line { line, message, .. }) => {
                assert_eq!(line, 3);
                assert!(message.contains("step"), "{message}");
            }
            other => panic!("{other:?}"),
        }
        assert!(parse_steps("episode,step\n", Path::new("s.csv")).is_err());
    }
}
