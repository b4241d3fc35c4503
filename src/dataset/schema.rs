//! The column layout of fovea's Parquet files, defined once as tables of columns that the writer
//! and the reader both walk, so the two cannot drift apart.
//!
//! One column per scalar; arrays are flattened with suffixes (`marker_x_mm`, `camera_qw`, ...).
//! Types are chosen for the readers researchers use (pyarrow/pandas, Polars, DuckDB, Hugging Face
//! `datasets`): `UInt32` for counters, `Float64` for every measured quantity (the render stage
//! re-renders frames from the states, so they must round-trip bit for bit), `Boolean` for flags,
//! plain `Utf8` for the split (Parquet dictionary-encodes it on disk, yet every reader sees plain
//! strings), and `Int16` for action indices: signed so that `action - oracle_action` in numpy or
//! pandas cannot wrap around as `uint8` arithmetic would. The image is Hugging Face's `Image`
//! layout, a struct `{bytes: Binary, path: Utf8}` with `path` null.
//! `datasets/README.md` documents every column; keep it in step with these tables.

use super::record::{DatasetMeta, FrameRecord, Split, StateRecord, SCHEMA_VERSION};
use arrow::datatypes::{DataType, Field, Fields, Schema};
use std::collections::HashMap;
use std::sync::Arc;

/// Name of the image column (frames only).
pub(crate) const IMAGE: &str = "image";

/// Parquet/Arrow metadata keys written into every file.
pub(crate) mod keys {
    pub(crate) const PIPELINE: &str = "fovea.pipeline";
    pub(crate) const STAGE: &str = "fovea.stage";
    pub(crate) const SEED: &str = "fovea.seed";
    pub(crate) const CONFIG_HASH: &str = "fovea.config_hash";
    pub(crate) const VERSION: &str = "fovea.version";
    pub(crate) const SCHEMA_VERSION: &str = "fovea.schema_version";
    pub(crate) const ACTION_NAMES: &str = "fovea.action_names";
    /// Hugging Face `datasets` feature description.
    pub(crate) const HUGGINGFACE: &str = "huggingface";
}

/// Rows that carry a [`StateRecord`], so the state columns can be shared by both files.
pub(crate) trait StateRow {
    fn state(&self) -> &StateRecord;
    fn state_mut(&mut self) -> &mut StateRecord;
}

impl StateRow for StateRecord {
    fn state(&self) -> &StateRecord {
        self
    }
    fn state_mut(&mut self) -> &mut StateRecord {
        self
    }
}

impl StateRow for FrameRecord {
    fn state(&self) -> &StateRecord {
        &self.state
    }
    fn state_mut(&mut self) -> &mut StateRecord {
        &mut self.state
    }
}

/// How one column reads its value from a row and writes it back. The variant fixes the Arrow
/// type, so the writer, the reader, the schema and the Hugging Face features agree by
/// construction.
pub(crate) enum Access<R> {
    /// `UInt32`, not null.
    U32(fn(&R) -> u32, fn(&mut R, u32)),
    /// `UInt64`, not null.
    U64(fn(&R) -> u64, fn(&mut R, u64)),
    /// `Float64`, not null.
    F64(fn(&R) -> f64, fn(&mut R, f64)),
    /// `Float64`, nullable.
    OptF64(fn(&R) -> Option<f64>, fn(&mut R, Option<f64>)),
    /// `Boolean`, not null.
    Bool(fn(&R) -> bool, fn(&mut R, bool)),
    /// `Boolean`, nullable.
    OptBool(fn(&R) -> Option<bool>, fn(&mut R, Option<bool>)),
    /// An index into the action set, stored as `Int16`, not null.
    Index(fn(&R) -> u8, fn(&mut R, u8)),
    /// An index into the action set, stored as `Int16`, nullable.
    OptIndex(fn(&R) -> Option<u8>, fn(&mut R, Option<u8>)),
    /// The split's name, `Utf8`, not null.
    Split(fn(&R) -> Split, fn(&mut R, Split)),
    /// PNG bytes as a Hugging Face `Image` struct.
    Image(fn(&R) -> &[u8], fn(&mut R, Vec<u8>)),
}

