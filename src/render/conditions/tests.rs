//! The conditions in whole frames: nominal frames untouched, each effect visible where it
//! should be, the labels never changed.

use crate::geometry::{CameraPose, Point3, Vec3};
use crate::pipeline::config::{
    BlobConfig, ConditionsConfig, DistractorsConfig, FloatersConfig, GlareConfig, HazeConfig,
    MicroscopeConfig, MotionBlurConfig, RenderConfig, SecondInstrumentConfig,
};
use crate::render::{plain_look, Effects, RenderedFrame, Renderer};
use crate::scene::SceneSnapshot;

const SIZE: usize = 128;

fn configs(conditions: ConditionsConfig) -> (RenderConfig, MicroscopeConfig) {
    let render = RenderConfig {
        conditions: Box::new(conditions),
        ..RenderConfig::with_defaults(vec!["sim".into()], SIZE as u32)
    };
    (render, MicroscopeConfig::default())
}

/// Frame `i` of a short episode: the marker 2 mm above the retina drifting to +x, the camera
/// following a little behind, the shaft leaning to -x.
fn scene(i: usize) -> SceneSnapshot {
    let t = i as f64;
    let axis = Vec3::new(-0.7, 0.1, 1.0).normalize();
    let marker = Point3::new(0.2 * t, 0.1, -9.0);
    let tip = marker - axis * 1.5;
    SceneSnapshot {
        time_s: 0.1 * t,
        camera: CameraPose::looking_down(Point3::new(0.12 * t, 0.0, 29.0)),
        focus_height_mm: 0.0,
        eye_centre_mm: Point3::origin(),
        retina_radius_mm: 11.0,
        trocar_mm: tip + axis * 20.0,
        tip_mm: tip,
        shaft_axis: axis,
        marker_centre_mm: marker,
        marker_radius_mm: 0.6,
        shaft_radius_mm: 0.3,
    }
}

fn episode(conditions: ConditionsConfig, seed: u64, frames: usize) -> Vec<RenderedFrame> {
    let (render, micro) = configs(conditions);
    let mut r = Renderer::new(&render, &micro, seed);
    (0..frames).map(|i| r.render(&scene(i))).collect()
}

fn is_marker(p: &[u8]) -> bool {
    p[1] as i32 > p[0] as i32 + 10 && p[1] as i32 > p[2] as i32 + 10
}

fn count(frame: &RenderedFrame, f: impl Fn(&[u8]) -> bool) -> usize {
    frame.rgb.chunks(3).filter(|p| f(p)).count()
}

/// The largest per-channel difference between two frames.
fn max_diff(a: &RenderedFrame, b: &RenderedFrame) -> u8 {
    a.rgb
        .iter()
        .zip(&b.rgb)
        .map(|(x, y)| x.abs_diff(*y))
        .max()
        .unwrap()
}

/// Each effect on its own, at its defaults.
fn only(set: impl Fn(&mut ConditionsConfig)) -> ConditionsConfig {
    let mut c = ConditionsConfig::default();
    set(&mut c);
    c
}

#[test]
fn without_conditions_frames_and_configs_are_the_nominal_ones() {
    // Written but empty is off: the same bytes, and the config serialises without the key.
    let parsed: RenderConfig = serde_yaml::from_str("{inputs: [sim], conditions: {}}").unwrap();
    assert!(parsed.conditions.is_off());
    let json = serde_json::to_value(&parsed).unwrap();
    assert!(json.get("conditions").is_none(), "{json}");
    let default = RenderConfig::with_defaults(vec!["sim".into()], 128);
    assert_eq!(serde_json::to_value(&default).unwrap(), json);
    for seed in [1, 7] {
        let (a, b) = (
            episode(ConditionsConfig::default(), seed, 4),
            episode((*parsed.conditions).clone(), seed, 4),
        );
        assert_eq!(a, b);
    }
    // On, the block is serialised (so it enters the stage key).
    let on = configs(only(|c| c.haze = Some(HazeConfig::default()))).0;
    let json = serde_json::to_value(&on).unwrap();
    assert_eq!(json["conditions"]["haze"]["strength"][1], 0.5);
    assert!(json["conditions"].get("glare").is_none());
}

