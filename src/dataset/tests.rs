//! Round trips and file-level properties of the writers, readers and `inspect`.

use super::atomic::temp_path;
use super::schema::{self, keys, Access};
use super::writer::WriteSummary;
use super::*;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::basic::Compression;
use parquet::file::metadata::ParquetMetaData;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// A scratch folder for one test under the system temp folder, named by test and process,
/// emptied first and removed when the test passes (kept for a look when it fails).
pub(crate) struct Scratch(PathBuf);

impl Scratch {
    pub(crate) fn new(name: &str) -> Scratch {
        let dir =
            std::env::temp_dir().join(format!("fovea-dataset-{}-{}", name, std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        Scratch(dir)
    }
}

impl std::ops::Deref for Scratch {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.0
    }
}

impl AsRef<Path> for Scratch {
    fn as_ref(&self) -> &Path {
        &self.0
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        if !std::thread::panicking() {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }
}

fn scratch(name: &str) -> Scratch {
    Scratch::new(name)
}

fn meta() -> DatasetMeta {
    DatasetMeta {
        pipeline: "unit".into(),
        stage: "simulate".into(),
        seed: 0xDEAD_BEEF_0123_4567,
        config_hash: "0f".repeat(32),
        fovea_version: "0.1.0".into(),
        action_names: ["stay", "left", "right", "up", "down"]
            .map(String::from)
            .to_vec(),
    }
}

/// A deterministic, non-trivial value for field `k` of row `i`.
fn v(i: usize, k: usize) -> f64 {
    ((i * 31 + k * 7) as f64 * 0.731_1).sin() * 10f64.powi((k % 7) as i32 - 3)
}

/// `episodes` episodes of `steps` rows, the last row of each with null action and reward, and a
/// few awkward floats (negative zero, subnormal, NaN, extremes) that must survive bit for bit.
fn states(episodes: u32, steps: u32) -> Vec<StateRecord> {
    let mut out = Vec::new();
    for e in 0..episodes {
        for s in 0..steps {
            let i = out.len();
            let last = s + 1 == steps;
            let a = |k| [v(i, k), v(i, k + 1), v(i, k + 2)];
            out.push(StateRecord {
                episode: e,
                step: s,
                time_s: f64::from(s) * 0.05,
                split: Split::ALL[e as usize % 3],
                marker_mm: a(0),
                tip_mm: a(3),
                tip_camera_mm: a(6),
                shaft_axis: a(9),
                trocar_mm: a(12),
                eye_centre_mm: [-0.0, f64::MIN_POSITIVE / 4.0, v(i, 15)],
                insertion_depth_mm: v(i, 16),
                tip_retina_distance_mm: -v(i, 17).abs(),
                retina_contact: i % 4 == 1,
                camera_mm: a(18),
                camera_quat: [v(i, 21), v(i, 22), v(i, 23), 0.1 + 0.2],
                arm_joints: [v(i, 24), f64::MAX, f64::MIN, v(i, 25)],
                fov_centre_mm: [v(i, 26), v(i, 27)],
                centring_error_mm: v(i, 28).abs(),
                marker_visible: i % 5 != 0,
                action: (!last).then_some((i % 5) as u8),
                action_random: (!last).then_some(i % 3 == 0),
                reward: (!last).then_some(if i == 1 { f64::NAN } else { v(i, 29) }),
                terminated: last && e % 2 == 0,
                truncated: last && e % 2 == 1,
                oracle_action: ((i * 7) % 5) as u8,
                params: SceneParams {
                    trocar_azimuth_rad: v(e as usize, 30),
                    tremor_hz: 8.0 + v(e as usize, 31),
                    tremor_amplitude_mm: v(e as usize, 32).abs(),
                    wander_speed_mm_s: v(e as usize, 33).abs(),
                },
            });
        }
    }
    out
}

fn frames(states: &[StateRecord], png_len: usize) -> Vec<FrameRecord> {
    states
        .iter()
        .enumerate()
        .map(|(i, s)| FrameRecord {
            state: s.clone(),
            // Not a real PNG: these tests never decode it (tests/python_interop.rs does).
            png: (0..png_len).map(|j| ((i * 13 + j) % 251) as u8).collect(),
            resolution: 128,
            pixels: PixelLabels {
                marker_u_px: v(i, 40) * 10.0,
                marker_v_px: v(i, 41) * 10.0,
                ellipse_u_px: v(i, 42),
                ellipse_v_px: v(i, 43),
                ellipse_major_px: v(i, 44).abs(),
                ellipse_minor_px: v(i, 45).abs(),
                ellipse_angle_rad: v(i, 46),
            },
            look: LookParams {
                fundus_seed: u64::MAX - i as u64,
                light_spot_x_mm: v(i, 47),
                light_spot_y_mm: v(i, 48),
                light_spot_radius_mm: v(i, 49),
                light_intensity: v(i, 50),
                light_colour_temperature_k: 4000.0 + v(i, 51),
                light_ambient: v(i, 52),
                shadow_strength: v(i, 53),
                noise_sigma: v(i, 54),
                focus_height_mm: v(i, 55),
            },
        })
        .collect()
}

/// Every float of every row, as bits, through the column table (so no column is forgotten).
fn float_bits<R: schema::StateRow>(rows: &[R], cols: &[schema::Column<R>]) -> Vec<Option<u64>> {
    let mut out = Vec::new();
    for r in rows {
        for c in cols {
            match c.access {
                Access::F64(get, _) => out.push(Some(get(r).to_bits())),
                Access::OptF64(get, _) => out.push(get(r).map(f64::to_bits)),
                _ => {}
            }
        }
    }
    out
}

fn write_states(path: &Path, rows: &[StateRecord], opts: WriteOptions) -> WriteSummary {
    let mut w = StateWriter::create(path, &meta(), opts).unwrap();
    for r in rows {
        w.push(r).unwrap();
    }
    w.finish().unwrap()
}

fn write_frames(path: &Path, rows: &[FrameRecord], opts: WriteOptions) -> WriteSummary {
    let mut m = meta();
    m.stage = "render".into();
    let mut w = FrameWriter::create(path, &m, opts).unwrap();
    for r in rows {
        w.push(r).unwrap();
    }
    w.finish().unwrap()
}

fn parquet_meta(path: &Path) -> Arc<ParquetMetaData> {
    let b = ParquetRecordBatchReaderBuilder::try_new(File::open(path).unwrap()).unwrap();
    b.metadata().clone()
}

/// Reads the `fovea.*` metadata of a file without reading its rows.
fn read_meta(path: &Path) -> Result<DatasetMeta, DatasetError> {
    let file = File::open(path).map_err(|e| DatasetError::io(path, "open", e))?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file)
        .map_err(|e| DatasetError::parquet(path, e))?;
    super::reader::meta_of(path, &builder)
}

#[test]
fn states_round_trip_bit_exact() {
    let dir = scratch("states");
    let path = dir.join("states.parquet");
    let rows = states(4, 9);
    // Small row groups so the read spans several batches and row groups.
    let opts = WriteOptions {
        row_group_rows: 10,
        ..WriteOptions::default()
    };
    let summary = write_states(&path, &rows, opts);
    assert_eq!(summary.rows, 36);
    assert_eq!(summary.row_groups, 4);
    assert_eq!(summary.path, path);
    assert_eq!(summary.bytes, std::fs::metadata(&path).unwrap().len());

    let (back, m) = read_states(&path).unwrap();
    assert_eq!(m, meta());
    assert_eq!(back.len(), rows.len());
    let cols = schema::state_columns::<StateRecord>();
    assert_eq!(float_bits(&back, &cols), float_bits(&rows, &cols));
    // Everything else (NaN reward aside, which PartialEq cannot compare).
    for (a, b) in back.iter().zip(&rows) {
        let (mut a, mut b) = (a.clone(), b.clone());
        a.reward = a.reward.map(f64::to_bits).map(|x| x as f64);
        b.reward = b.reward.map(f64::to_bits).map(|x| x as f64);
        assert_eq!(a, b);
    }
    assert!(back[1].reward.unwrap().is_nan());
    assert_eq!(back[8].action, None);
    assert_eq!(back[8].reward, None);
    assert_eq!(back[2].eye_centre_mm[0].to_bits(), (-0.0f64).to_bits());
}

#[test]
fn frames_round_trip_and_state_part_reads_as_states() {
    let dir = scratch("frames");
    let path = dir.join("train.parquet");
    let st = states(2, 5);
    let rows = frames(&st, 300);
    write_frames(&path, &rows, WriteOptions::default());
    let (back, m) = read_frames(&path).unwrap();
    assert_eq!(m.stage, "render");
    let cols = schema::frame_columns();
    assert_eq!(float_bits(&back, &cols), float_bits(&rows, &cols));
    for (a, b) in back.iter().zip(&rows) {
        assert_eq!(a.png, b.png);
        assert_eq!(a.look, b.look);
        assert_eq!(a.pixels, b.pixels);
        assert_eq!(a.resolution, b.resolution);
        assert_eq!(a.state.episode, b.state.episode);
        assert_eq!(a.state.split, b.state.split);
    }
    // A frames file holds every state column: read_states projects them, skipping images.
    let (just_states, _) = read_states(&path).unwrap();
    let scols = schema::state_columns::<StateRecord>();
    assert_eq!(float_bits(&just_states, &scols), float_bits(&st, &scols));
}

#[test]
fn dropped_writer_leaves_no_file() {
    let dir = scratch("drop");
    let path = dir.join("states.parquet");
    let rows = states(2, 20);
    let opts = WriteOptions {
        row_group_rows: 8,
        ..WriteOptions::default()
    };
    let mut w = StateWriter::create(&path, &meta(), opts).unwrap();
    for r in &rows {
        w.push(r).unwrap();
    }
    // Row groups were written, so the temp file exists and is non-empty.
    let temp = std::fs::read_dir(&dir)
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .find(|p| p.to_string_lossy().contains(".tmp-"))
        .unwrap();
    assert!(std::fs::metadata(&temp).unwrap().len() > 0);
    assert!(!path.exists());
    drop(w);
    assert!(!temp.exists());
    assert!(!path.exists());
    assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 0);
}

