//! `predictions.parquet`: one row per frame a policy acted on (closed loop) or labelled (open
//! loop), with the oracle's label, the chosen action, the per-action scores and the marker's
//! offset, so that any metric of `metrics.json` can be recomputed from it (columns documented
//! in `datasets/README.md`). Written atomically (`dataset::atomic`), zstd-compressed.

use crate::dataset::atomic::AtomicOutput;
use crate::dataset::{schema, DatasetError, DatasetMeta};
use arrow::array::{
    ArrayRef, BooleanArray, Float64Array, ListArray, StringArray, UInt32Array, UInt8Array,
};
use arrow::datatypes::{Field, Float32Type, Float64Type, Schema};
use arrow::record_batch::RecordBatch;
use parquet::arrow::ArrowWriter;
use parquet::basic::{Compression, ZstdLevel};
use parquet::file::metadata::KeyValue;
use parquet::file::properties::WriterProperties;
use std::path::Path;
use std::sync::Arc;

/// Version of this column layout, in the file's `fovea.predictions_version` metadata key
/// (2: `margins`, `regret_mm` and `action_regrets_mm` added).
pub(crate) const PREDICTIONS_VERSION: u32 = 2;

/// How the frames were produced.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Mode {
    /// The policy's own actions drove the scene.
    ClosedLoop,
    /// Frames of the render stage's test split, recorded under the behaviour policy.
    OpenLoop,
}

impl Mode {
    pub(crate) fn name(self) -> &'static str {
        match self {
            Mode::ClosedLoop => "closed_loop",
            Mode::OpenLoop => "open_loop",
        }
    }
}

/// One row.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct PredictionRow {
    pub mode: Mode,
    pub policy: String,
    pub episode: u32,
    pub step: u32,
    /// The oracle's action for this frame.
    pub label: u8,
    /// The policy's action.
    pub action: u8,
    /// One per action, summing to 1.
    pub scores: Vec<f32>,
    /// One per action: the margins AUC ranks by (`evaluation::margins`).
    pub margins: Vec<f32>,
    pub q_values: Option<Vec<f32>>,
    /// One per action: its one-step regret by the oracle's prediction model, mm
    /// (`evaluation::regret`).
    pub action_regrets_mm: Vec<f64>,
    /// Marker minus field-of-view centre in the retina plane, mm.
    pub offset_mm: [f64; 2],
    /// Marker's projected centre minus the image centre, px (u right, v down).
    pub offset_px: [f64; 2],
    pub centring_error_mm: f64,
    pub centring_error_px: f64,
    /// The marker centre images inside the field stop in this frame.
    pub in_view: bool,
    /// Eq. 8 reward after the policy's action (closed loop); None open loop.
    pub reward: Option<f64>,
    /// The policy's action lost the marker (closed loop); None open loop.
    pub terminated: Option<bool>,
}

fn list(values: impl Iterator<Item = Option<Vec<f32>>>) -> ListArray {
    ListArray::from_iter_primitive::<Float32Type, _, _>(
        values.map(|v| v.map(|v| v.into_iter().map(Some).collect::<Vec<_>>())),
    )
}

fn list64(values: impl Iterator<Item = Vec<f64>>) -> ListArray {
    ListArray::from_iter_primitive::<Float64Type, _, _>(
        values.map(|v| Some(v.into_iter().map(Some).collect::<Vec<_>>())),
    )
}

impl PredictionRow {
    /// The regret of the chosen action, mm.
    pub(crate) fn regret_mm(&self) -> f64 {
        self.action_regrets_mm[self.action as usize]
    }
}

/// Writes `rows` to `path` (refusing to replace an existing file), with the `fovea.*` metadata
/// of `meta`.
pub(crate) fn write_predictions(
    path: &Path,
    meta: &DatasetMeta,
    rows: &[PredictionRow],
) -> Result<u64, DatasetError> {
    write_columns(path, meta, columns(rows))?;
    Ok(rows.len() as u64)
}

/// Writes the rows of the robustness benchmark's levels to `path` (`robustness.parquet`): the
/// columns of `predictions.parquet` after two of their own, `condition` and `severity` (1 the
/// mildest), so any figure of `metrics.json`'s `robustness` block recomputes from it beside
/// the nominal rows of `predictions.parquet`.
pub(crate) fn write_level_rows(
    path: &Path,
    meta: &DatasetMeta,
    levels: &[(&str, u32, &[PredictionRow])],
) -> Result<u64, DatasetError> {
    let rows: Vec<PredictionRow> = levels
        .iter()
        .flat_map(|(_, _, r)| r.iter().cloned())
        .collect();
    let condition = levels
        .iter()
        .flat_map(|(c, _, r)| std::iter::repeat_n(*c, r.len()));
    let severity = levels
        .iter()
        .flat_map(|(_, s, r)| std::iter::repeat_n(*s, r.len()));
    let mut all: Vec<(&str, ArrayRef)> = vec![
        (
            "condition",
            Arc::new(StringArray::from_iter_values(condition)),
        ),
        (
            "severity",
            Arc::new(UInt32Array::from_iter_values(severity)),
        ),
    ];
    all.extend(columns(&rows));
    write_columns(path, meta, all)?;
    Ok(rows.len() as u64)
}