#[test]
fn the_unquantised_pass_with_nothing_to_do_is_the_nominal_frame() {
    // Haze of strength 0 takes the conditions' path (compose unquantised, finish with the same
    // stop and the same noise draws) and changes nothing: rounding aside, the nominal frame.
    let none = only(|c| {
        c.haze = Some(HazeConfig {
            strength: [0.0, 0.0],
        })
    });
    for seed in [2, 3] {
        let (a, b) = (
            episode(ConditionsConfig::default(), seed, 3),
            episode(none.clone(), seed, 3),
        );
        for (x, y) in a.iter().zip(&b) {
            assert!(max_diff(x, y) <= 1, "seed {seed}: {}", max_diff(x, y));
            let same = x.rgb.iter().zip(&y.rgb).filter(|(p, q)| p == q).count();
            assert!(same as f64 > 0.99 * x.rgb.len() as f64);
            assert_eq!((x.look, x.pixels), (y.look, y.pixels));
        }
    }
}

/// Frames of an episode with `conditions` against the nominal ones: the labels and looks are
/// the same, and the pixels differ.
fn against_nominal(
    conditions: ConditionsConfig,
    seed: u64,
) -> (Vec<RenderedFrame>, Vec<RenderedFrame>) {
    let (nominal, with) = (
        episode(ConditionsConfig::default(), seed, 6),
        episode(conditions, seed, 6),
    );
    for (a, b) in nominal.iter().zip(&with) {
        assert_eq!(a.pixels, b.pixels, "labels are the geometry");
        assert_eq!(a.look, b.look);
    }
    assert!(nominal.iter().zip(&with).any(|(a, b)| a.rgb != b.rgb));
    // The field stop still blacks out the corners.
    assert!(with.iter().all(|f| f.rgb[..3] == [0, 0, 0]));
    (nominal, with)
}

#[test]
fn glare_saturates_pixels() {
    let glare = only(|c| {
        c.glare = Some(GlareConfig {
            offset_mm: [0.0, 0.3],
            ..GlareConfig::default()
        })
    });
    let (nominal, with) = against_nominal(glare, 4);
    let white = |p: &[u8]| p.iter().all(|&x| x == 255);
    let (a, b) = (count(&nominal[0], white), count(&with[0], white));
    assert!(b > a + 3, "saturated pixels {a} -> {b}");
}

#[test]
fn a_second_instrument_hides_part_of_the_disc_at_some_time() {
    let second = only(|c| {
        c.second_instrument = Some(SecondInstrumentConfig {
            reach_fraction: [1.0, 1.2],
            sweep_rad: [0.0, 0.0],
            ..SecondInstrumentConfig::default()
        })
    });
    // Reaching to the centre and beyond, the shaft crosses the disc in most episodes.
    let hidden = (0..6u64)
        .filter(|&seed| {
            let (nominal, with) = against_nominal(second.clone(), seed);
            nominal
                .iter()
                .zip(&with)
                .any(|(a, b)| count(b, is_marker) + 10 < count(a, is_marker))
        })
        .count();
    assert!(hidden >= 3, "{hidden} of 6 episodes");
}

#[test]
fn motion_blur_smears_moving_frames_but_not_the_first() {
    let blur = only(|c| {
        c.motion_blur = Some(MotionBlurConfig {
            exposure_s: [0.1, 0.1],
        })
    });
    let (nominal, with) = against_nominal(blur.clone(), 5);
    // No previous frame: no motion, the nominal frame up to rounding.
    assert!(max_diff(&nominal[0], &with[0]) <= 1);
    // Later frames: the view moves 0.12 mm (1.5 px) a frame, the marker 0.2 mm, and the
    // exposure spans the whole period: the horizontal detail of the fundus drops (seen
    // without the sensor noise, which is added after the blur).
    let clean = |conditions: ConditionsConfig| {
        let (render, micro) = configs(conditions);
        let effects = Effects {
            fundus_detail: true,
            shaft: true,
            ..Effects::NONE
        };
        let mut r = Renderer::with_look(&render, &micro, plain_look(5), effects, 5);
        (0..6).map(|i| r.render(&scene(i))).collect::<Vec<_>>()
    };
    let (nominal, with) = (clean(ConditionsConfig::default()), clean(blur));
    let roughness = |f: &RenderedFrame| -> f64 {
        let mut s = 0.0;
        for v in 30..98 {
            for u in 30..97 {
                let i = (v * SIZE + u) * 3;
                s += (f.rgb[i] as f64 - f.rgb[i + 3] as f64).abs();
            }
        }
        s
    };
    let (a, b) = (roughness(&nominal[4]), roughness(&with[4]));
    assert!(b < 0.9 * a, "roughness {a} -> {b}");
}