#[test]
fn refuses_to_overwrite_unless_asked() {
    let dir = scratch("overwrite");
    let path = dir.join("states.parquet");
    write_states(&path, &states(1, 3), WriteOptions::default());
    let err = StateWriter::create(&path, &meta(), WriteOptions::default())
        .err()
        .unwrap();
    assert!(matches!(err, DatasetError::AlreadyExists { .. }), "{err}");
    assert!(err.to_string().contains("states.parquet"), "{err}");
    // The refused attempt left the original intact.
    assert_eq!(read_states(&path).unwrap().0.len(), 3);

    let opts = WriteOptions {
        overwrite: true,
        ..WriteOptions::default()
    };
    write_states(&path, &states(1, 5), opts);
    assert_eq!(read_states(&path).unwrap().0.len(), 5);
}

#[test]
fn image_column_has_no_statistics_and_others_do() {
    let dir = scratch("stats");
    let path = dir.join("train.parquet");
    write_frames(&path, &frames(&states(1, 6), 500), WriteOptions::default());
    let md = parquet_meta(&path);
    let mut seen_image = 0;
    for rg in md.row_groups() {
        for col in rg.columns() {
            let name = col.column_path().string();
            let expected = if name.starts_with("image.") {
                Compression::UNCOMPRESSED // PNG is compressed already
            } else {
                Compression::ZSTD(Default::default())
            };
            assert_eq!(col.compression(), expected, "{name}");
            if name.starts_with("image.") {
                seen_image += 1;
                assert!(col.statistics().is_none(), "{name} has statistics");
                // No column index (the min/max half of the page index) either.
                assert!(
                    col.column_index_offset().is_none(),
                    "{name} has a page index"
                );
            } else if name == "episode" {
                assert!(col.statistics().is_some(), "episode lacks statistics");
                assert!(
                    col.column_index_offset().is_some(),
                    "episode lacks a page index"
                );
            }
        }
    }
    assert_eq!(seen_image, 2 * md.num_row_groups());
}

