//! The rules table: every single-field limit of the file, declared once, in [`RULES`].
//!
//! A rule is checked against the resolved config (defaults filled in, via its JSON form), and
//! the same rule words the expectation in a type error (`resolution: big` -> "expected an
//! integer >= 16 and <= 1024"), so the two kinds of error never describe one field
//! differently.

use super::super::config::StageConfig;
use super::super::limits::{self, Bound, Rule};
use super::super::path::FieldPath;
use super::{json_at, Issue};
use serde_json::Value as Json;

// Bound and Rule are `pipeline::limits`' (shared with the constructors that check the same
// fields); the table names a shared limit by its constant and writes the others inline.

/// Which part of the file a rule's field path is relative to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Scope {
    /// The top level of the file.
    Top,
    /// A stage of kind `simulate` (`stages.<name>.`).
    Simulate,
    /// A stage of kind `render`.
    Render,
    /// A stage of kind `train`.
    Train,
    /// A stage of kind `evaluate`.
    Evaluate,
    /// A stage of kind `report`.
    Report,
}

impl Scope {
    pub(crate) fn of(stage: &StageConfig) -> Scope {
        match stage {
            StageConfig::Simulate(_) => Scope::Simulate,
            StageConfig::Render(_) => Scope::Render,
            StageConfig::Train(_) => Scope::Train,
            StageConfig::Evaluate(_) => Scope::Evaluate,
            StageConfig::Report(_) => Scope::Report,
        }
    }
}

/// A rule for the field at the dotted path `field` of `scope`.
#[derive(Debug, Clone, Copy)]
pub(crate) struct FieldRule {
    pub scope: Scope,
    pub field: &'static str,
    pub rule: Rule,
    /// The field may be absent (an option left off, or one inside an absent block); present,
    /// it must satisfy the rule.
    pub optional: bool,
}

use Bound::{Excl, Free, Incl};
use Scope::{Evaluate, Render, Report, Simulate, Top, Train};

const fn rule(scope: Scope, field: &'static str, rule: Rule) -> FieldRule {
    FieldRule {
        scope,
        field,
        rule,
        optional: false,
    }
}
/// A count: every one has an upper limit (a typo such as 4e9 must not run until killed).
const fn int(scope: Scope, field: &'static str, min: u64, max: u64) -> FieldRule {
    rule(
        scope,
        field,
        Rule::Int {
            min,
            max: Some(max),
        },
    )
}
/// A count that may be left off.
const fn opt_int(scope: Scope, field: &'static str, min: u64, max: u64) -> FieldRule {
    FieldRule {
        optional: true,
        ..int(scope, field, min, max)
    }
}
const fn num(scope: Scope, field: &'static str, low: Bound, high: Bound) -> FieldRule {
    rule(scope, field, Rule::Num { low, high })
}
const fn range(scope: Scope, field: &'static str, low: Bound, high: Bound) -> FieldRule {
    rule(scope, field, Rule::Range { low, high })
}
/// A number that may be left off (a condition off by default, absent from the resolved file:
/// a scene condition, or a field of a render stage's conditions).
const fn opt_num(scope: Scope, field: &'static str, low: Bound, high: Bound) -> FieldRule {
    FieldRule {
        optional: true,
        ..num(scope, field, low, high)
    }
}
/// A range that may be left off.
const fn opt_range(scope: Scope, field: &'static str, low: Bound, high: Bound) -> FieldRule {
    FieldRule {
        optional: true,
        ..range(scope, field, low, high)
    }
}

/// Episodes of a simulate or train stage, and the episode periods of a train stage.
const MAX_EPISODES: u64 = 1_000_000;
/// An episode's step limit, control steps (simulate and evaluate stages).
const MAX_STEPS_PER_EPISODE: u64 = 100_000;

