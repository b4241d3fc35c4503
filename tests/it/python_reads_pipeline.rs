//! A researcher's view: a tiny pipeline's render output, opened in Python with pyarrow and
//! Pillow, holds exactly the pixels and labels fovea rendered.

use crate::common;

use fovea::dataset::read_states;
use fovea::engine::run_pipeline;
use fovea::pipeline::config::StageConfig;
use fovea::pipeline::parse;
use fovea::render::episode::render_episode;
use std::process::Command;

const SCRIPT: &str = r#"
import io, json, sys
import numpy as np
import pyarrow.parquet as pq
from PIL import Image
f = pq.ParquetFile(sys.argv[1])
meta = {k.decode(): v.decode() for k, v in f.metadata.metadata.items()}
t = f.read().to_pydict()
rows = []
for i in range(len(t["episode"])):
    img = np.asarray(Image.open(io.BytesIO(t["image"][i]["bytes"])).convert("RGB"))
    rows.append({
        "episode": t["episode"][i], "step": t["step"][i], "split": t["split"][i],
        "shape": list(img.shape), "sum": [int(img[..., c].sum()) for c in range(3)],
        "centre_pixel": img[img.shape[0] // 2, img.shape[1] // 2].tolist(),
        "marker_u_px": t["marker_u_px"][i], "marker_v_px": t["marker_v_px"][i],
        "marker_visible": t["marker_visible"][i], "oracle_action": t["oracle_action"][i],
    })
print(json.dumps({"actions": json.loads(meta["fovea.action_names"]), "rows": rows}))
"#;

#[test]
fn python_reads_the_frames_and_labels_fovea_rendered() {
    let root = common::scratch("pyview");
    let text = common::tiny(
        "frames",
        &[
            "name=pyview",
            "threads=2",
            "stages.simulate.episodes=4",
            "stages.simulate.steps_per_episode=6",
            "stages.simulate.splits={train: 0.5, val: 0.25, test: 0.25}",
            "stages.render.resolution=40",
        ],
    );
    let p = parse(&text, "pyview.yaml").unwrap();
    run_pipeline(&p, &root, true, false).unwrap();
    let (StageConfig::Simulate(sim), StageConfig::Render(ren)) =
        (&p.config.stages["simulate"], &p.config.stages["render"])
    else {
        panic!("stage kinds")
    };
    let (states, _) = read_states(&root.join("datasets/pyview/simulate/train.parquet")).unwrap();
    // Render the same states again in Rust: the reference Python must match.
    let mut expected = Vec::new();
    let mut start = 0;
    while start < states.len() {
        let ep = states[start].episode;
        let end = start
            + states[start..]
                .iter()
                .take_while(|s| s.episode == ep)
                .count();
        expected.extend(render_episode(sim, ren, p.config.seed, &states[start..end]).unwrap());
        start = end;
    }
    let script = root.join("read.py");
    std::fs::write(&script, SCRIPT).unwrap();
    let out = Command::new(common::python())
        .arg(&script)
        .arg(root.join("datasets/pyview/render/train.parquet"))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let got: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(
        got["actions"],
        serde_json::json!(["fov_plus_x", "fov_minus_x", "fov_plus_y", "fov_minus_y"])
    );
    let rows = got["rows"].as_array().unwrap();
    assert_eq!(rows.len(), expected.len());
    assert!(!rows.is_empty());
    for (r, f) in rows.iter().zip(&expected) {
        // The frame fovea rendered, as raw RGB, against what Python decoded.
        let rgb = png_rgb(&f.png);
        let n = (f.resolution * f.resolution) as usize;
        let sums: Vec<u64> = (0..3)
            .map(|c| (0..n).map(|i| rgb[3 * i + c] as u64).sum())
            .collect();
        assert_eq!(r["shape"], serde_json::json!([40, 40, 3]));
        assert_eq!(r["sum"], serde_json::json!(sums));
        let c = (20 * 40 + 20) * 3;
        assert_eq!(
            r["centre_pixel"],
            serde_json::json!([rgb[c], rgb[c + 1], rgb[c + 2]])
        );
        assert_eq!(r["episode"], f.state.episode);
        assert_eq!(r["step"], f.state.step);
        assert_eq!(r["split"], "train");
        assert_eq!(r["oracle_action"], f.state.oracle_action);
        assert_eq!(r["marker_visible"], f.state.marker_visible);
        assert!((r["marker_u_px"].as_f64().unwrap() - f.pixels.marker_u_px).abs() < 1e-4);
        assert!((r["marker_v_px"].as_f64().unwrap() - f.pixels.marker_v_px).abs() < 1e-4);
    }
    let _ = std::fs::remove_dir_all(&root);
}

fn png_rgb(bytes: &[u8]) -> Vec<u8> {
    let decoder = png::Decoder::new(std::io::Cursor::new(bytes));
    let mut reader = decoder.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size().unwrap()];
    let info = reader.next_frame(&mut buf).unwrap();
    assert_eq!(info.color_type, png::ColorType::Rgb);
    buf.truncate(info.buffer_size());
    buf
}