#[test]
fn row_groups_bounded_by_rows_and_by_image_bytes() {
    let dir = scratch("groups");
    let rows = frames(&states(1, 10), 1000);
    // 1000-byte images, 2500-byte bound: a group closes after 3 images.
    let by_bytes = WriteOptions {
        row_group_rows: 100,
        row_group_image_bytes: 2500,
        overwrite: false,
    };
    let s = write_frames(&dir.join("a.parquet"), &rows, by_bytes);
    let sizes: Vec<i64> = parquet_meta(&s.path)
        .row_groups()
        .iter()
        .map(|g| g.num_rows())
        .collect();
    assert_eq!(sizes, [3, 3, 3, 1]);
    // The row bound, when it comes first.
    let by_rows = WriteOptions {
        row_group_rows: 4,
        ..by_bytes
    };
    let s = write_frames(&dir.join("b.parquet"), &rows, by_rows);
    let sizes: Vec<i64> = parquet_meta(&s.path)
        .row_groups()
        .iter()
        .map(|g| g.num_rows())
        .collect();
    assert_eq!(sizes, [3, 3, 3, 1]);
    let by_rows = WriteOptions {
        row_group_rows: 2,
        ..by_bytes
    };
    let s = write_frames(&dir.join("c.parquet"), &rows, by_rows);
    assert_eq!(s.row_groups, 5);
    assert_eq!(parquet_meta(&s.path).num_row_groups(), 5);
}

