//! The frames file as Python sees it: written here with synthetic PNG frames and known labels,
//! then read by pyarrow, pandas, Polars and DuckDB and decoded with PIL in a child Python
//! process, whose JSON report is compared with what was written. Needs the packages of
//! `common::python()` (a venv is built from PyPI on first use).

use crate::common;

use fovea::dataset::{
    DatasetMeta, FrameRecord, FrameWriter, LookParams, PixelLabels, SceneParams, Split,
    StateRecord, WriteOptions,
};
use serde_json::Value;
use std::path::Path;
use std::process::Command;

const SIDE: u32 = 16;
const ACTIONS: [&str; 5] = ["stay", "left", "right", "up", "down"];

/// The synthetic frame of row `i`: RGB, each channel a different function of (u, v, i), so
/// orientation, channel order and row order all show in the sums and sampled pixels.
fn pixel(i: usize, u: u32, v: u32) -> [u8; 3] {
    [
        (u * 16 + i as u32) as u8,
        (v * 16) as u8,
        ((u * 3 + v * 5 + i as u32 * 40) % 256) as u8,
    ]
}

fn rgb(i: usize) -> Vec<u8> {
    let mut data = Vec::with_capacity((SIDE * SIDE * 3) as usize);
    for v in 0..SIDE {
        for u in 0..SIDE {
            data.extend(pixel(i, u, v));
        }
    }
    data
}

fn png(i: usize) -> Vec<u8> {
    let mut out = Vec::new();
    let mut enc = png::Encoder::new(&mut out, SIDE, SIDE);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let mut w = enc.write_header().unwrap();
    w.write_image_data(&rgb(i)).unwrap();
    w.finish().unwrap();
    out
}

fn frame(i: usize) -> FrameRecord {
    let last = i == 2;
    let x = i as f64;
    let state = StateRecord {
        episode: 7,
        step: i as u32,
        time_s: 0.05 * x,
        split: Split::Val,
        marker_mm: [0.1 * x, -0.2, 0.3],
        tip_mm: [1.0, 2.0, 3.0 + x],
        tip_camera_mm: [0.5, -0.5, 20.0],
        shaft_axis: [0.0, 0.6, 0.8],
        trocar_mm: [5.0, 0.0, 10.0],
        eye_centre_mm: [0.0, 0.0, 12.0],
        insertion_depth_mm: 14.5,
        tip_retina_distance_mm: 1.25 - 0.1 * x,
        retina_contact: i == 1,
        camera_mm: [0.0, 0.0, 100.0],
        camera_quat: [0.0, 1.0, 0.0, 0.0],
        arm_joints: [0.1, 0.2, 0.3, 0.01 * x],
        fov_centre_mm: [0.05 * x, 0.0],
        centring_error_mm: 0.1 + 0.01 * x,
        marker_visible: i != 1,
        action: [Some(3u8), Some(0), None][i],
        action_random: (!last).then_some(i == 0),
        reward: (!last).then_some(-0.1 - x),
        terminated: last,
        truncated: false,
        oracle_action: [4u8, 1, 2][i],
        params: SceneParams {
            trocar_azimuth_rad: 1.2,
            tremor_hz: 9.0,
            tremor_amplitude_mm: 0.02,
            wander_speed_mm_s: 0.5,
        },
    };
    FrameRecord {
        state,
        png: png(i),
        resolution: SIDE,
        pixels: PixelLabels {
            // Awkward values: they must come out of every reader bit for bit.
            marker_u_px: 7.25 + 0.1 * x,
            marker_v_px: 3.0 + 1.0 / 3.0 + x,
            ellipse_u_px: 7.3,
            ellipse_v_px: 3.4,
            ellipse_major_px: 2.5,
            ellipse_minor_px: 2.25,
            ellipse_angle_rad: -0.3,
        },
        look: LookParams {
            fundus_seed: u64::MAX - i as u64,
            light_spot_x_mm: 0.1,
            light_spot_y_mm: -0.1,
            light_spot_radius_mm: 3.0,
            light_intensity: 1.0,
            light_colour_temperature_k: 4500.0,
            light_ambient: 0.1,
            shadow_strength: 0.5,
            noise_sigma: 2.0,
            focus_height_mm: 0.0,
        },
    }
}

const SCRIPT: &str = r#"
import io, json, sys
import duckdb, pandas as pd, polars as pl, pyarrow as pa, pyarrow.parquet as pq
from PIL import Image

