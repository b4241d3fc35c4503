//! Whole-frame tests of the renderer: geometry against the labels, the field stop, the colour,
//! determinism, depth order, and PNG round trips.

use super::*;
use crate::geometry::{CameraPose, Vec3};

fn configs() -> (RenderConfig, MicroscopeConfig) {
    let render = RenderConfig::with_defaults(vec!["sim".into()], 128);
    (render, MicroscopeConfig::default())
}

/// A scene with the camera at its home pose over a still eye, the marker `height_mm` above the
/// retina at `(x, y)`, the shaft leaning along `axis`.
fn scene(x: f64, y: f64, height_mm: f64, axis: Vec3) -> SceneSnapshot {
    let axis = axis.normalize();
    let marker = Point3::new(x, y, -11.0 + height_mm);
    let tip = marker - axis * 1.5;
    SceneSnapshot {
        time_s: 0.0,
        camera: CameraPose::looking_down(Point3::new(0.0, 0.0, 29.0)),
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

fn pixel(frame: &RenderedFrame, size: usize, u: usize, v: usize) -> [u8; 3] {
    let i = (v * size + u) * 3;
    [frame.rgb[i], frame.rgb[i + 1], frame.rgb[i + 2]]
}

/// Marker-coloured pixels: green above red (nothing in a fundus is).
fn is_marker(p: [u8; 3]) -> bool {
    p[1] as i32 > p[0] as i32 + 10 && p[1] as i32 > p[2] as i32 + 10
}

#[test]
fn marker_centroid_matches_the_labels() {
    let (render, micro) = configs();
    let k = pinhole(&render, &micro);
    let poses = [
        scene(0.0, 0.0, 2.0, Vec3::z()),
        scene(1.5, -1.0, 3.0, Vec3::new(0.0, -0.5, 1.0)),
        scene(-2.0, 2.5, 2.5, Vec3::new(-0.8, -0.8, 1.0)),
        scene(3.0, 0.5, 1.5, Vec3::new(-1.2, 0.1, 1.0)),
    ];
    for look in [
        plain_look(3),
        LookParams {
            fundus_seed: 4,
            ..plain_look(4)
        },
    ] {
        for fundus_detail in [false, true] {
            let effects = Effects {
                fundus_detail,
                ..Effects::NONE
            };
            let mut r = Renderer::with_look(&render, &micro, look, effects, 9);
            for snap in &poses {
                let frame = r.render(snap);
                let (mut n, mut su, mut sv) = (0.0, 0.0, 0.0);
                for v in 0..128 {
                    for u in 0..128 {
                        if is_marker(pixel(&frame, 128, u, v)) {
                            n += 1.0;
                            su += u as f64 + 0.5;
                            sv += v as f64 + 0.5;
                        }
                    }
                }
                let labels = pixel_labels(&k, snap);
                assert_eq!(frame.pixels, labels);
                let area =
                    std::f64::consts::PI * labels.ellipse_major_px * labels.ellipse_minor_px / 4.0;
                assert!(
                    (n / area - 1.0).abs() < 0.1,
                    "marker pixels {n}, ellipse area {area}"
                );
                let (cu, cv) = (su / n, sv / n);
                let err = (cu - labels.marker_u_px).hypot(cv - labels.marker_v_px);
                assert!(err < 0.5, "centroid ({cu}, {cv}) vs {labels:?}: {err} px");
            }
        }
    }
}

#[test]
fn tilted_marker_images_as_its_labelled_ellipse() {
    let (render, micro) = configs();
    // Tilted 45 degrees about world x: world y (image v) is foreshortened.
    let snap = scene(0.0, 0.0, 2.0, Vec3::new(0.0, -1.0, 1.0));
    let mut r = Renderer::with_look(&render, &micro, plain_look(1), Effects::NONE, 1);
    let frame = r.render(&snap);
    let (mut u_min, mut u_max, mut v_min, mut v_max) = (128, 0, 128, 0);
    for v in 0..128 {
        for u in 0..128 {
            if is_marker(pixel(&frame, 128, u, v)) {
                (u_min, u_max, v_min, v_max) =
                    (u_min.min(u), u_max.max(u), v_min.min(v), v_max.max(v));
            }
        }
    }
    let (w, h) = ((u_max - u_min + 1) as f64, (v_max - v_min + 1) as f64);
    let p = frame.pixels;
    assert!(p.ellipse_angle_rad.abs() < 0.01, "{p:?}");
    assert!((w - p.ellipse_major_px).abs() <= 1.0, "width {w} vs {p:?}");
    assert!((h - p.ellipse_minor_px).abs() <= 1.0, "height {h} vs {p:?}");
    assert!((p.ellipse_minor_px / p.ellipse_major_px - 0.5f64.sqrt()).abs() < 0.02);
}

#[test]
fn shaft_is_in_front_above_the_marker_and_behind_it_below() {
    let (render, micro) = configs();
    // Shaft leaning towards -x (trocar on the left): the upper shaft runs left from the
    // marker's centre, the lower shaft (to the tip) right, under the disc.
    let snap = scene(0.0, 0.0, 2.5, Vec3::new(-1.0, 0.0, 1.0));
    let effects = Effects {
        shaft: true,
        ..Effects::NONE
    };
    let mut r = Renderer::with_look(&render, &micro, plain_look(2), effects, 2);
    let frame = r.render(&snap);
    let p = frame.pixels;
    let (cu, cv) = (p.marker_u_px, p.marker_v_px);
    let half = p.ellipse_minor_px / 2.0;
    let at = |du: f64| pixel(&frame, 128, (cu + du) as usize, cv as usize);
    let grey = |q: [u8; 3]| !is_marker(q) && (q[0] as i32 - q[2] as i32).abs() < 40 && q[1] > 60;
    // On the disc, left of centre: the upper shaft covers it.
    assert!(grey(at(-0.6 * half)), "{:?}", at(-0.6 * half));
    // On the disc, right of centre (beyond the upper shaft's base, whose half-width along u is
    // half the disc's): the lower shaft is hidden behind it.
    assert!(is_marker(at(0.75 * half)), "{:?}", at(0.75 * half));
    // Beyond the disc on both sides: shaft.
    assert!(grey(at(-2.0 * half)) && grey(at(2.0 * half + 2.0)));
}

#[test]
fn outside_the_field_stop_is_black() {
    let (render, micro) = configs();
    let mut r = Renderer::new(&render, &micro, 17);
    let frame = r.render(&scene(0.5, 0.5, 2.0, Vec3::new(-0.7, 0.1, 1.0)));
    let radius = 0.95 * 64.0;
    let mut inside_nonblack = 0;
    for v in 0..128 {
        for u in 0..128 {
            let d = (u as f64 + 0.5 - 64.0).hypot(v as f64 + 0.5 - 64.0);
            let p = pixel(&frame, 128, u, v);
            if d > radius + 0.5 {
                assert_eq!(p, [0, 0, 0], "({u}, {v}) at {d} px");
            } else if d < radius - 1.0 && p != [0, 0, 0] {
                inside_nonblack += 1;
            }
        }
    }
    assert!(inside_nonblack > 10_000);
}

#[test]
fn frames_are_predominantly_red() {
    let (render, micro) = configs();
    for seed in 0..6 {
        let mut r = Renderer::new(&render, &micro, seed);
        let frame = r.render(&scene(0.0, 1.0, 2.0, Vec3::new(-0.7, 0.2, 1.0)));
        let mut m = [0f64; 3];
        for p in frame.rgb.chunks(3) {
            for ch in 0..3 {
                m[ch] += p[ch] as f64;
            }
        }
        assert!(m[0] > 1.5 * m[1] && m[0] > 1.5 * m[2], "seed {seed}: {m:?}");
    }
}

#[test]
fn same_seed_same_frames_different_seed_different() {
    let (render, micro) = configs();
    let run = |seed: u64| {
        let mut r = Renderer::new(&render, &micro, seed);
        (0..4)
            .map(|i| {
                let mut s = scene(0.2 * i as f64, 0.0, 2.0, Vec3::new(-0.7, 0.0, 1.0));
                s.time_s = 0.1 * i as f64;
                r.render(&s)
            })
            .collect::<Vec<_>>()
    };
    let (a, b, c) = (run(5), run(5), run(6));
    assert_eq!(a, b);
    assert_ne!(a[0].rgb, c[0].rgb);
    assert_ne!(a[0].look, c[0].look);
    // The spot drifts within the episode; the rest of the look does not.
    assert_ne!(a[0].look.light_spot_x_mm, a[3].look.light_spot_x_mm);
    assert_eq!(a[0].look.light_ambient, a[3].look.light_ambient);
}

#[test]
fn fundus_moves_with_the_eye() {
    let (render, micro) = configs();
    let effects = Effects {
        fundus_detail: true,
        ..Effects::NONE
    };
    let mut r = Renderer::with_look(&render, &micro, plain_look(8), effects, 8);
    // One pixel at the retina plane, 40 mm from the lens.
    let k = pinhole(&render, &micro);
    let px_mm = 40.0 / k.focal_px;
    let base = scene(5.0, 5.0, 2.0, Vec3::z());
    let mut moved = base;
    moved.eye_centre_mm.x += 3.0 * px_mm;
    let (a, b) = (r.render(&base), r.render(&moved));
    let mut worst = 0;
    // A block well inside the field stop.
    for v in 34..74 {
        for u in 34..74 {
            let (p, q) = (pixel(&a, 128, u, v), pixel(&b, 128, u + 3, v));
            for ch in 0..3 {
                worst = worst.max((p[ch] as i32 - q[ch] as i32).abs());
            }
        }
    }
    assert!(worst <= 2, "worst difference {worst}");
    assert_ne!(a.rgb, b.rgb);
}

#[test]
fn frames_round_trip_through_png() {
    let (render, micro) = configs();
    let mut r = Renderer::new(&render, &micro, 3);
    let frame = r.render(&scene(0.0, 0.0, 2.0, Vec3::new(-0.7, 0.0, 1.0)));
    let bytes = encode_png(&frame.rgb, 128).unwrap();
    let mut reader = ::png::Decoder::new(std::io::Cursor::new(&bytes))
        .read_info()
        .unwrap();
    let mut buf = vec![0; reader.output_buffer_size().unwrap()];
    let info = reader.next_frame(&mut buf).unwrap();
    assert_eq!(
        (info.width, info.height, info.color_type),
        (128, 128, ::png::ColorType::Rgb)
    );
    assert_eq!(&buf[..info.buffer_size()], &frame.rgb[..]);
}

#[test]
fn other_resolutions_render_and_place_the_marker() {
    let (mut render, micro) = configs();
    for size in [64u32, 97, 200] {
        render.resolution = size;
        let k = pinhole(&render, &micro);
        let snap = scene(1.0, -0.5, 2.5, Vec3::new(0.3, -0.4, 1.0));
        let frame =
            Renderer::with_look(&render, &micro, plain_look(5), Effects::NONE, 5).render(&snap);
        let n = size as usize;
        assert_eq!(frame.rgb.len(), n * n * 3);
        assert_eq!(pixel(&frame, n, 0, 0), [0, 0, 0]);
        let (mut count, mut su, mut sv) = (0.0, 0.0, 0.0);
        for v in 0..n {
            for u in 0..n {
                if is_marker(pixel(&frame, n, u, v)) {
                    count += 1.0;
                    su += u as f64 + 0.5;
                    sv += v as f64 + 0.5;
                }
            }
        }
        let l = pixel_labels(&k, &snap);
        let err = (su / count - l.marker_u_px).hypot(sv / count - l.marker_v_px);
        assert!(err < 0.5, "{size} px: centroid off by {err}");
        // Full effects at this size too.
        let full = Renderer::new(&render, &micro, 5).render(&snap);
        assert_eq!(full.rgb.len(), n * n * 3);
    }
}

/// Sum of absolute horizontal differences of the red channel in a block away from the marker.
fn roughness(frame: &RenderedFrame) -> f64 {
    let mut sum = 0.0;
    for v in 70..110 {
        for u in 20..60 {
            let (a, b) = (pixel(frame, 128, u, v)[0], pixel(frame, 128, u + 1, v)[0]);
            sum += (a as f64 - b as f64).abs();
        }
    }
    sum
}

#[test]
fn defocus_blurs_the_retina_and_softens_the_marker() {
    let (render, micro) = configs();
    let snap = scene(0.0, 0.0, 2.0, Vec3::z());
    let effects = Effects {
        defocus: true,
        fundus_detail: true,
        ..Effects::NONE
    };
    let frame = |focus_height_mm: f64| {
        let look = LookParams {
            focus_height_mm,
            ..plain_look(6)
        };
        Renderer::with_look(&render, &micro, look, effects, 6).render(&snap)
    };
    // Focus on the retina: sharp retina, marker (2 mm up) blurred by 1.2 px; focus 3 mm up:
    // retina blurred by 1.8 px, marker by 0.6 px.
    let (on_retina, on_marker) = (frame(0.0), frame(3.0));
    let (r0, r1) = (roughness(&on_retina), roughness(&on_marker));
    assert!(r1 < 0.75 * r0, "{r1} vs {r0}");
    let partial = |f: &RenderedFrame| {
        f.rgb
            .chunks(3)
            .filter(|p| p[1] > p[0] && !is_marker([p[0], p[1], p[2]]))
            .count()
            + f.rgb
                .chunks(3)
                .filter(|p| is_marker([p[0], p[1], p[2]]) && p[1] < 190)
                .count()
    };
    assert!(partial(&on_retina) > partial(&on_marker) + 10);
    assert_eq!(on_marker.look.focus_height_mm, 3.0);
}

#[test]
fn the_shadow_only_darkens_the_spot() {
    let (render, micro) = configs();
    let snap = scene(0.5, 0.0, 2.5, Vec3::new(-0.7, 0.0, 1.0));
    let look = LookParams {
        light_intensity: 1.0,
        light_ambient: 0.1,
        light_spot_radius_mm: 5.0,
        shadow_strength: 0.6,
        ..plain_look(7)
    };
    let lit = |shadow: bool| {
        let effects = Effects {
            shadow,
            ..Effects::NONE
        };
        Renderer::with_look(&render, &micro, look, effects, 7).render(&snap)
    };
    let (with, without) = (lit(true), lit(false));
    let mut darker = 0;
    for (a, b) in with.rgb.chunks(3).zip(without.rgb.chunks(3)) {
        assert!(a[0] <= b[0] && a[1] <= b[1] && a[2] <= b[2]);
        darker += (a[0] + 10 < b[0]) as usize;
    }
    assert!(darker > 50, "{darker} shadowed pixels");
}

#[test]
fn labels_are_nan_when_the_marker_is_behind_the_camera() {
    let (render, micro) = configs();
    let k = pinhole(&render, &micro);
    let mut snap = scene(0.0, 0.0, 2.0, Vec3::z());
    snap.marker_centre_mm.z = 40.0;
    let p = pixel_labels(&k, &snap);
    assert!(p.marker_u_px.is_nan() && p.ellipse_major_px.is_nan());
}
