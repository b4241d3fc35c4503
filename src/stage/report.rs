//! The `report` stage: finds its evaluate stage and everything upstream of it through the stage
//! graph ([`crate::report::sources`]), builds the report and writes `reports/<pipeline>/` as
//! one unit: files go to a hidden partial folder, swapped in with a manifest when complete, and
//! an existing folder is replaced only if fovea wrote every file in it.

use super::{StageContext, StageError, StageSummary};
use crate::pipeline::config::ReportConfig;
use crate::pipeline::StageKind;
use crate::report::{self, sources::Sources};
use std::time::Instant;

pub(crate) fn run(
    ctx: &StageContext,
    name: &str,
    cfg: &ReportConfig,
) -> Result<StageSummary, StageError> {
    let sources = Sources::resolve(ctx.pipeline, &ctx.root, &cfg.inputs)
        .map_err(|message| StageError::input(name, message))?;
    run_with(ctx, name, cfg, &sources)
}

/// Runs the stage on already resolved `sources` (tests point it at stage folders directly).
pub fn run_with(
    ctx: &StageContext,
    name: &str,
    cfg: &ReportConfig,
    sources: &Sources,
) -> Result<StageSummary, StageError> {
    let start = Instant::now();
    let built = report::build(ctx.pipeline, sources, cfg)?;
    let out = ctx.outputs().begin_report(ctx.force)?;
    report::write_files(&built, out.partial())?;
    let manifest = ctx.manifest(
        name,
        StageKind::Report,
        built.figures as u64,
        start.elapsed().as_secs_f64(),
    );
    let dir = out.commit(manifest)?;
    Ok(StageSummary {
        stage: name.to_string(),
        kind: StageKind::Report,
        dir,
        rows: built.figures as u64,
        wall_s: start.elapsed().as_secs_f64(),
    })
}