#[test]
fn metadata_present_in_parquet_and_arrow_schema() {
    let dir = scratch("meta");
    let path = dir.join("train.parquet");
    write_frames(&path, &frames(&states(1, 2), 10), WriteOptions::default());
    let b = ParquetRecordBatchReaderBuilder::try_new(File::open(&path).unwrap()).unwrap();
    let kv = b.metadata().file_metadata().key_value_metadata().unwrap();
    let get = |k: &str| {
        kv.iter()
            .find(|e| e.key == k)
            .and_then(|e| e.value.clone())
            .unwrap_or_else(|| panic!("no {k}"))
    };
    assert_eq!(get(keys::PIPELINE), "unit");
    assert_eq!(get(keys::STAGE), "render");
    assert_eq!(get(keys::SEED), 0xDEAD_BEEF_0123_4567u64.to_string());
    assert_eq!(get(keys::CONFIG_HASH), "0f".repeat(32));
    assert_eq!(get(keys::VERSION), "0.1.0");
    assert_eq!(get(keys::SCHEMA_VERSION), SCHEMA_VERSION.to_string());
    assert_eq!(
        get(keys::ACTION_NAMES),
        r#"["stay","left","right","up","down"]"#
    );
    let hf: serde_json::Value = serde_json::from_str(&get(keys::HUGGINGFACE)).unwrap();
    assert_eq!(hf["info"]["features"]["image"]["_type"], "Image");
    assert_eq!(
        hf["info"]["features"].as_object().unwrap().len(),
        schema::frame_columns().len()
    );
    // The Arrow schema (what pyarrow shows as schema.metadata) carries the same keys.
    let arrow_md = b.schema().metadata();
    assert_eq!(
        arrow_md.get(keys::HUGGINGFACE),
        Some(&get(keys::HUGGINGFACE))
    );
    assert_eq!(arrow_md.get(keys::SEED), Some(&get(keys::SEED)));
    assert_eq!(read_meta(&path).unwrap().stage, "render");
}

#[test]
fn empty_file_is_valid() {
    let dir = scratch("empty");
    let path = dir.join("test.parquet");
    let s = write_states(&path, &[], WriteOptions::default());
    assert_eq!((s.rows, s.row_groups), (0, 0));
    let (rows, m) = read_states(&path).unwrap();
    assert!(rows.is_empty());
    assert_eq!(m, meta());
}

#[test]
fn read_errors_name_the_file() {
    let dir = scratch("errors");
    let missing = dir.join("nope.parquet");
    let err = read_states(&missing).unwrap_err();
    assert!(err.to_string().contains("nope.parquet"), "{err}");
    let garbage = dir.join("garbage.parquet");
    std::fs::write(&garbage, b"not parquet at all").unwrap();
    let err = read_states(&garbage).unwrap_err();
    assert!(matches!(err, DatasetError::Parquet { .. }), "{err}");
    assert!(err.to_string().contains("garbage.parquet"), "{err}");
    // A states file lacks the frame columns.
    let states_path = dir.join("states.parquet");
    write_states(&states_path, &states(1, 2), WriteOptions::default());
    let err = read_frames(&states_path).unwrap_err();
    assert!(
        matches!(&err, DatasetError::Column { column, .. } if column == "image"),
        "{err}"
    );
    let zero = WriteOptions {
        row_group_rows: 0,
        ..WriteOptions::default()
    };
    let err = StateWriter::create(&dir.join("z.parquet"), &meta(), zero)
        .err()
        .unwrap();
    assert!(matches!(err, DatasetError::Options { .. }), "{err}");
}

