//! The aggregate at the end of a `training_seed` sweep, a shell like the stage files: finds
//! each variant's evaluate `metrics.json` as its stage manifest lists it, has
//! `evaluation::seeds` aggregate them into `seeds.json`, and `report::seeds` draw the page.

use crate::evaluation::seeds::{summary_json, SeedRun};
use crate::pipeline::overrides::Variant;
use crate::pipeline::{Pipeline, StageKind};
use crate::store::{Manifest, Outputs};
use std::path::{Path, PathBuf};

/// The matrix axis that makes a sweep a seeds sweep.
pub const AXIS: &str = "training_seed";

/// What [`summarise`] did.
#[derive(Debug)]
pub enum Outcome {
    /// Not a sweep over `training_seed` alone, or no evaluate stage: nothing to aggregate.
    NotASeedsSweep,
    /// These variants have no finished evaluate stage yet.
    Waiting(Vec<String>),
    /// The aggregate's folder.
    Written(PathBuf),
}

/// Aggregates the evaluate stage of every variant of `base` (a pipeline whose `matrix:` is
/// over `training_seed` alone) under `root` into `<root>/reports/<base>/seeds/`.
pub fn summarise(
    base: &Pipeline,
    variants: &[Variant],
    root: &Path,
) -> Result<Outcome, Box<dyn std::error::Error + Send + Sync>> {
    let axes: Vec<&String> = base.config.matrix.keys().collect();
    let evaluate = base.order.iter().find(|n| {
        base.stage(n)
            .is_some_and(|s| s.kind() == StageKind::Evaluate)
    });
    let (Some(evaluate), [axis]) = (evaluate, axes.as_slice()) else {
        return Ok(Outcome::NotASeedsSweep);
    };
    if axis.as_str() != AXIS {
        return Ok(Outcome::NotASeedsSweep);
    }
    let mut runs = Vec::new();
    let mut waiting = Vec::new();
    for v in variants {
        let dir = Outputs::new(root, &v.pipeline.config.name).stage(evaluate);
        match Manifest::read(&dir) {
            Ok(m) if m.files.iter().any(|(f, _)| f == "metrics.json") => runs.push(SeedRun {
                variant: v.name.clone(),
                training_seed: v.pipeline.training_seed(),
                metrics: dir.join("metrics.json"),
                blake3: m.hashes.get("metrics.json").cloned(),
            }),
            _ => waiting.push(v.name.clone()),
        }
    }
    if !waiting.is_empty() {
        return Ok(Outcome::Waiting(waiting));
    }
    let json = summary_json(&runs, base.config.seed)?;
    let out = Outputs::new(root, &base.config.name).seeds_summary();
    std::fs::create_dir_all(&out)?;
    crate::dataset::atomic::write_file(&out.join("seeds.json"), json.as_bytes())?;
    crate::report::seeds::write(&out)?;
    Ok(Outcome::Written(out))
}
