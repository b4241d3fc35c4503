//! The visual-servo baseline's own section: how well its detector locates the marker on the
//! test frames (against the exact labels), and the calibration its law was fitted with.

use crate::report::doc::Block;
use crate::report::metrics::show;
use serde_json::Value as Json;

/// The section's blocks; none when the run evaluated no visual servo.
pub(crate) fn servo_section(raw: &Json) -> Vec<Block> {
    let (loc, cal) = (raw.get("marker_localisation"), raw.get("servo_calibration"));
    if loc.is_none() && cal.is_none() {
        return Vec::new();
    }
    let mut out = vec![
        Block::Heading(2, "The visual-servo baseline".into()),
        Block::Para("The classical baseline locates the marker from the frame's pixels alone: the centre of the ellipse fitted to its rim (the paper's marker model), robust to the shaft that hides part of the disc, falling back to the excess-green centroid of its pixels where no ellipse fits. Its proportional law maps that image offset to a retina-plane offset with a map calibrated on the render stage's train split only, and takes the nearest action.".into()),
    ];
    if let Some(l) = loc.filter(|l| !l.is_null()) {
        let f = |k: &str| l.get(k).and_then(Json::as_f64);
        let row = |name: &str, key: &str| -> Vec<String> {
            let s = l.get(key);
            let g = |q: &str| show(s.and_then(|s| s.get(q)).and_then(Json::as_f64));
            vec![name.to_string(), g("mean"), g("p50"), g("p95"), g("max")]
        };
        out.push(Block::Para(format!(
            "Localisation on {}: {} frames with the marker in view; located on {} of them, the rim's ellipse fitted on {} of those. Error: distance from the exact label (the projected marker centre), px.",
            l.get("split").and_then(Json::as_str).unwrap_or("the test split"),
            show_count(f("frames_in_view")),
            share(f("located_fraction")),
            share(f("ellipse_fitted_fraction")),
        )));
        out.push(Block::Table {
            header: ["estimate", "mean", "median", "95th percentile", "max"]
                .map(String::from)
                .to_vec(),
            rows: vec![
                row("ellipse centre (what the servo uses)", "error_px"),
                row("excess-green centroid", "centroid_error_px"),
            ],
        });
    }
    match cal {
        Some(c) if !c.is_null() => {
            let m = |i: usize, j: usize| {
                c.get("mm_per_px")
                    .and_then(|m| m.get(i))
                    .and_then(|r| r.get(j))
                    .and_then(Json::as_f64)
                    .map(|x| x * 1000.0)
            };
            let o = |i: usize| {
                c.get("offset_mm")
                    .and_then(|m| m.get(i))
                    .and_then(Json::as_f64)
                    .map(|x| x * 1000.0)
            };
            let line = |i: usize| {
                format!(
                    "{} u {} v {} um",
                    show(m(i, 0)),
                    term(m(i, 1)),
                    term(o(i))
                )
            };
            out.push(Block::Para(format!(
                "Calibration on {} ({} frames): x = {}, y = {} (u, v: the marker's image offset from the image centre, px); residual {} um RMS.",
                c.get("split").and_then(Json::as_str).unwrap_or("the train split"),
                show_count(c.get("calibration_frames").and_then(Json::as_f64)),
                line(0),
                line(1),
                show(c.get("residual_mm_rms").and_then(Json::as_f64).map(|x| x * 1000.0)),
            )));
        }
        Some(_) => out.push(Block::Para("No calibration: the render stage's train split had too few frames with the marker located, so the law used the nominal map (working distance over focal length).".into())),
        None => {}
    }
    out
}

/// A sum's next term: `+ x` or `- |x|`.
fn term(v: Option<f64>) -> String {
    match v {
        Some(x) if x < 0.0 => format!("- {}", show(Some(-x))),
        _ => format!("+ {}", show(v)),
    }
}

fn show_count(v: Option<f64>) -> String {
    crate::report::metrics::show_as(v, true)
}

fn share(v: Option<f64>) -> String {
    v.map_or_else(|| "n/a".into(), |x| format!("{:.1}%", 100.0 * x))
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn the_section_shows_localisation_and_calibration_or_nothing() {
        assert!(servo_section(&json!({})).is_empty());
        let raw = json!({
            "marker_localisation": {
                "split": "render/test.parquet", "frames_in_view": 10,
                "located_fraction": 1.0, "ellipse_fitted_fraction": 0.9,
                "error_px": {"mean": 0.1, "p50": 0.08, "p95": 0.2, "max": 0.4},
                "centroid_error_px": {"mean": 1.7, "p50": 1.7, "p95": 2.1, "max": 2.5},
            },
            "servo_calibration": {
                "split": "render/train.parquet", "calibration_frames": 500,
                "mm_per_px": [[0.0213, 0.0], [0.0001, -0.0213]], "offset_mm": [0.001, -0.002],
                "residual_mm_rms": 0.002,
            },
        });
        let blocks = servo_section(&raw);
        let text = format!("{blocks:?}");
        assert!(text.contains("100.0%") && text.contains("90.0%"), "{text}");
        assert!(text.contains("0.100") && text.contains("1.700"), "{text}");
        assert!(text.contains("x = 21.300 u + 0.000 v + 1.000 um"), "{text}");
        assert!(text.contains("y = 0.100 u - 21.300 v - 2.000 um"), "{text}");
        assert!(
            text.contains("500 frames") && text.contains("2.000 um RMS"),
            "{text}"
        );
        let none = servo_section(&json!({"servo_calibration": null}));
        assert!(format!("{none:?}").contains("nominal map"));
    }
}