#[test]
fn haze_lowers_contrast_and_floaters_and_blood_darken() {
    let spread = |f: &RenderedFrame| {
        let g: Vec<f64> = (40..88)
            .flat_map(|v| (40..88).map(move |u| (v, u)))
            .map(|(v, u)| f.rgb[(v * SIZE + u) * 3] as f64)
            .collect();
        let m = g.iter().sum::<f64>() / g.len() as f64;
        (g.iter().map(|x| (x - m).powi(2)).sum::<f64>() / g.len() as f64).sqrt()
    };
    let (nominal, hazy) = against_nominal(only(|c| c.haze = Some(HazeConfig::default())), 6);
    assert!(spread(&hazy[0]) < 0.85 * spread(&nominal[0]));
    let total = |f: &RenderedFrame| f.rgb.iter().map(|&x| x as u64).sum::<u64>();
    let floaters = only(|c| {
        c.floaters = Some(FloatersConfig {
            count: [3, 3],
            ..FloatersConfig::default()
        })
    });
    let (nominal, dark) = against_nominal(floaters, 6);
    assert!(total(&dark[0]) < total(&nominal[0]));
    let blood = only(|c| {
        c.blob = Some(BlobConfig {
            bubble_probability: 0.0,
            ..BlobConfig::default()
        })
    });
    let (nominal, red) = against_nominal(blood, 6);
    let green = |f: &RenderedFrame| f.rgb.chunks(3).map(|p| p[1] as u64).sum::<u64>();
    assert!(green(&red[0]) < green(&nominal[0]));
    let bubble = only(|c| {
        c.blob = Some(BlobConfig {
            bubble_probability: 1.0,
            ..BlobConfig::default()
        })
    });
    against_nominal(bubble, 6);
}

#[test]
fn distractors_add_marker_coloured_pixels_away_from_the_marker() {
    let d = only(|c| {
        c.distractors = Some(DistractorsConfig {
            count: [2, 2],
            hue_offset_rad: [0.0, 0.2],
            opacity: [0.9, 0.9],
            ..DistractorsConfig::default()
        })
    });
    let (nominal, with) = against_nominal(d, 7);
    let (a, b) = (count(&nominal[0], is_marker), count(&with[0], is_marker));
    assert!(b > a + 50, "marker-coloured pixels {a} -> {b}");
    // Fixed on the retina: placed once, they move with the view, not with the marker.
    let extra = |i: usize| count(&with[i], is_marker) as i64 - count(&nominal[i], is_marker) as i64;
    assert!(extra(3) > 50, "{}", extra(3));
}

#[test]
fn every_condition_at_once_is_deterministic() {
    let all = ConditionsConfig {
        glare: Some(GlareConfig::default()),
        second_instrument: Some(SecondInstrumentConfig::default()),
        motion_blur: Some(MotionBlurConfig::default()),
        haze: Some(HazeConfig::default()),
        floaters: Some(FloatersConfig::default()),
        blob: Some(BlobConfig::default()),
        distractors: Some(DistractorsConfig::default()),
    };
    let (nominal, a) = against_nominal(all.clone(), 8);
    assert_eq!(a, episode(all.clone(), 8, 6));
    assert_ne!(a[0].rgb, episode(all, 9, 6)[0].rgb);
    assert_ne!(a[0].rgb, nominal[0].rgb);
}