/// One column of a file.
pub(crate) struct Column<R> {
    pub name: &'static str,
    pub access: Access<R>,
}

impl<R> Column<R> {
    /// The column's Arrow type.
    pub(crate) fn data_type(&self) -> DataType {
        match self.access {
            Access::U32(..) => DataType::UInt32,
            Access::U64(..) => DataType::UInt64,
            Access::F64(..) | Access::OptF64(..) => DataType::Float64,
            Access::Bool(..) | Access::OptBool(..) => DataType::Boolean,
            Access::Index(..) | Access::OptIndex(..) => DataType::Int16,
            Access::Split(..) => DataType::Utf8,
            Access::Image(..) => DataType::Struct(image_fields()),
        }
    }

    /// The column's Arrow field. Every field is declared nullable, even those that never hold a
    /// null: Hugging Face `datasets` uses the features in the `huggingface` metadata only for
    /// fields equal to its own (always nullable) schema, so a non-nullable `image` field would
    /// load as a raw struct instead of an `Image`.
    pub(crate) fn field(&self) -> Field {
        Field::new(self.name, self.data_type(), true)
    }

    /// The column's Hugging Face feature, as JSON.
    pub(crate) fn hf_feature(&self) -> &'static str {
        match self.access {
            Access::U32(..) => r#"{"dtype":"uint32","_type":"Value"}"#,
            Access::U64(..) => r#"{"dtype":"uint64","_type":"Value"}"#,
            Access::F64(..) | Access::OptF64(..) => r#"{"dtype":"float64","_type":"Value"}"#,
            Access::Bool(..) | Access::OptBool(..) => r#"{"dtype":"bool","_type":"Value"}"#,
            Access::Index(..) | Access::OptIndex(..) => r#"{"dtype":"int16","_type":"Value"}"#,
            Access::Split(..) => r#"{"dtype":"string","_type":"Value"}"#,
            Access::Image(..) => r#"{"_type":"Image"}"#,
        }
    }
}

/// The children of the image struct, in Hugging Face's order.
pub(crate) fn image_fields() -> Fields {
    Fields::from(vec![
        Field::new("bytes", DataType::Binary, true),
        Field::new("path", DataType::Utf8, true),
    ])
}

/// Builds a state column for any [`StateRow`]: `st!(name, Variant, field path)` reads
/// `row.state().<path>` and writes `row.state_mut().<path> = value`.
macro_rules! st {
    ($name:literal, $kind:ident, $($path:tt)+) => {
        Column {
            name: $name,
            access: Access::$kind(|r: &R| r.state().$($path)+, |r: &mut R, v| {
                r.state_mut().$($path)+ = v
            }),
        }
    };
}

/// Builds a frame-only column: `fr!(name, Variant, field path)` on a [`FrameRecord`].
macro_rules! fr {
    ($name:literal, $kind:ident, $($path:tt)+) => {
        Column {
            name: $name,
            access: Access::$kind(|r: &FrameRecord| r.$($path)+, |r: &mut FrameRecord, v| {
                r.$($path)+ = v
            }),
        }
    };
}

