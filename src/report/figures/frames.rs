//! A strip of sample test frames, each enlarged with the marker ellipse (from the frame's pixel
//! labels), the field-of-view centre, the oracle label and the agent's open-loop action drawn
//! over it.

use super::super::aggregate;
use super::super::doc::Block;
use super::super::plot::{self, FONT};
use super::super::ReportError;
use super::{figure, missing};
use crate::dataset::FrameRecord;
use plotters::prelude::*;
use polars::prelude::DataFrame;
use std::collections::BTreeMap;

const TILE: u32 = 192;
const GAP: u32 = 8;
const BAND: u32 = 44;
const PER_ROW: usize = 4;

fn decode(png_bytes: &[u8]) -> Option<(u32, Vec<u8>)> {
    let d = crate::render::decode_rgb(png_bytes).ok()?;
    (d.width == d.height).then_some((d.width, d.rgb))
}

/// `n` indices spread evenly over `len` items.
pub(crate) fn spread(len: usize, n: usize) -> Vec<usize> {
    let n = n.min(len);
    (0..n).map(|i| i * len / n).collect()
}

/// The strip of `frames` (the test frames [`spread`] picked from the render stage's test
/// split) and `policy`'s open-loop actions from `predictions`.
pub(crate) fn strip(
    frames: &[FrameRecord],
    predictions: Option<&DataFrame>,
    policy: Option<&str>,
    actions: &[String],
) -> Result<Vec<Block>, ReportError> {
    const TITLE: &str = "Sample test frames";
    if frames.is_empty() {
        return Ok(vec![missing(
            TITLE,
            "the render stage's test split has no frames",
        )]);
    }
    // (episode, step) -> open-loop action of the policy.
    let mut chosen: BTreeMap<(i64, i64), i64> = BTreeMap::new();
    if let (Some(df), Some(p)) = (predictions, policy) {
        let rows = aggregate::where_str(df, "mode", "open_loop")?;
        let rows = aggregate::where_str(&rows, "policy", p)?;
        let e = aggregate::ints(&rows, "episode")?;
        let s = aggregate::ints(&rows, "step")?;
        let a = aggregate::ints(&rows, "action")?;
        for ((e, s), a) in e.into_iter().zip(s).zip(a) {
            if let (Some(e), Some(s), Some(a)) = (e, s, a) {
                chosen.insert((e, s), a);
            }
        }
    }
    let cols = frames.len().min(PER_ROW) as u32;
    let rows = frames.len().div_ceil(PER_ROW) as u32;
    let (w, h) = (GAP + cols * (TILE + GAP), GAP + rows * (TILE + BAND + GAP));
    let name = |i: i64| {
        actions
            .get(i as usize)
            .cloned()
            .unwrap_or_else(|| format!("action {i}"))
    };
    let png = plot::canvas(w, h, |root| {
        let err = |e: String| plot::PlotError(e);
        root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
        for (k, f) in frames.iter().enumerate() {
            let (x0, y0) = (
                (GAP + (k % PER_ROW) as u32 * (TILE + GAP)) as i32,
                (GAP + (k / PER_ROW) as u32 * (TILE + BAND + GAP)) as i32,
            );
            let Some((side, rgb)) = decode(&f.png) else {
                return Err(err(format!("test frame {k} is not a square RGB PNG")));
            };
            let s = TILE as f64 / side as f64;
            enlarge(root, (x0, y0), side, &rgb)?;
            let to_tile =
                |u: f64, v: f64| (x0 + (u * s).round() as i32, y0 + (v * s).round() as i32);
            // Field-of-view centre.
            let (cx, cy) = to_tile(side as f64 / 2.0, side as f64 / 2.0);
            let cross = ShapeStyle::from(&WHITE.mix(0.8)).stroke_width(1);
            root.draw(&PathElement::new(vec![(cx - 6, cy), (cx + 6, cy)], cross))
                .map_err(|e| err(e.to_string()))?;
            root.draw(&PathElement::new(vec![(cx, cy - 6), (cx, cy + 6)], cross))
                .map_err(|e| err(e.to_string()))?;
            // Marker ellipse.
            let p = &f.pixels;
            let vals = [
                p.ellipse_u_px,
                p.ellipse_v_px,
                p.ellipse_major_px,
                p.ellipse_minor_px,
                p.ellipse_angle_rad,
            ];
            if vals.iter().all(|v| v.is_finite()) {
                let (a, b, t) = (
                    p.ellipse_major_px / 2.0,
                    p.ellipse_minor_px / 2.0,
                    p.ellipse_angle_rad,
                );
                let pts: Vec<(i32, i32)> = (0..=48)
                    .map(|j| {
                        let q = j as f64 / 48.0 * std::f64::consts::TAU;
                        let u = p.ellipse_u_px + a * t.cos() * q.cos() - b * t.sin() * q.sin();
                        let v = p.ellipse_v_px + a * t.sin() * q.cos() + b * t.cos() * q.sin();
                        to_tile(u, v)
                    })
                    .collect();
                root.draw(&PathElement::new(
                    pts,
                    RGBColor(255, 215, 0).stroke_width(2),
                ))
                .map_err(|e| err(e.to_string()))?;
            }
            let label = f.state.oracle_action as i64;
            let key = (f.state.episode as i64, f.state.step as i64);
            let (agent, colour) = match chosen.get(&key) {
                Some(&a) if a == label => (format!("agent: {}", name(a)), RGBColor(0, 130, 60)),
                Some(&a) => (format!("agent: {}", name(a)), RGBColor(200, 40, 0)),
                None => (
                    "agent: not evaluated open loop".to_string(),
                    RGBColor(90, 90, 90),
                ),
            };
            let text = |s: &str, y: i32, c: RGBColor| {
                root.draw(&Text::new(
                    s.to_string(),
                    (x0, y),
                    (FONT, 13).into_font().color(&c),
                ))
                .map_err(|e| err(e.to_string()))
            };
            let by = y0 + TILE as i32 + 3;
            text(
                &format!("ep {} step {} | label: {}", key.0, key.1, name(label)),
                by,
                BLACK,
            )?;
            text(&agent, by + 18, colour)?;
        }
        Ok(())
    });
    let who = policy.unwrap_or("the agent");
    Ok(vec![figure(
        "frames_strip.png",
        TITLE,
        format!("{} frames spread evenly over the render stage's test split, enlarged; yellow: the marker ellipse from the frame's pixel labels; cross: the field-of-view centre; below: the oracle label and the action {who} chose on the frame (open loop; green when it matches the label).", frames.len()),
        png,
    )?])
}