path = sys.argv[1]
out = {}

# pyarrow: types, metadata (Arrow schema and Parquet key-value), statistics, images.
table = pq.read_table(path)
out["rows"] = table.num_rows
out["arrow_types"] = {f.name: str(f.type) for f in table.schema}
schema_md = {k.decode(): v.decode() for k, v in (table.schema.metadata or {}).items()}
pf = pq.ParquetFile(path)
file_md = {k.decode(): v.decode() for k, v in (pf.metadata.metadata or {}).items()}
out["schema_metadata"] = {k: v for k, v in schema_md.items() if k != "ARROW:schema"}
out["file_metadata"] = {k: v for k, v in file_md.items() if k != "ARROW:schema"}
stats = {}
rg = pf.metadata.row_group(0)
for c in range(rg.num_columns):
    col = rg.column(c)
    stats[col.path_in_schema] = col.is_stats_set
out["has_statistics"] = stats

# Hugging Face features against the actual Arrow types (what `datasets` would cast to).
features = json.loads(schema_md["huggingface"])["info"]["features"]
out["feature_names"] = list(features)
mismatch = []
for name, feat in features.items():
    if feat["_type"] == "Image":
        want = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    else:
        want = pa.type_for_alias(feat["dtype"])
    # `datasets` applies a feature only where its (nullable) field equals the file's field.
    if table.schema.field(name) != pa.field(name, want, nullable=True):
        mismatch.append(f"{name}: feature {feat} vs arrow {table.schema.field(name)}")
out["feature_mismatch"] = mismatch

images = []
for cell in table.column("image").to_pylist():
    img = Image.open(io.BytesIO(cell["bytes"]))
    img.load()
    px = img.load()
    images.append({
        "mode": img.mode,
        "size": list(img.size),
        "path": cell["path"],
        "channel_sums": [sum(img.getdata(band=b)) for b in range(3)],
        "px_3_5": list(px[3, 5]),
        "px_15_0": list(px[15, 0]),
    })
out["images"] = images

# pandas.
df = pd.read_parquet(path)
out["pandas"] = {
    "dtypes": {c: str(df[c].dtype) for c in ["episode", "step", "split", "oracle_action",
                                             "marker_visible", "marker_u_px", "action"]},
    "split": [str(s) for s in df["split"]],
    "split_is_str": all(isinstance(s, str) for s in df["split"]),
    "marker_u_px": [float(x) for x in df["marker_u_px"]],
    "marker_v_px": [float(x) for x in df["marker_v_px"]],
    "action": [None if pd.isna(x) else int(x) for x in df["action"]],
    "oracle_action": [int(x) for x in df["oracle_action"]],
    "marker_visible": [bool(x) for x in df["marker_visible"]],
    "fundus_seed": [int(x) for x in df["fundus_seed"]],
}

# Polars.
pdf = pl.read_parquet(path)
out["polars"] = {
    "dtypes": {c: str(pdf.schema[c]) for c in ["episode", "split", "oracle_action", "action",
                                                "marker_visible", "marker_u_px", "image"]},
    "split": pdf["split"].to_list(),
    "marker_v_px": pdf["marker_v_px"].to_list(),
    "action": pdf["action"].to_list(),
}

# DuckDB.
con = duckdb.connect()
desc = con.execute(f"DESCRIBE SELECT * FROM read_parquet('{path}')").fetchall()
out["duckdb"] = {
    "types": {row[0]: row[1] for row in desc},
    "by_split": con.execute(
        f"SELECT split, count(*), count(DISTINCT episode) FROM read_parquet('{path}') GROUP BY split"
    ).fetchall(),
    "oracle": [r[0] for r in con.execute(
        f"SELECT oracle_action FROM read_parquet('{path}') ORDER BY step").fetchall()],
    "png_len": [r[0] for r in con.execute(
        f"SELECT octet_length(image.bytes) FROM read_parquet('{path}') ORDER BY step").fetchall()],
    "marker_u_px": [r[0] for r in con.execute(
        f"SELECT marker_u_px FROM read_parquet('{path}') ORDER BY step").fetchall()],
    "kv_keys": sorted({r[0].decode() if isinstance(r[0], bytes) else r[0] for r in con.execute(
        f"SELECT key FROM parquet_kv_metadata('{path}')").fetchall()}),
}
print(json.dumps(out))
"#;

