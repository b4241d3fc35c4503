//! Training figures from the train stages' logs: accuracy and loss per epoch on train and val
//! (paper Figs 8, 9), reward and length per episode (12, 13), and the state and action
//! distributions early versus late in training (19, from `steps.csv`).

use super::super::aggregate;
use super::super::doc::Block;
use super::super::plot::{self, Axes, Series};
use super::super::ReportError;
use super::{figure, missing};
use crate::agent::log::TrainingLog;
use polars::prelude::{Column, DataFrame};

/// One train stage's logs.
pub(crate) struct TrainLogs {
    pub stage: String,
    pub log: TrainingLog,
    /// `steps.csv`, when the stage wrote one.
    pub steps: Option<DataFrame>,
}

/// Figs 8, 9, 12 and 13.
pub(crate) fn curves(logs: &[TrainLogs]) -> Result<Vec<Block>, ReportError> {
    let mut out = Vec::new();
    let mut acc = Vec::new();
    let mut loss = Vec::new();
    for t in logs {
        for split in ["train", "val"] {
            let rows: Vec<_> = t
                .log
                .evals
                .iter()
                .filter(|e| e.split.name() == split)
                .collect();
            if rows.is_empty() {
                continue;
            }
            let name = format!("{} {split}", t.stage);
            acc.push(Series {
                name: name.clone(),
                points: rows
                    .iter()
                    .map(|e| (e.episode as f64, e.accuracy_vs_oracle))
                    .collect(),
            });
            let l: Vec<(f64, f64)> = rows
                .iter()
                .filter_map(|e| e.loss.map(|l| (e.episode as f64, l)))
                .collect();
            if !l.is_empty() {
                loss.push(Series { name, points: l });
            }
        }
    }
    const F8: &str = "Fig. 8: accuracy per epoch";
    if acc.is_empty() {
        out.push(missing(
            F8,
            "no train stage upstream logged an evaluation (eval.csv)",
        ));
    } else {
        let axes = Axes {
            title: "Greedy accuracy against the oracle label".into(),
            x: "training episodes (epochs)".into(),
            y: "accuracy".into(),
            y_range: Some((0.0, 1.05)),
            y_names: Vec::new(),
        };
        out.push(figure(
            "fig08_accuracy.png",
            F8,
            "Share of the render stage's train and val frames on which the greedy action equals the oracle label, at each periodic evaluation during training (eval.csv).".into(),
            plot::line_chart(&axes, &acc, false),
        )?);
    }
    const F9: &str = "Fig. 9: loss per epoch";
    if loss.is_empty() {
        out.push(missing(F9, "no evaluation logged a loss (eval.csv)"));
    } else {
        let axes = Axes {
            title: "TD loss on train and val transitions".into(),
            x: "training episodes (epochs)".into(),
            y: "loss".into(),
            y_range: None,
            y_names: Vec::new(),
        };
        out.push(figure(
            "fig09_loss.png",
            F9,
            "Mean TD loss (as trained: Huber or squared error) of the online network against the target network on the render stage's train and val transitions, at each evaluation (eval.csv).".into(),
            plot::line_chart(&axes, &loss, false),
        )?);
    }
    let per_episode = |value: fn(&crate::agent::log::EpisodeRow) -> f64| -> Vec<Series> {
        logs.iter()
            .filter(|t| !t.log.episodes.is_empty())
            .map(|t| Series {
                name: t.stage.clone(),
                points: t
                    .log
                    .episodes
                    .iter()
                    .map(|e| (e.episode as f64, value(e)))
                    .collect(),
            })
            .collect()
    };
    let rewards = per_episode(|e| e.reward_sum);
    const F12: &str = "Fig. 12: reward per episode";
    const F13: &str = "Fig. 13: episode length";
    if rewards.is_empty() {
        out.push(missing(
            F12,
            "no train stage upstream logged an episode (episodes.csv)",
        ));
        out.push(missing(
            F13,
            "no train stage upstream logged an episode (episodes.csv)",
        ));
        return Ok(out);
    }
    let axes = Axes {
        title: "Reward per training episode".into(),
        x: "episode".into(),
        y: "sum of Eq. 8 rewards, mm".into(),
        y_range: None,
        y_names: Vec::new(),
    };
    out.push(figure(
        "fig12_reward.png",
        F12,
        "Undiscounted sum of the Eq. 8 rewards (minus the marker's distance from the field-of-view centre, mm) over each training episode (episodes.csv).".into(),
        plot::line_chart(&axes, &rewards, false),
    )?);
    let axes = Axes {
        title: "Length of each training episode".into(),
        x: "episode".into(),
        y: "steps".into(),
        y_range: None,
        y_names: Vec::new(),
    };
    out.push(figure(
        "fig13_length.png",
        F13,
        "Control steps each training episode lasted: it ends at the step limit or when the marker leaves the field of view (episodes.csv).".into(),
        plot::line_chart(&axes, &per_episode(|e| e.length as f64), false),
    )?);
    Ok(out)
}