/// The columns of a state row, in file order (also the middle part of a frame row).
pub(crate) fn state_columns<R: StateRow>() -> Vec<Column<R>> {
    vec![
        st!("episode", U32, episode),
        st!("step", U32, step),
        st!("time_s", F64, time_s),
        st!("split", Split, split),
        st!("marker_x_mm", F64, marker_mm[0]),
        st!("marker_y_mm", F64, marker_mm[1]),
        st!("marker_z_mm", F64, marker_mm[2]),
        st!("tip_x_mm", F64, tip_mm[0]),
        st!("tip_y_mm", F64, tip_mm[1]),
        st!("tip_z_mm", F64, tip_mm[2]),
        st!("tip_camera_x_mm", F64, tip_camera_mm[0]),
        st!("tip_camera_y_mm", F64, tip_camera_mm[1]),
        st!("tip_camera_z_mm", F64, tip_camera_mm[2]),
        st!("shaft_axis_x", F64, shaft_axis[0]),
        st!("shaft_axis_y", F64, shaft_axis[1]),
        st!("shaft_axis_z", F64, shaft_axis[2]),
        st!("trocar_x_mm", F64, trocar_mm[0]),
        st!("trocar_y_mm", F64, trocar_mm[1]),
        st!("trocar_z_mm", F64, trocar_mm[2]),
        st!("eye_centre_x_mm", F64, eye_centre_mm[0]),
        st!("eye_centre_y_mm", F64, eye_centre_mm[1]),
        st!("eye_centre_z_mm", F64, eye_centre_mm[2]),
        st!("insertion_depth_mm", F64, insertion_depth_mm),
        st!("tip_retina_distance_mm", F64, tip_retina_distance_mm),
        st!("retina_contact", Bool, retina_contact),
        st!("camera_x_mm", F64, camera_mm[0]),
        st!("camera_y_mm", F64, camera_mm[1]),
        st!("camera_z_mm", F64, camera_mm[2]),
        st!("camera_qw", F64, camera_quat[0]),
        st!("camera_qx", F64, camera_quat[1]),
        st!("camera_qy", F64, camera_quat[2]),
        st!("camera_qz", F64, camera_quat[3]),
        st!("arm_x_mm", F64, arm_joints[0]),
        st!("arm_y_mm", F64, arm_joints[1]),
        st!("arm_focus_mm", F64, arm_joints[2]),
        st!("arm_tilt_rad", F64, arm_joints[3]),
        st!("fov_centre_x_mm", F64, fov_centre_mm[0]),
        st!("fov_centre_y_mm", F64, fov_centre_mm[1]),
        st!("centring_error_mm", F64, centring_error_mm),
        st!("marker_visible", Bool, marker_visible),
        st!("action", OptIndex, action),
        st!("action_random", OptBool, action_random),
        st!("reward", OptF64, reward),
        st!("terminated", Bool, terminated),
        st!("truncated", Bool, truncated),
        st!("oracle_action", Index, oracle_action),
        st!("trocar_azimuth_rad", F64, params.trocar_azimuth_rad),
        st!("tremor_hz", F64, params.tremor_hz),
        st!("tremor_amplitude_mm", F64, params.tremor_amplitude_mm),
        st!("wander_speed_mm_s", F64, params.wander_speed_mm_s),
    ]
}

/// The columns of a frame row, in file order: the image first (dataset viewers show the first
/// column most prominently), then the state columns, the pixel labels and the look parameters.
pub(crate) fn frame_columns() -> Vec<Column<FrameRecord>> {
    let mut cols = vec![Column {
        name: IMAGE,
        access: Access::Image(
            |r: &FrameRecord| r.png.as_slice(),
            |r: &mut FrameRecord, v| r.png = v,
        ),
    }];
    cols.extend(state_columns::<FrameRecord>());
    cols.extend([
        fr!("resolution", U32, resolution),
        fr!("marker_u_px", F64, pixels.marker_u_px),
        fr!("marker_v_px", F64, pixels.marker_v_px),
        fr!("ellipse_u_px", F64, pixels.ellipse_u_px),
        fr!("ellipse_v_px", F64, pixels.ellipse_v_px),
        fr!("ellipse_major_px", F64, pixels.ellipse_major_px),
        fr!("ellipse_minor_px", F64, pixels.ellipse_minor_px),
        fr!("ellipse_angle_rad", F64, pixels.ellipse_angle_rad),
        fr!("fundus_seed", U64, look.fundus_seed),
        fr!("light_spot_x_mm", F64, look.light_spot_x_mm),
        fr!("light_spot_y_mm", F64, look.light_spot_y_mm),
        fr!("light_spot_radius_mm", F64, look.light_spot_radius_mm),
        fr!("light_intensity", F64, look.light_intensity),
        fr!(
            "light_colour_temperature_k",
            F64,
            look.light_colour_temperature_k
        ),
        fr!("light_ambient", F64, look.light_ambient),
        fr!("shadow_strength", F64, look.shadow_strength),
        fr!("noise_sigma", F64, look.noise_sigma),
        fr!("focus_height_mm", F64, look.focus_height_mm),
    ]);
    cols
}