/// Single-field limits. Physical reasons, where not obvious: an eye globe is 10-13 mm in
/// radius, so (5, 20) mm admits every real eye and rejects unit mistakes (m, cm, µm); a trocar
/// enters between the anterior pole (0°) and the equator (90°); a microscope's full field of
/// view must be under 90° for the pinhole model to hold; frequencies must be positive while
/// amplitudes, speeds and rates may be 0 (the effect switched off); colour temperatures of
/// real light sources lie in 1000-20000 K.
pub(crate) const RULES: &[FieldRule] = &[
    int(Top, "threads", 1, 256),
    // A cluster job's request (`fovea submit`): past these no cluster node is that large.
    opt_int(Top, "resources.cpus", 1, 4096),
    opt_int(Top, "resources.memory_mb", 1, 16_777_216),
    opt_int(Top, "resources.time_min", 1, 525_600),
    // Upper bounds keep allocations and loops sane (a typo such as 4e9 steps was a 1.4 TB
    // allocation): a million episodes, 100,000 steps (2.8 h of surgery at 10 Hz, longer than a
    // whole vitrectomy, let alone one phase of it).
    int(Simulate, "episodes", 1, MAX_EPISODES),
    int(Simulate, "steps_per_episode", 1, MAX_STEPS_PER_EPISODE),
    num(Simulate, "splits.train", Incl(0.0), Incl(1.0)),
    num(Simulate, "splits.val", Incl(0.0), Incl(1.0)),
    num(Simulate, "splits.test", Incl(0.0), Incl(1.0)),
    // Microscope cameras run at 30-120 Hz; above 1 kHz the time step underflows `time_s`.
    num(Simulate, "control_hz", Excl(0.0), Incl(1000.0)),
    int(Simulate, "physics_substeps", 1, 1000),
    num(Simulate, "eye.radius_mm", Excl(5.0), Excl(20.0)),
    num(Simulate, "eye.wall_thickness_mm", Excl(0.0), Free),
    num(Simulate, "eye.motion_mm", Incl(0.0), Free),
    num(Simulate, "eye.motion_time_constant_s", Excl(0.0), Free),
    // Saccades (off by default, so absent from a resolved file that leaves them off): a
    // fixating eye makes at most a few a second, so 5 Hz is a typo's ceiling; 5 mm (about 17
    // degrees) is past the view's radius and no longer a small saccade under a block; the main
    // sequence's longest saccades (40 degrees and more) last 100-150 ms.
    opt_num(Simulate, "eye.saccade_rate_hz", Incl(0.0), Incl(5.0)),
    opt_range(Simulate, "eye.saccade_amplitude_mm", Incl(0.0), Incl(5.0)),
    opt_num(Simulate, "eye.saccade_duration_s", Excl(0.0), Incl(0.2)),
    num(Simulate, "instrument.shaft_diameter_mm", Excl(0.0), Free),
    num(Simulate, "instrument.marker_diameter_mm", Excl(0.0), Free),
    num(Simulate, "instrument.marker_offset_mm", Excl(0.0), Free),
    num(
        Simulate,
        "instrument.trocar_polar_deg",
        Excl(0.0),
        Excl(90.0),
    ),
    range(
        Simulate,
        "instrument.trocar_azimuth_deg",
        Incl(-360.0),
        Incl(360.0),
    ),
    num(Simulate, "instrument.workspace_radius_mm", Excl(0.0), Free),
    range(Simulate, "instrument.marker_height_mm", Excl(0.0), Free),
    range(Simulate, "instrument.wander_speed_mm_s", Incl(0.0), Free),
    num(
        Simulate,
        "instrument.wander_time_constant_s",
        Excl(0.0),
        Free,
    ),
    range(Simulate, "instrument.tremor_hz", Excl(0.0), Free),
    range(Simulate, "instrument.tremor_amplitude_mm", Incl(0.0), Free),
    num(Simulate, "instrument.quick_move_rate_hz", Incl(0.0), Free),
    range(
        Simulate,
        "instrument.quick_move_distance_mm",
        Incl(0.0),
        Free,
    ),
    num(
        Simulate,
        "instrument.quick_move_duration_s",
        Excl(0.0),
        Free,
    ),
    num(Simulate, "instrument.contact_distance_mm", Incl(0.0), Free),
    // A fraction of the field stop's radius: at 1 the marker would start on the stop's edge,
    // and the first step could end the episode.
    opt_range(
        Simulate,
        "instrument.start_offset_fraction",
        Incl(0.0),
        Excl(1.0),
    ),
    num(Simulate, "microscope.working_distance_mm", Excl(0.0), Free),
    num(
        Simulate,
        "microscope.field_of_view_deg",
        Excl(0.0),
        Excl(90.0),
    ),
    num(
        Simulate,
        "microscope.field_stop_fraction",
        Excl(0.0),
        Incl(1.0),
    ),
    num(Simulate, "microscope.action_step_mm", Excl(0.0), Free),
    num(Simulate, "microscope.joint_travel_mm", Excl(0.0), Free),
    num(Simulate, "microscope.servo_hz", Excl(0.0), Free),
    // Control steps of latency: real loops take 50-200 ms; 20 steps is 2 s at 10 Hz, far past
    // any microscope, and 200 ms at 100 Hz.
    opt_int(Simulate, "microscope.latency_steps", 0, 20),
    num(Simulate, "behaviour.random_fraction", Incl(0.0), Incl(1.0)),
    rule(Render, "resolution", limits::RESOLUTION_PX),
    // The Parquet writer holds a row group in memory: 65,536 frames at the paper's 128 px are
    // 3.2 GB (the default 4096, 200 MB).
    int(Render, "row_group_rows", 1, 65_536),
    range(Render, "lighting.spot_offset_mm", Incl(0.0), Free),
    range(Render, "lighting.spot_radius_mm", Excl(0.0), Free),
    range(Render, "lighting.intensity", Incl(0.0), Free),
    range(
        Render,
        "lighting.colour_temperature_k",
        Incl(1000.0),
        Incl(20000.0),
    ),
    range(Render, "lighting.ambient", Incl(0.0), Free),
    num(Render, "lighting.drift_mm", Incl(0.0), Free),
    range(Render, "lighting.shadow_strength", Incl(0.0), Incl(1.0)),
    range(Render, "optics.noise_sigma", Incl(0.0), Free),
    num(Render, "optics.defocus_px_per_mm", Incl(0.0), Free),
    range(Render, "optics.focus_height_mm", Free, Free),
    // Surgical image conditions (each block optional; `config::conditions` says where each
    // range comes from). Counts: 16 of anything fills a 10 mm field. Sizes: a reflex, floater,
    // blob or distractor larger than 5 mm (half the field) is no longer that thing; a second
    // instrument is 0.3 (30 G) to 1.5 mm (a wide 17 G light pipe) and works 0-10 mm above the
    // retina (beyond, it is out of the posterior segment). Speeds: the vitreous drifts well
    // under 5 mm/s. Times: a camera exposure is at most 0.1 s (10 Hz); a hand's motion takes
    // 0.2-60 s. Fractions and opacities lie in [0, 1]; haze below 1 (a total veil shows
    // nothing).
    opt_range(Render, "conditions.glare.count", Incl(0.0), Incl(16.0)),
    opt_range(Render, "conditions.glare.radius_mm", Excl(0.0), Incl(5.0)),
    opt_range(Render, "conditions.glare.offset_mm", Incl(0.0), Incl(10.0)),
    opt_range(Render, "conditions.glare.strength", Incl(0.0), Incl(1.0)),
    opt_range(
        Render,
        "conditions.glare.marker_strength",
        Incl(0.0),
        Incl(1.0),
    ),
    opt_range(
        Render,
        "conditions.second_instrument.diameter_mm",
        Incl(0.3),
        Incl(1.5),
    ),
    opt_range(
        Render,
        "conditions.second_instrument.height_mm",
        Incl(0.0),
        Incl(10.0),
    ),
    opt_range(
        Render,
        "conditions.second_instrument.reach_fraction",
        Incl(0.0),
        Incl(2.0),
    ),
    opt_range(
        Render,
        "conditions.second_instrument.period_s",
        Incl(0.2),
        Incl(60.0),
    ),
    opt_range(
        Render,
        "conditions.second_instrument.sweep_rad",
        Incl(0.0),
        Incl(1.5),
    ),
    opt_range(
        Render,
        "conditions.second_instrument.brightness",
        Incl(0.0),
        Incl(1.0),
    ),
    opt_range(
        Render,
        "conditions.motion_blur.exposure_s",
        Incl(0.0),
        Incl(0.1),
    ),
    opt_range(Render, "conditions.haze.strength", Incl(0.0), Excl(1.0)),
    opt_range(Render, "conditions.floaters.count", Incl(0.0), Incl(16.0)),
    opt_range(
        Render,
        "conditions.floaters.radius_mm",
        Excl(0.0),
        Incl(5.0),
    ),
    opt_range(Render, "conditions.floaters.darkness", Incl(0.0), Incl(1.0)),
    opt_range(
        Render,
        "conditions.floaters.drift_speed_mm_s",
        Incl(0.0),
        Incl(5.0),
    ),
    opt_range(Render, "conditions.blob.radius_mm", Excl(0.0), Incl(5.0)),
    opt_range(Render, "conditions.blob.opacity", Incl(0.0), Incl(1.0)),
    opt_num(
        Render,
        "conditions.blob.bubble_probability",
        Incl(0.0),
        Incl(1.0),
    ),
    opt_range(
        Render,
        "conditions.blob.drift_speed_mm_s",
        Incl(0.0),
        Incl(5.0),
    ),
    opt_range(
        Render,
        "conditions.distractors.count",
        Incl(0.0),
        Incl(16.0),
    ),
    opt_range(
        Render,
        "conditions.distractors.radius_mm",
        Excl(0.0),
        Incl(5.0),
    ),
    // A quarter turn of hue makes green yellow or cyan: past it a distractor is not green-ish.
    opt_range(
        Render,
        "conditions.distractors.hue_offset_rad",
        Incl(0.0),
        Incl(std::f64::consts::FRAC_PI_2),
    ),
    opt_range(
        Render,
        "conditions.distractors.opacity",
        Incl(0.0),
        Incl(1.0),
    ),
    // The paper trains 1000 episodes; a million (any agent, tabular too) at 100 steps is 10^8
    // environment steps, days of training.
    int(Train, "episodes", 1, MAX_EPISODES),
    int(Train, "episodes_per_round", 1, 256),
    rule(Train, "gamma", limits::GAMMA),
    num(Train, "learning_rate", Excl(0.0), Incl(1.0)),
    num(Train, "learning_rate_final_fraction", Excl(0.0), Incl(1.0)),
    int(Train, "batch_size", 1, 4096),
    // Transitions: Atari DQN's buffer holds 1 million; `cross::check_memory` refuses any
    // buffer whose frames do not fit this machine's memory, this one any that no machine's do.
    int(Train, "buffer_size", 1, 10_000_000),
    // Environment steps: the most a train stage can take (episodes x steps at their limits),
    // past which learning would never start.
    int(
        Train,
        "learning_starts",
        0,
        MAX_EPISODES * MAX_STEPS_PER_EPISODE,
    ),
    // Environment steps per gradient step: at one per 10,000 (100 of the paper's episodes) a
    // network barely learns.
    int(Train, "train_every", 1, 10_000),
    // Gradient steps between refreshes: Atari DQN's is 10,000; 10 million is more gradient
    // steps than a run at the default train_every takes in a million 40-step episodes, so a
    // larger period would never refresh.
    int(Train, "target_update_every", 1, 10_000_000),
    num(Train, "tau", Excl(0.0), Incl(1.0)),
    num(Train, "advantage_learning", Incl(0.0), Excl(1.0)),
    int(Train, "n_step", 1, 10),
    num(Train, "max_grad_norm", Excl(0.0), Free),
    rule(
        Train,
        "lost_marker_penalty_mm",
        Rule::NumOrAuto {
            low: Incl(0.0),
            high: Free,
        },
    ),
    num(Train, "exploration.initial", Incl(0.0), Incl(1.0)),
    num(Train, "exploration.final", Incl(0.0), Incl(1.0)),
    num(Train, "exploration.fraction", Excl(0.0), Incl(1.0)),
    // Episodes, as `episodes` (the last episode is always evaluated and checkpointed).
    int(Train, "eval_every", 1, MAX_EPISODES),
    // Frames per split and evaluation: a million frames at 128 px are 49 GB read and scored
    // at every evaluation.
    int(Train, "eval_frames", 1, 1_000_000),
    int(Train, "checkpoint_every", 1, MAX_EPISODES),
    // Epochs without a better val accuracy (supervised): 1000 is far past any useful wait.
    opt_int(Train, "early_stopping_patience", 0, 1000),
    // DQfD's pre-training phase, gradient steps (Hester et al.: 750,000 for Atari).
    opt_int(Train, "demonstrations.pretrain_steps", 0, 1_000_000),
    // Image augmentation: a gain past 4x or below 1/4 saturates or blacks out most frames.
    opt_range(Train, "augment.gain", Incl(0.25), Incl(4.0)),
    opt_num(Train, "augment.channel_gain", Incl(0.0), Incl(0.5)),
    opt_range(Train, "augment.noise_sigma", Incl(0.0), Incl(64.0)),
    opt_num(Train, "augment.blur_probability", Incl(0.0), Incl(1.0)),
    opt_num(Train, "augment.cutout_probability", Incl(0.0), Incl(1.0)),
    opt_num(Train, "augment.cutout_size_fraction", Excl(0.0), Incl(0.5)),
    int(Train, "network.channels.0", 1, 1024),
    int(Train, "network.channels.1", 1, 1024),
    int(Train, "network.channels.2", 1, 1024),
    int(Train, "network.dense.0", 1, 65536),
    int(Train, "network.dense.1", 1, 65536),
    rule(Train, "network.dropout", limits::NETWORK_DROPOUT),
    rule(
        Train,
        "tabular.bins_per_axis",
        limits::TABULAR_BINS_PER_AXIS,
    ),
    num(Train, "tabular.range_fraction", Excl(0.0), Incl(1.0)),
    rule(
        Train,
        "tabular.learning_rate",
        limits::TABULAR_LEARNING_RATE,
    ),
    // Test scenes each policy plays: 100,000 give bootstrap intervals far narrower than any
    // difference the report resolves, at 10^7 steps per policy with 100-step episodes.
    int(Evaluate, "episodes", 1, 100_000),
    // As a simulate stage's episodes: 2.8 h of surgery at 10 Hz.
    int(Evaluate, "steps_per_episode", 1, MAX_STEPS_PER_EPISODE),
    num(Evaluate, "tolerance_mm", Excl(0.0), Free),
    int(Evaluate, "bootstrap_resamples", 1, 1_000_000),
    num(Evaluate, "unambiguous_min_error_mm", Incl(0.0), Free),
    num(Evaluate, "unambiguous_axis_ratio", Incl(1.0), Free),
    // Below the action step too: a cross-field check with the scene (`cross::check_epsilon`).
    num(Evaluate, "near_optimal_epsilon_mm", Incl(0.0), Free),
    int(Report, "sample_frames", 0, 64),
];

/// The rule for `field` (a path relative to its scope), if the table has one.
pub(crate) fn rule_for(scope: Scope, field: &FieldPath) -> Option<&'static FieldRule> {
    RULES
        .iter()
        .find(|r| r.scope == scope && FieldPath::from_dotted(r.field) == *field)
}

/// Checks every rule of `scope` on `root`, the resolved JSON of the part of the file at `base`.
/// `got` words a value for the message, saying whether it is a default.
pub(super) fn check(
    scope: Scope,
    base: &FieldPath,
    root: &Json,
    got: &dyn Fn(&FieldPath, &Json) -> String,
) -> Vec<Issue> {
    let mut out = Vec::new();
    for r in RULES.iter().filter(|r| r.scope == scope) {
        let rel = FieldPath::from_dotted(r.field);
        let v = match json_at(root, &rel) {
            Some(v) => v,
            None if r.optional => continue,
            None => &Json::Null,
        };
        if !r.rule.accepts(v) {
            let path = base.join(&rel);
            let message = format!("expected {}, got {}", r.rule.describe(), got(&path, v));
            out.push(Issue::value(path, message));
        }
    }
    out
}