/// Draws a `side x side` RGB frame enlarged to a `TILE`-pixel square at `(x0, y0)`, nearest
/// neighbour, pixel by pixel.
fn enlarge(
    root: &DrawingArea<BitMapBackend, plotters::coord::Shift>,
    (x0, y0): (i32, i32),
    side: u32,
    rgb: &[u8],
) -> Result<(), plot::PlotError> {
    let s = TILE as f64 / side as f64;
    for ty in 0..TILE {
        for tx in 0..TILE {
            let (sx, sy) = ((tx as f64 / s) as u32, (ty as f64 / s) as u32);
            let p = ((sy.min(side - 1) * side + sx.min(side - 1)) * 3) as usize;
            root.draw_pixel(
                (x0 + tx as i32, y0 + ty as i32),
                &RGBColor(rgb[p], rgb[p + 1], rgb[p + 2]),
            )
            .map_err(|e| plot::PlotError(e.to_string()))?;
        }
    }
    Ok(())
}

/// A row of frames (PNG), each enlarged to a tile with its caption below: what a condition
/// does to one frame at each severity.
pub(crate) fn captioned_row(tiles: &[(String, Vec<u8>)]) -> Result<Vec<u8>, plot::PlotError> {
    let err = |e: String| plot::PlotError(e);
    let n = tiles.len().max(1) as u32;
    let (w, h) = (GAP + n * (TILE + GAP), GAP + TILE + 24 + GAP);
    plot::canvas(w, h, |root| {
        root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
        for (k, (caption, png)) in tiles.iter().enumerate() {
            let (x0, y0) = ((GAP + k as u32 * (TILE + GAP)) as i32, GAP as i32);
            let Some((side, rgb)) = decode(png) else {
                return Err(err(format!("sample frame {k} is not a square RGB PNG")));
            };
            enlarge(root, (x0, y0), side, &rgb)?;
            root.draw(&Text::new(
                caption.clone(),
                (x0, y0 + TILE as i32 + 4),
                (FONT, 13).into_font().color(&BLACK),
            ))
            .map_err(|e| err(e.to_string()))?;
        }
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spreads_picks_evenly() {
        assert_eq!(spread(10, 4), vec![0, 2, 5, 7]);
        assert_eq!(spread(3, 8), vec![0, 1, 2]);
        assert!(spread(0, 8).is_empty());
    }
}
