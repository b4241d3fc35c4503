//! Loading the policies an evaluation plays, from what the evaluate stage found: a trained
//! agent from its train stage's model file (checked against the scene's action set), and the
//! visual servo's law from its calibration on the render train split (or the nominal law).

use super::error::EvaluationError;
use super::marker::locate_marker;
use super::policy::Agent;
use super::servo::{Calibration, ServoLaw};
use crate::agent::tabular::TabularQ;
use crate::agent::{NetConfig, QNet};
use crate::dataset::{FrameRecord, Split};
use crate::pipeline::config::{PolicyKind, RenderConfig, SimulateConfig, TrainConfig};
use crate::render::{decode_png, pinhole};
use rayon::prelude::*;
use std::path::PathBuf;

/// A learned policy's model, as the evaluate stage found it.
pub(crate) struct TrainedModel<'a> {
    /// The train stage's name.
    pub stage: String,
    pub train: &'a TrainConfig,
    /// The train stage's folder.
    pub dir: PathBuf,
}

/// Policy `policy` of `kind` (dqn or supervised): the network of `model`, of shape and
/// precision `cfg` (the stage's: the train stage's network in the precision it trained in).
pub(crate) fn network(
    policy: &str,
    kind: PolicyKind,
    model: &TrainedModel,
    cfg: NetConfig,
) -> Result<Agent, EvaluationError> {
    let path = model.dir.join("model.safetensors");
    let (net, _) = QNet::load(cfg, &path).map_err(|e| EvaluationError::Model {
        policy: policy.to_string(),
        stage: model.stage.clone(),
        source: Box::new(e),
    })?;
    Ok(if kind == PolicyKind::Supervised {
        Agent::Supervised(net)
    } else {
        Agent::Dqn(net)
    })
}

/// Policy `policy`, tabular: the Q-table of `model`, which must have the scene's `actions`.
pub(crate) fn tabular(
    policy: &str,
    model: &TrainedModel,
    actions: usize,
) -> Result<Agent, EvaluationError> {
    let (policy, stage) = (policy.to_string(), model.stage.clone());
    let (q, bins) = match TabularQ::load_json(&model.dir.join("q_table.json")) {
        Ok(loaded) => loaded,
        Err(e) => {
            let source = Box::new(e);
            return Err(EvaluationError::QTable {
                policy,
                stage,
                source,
            });
        }
    };
    let Some(bins) = bins else {
        return Err(EvaluationError::NoBins { policy, stage });
    };
    if q.n_actions() != actions {
        return Err(EvaluationError::Actions {
            policy,
            stage,
            table: q.n_actions(),
            scene: actions,
        });
    }
    Ok(Agent::Tabular(q, bins))
}

/// The visual servo of `gain` (default 1): the law of `calibration`, or without one the
/// nominal law of the scene's optics (working distance / focal length).
pub(crate) fn visual_servo(
    gain: Option<f64>,
    calibration: Option<Calibration>,
    sim: &SimulateConfig,
    ren: &RenderConfig,
) -> Agent {
    let gain = gain.unwrap_or(1.0);
    match calibration {
        Some(c) => Agent::VisualServo(ServoLaw::calibrated(gain, &c), Some(c)),
        None => Agent::VisualServo(
            ServoLaw::new(
                gain,
                pinhole(ren, &sim.microscope).focal_px,
                sim.microscope.working_distance_mm,
            ),
            None,
        ),
    }
}

/// One frame's calibration sample: the located image offset (px) and the true retina-plane
/// offset (mm), as `Calibration::fit` takes them.
pub(crate) type CalibrationSample = ([f64; 2], [f64; 2]);

/// The servo's calibration samples (`Calibration::fit`) of some render train frames: for each
/// frame with the marker in view and located, the located centre's offset from the image
/// centre (px) and the marker's from the field-of-view centre (mm). Runs on the current pool.
pub(crate) fn calibration_samples(
    recs: &[FrameRecord],
) -> Result<Vec<CalibrationSample>, EvaluationError> {
    let found = recs
        .par_iter()
        .filter(|r| r.state.marker_visible)
        .map(|r| {
            let rgb = decode_png(&r.png).map_err(|message| EvaluationError::Frame {
                split: Split::Train.name(),
                episode: r.state.episode,
                message,
            })?;
            let c = 0.5 * r.resolution as f64;
            Ok(locate_marker(&rgb, r.resolution).map(|f| {
                let [u, v] = f.centre();
                let (m, o) = (r.state.marker_mm, r.state.fov_centre_mm);
                ([u - c, v - c], [m[0] - o[0], m[1] - o[1]])
            }))
        })
        .collect::<Result<Vec<_>, EvaluationError>>()?;
    Ok(found.into_iter().flatten().collect())
}