/// The `huggingface` metadata value: `{"info": {"features": {...}}}` with one feature per
/// column, in column order (written by hand because `serde_json`'s map would sort the keys).
pub(crate) fn hf_features<R>(columns: &[Column<R>]) -> String {
    let entries: Vec<String> = columns
        .iter()
        .map(|c| format!("{}:{}", json_string(c.name), c.hf_feature()))
        .collect();
    format!(r#"{{"info":{{"features":{{{}}}}}}}"#, entries.join(","))
}

fn json_string(s: &str) -> String {
    serde_json::Value::String(s.to_owned()).to_string()
}

/// The `fovea.*` key-value metadata of a file, in a fixed order.
pub(crate) fn fovea_metadata(meta: &DatasetMeta) -> Vec<(String, String)> {
    let names = serde_json::Value::Array(
        meta.action_names
            .iter()
            .map(|n| serde_json::Value::String(n.clone()))
            .collect(),
    );
    vec![
        (keys::PIPELINE.into(), meta.pipeline.clone()),
        (keys::STAGE.into(), meta.stage.clone()),
        (keys::SEED.into(), meta.seed.to_string()),
        (keys::CONFIG_HASH.into(), meta.config_hash.clone()),
        (keys::VERSION.into(), meta.fovea_version.clone()),
        (keys::SCHEMA_VERSION.into(), SCHEMA_VERSION.to_string()),
        (keys::ACTION_NAMES.into(), names.to_string()),
    ]
}

/// Every metadata entry of a file: the `fovea.*` keys and the Hugging Face features.
pub(crate) fn file_metadata<R>(meta: &DatasetMeta, columns: &[Column<R>]) -> Vec<(String, String)> {
    let mut kv = fovea_metadata(meta);
    kv.push((keys::HUGGINGFACE.into(), hf_features(columns)));
    kv
}

/// The Arrow schema of a file, carrying the metadata too (pyarrow shows it as
/// `schema.metadata`, which is where Hugging Face `datasets` looks for its features).
pub(crate) fn arrow_schema<R>(columns: &[Column<R>], metadata: &[(String, String)]) -> Arc<Schema> {
    let fields: Vec<Field> = columns.iter().map(Column::field).collect();
    let md: HashMap<String, String> = metadata.iter().cloned().collect();
    Arc::new(Schema::new_with_metadata(fields, md))
}

/// Parses the `fovea.*` metadata back into a [`DatasetMeta`] and the schema version it names.
/// `lookup` returns a key's value; errors name the missing or malformed key.
pub(crate) fn parse_metadata(
    lookup: impl Fn(&str) -> Option<String>,
) -> Result<(DatasetMeta, u32), (String, String)> {
    let get = |key: &str| lookup(key).ok_or_else(|| (key.to_owned(), "missing".to_owned()));
    let seed_text = get(keys::SEED)?;
    let seed = seed_text
        .parse::<u64>()
        .map_err(|e| (keys::SEED.to_owned(), format!("`{seed_text}`: {e}")))?;
    let version_text = get(keys::SCHEMA_VERSION)?;
    let version = version_text.parse::<u32>().map_err(|e| {
        (
            keys::SCHEMA_VERSION.to_owned(),
            format!("`{version_text}`: {e}"),
        )
    })?;
    let names_text = get(keys::ACTION_NAMES)?;
    let action_names: Vec<String> = serde_json::from_str(&names_text).map_err(|e| {
        (
            keys::ACTION_NAMES.to_owned(),
            format!("not a JSON array of strings: {e}"),
        )
    })?;
    let meta = DatasetMeta {
        pipeline: get(keys::PIPELINE)?,
        stage: get(keys::STAGE)?,
        seed,
        config_hash: get(keys::CONFIG_HASH)?,
        fovea_version: get(keys::VERSION)?,
        action_names,
    };
    Ok((meta, version))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashSet;

    #[test]
    fn column_names_are_unique_and_fixed_names_present() {
        let cols = frame_columns();
        let names: Vec<&str> = cols.iter().map(|c| c.name).collect();
        let unique: HashSet<&str> = names.iter().copied().collect();
        assert_eq!(unique.len(), names.len(), "duplicate column names");
        for fixed in [
            "image",
            "episode",
            "step",
            "split",
            "oracle_action",
            "marker_u_px",
            "marker_v_px",
            "marker_visible",
        ] {
            assert!(unique.contains(fixed), "missing {fixed}");
        }
        // The frame file holds every state column.
        for c in state_columns::<StateRecord>() {
            assert!(unique.contains(c.name), "frames lack {}", c.name);
        }
    }

    #[test]
    fn fixed_types() {
        let cols = frame_columns();
        let ty = |n: &str| cols.iter().find(|c| c.name == n).unwrap().data_type();
        assert_eq!(ty("episode"), DataType::UInt32);
        assert_eq!(ty("step"), DataType::UInt32);
        assert_eq!(ty("split"), DataType::Utf8);
        assert_eq!(ty("oracle_action"), DataType::Int16);
        assert_eq!(ty("action"), DataType::Int16);
        assert_eq!(ty("marker_visible"), DataType::Boolean);
        assert_eq!(ty("marker_u_px"), DataType::Float64);
        assert_eq!(ty("image"), DataType::Struct(image_fields()));
    }

    #[test]
    fn hf_features_is_json_in_column_order() {
        let cols = frame_columns();
        let text = hf_features(&cols);
        let v: serde_json::Value = serde_json::from_str(&text).unwrap();
        let feats = v["info"]["features"].as_object().unwrap();
        assert_eq!(feats.len(), cols.len());
        assert_eq!(feats["image"]["_type"], "Image");
        assert_eq!(feats["episode"]["dtype"], "uint32");
        assert_eq!(feats["action"]["dtype"], "int16");
        assert_eq!(feats["split"]["dtype"], "string");
        assert_eq!(feats["fundus_seed"]["dtype"], "uint64");
        assert_eq!(feats["marker_visible"]["dtype"], "bool");
        assert_eq!(feats["reward"]["dtype"], "float64");
        // Order as written (serde_json's map sorts, so check the raw text).
        let first = text.find("\"image\"").unwrap();
        let second = text.find("\"episode\"").unwrap();
        let last = text.find("\"focus_height_mm\"").unwrap();
        assert!(first < second && second < last);
    }

    #[test]
    fn metadata_round_trips() {
        let meta = DatasetMeta {
            pipeline: "p".into(),
            stage: "s".into(),
            seed: u64::MAX,
            config_hash: "abc".into(),
            fovea_version: "0.1.0".into(),
            action_names: vec!["stay".into(), "left \"quoted\"".into()],
        };
        let kv: HashMap<String, String> = fovea_metadata(&meta).into_iter().collect();
        let (back, version) = parse_metadata(|k| kv.get(k).cloned()).unwrap();
        assert_eq!(back, meta);
        assert_eq!(version, SCHEMA_VERSION);
        let err = parse_metadata(|k| (k != keys::STAGE).then(|| kv[k].clone())).unwrap_err();
        assert_eq!(err.0, keys::STAGE);
    }
}