#[test]
fn inspect_reports_schema_splits_episodes_and_action_balance() {
    let dir = scratch("inspect");
    // Episodes 0..3 with splits train, val, train... by e % 3: 0 train, 1 val, 2 test, 3 train.
    let st = states(4, 5);
    let (train, rest): (Vec<_>, Vec<_>) = st.iter().cloned().partition(|s| s.split == Split::Train);
    write_frames(
        &dir.join("train.parquet"),
        &frames(&train, 50),
        WriteOptions::default(),
    );
    write_frames(
        &dir.join("rest.parquet"),
        &frames(&rest, 50),
        WriteOptions::default(),
    );
    // An unfinished output in the folder must be ignored.
    std::fs::write(temp_path(&dir.join("val.parquet")), b"partial").unwrap();

    let text = inspect(&dir).unwrap();
    assert!(text.contains("(2 file(s))"), "{text}");
    assert!(
        text.contains("  image: struct{bytes: binary, path: str}"),
        "{text}"
    );
    assert!(text.contains("  episode: u32"), "{text}");
    assert!(text.contains("  oracle_action: i16"), "{text}");
    assert!(text.contains("rows: 20"), "{text}");
    assert!(text.contains("episodes: 4"), "{text}");
    assert!(
        text.contains("  train: 10 rows (50.0%), 2 episode(s)"),
        "{text}"
    );
    assert!(
        text.contains("  val: 5 rows (25.0%), 1 episode(s)"),
        "{text}"
    );
    assert!(
        text.contains("  test: 5 rows (25.0%), 1 episode(s)"),
        "{text}"
    );
    // oracle_action = (i * 7) % 5 over i in 0..20: each action 4 times.
    for (i, name) in ["stay", "left", "right", "up", "down"].iter().enumerate() {
        assert!(text.contains(&format!("  {i} {name}: 4 (20.0%)")), "{text}");
    }
    assert!(text.contains("  fovea.pipeline: unit"), "{text}");
    assert!(
        text.contains(&format!("  fovea.schema_version: {SCHEMA_VERSION}")),
        "{text}"
    );
    assert!(text.contains("Hugging Face features of"), "{text}");
    assert!(!text.contains("ARROW:schema"), "{text}");

    // A single file works too, and a folder without parquet files is an error.
    let one = inspect(&dir.join("rest.parquet")).unwrap();
    assert!(one.contains("rows: 10"), "{one}");
    // Actions that never occur are listed too.
    let single = dir.join("single").join("one.parquet");
    write_states(&single, &states(1, 1), WriteOptions::default());
    let one = inspect(&single).unwrap();
    assert!(one.contains("  0 stay: 1 (100.0%)"), "{one}");
    assert!(one.contains("  4 down: 0 (0.0%)"), "{one}");
    let empty = scratch("inspect-empty");
    assert!(matches!(inspect(&empty), Err(DatasetError::Empty { .. })));
}

#[test]
fn action_indices_outside_the_files_action_set_are_an_error_naming_file_row_and_value() {
    let dir = scratch("actions");
    let path = dir.join("test.parquet");
    let mut rows = states(1, 4);
    rows[2].oracle_action = 200;
    write_states(&path, &rows, WriteOptions::default());
    let err = read_states(&path).unwrap_err().to_string();
    for part in ["test.parquet", "oracle_action", "row 2", "200", "has 5"] {
        assert!(err.contains(part), "{part}: {err}");
    }
    let path = dir.join("train.parquet");
    let mut rows = states(1, 4);
    rows[1].action = Some(9);
    write_states(&path, &rows, WriteOptions::default());
    let err = read_states(&path).unwrap_err().to_string();
    assert!(
        err.contains("`action`") && err.contains("row 1") && err.contains(" 9 "),
        "{err}"
    );
    // The indices that do name an action read back.
    let path = dir.join("val.parquet");
    rows[1].action = Some(4);
    write_states(&path, &rows, WriteOptions::default());
    assert_eq!(read_states(&path).unwrap().0.len(), rows.len());
}

#[test]
#[allow(clippy::single_range_in_vec_init)] // lists of row ranges, some of one range
fn frames_read_by_row_ranges_across_files_and_row_groups_equal_the_full_read_sliced() {
    let dir = scratch("ranges");
    let st = states(4, 5); // 4 episodes of 5 rows
    let rows = frames(&st, 200);
    // Two files (as two shards), each in row groups of 4 rows.
    let opts = WriteOptions {
        row_group_rows: 4,
        ..WriteOptions::default()
    };
    let (a, b) = (dir.join("a.parquet"), dir.join("b.parquet"));
    write_frames(&a, &rows[..10], opts);
    write_frames(&b, &rows[10..], opts);
    let files = [a, b];
    let (all, meta) = read_frames_of(&files).unwrap();
    assert_eq!(all.len(), 20);
    let key = |f: &FrameRecord| (f.state.episode, f.state.step, f.png.clone());
    for ranges in [
        vec![],
        vec![0..1],
        vec![3..5, 8..13, 19..20],
        vec![9..11],
        vec![0..20],
    ] {
        let (got, m) = read_frames_ranges_of(&files, &ranges).unwrap();
        assert_eq!(m, meta);
        let want: Vec<_> = ranges
            .iter()
            .flat_map(|r| all[r.clone()].iter())
            .map(key)
            .collect();
        assert_eq!(got.iter().map(key).collect::<Vec<_>>(), want, "{ranges:?}");
    }
    for bad in [vec![0..3, 2..4], vec![5..6, 1..2], vec![18..21]] {
        let err = read_frames_ranges_of(&files, &bad).unwrap_err().to_string();
        assert!(err.contains("rows"), "{bad:?}: {err}");
    }
}