/// Fig. 19: state (marker distance from the centre) and action distributions in the first and
/// last fifth of training, from the first train stage with a `steps.csv`.
pub(crate) fn early_late(
    logs: &[TrainLogs],
    actions: &[String],
) -> Result<Vec<Block>, ReportError> {
    const F19: &str = "Fig. 19: state and action distributions, early versus late in training";
    let Some((stage, steps)) = logs
        .iter()
        .find_map(|t| t.steps.as_ref().map(|s| (&t.stage, s)))
    else {
        return Ok(vec![missing(
            F19,
            "no train stage upstream wrote steps.csv (its per-step log), so the distributions over training cannot be drawn",
        )]);
    };
    let first = aggregate::min_int(steps, "episode")?;
    let last = aggregate::max_int(steps, "episode")?;
    let (Some(first), Some(last)) = (first, last) else {
        return Ok(vec![missing(F19, format!("{stage}/steps.csv has no rows"))]);
    };
    let fifth = ((last - first + 1) / 5).max(1);
    let early = aggregate::where_between(steps, "episode", first, first + fifth - 1)?;
    let late = aggregate::where_between(steps, "episode", last - fifth + 1, last)?;
    let distance = |df: &DataFrame| -> Result<DataFrame, ReportError> {
        let x = aggregate::floats(df, "offset_x_mm")?;
        let y = aggregate::floats(df, "offset_y_mm")?;
        let d: Vec<Option<f64>> = x
            .iter()
            .zip(&y)
            .map(|(x, y)| Some(x.as_ref()?.hypot(*y.as_ref()?)))
            .collect();
        let mut df = df.clone();
        df.with_column(Column::new("distance_mm".into(), d))?;
        Ok(df)
    };
    let (early, late) = (distance(&early)?, distance(&late)?);
    let hi = aggregate::floats(&early, "distance_mm")?
        .into_iter()
        .chain(aggregate::floats(&late, "distance_mm")?)
        .flatten()
        .fold(0.0f64, f64::max)
        .max(1e-6);
    const BINS: usize = 20;
    let width = hi / BINS as f64;
    let mut states = Vec::new();
    let mut action_series = Vec::new();
    let names = [
        format!("episodes {first}-{}", first + fifth - 1),
        format!("episodes {}-{last}", last - fifth + 1),
    ];
    for (name, df) in names.iter().zip([&early, &late]) {
        let binned = aggregate::with_bins(df, "distance_mm", "bin", 0.0, hi, BINS)?;
        let counts = aggregate::counts(&binned, &["bin"])?;
        let total: u64 = counts.values().sum::<u64>().max(1);
        states.push(Series {
            name: name.clone(),
            points: plot::histogram_outline(0.0, width, BINS, |b| {
                counts.get(&vec![b as i64]).copied().unwrap_or(0) as f64 / total as f64
            }),
        });
        let a = aggregate::counts(df, &["action"])?;
        let total: u64 = a.values().sum::<u64>().max(1);
        action_series.push((
            name.clone(),
            (0..actions.len() as i64)
                .map(|i| Some(a.get(&vec![i]).copied().unwrap_or(0) as f64 / total as f64))
                .collect(),
        ));
    }
    let axes = Axes {
        title: format!("(a) State distribution, {stage}"),
        x: "marker distance from the field-of-view centre, mm".into(),
        y: "share of steps".into(),
        y_range: None,
        y_names: Vec::new(),
    };
    let a = figure(
        "fig19a_states_early_late.png",
        "Fig. 19a: state distribution early versus late in training",
        format!("Distribution of the marker's distance from the field-of-view centre (retina plane) over the steps of the first and last fifth of {stage}'s training episodes (steps.csv)."),
        plot::line_chart(&axes, &states, false),
    )?;
    let axes = Axes {
        title: format!("(b) Action distribution, {stage}"),
        x: "action".into(),
        y: "share of steps".into(),
        y_range: Some((0.0, 1.35)),
        y_names: Vec::new(),
    };
    let b = figure(
        "fig19b_actions_early_late.png",
        "Fig. 19b: action distribution early versus late in training",
        format!("Share of each action taken (exploration included) in the first and last fifth of {stage}'s training episodes (steps.csv)."),
        plot::bars(&axes, actions, &action_series),
    )?;
    Ok(vec![a, b])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::report::tables::parse_steps;
    use std::path::Path;

    fn logs(steps: Option<DataFrame>) -> Vec<TrainLogs> {
        vec![TrainLogs {
            stage: "dqn".into(),
            log: TrainingLog::default(),
            steps,
        }]
    }

    #[test]
    fn early_late_draws_from_steps_or_says_why_not() {
        let names: Vec<String> = ["a", "b"].map(String::from).to_vec();
        let blocks = early_late(&logs(None), &names).unwrap();
        assert!(
            matches!(&blocks[..], [Block::Missing { reason, .. }] if reason.contains("steps.csv"))
        );
        let mut text = String::from("episode,step,offset_x_mm,offset_y_mm,offset_u_px,offset_v_px,action,oracle,reward,epsilon\n");
        for e in 0..10 {
            for s in 0..5 {
                let x = if e < 5 { 2.0 } else { 0.1 };
                text.push_str(&format!("{e},{s},{x},0,0,0,{},0,-1,0.5\n", e % 2));
            }
        }
        let df = parse_steps(&text, Path::new("steps.csv")).unwrap();
        let blocks = early_late(&logs(Some(df)), &names).unwrap();
        assert_eq!(blocks.len(), 2);
        assert!(blocks
            .iter()
            .all(|b| matches!(b, Block::Figure(f) if !f.png.is_empty())));
        // No evaluations or episodes: curves say so instead of drawing.
        let blocks = curves(&logs(None)).unwrap();
        assert_eq!(
            blocks
                .iter()
                .filter(|b| matches!(b, Block::Missing { .. }))
                .count(),
            4
        );
    }
}
