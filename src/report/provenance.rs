//! How the run was made: fovea's version and git commit, the configuration's hash, the seeds
//! and thread count, every upstream stage's output files with their BLAKE3 hashes, the wall
//! time and peak memory each stage recorded in its manifest, and the pipeline as run.

use super::doc::Block;
use super::sources::Sources;
use super::ReportError;
use crate::pipeline::Pipeline;
use crate::store::MANIFEST;
use serde_json::Value as Json;
use std::io::Read;
use std::path::Path;

/// The git commit fovea was built from (see build.rs), or "unknown".
pub(crate) const GIT_COMMIT: &str = env!("FOVEA_GIT_COMMIT");

/// Hex BLAKE3 of a file's bytes, read in chunks.
pub(crate) fn hash_file(path: &Path) -> Result<String, ReportError> {
    let mut f = std::fs::File::open(path).map_err(|e| ReportError::io(path, e))?;
    let mut hasher = blake3::Hasher::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = f.read(&mut buf).map_err(|e| ReportError::io(path, e))?;
        if n == 0 {
            break;
        }
        hasher.update(&buf[..n]);
    }
    Ok(hasher.finalize().to_hex().to_string())
}

/// A stage's manifest as JSON (read loosely: fields a newer fovea adds are simply shown).
pub(crate) fn read_manifest(dir: &Path) -> Result<Json, ReportError> {
    let path = dir.join(MANIFEST);
    let text = std::fs::read_to_string(&path).map_err(|e| ReportError::io(&path, e))?;
    serde_json::from_str(&text).map_err(|e| ReportError::Input {
        path: path.clone(),
        message: format!("not a stage manifest: {e}"),
    })
}

fn mib(bytes: f64) -> String {
    format!("{:.1} MiB", bytes / (1024.0 * 1024.0))
}

/// The provenance section.
pub(crate) fn blocks(
    pipeline: &Pipeline,
    sources: &Sources,
    metrics: &Json,
) -> Result<Vec<Block>, ReportError> {
    let c = &pipeline.config;
    let mut facts = vec![
        format!("fovea version: {}", env!("CARGO_PKG_VERSION")),
        format!("git commit: {GIT_COMMIT}"),
        format!("pipeline: {} (from {})", c.name, pipeline.source.display()),
        format!(
            "config hash (BLAKE3 of the resolved configuration, threads left out): {}",
            pipeline.config_hash()
        ),
        format!(
            "seed: {} (every random draw derives from it, by stream and episode)",
            c.seed
        ),
        format!(
            "threads: {} (datasets are the same for any thread count; a trained network may differ in floating-point rounding)",
            c.threads
        ),
    ];
    if let Some(t) = metrics.get("test_scenes").and_then(Json::as_object) {
        let parts: Vec<String> = t
            .iter()
            .map(|(k, v)| format!("{k} {}", show_json(v)))
            .collect();
        facts.push(format!("test scenes: {}", parts.join(", ")));
    }
    let mut stage_rows = Vec::new();
    let mut timing_rows = Vec::new();
    let mut file_rows = Vec::new();
    for s in &sources.upstream {
        let m = read_manifest(&s.dir)?;
        let files: Vec<(String, u64)> = m
            .get("files")
            .and_then(Json::as_array)
            .map(|fs| {
                fs.iter()
                    .filter_map(|f| Some((f.get(0)?.as_str()?.to_string(), f.get(1)?.as_u64()?)))
                    .collect()
            })
            .unwrap_or_default();
        stage_rows.push(vec![
            s.name.clone(),
            s.kind.to_string(),
            m.get("stage_hash")
                .and_then(Json::as_str)
                .map(|h| h.chars().take(16).collect())
                .unwrap_or_else(|| "n/a".into()),
            m.get("rows").map(show_json).unwrap_or_else(|| "n/a".into()),
            files.len().to_string(),
        ]);
        let wall = m
            .get("wall_s")
            .and_then(Json::as_f64)
            .map(|w| format!("{w:.1} s"))
            .unwrap_or_else(|| "not recorded".into());
        let peak = m
            .get("peak_rss_bytes")
            .and_then(Json::as_f64)
            .map(mib)
            .unwrap_or_else(|| "not recorded".into());
        timing_rows.push(vec![s.name.clone(), wall, peak]);
        if let Some(p) = m.get("precision").and_then(Json::as_str) {
            facts.push(format!(
                "{}: network precision {p} ({})",
                s.name,
                if p == "bf16" {
                    "bf16 operands with fp32 accumulation on Intel AMX; fp32 master weights, optimiser, loss and Q-value head"
                } else {
                    "fp32 throughout"
                }
            ));
        }
        if let Some(mm) = m.get("lost_marker_penalty_mm").and_then(Json::as_f64) {
            facts.push(format!(
                "{}: lost-marker penalty {mm:.2} mm subtracted from the reward of the step that loses the marker",
                s.name
            ));
        }
        if let Some(after) = m.get("model_after_episodes").and_then(Json::as_u64) {
            let acc = m
                .get("model_val_accuracy")
                .and_then(Json::as_f64)
                .map_or_else(String::new, |a| format!(", val accuracy {a:.3}"));
            facts.push(format!(
                "{}: model = the weights after {after} training episodes, the best of its periodic val evaluations{acc}",
                s.name
            ));
        }
        for (name, bytes) in files {
            let hash = hash_file(&s.dir.join(&name))?;
            file_rows.push(vec![format!("{}/{name}", s.name), bytes.to_string(), hash]);
        }
    }
    let yaml = serde_yaml::to_string(c).map_err(|e| ReportError::Input {
        path: pipeline.source.clone(),
        message: format!("cannot write the resolved pipeline as YAML: {e}"),
    })?;
    Ok(vec![
        Block::Heading(2, "Provenance".into()),
        Block::List(facts),
        Block::Heading(3, "Stages".into()),
        Block::Table {
            header: ["stage", "kind", "stage hash", "rows", "files"]
                .map(String::from)
                .to_vec(),
            rows: stage_rows,
        },
        Block::Timing(vec![
            Block::Heading(3, "Wall time and peak memory per stage".into()),
            Block::Para(
                "As each stage recorded them in its manifest (these differ from run to run)."
                    .into(),
            ),
            Block::Table {
                header: ["stage", "wall time", "peak memory (RSS)"]
                    .map(String::from)
                    .to_vec(),
                rows: timing_rows,
            },
        ]),
        Block::Heading(3, "Dataset files".into()),
        Block::Table {
            header: ["file", "bytes", "BLAKE3"].map(String::from).to_vec(),
            rows: file_rows,
        },
        Block::Heading(3, "The pipeline as run".into()),
        Block::Para("The resolved configuration, defaults filled in.".into()),
        Block::Code(yaml),
    ])
}

fn show_json(v: &Json) -> String {
    match v {
        Json::String(s) => s.clone(),
        other => other.to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hashes_files_and_records_the_commit() {
        let dir = std::env::temp_dir().join(format!("fovea-prov-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("a.bin");
        std::fs::write(&p, b"abc").unwrap();
        assert_eq!(
            hash_file(&p).unwrap(),
            blake3::hash(b"abc").to_hex().to_string()
        );
        assert!(hash_file(&dir.join("missing")).is_err());
        std::fs::remove_dir_all(&dir).unwrap();
        assert!(
            GIT_COMMIT == "unknown"
                || (GIT_COMMIT.len() == 40 && GIT_COMMIT.bytes().all(|b| b.is_ascii_hexdigit()))
        );
    }
}