/// The columns of `rows`, in the file's order.
fn columns(rows: &[PredictionRow]) -> Vec<(&'static str, ArrayRef)> {
    let f64s = |f: fn(&PredictionRow) -> f64| -> ArrayRef {
        Arc::new(Float64Array::from_iter_values(rows.iter().map(f)))
    };
    vec![
        (
            "mode",
            Arc::new(StringArray::from_iter_values(
                rows.iter().map(|r| r.mode.name()),
            )),
        ),
        (
            "policy",
            Arc::new(StringArray::from_iter_values(
                rows.iter().map(|r| r.policy.as_str()),
            )),
        ),
        (
            "episode",
            Arc::new(UInt32Array::from_iter_values(
                rows.iter().map(|r| r.episode),
            )),
        ),
        (
            "step",
            Arc::new(UInt32Array::from_iter_values(rows.iter().map(|r| r.step))),
        ),
        (
            "label",
            Arc::new(UInt8Array::from_iter_values(rows.iter().map(|r| r.label))),
        ),
        (
            "action",
            Arc::new(UInt8Array::from_iter_values(rows.iter().map(|r| r.action))),
        ),
        (
            "scores",
            Arc::new(list(rows.iter().map(|r| Some(r.scores.clone())))),
        ),
        (
            "q_values",
            Arc::new(list(rows.iter().map(|r| r.q_values.clone()))),
        ),
        (
            "margins",
            Arc::new(list(rows.iter().map(|r| Some(r.margins.clone())))),
        ),
        ("regret_mm", f64s(PredictionRow::regret_mm)),
        (
            "action_regrets_mm",
            Arc::new(list64(rows.iter().map(|r| r.action_regrets_mm.clone()))),
        ),
        ("offset_x_mm", f64s(|r| r.offset_mm[0])),
        ("offset_y_mm", f64s(|r| r.offset_mm[1])),
        ("offset_u_px", f64s(|r| r.offset_px[0])),
        ("offset_v_px", f64s(|r| r.offset_px[1])),
        ("centring_error_mm", f64s(|r| r.centring_error_mm)),
        ("centring_error_px", f64s(|r| r.centring_error_px)),
        (
            "in_view",
            Arc::new(
                rows.iter()
                    .map(|r| Some(r.in_view))
                    .collect::<BooleanArray>(),
            ),
        ),
        (
            "reward",
            Arc::new(rows.iter().map(|r| r.reward).collect::<Float64Array>()),
        ),
        (
            "terminated",
            Arc::new(rows.iter().map(|r| r.terminated).collect::<BooleanArray>()),
        ),
    ]
}

/// Writes `columns` as one Parquet file at `path` (atomically), with the `fovea.*` metadata of
/// `meta` and this layout's version.
fn write_columns(
    path: &Path,
    meta: &DatasetMeta,
    columns: Vec<(&str, ArrayRef)>,
) -> Result<(), DatasetError> {
    let mut kv = schema::fovea_metadata(meta);
    // The frame layout's version does not describe this file; its own does.
    kv.retain(|(k, _)| !k.ends_with("schema_version"));
    kv.push((
        "fovea.predictions_version".into(),
        PREDICTIONS_VERSION.to_string(),
    ));
    // Every field nullable, as in the datasets (Hugging Face ignores non-nullable features).
    let fields: Vec<Field> = columns
        .iter()
        .map(|(name, a)| Field::new(*name, a.data_type().clone(), true))
        .collect();
    let arrow_schema = Arc::new(Schema::new_with_metadata(
        fields,
        kv.iter()
            .cloned()
            .collect::<std::collections::HashMap<_, _>>(),
    ));
    let props = WriterProperties::builder()
        .set_compression(Compression::ZSTD(ZstdLevel::default()))
        .set_key_value_metadata(Some(
            kv.iter()
                .map(|(k, v)| KeyValue::new(k.clone(), v.clone()))
                .collect(),
        ))
        .build();
    let (output, file) = AtomicOutput::create(path, false)?;
    let batch = RecordBatch::try_new(
        arrow_schema.clone(),
        columns.into_iter().map(|(_, a)| a).collect(),
    )
    .map_err(|e| DatasetError::arrow(output.temp(), e))?;
    let mut writer = ArrowWriter::try_new(file, arrow_schema, Some(props))
        .map_err(|e| DatasetError::parquet(output.temp(), e))?;
    writer
        .write(&batch)
        .map_err(|e| DatasetError::parquet(output.temp(), e))?;
    let file = writer
        .into_inner()
        .map_err(|e| DatasetError::parquet(output.temp(), e))?;
    output.commit(file)?;
    Ok(())
}