fn run_python(path: &Path, dir: &Path) -> Value {
    let script = dir.join("read.py");
    std::fs::write(&script, SCRIPT).unwrap();
    let out = Command::new(common::python())
        .arg(&script)
        .arg(path)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "python failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "bad JSON from python ({e}):\n{}",
            String::from_utf8_lossy(&out.stdout)
        )
    })
}

#[test]
fn python_readers_see_what_fovea_wrote() {
    let dir = common::scratch("python-interop");
    let path = dir.join("val.parquet");
    let meta = DatasetMeta {
        pipeline: "interop".into(),
        stage: "render".into(),
        seed: 42,
        config_hash: "ab".repeat(32),
        fovea_version: env!("CARGO_PKG_VERSION").into(),
        action_names: ACTIONS.map(String::from).to_vec(),
    };
    let frames: Vec<FrameRecord> = (0..3).map(frame).collect();
    // Two row groups, so readers must stitch them.
    let opts = WriteOptions {
        row_group_rows: 2,
        ..WriteOptions::default()
    };
    let mut w = FrameWriter::create(&path, &meta, opts).unwrap();
    for f in &frames {
        w.push(f).unwrap();
    }
    let summary = w.finish().unwrap();
    assert_eq!((summary.rows, summary.row_groups), (3, 2));

    let out = run_python(&path, &dir);

    // pyarrow.
    assert_eq!(out["rows"], 3);
    let ty = &out["arrow_types"];
    assert_eq!(ty["image"], "struct<bytes: binary, path: string>");
    assert_eq!(ty["episode"], "uint32");
    assert_eq!(ty["step"], "uint32");
    assert_eq!(ty["split"], "string");
    assert_eq!(ty["oracle_action"], "int16");
    assert_eq!(ty["action"], "int16");
    assert_eq!(ty["marker_visible"], "bool");
    assert_eq!(ty["marker_u_px"], "double");
    assert_eq!(ty["fundus_seed"], "uint64");
    for md in ["schema_metadata", "file_metadata"] {
        let m = &out[md];
        assert_eq!(m["fovea.pipeline"], "interop", "{md}");
        assert_eq!(m["fovea.stage"], "render", "{md}");
        assert_eq!(m["fovea.seed"], "42", "{md}");
        assert_eq!(m["fovea.config_hash"], "ab".repeat(32), "{md}");
        assert_eq!(m["fovea.version"], env!("CARGO_PKG_VERSION"), "{md}");
        assert_eq!(
            m["fovea.schema_version"],
            fovea::dataset::SCHEMA_VERSION.to_string(),
            "{md}"
        );
        let names: Vec<String> =
            serde_json::from_str(m["fovea.action_names"].as_str().unwrap()).unwrap();
        assert_eq!(names, ACTIONS, "{md}");
        assert!(m["huggingface"].is_string(), "{md}");
    }
    let stats = out["has_statistics"].as_object().unwrap();
    assert_eq!(stats["image.bytes"], false);
    assert_eq!(stats["image.path"], false);
    assert_eq!(stats["episode"], true);
    assert_eq!(stats["marker_u_px"], true);

    // Hugging Face features: one per column, each matching the Arrow type.
    let names: Vec<&str> = out["feature_names"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap())
        .collect();
    let columns: Vec<&str> = ty.as_object().unwrap().keys().map(String::as_str).collect();
    let mut sorted_names = names.clone();
    sorted_names.sort_unstable();
    assert_eq!(sorted_names, columns); // serde_json's map is sorted
    assert_eq!(names[0], "image");
    assert_eq!(out["feature_mismatch"], Value::Array(vec![]));

    // PIL decodes the frames: mode, size, and the pixels where we put them (u right, v down).
    let images = out["images"].as_array().unwrap();
    assert_eq!(images.len(), 3);
    for (i, img) in images.iter().enumerate() {
        assert_eq!(img["mode"], "RGB");
        assert_eq!(img["size"], serde_json::json!([SIDE, SIDE]));
        assert_eq!(img["path"], Value::Null);
        let data = rgb(i);
        let sums: Vec<u64> = (0..3)
            .map(|c| data.iter().skip(c).step_by(3).map(|&b| u64::from(b)).sum())
            .collect();
        assert_eq!(img["channel_sums"], serde_json::json!(sums), "frame {i}");
        assert_eq!(
            img["px_3_5"],
            serde_json::json!(pixel(i, 3, 5)),
            "frame {i}"
        );
        assert_eq!(
            img["px_15_0"],
            serde_json::json!(pixel(i, 15, 0)),
            "frame {i}"
        );
    }

    // Labels, bit for bit, through pandas, Polars and DuckDB.
    let u: Vec<f64> = frames.iter().map(|f| f.pixels.marker_u_px).collect();
    let v: Vec<f64> = frames.iter().map(|f| f.pixels.marker_v_px).collect();
    let action: Vec<Option<u8>> = frames.iter().map(|f| f.state.action).collect();
    let oracle: Vec<u8> = frames.iter().map(|f| f.state.oracle_action).collect();
    let floats = |x: &Value| -> Vec<f64> {
        x.as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect()
    };
    let bits = |x: &[f64]| x.iter().map(|f| f.to_bits()).collect::<Vec<_>>();

    let pd = &out["pandas"];
    assert_eq!(pd["dtypes"]["episode"], "uint32");
    assert_eq!(pd["dtypes"]["step"], "uint32");
    assert_eq!(pd["dtypes"]["oracle_action"], "int16");
    assert_eq!(pd["dtypes"]["marker_visible"], "bool");
    assert_eq!(pd["dtypes"]["marker_u_px"], "float64");
    assert_eq!(pd["split_is_str"], true);
    assert_eq!(pd["split"], serde_json::json!(["val", "val", "val"]));
    assert_eq!(bits(&floats(&pd["marker_u_px"])), bits(&u));
    assert_eq!(bits(&floats(&pd["marker_v_px"])), bits(&v));
    assert_eq!(pd["action"], serde_json::json!(action));
    assert_eq!(pd["oracle_action"], serde_json::json!(oracle));
    assert_eq!(pd["marker_visible"], serde_json::json!([true, false, true]));
    let seeds: Vec<u64> = frames.iter().map(|f| f.look.fundus_seed).collect();
    assert_eq!(pd["fundus_seed"], serde_json::json!(seeds));

    let pl = &out["polars"];
    assert_eq!(pl["dtypes"]["episode"], "UInt32");
    assert_eq!(pl["dtypes"]["split"], "String");
    assert_eq!(pl["dtypes"]["oracle_action"], "Int16");
    assert_eq!(pl["dtypes"]["action"], "Int16");
    assert_eq!(pl["dtypes"]["marker_visible"], "Boolean");
    assert_eq!(pl["dtypes"]["marker_u_px"], "Float64");
    assert!(
        pl["dtypes"]["image"]
            .as_str()
            .unwrap()
            .starts_with("Struct"),
        "{}",
        pl["dtypes"]["image"]
    );
    assert_eq!(pl["split"], serde_json::json!(["val", "val", "val"]));
    assert_eq!(bits(&floats(&pl["marker_v_px"])), bits(&v));
    assert_eq!(pl["action"], serde_json::json!(action));

    let db = &out["duckdb"];
    assert_eq!(db["types"]["episode"], "UINTEGER");
    assert_eq!(db["types"]["split"], "VARCHAR");
    assert_eq!(db["types"]["oracle_action"], "SMALLINT");
    assert_eq!(db["types"]["marker_visible"], "BOOLEAN");
    assert_eq!(db["types"]["marker_u_px"], "DOUBLE");
    // DuckDB versions differ in quoting struct field names.
    let image_type = db["types"]["image"].as_str().unwrap().replace('"', "");
    assert_eq!(image_type, "STRUCT(bytes BLOB, path VARCHAR)");
    assert_eq!(db["by_split"], serde_json::json!([["val", 3, 1]]));
    assert_eq!(db["oracle"], serde_json::json!(oracle));
    let png_len: Vec<usize> = frames.iter().map(|f| f.png.len()).collect();
    assert_eq!(db["png_len"], serde_json::json!(png_len));
    assert_eq!(bits(&floats(&db["marker_u_px"])), bits(&u));
    let kv: Vec<&str> = db["kv_keys"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap())
        .collect();
    for key in [
        "fovea.pipeline",
        "fovea.stage",
        "fovea.seed",
        "fovea.config_hash",
        "fovea.version",
        "fovea.schema_version",
        "fovea.action_names",
        "huggingface",
    ] {
        assert!(kv.contains(&key), "duckdb lacks {key}: {kv:?}");
    }
}
