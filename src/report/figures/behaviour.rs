//! Closed-loop behaviour of the shown policy on the test scenes, from `predictions.parquet`:
//! states and actions over one episode (paper Fig. 14), the state-action scatter (16), state
//! and action histograms (17) and the advantage heatmap over state bins and actions (18: each
//! action's Q-value minus the state's mean Q-value, since the state's value dominates raw
//! Q-values and makes every action's panel look alike).

use super::super::aggregate;
use super::super::doc::Block;
use super::super::plot::{self, Axes, HeatPanel, Series};
use super::super::ReportError;
use super::{figure, missing};
use polars::prelude::DataFrame;

/// Bins per axis of the marker offset in the Q-value heatmap.
const Q_BINS: usize = 7;
/// Bins of the centring-error histogram.
const ERROR_BINS: usize = 20;

/// Figs 14, 16, 17 and 18 for `policy`'s closed-loop rows of `predictions`.
pub(crate) fn figures(
    predictions: &DataFrame,
    policy: &str,
    actions: &[String],
) -> Result<Vec<Block>, ReportError> {
    const F14: &str = "Fig. 14: states and actions over time";
    const F16: &str = "Fig. 16: state-action scatter";
    const F17: &str = "Fig. 17: state and action histograms";
    const F18: &str = "Fig. 18: advantage heatmap";
    let rows = aggregate::where_str(predictions, "mode", "closed_loop")?;
    let rows = aggregate::where_str(&rows, "policy", policy)?;
    if rows.height() == 0 {
        let why = format!("predictions.parquet has no closed-loop rows for {policy}");
        return Ok(vec![
            missing(F14, why.clone()),
            missing(F16, why.clone()),
            missing(F17, why.clone()),
            missing(F18, why),
        ]);
    }
    let mut out = Vec::new();

    // Fig. 14: the first test episode.
    let first = aggregate::min_int(&rows, "episode")?.unwrap_or(0);
    let ep = aggregate::where_between(&rows, "episode", first, first)?;
    let ep = ep.sort(["step"], Default::default())?;
    let steps: Vec<f64> = aggregate::ints(&ep, "step")?
        .iter()
        .map(|s| s.unwrap_or(0) as f64)
        .collect();
    let series_of = |col: &str, name: &str| -> Result<Series, ReportError> {
        Ok(Series {
            name: name.to_string(),
            points: steps
                .iter()
                .zip(aggregate::floats(&ep, col)?)
                .filter_map(|(s, v)| Some((*s, v?)))
                .collect(),
        })
    };
    let states = vec![
        series_of("offset_x_mm", "marker offset x, mm")?,
        series_of("offset_y_mm", "marker offset y, mm")?,
        series_of("centring_error_mm", "centring error, mm")?,
    ];
    let axes = Axes {
        title: format!("(a) State over test episode {first}, {policy}"),
        x: "control step".into(),
        y: "mm (retina plane)".into(),
        y_range: None,
        y_names: Vec::new(),
    };
    out.push(figure(
        "fig14a_states_over_time.png",
        "Fig. 14a: states over time",
        format!("The marker's offset from the field-of-view centre in the retina plane, and its distance (the centring error), at each step of test episode {first} with {policy} in control."),
        plot::line_chart(&axes, &states, false),
    )?);
    let chosen = Series {
        name: "chosen action".into(),
        points: steps
            .iter()
            .zip(aggregate::ints(&ep, "action")?)
            .filter_map(|(s, a)| Some((*s, a? as f64)))
            .collect(),
    };
    let label = Series {
        name: "oracle label".into(),
        points: steps
            .iter()
            .zip(aggregate::ints(&ep, "label")?)
            .filter_map(|(s, a)| Some((*s, a? as f64 + 0.08)))
            .collect(),
    };
    let names: Vec<String> = actions
        .iter()
        .enumerate()
        .map(|(i, a)| format!("{i} = {a}"))
        .collect();
    let axes = Axes {
        title: format!("(b) Actions over test episode {first}, {policy}"),
        x: "control step".into(),
        y: "action".into(),
        y_range: Some((-0.5, actions.len() as f64 - 0.5)),
        y_names: actions.to_vec(),
    };
    out.push(figure(
        "fig14b_actions_over_time.png",
        "Fig. 14b: actions over time",
        format!("The action {policy} chose and the oracle label (drawn slightly raised) at each step of the same episode; actions: {}.", names.join(", ")),
        plot::line_chart(&axes, &[chosen, label], true),
    )?);

    // Fig. 16: offset of every step, by chosen action.
    let xs = aggregate::floats(&rows, "offset_x_mm")?;
    let ys = aggregate::floats(&rows, "offset_y_mm")?;
    let acts = aggregate::ints(&rows, "action")?;
    let groups: Vec<Series> = actions
        .iter()
        .enumerate()
        .map(|(i, name)| Series {
            name: name.clone(),
            points: xs
                .iter()
                .zip(&ys)
                .zip(&acts)
                .filter(|(_, a)| **a == Some(i as i64))
                .filter_map(|((x, y), _)| Some(((*x)?, (*y)?)))
                .collect(),
        })
        .collect();
    let axes = Axes {
        title: format!("State-action scatter, {policy}, closed loop"),
        x: "marker offset x, mm".into(),
        y: "marker offset y, mm".into(),
        y_range: None,
        y_names: Vec::new(),
    };
    out.push(figure(
        "fig16_state_action_scatter.png",
        F16,
        format!("Each test step's marker offset from the field-of-view centre (retina plane), coloured by the action {policy} chose there."),
        plot::scatter(&axes, &groups),
    )?);

    // Fig. 17: histograms.
    let hi = aggregate::floats(&rows, "centring_error_mm")?
        .into_iter()
        .flatten()
        .fold(0.0f64, f64::max)
        .max(1e-6);
    let binned = aggregate::with_bins(&rows, "centring_error_mm", "bin", 0.0, hi, ERROR_BINS)?;
    let counts = aggregate::counts(&binned, &["bin"])?;
    let width = hi / ERROR_BINS as f64;
    let hist = Series {
        name: "steps".into(),
        points: plot::histogram_outline(0.0, width, ERROR_BINS, |b| {
            counts.get(&vec![b as i64]).copied().unwrap_or(0) as f64
        }),
    };
    let axes = Axes {
        title: format!("(a) Centring error histogram, {policy}"),
        x: "marker distance from the field-of-view centre, mm".into(),
        y: "steps".into(),
        y_range: None,
        y_names: Vec::new(),
    };
    out.push(figure(
        "fig17a_state_histogram.png",
        "Fig. 17a: state histogram",
        format!("Test steps by the marker's distance from the field-of-view centre, {ERROR_BINS} equal bins, {policy} in control."),
        plot::line_chart(&axes, &[hist], false),
    )?);
    let chosen = aggregate::counts(&rows, &["action"])?;
    let labels = aggregate::counts(&rows, &["label"])?;
    let count = |m: &std::collections::BTreeMap<Vec<i64>, u64>| -> Vec<Option<f64>> {
        (0..actions.len() as i64)
            .map(|i| Some(m.get(&vec![i]).copied().unwrap_or(0) as f64))
            .collect()
    };
    let axes = Axes {
        title: format!("(b) Action histogram, {policy}"),
        x: String::new(),
        y: "steps".into(),
        y_range: None,
        y_names: Vec::new(),
    };
    out.push(figure(
        "fig17b_action_histogram.png",
        "Fig. 17b: action histogram",
        format!("How often {policy} chose each action on the test steps, beside how often each was the oracle label."),
        plot::bars(&axes, actions, &[(format!("{policy} chose"), count(&chosen)), ("oracle label".into(), count(&labels))]),
    )?);

    // Fig. 18: mean Q-value per offset cell and action.
    let q_cols: Vec<String> = (0..actions.len()).map(|a| format!("q_{a}")).collect();
    let has_q = q_cols.iter().any(|c| {
        rows.column(c)
            .map(|c| c.null_count() < c.len())
            .unwrap_or(false)
    });
    if !has_q {
        out.push(missing(
            F18,
            format!("{policy} has no Q-values (predictions.parquet q_values is null)"),
        ));
        return Ok(out);
    }
    let reach = xs
        .iter()
        .chain(&ys)
        .flatten()
        .fold(0.0f64, |m, v| m.max(v.abs()))
        .max(1e-6);
    let with_adv = aggregate::with_advantages(&rows, &q_cols)?;
    let binned = aggregate::with_bins(&with_adv, "offset_x_mm", "bx", -reach, reach, Q_BINS)?;
    let binned = aggregate::with_bins(&binned, "offset_y_mm", "by", -reach, reach, Q_BINS)?;
    let a_cols: Vec<String> = (0..actions.len()).map(|a| format!("a_{a}")).collect();
    let a_refs: Vec<&str> = a_cols.iter().map(String::as_str).collect();
    let means = aggregate::means(&binned, &["bx", "by"], &a_refs)?;
    let w = 2.0 * reach / Q_BINS as f64;
    let centre = |b: usize| format!("{:.2}", -reach + (b as f64 + 0.5) * w);
    let ticks: Vec<String> = (0..Q_BINS).map(centre).collect();
    let panels: Vec<HeatPanel> = actions
        .iter()
        .enumerate()
        .map(|(a, name)| HeatPanel {
            title: name.clone(),
            x: "offset x, mm".into(),
            y: "offset y, mm".into(),
            columns: ticks.clone(),
            rows: ticks.clone(),
            values: (0..Q_BINS as i64)
                .map(|by| {
                    (0..Q_BINS as i64)
                        .map(|bx| means.get(&vec![bx, by]).and_then(|m| m[a]))
                        .collect()
                })
                .collect(),
            annotate: false,
        })
        .collect();
    out.push(figure(
        "fig18_q_heatmap.png",
        F18,
        format!("Mean advantage of each action (panels): its Q-value minus the mean of the state's Q-values, over the test steps whose marker offset falls in each of {Q_BINS} x {Q_BINS} bins (retina plane, mm; grey: no step there), {policy} in control. Red: better than the state's average action, blue: worse; one colour scale, symmetric about 0, for all panels. The greedy action is the reddest panel at a cell."),
        plot::heatmaps_scaled(&format!("Advantage (Q minus the state's mean Q) over state bins, {policy}"), &panels, 300 * actions.len().max(1) as u32, 360, plot::ColourScale::Diverging),
    )?);
    Ok(out)
}
