//! Progress of long work: a bar with rate and ETA on a terminal, a periodic line otherwise (CI
//! logs), nothing with `--quiet`.

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use std::io::IsTerminal;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// A progress reporter for one stage, safe to tick from rayon workers.
pub struct Progress {
    bar: Option<ProgressBar>,
    lines: Option<LineState>,
    done: AtomicU64,
    total: u64,
    unit: &'static str,
    label: String,
    start: Instant,
}

struct LineState {
    last: Mutex<Instant>,
}

/// How often the plain-line reporter prints.
const LINE_INTERVAL: Duration = Duration::from_secs(5);

impl Progress {
    /// `total` items of `unit` (e.g. "frames") for the stage `label`.
    pub(crate) fn new(label: &str, total: u64, unit: &'static str, quiet: bool) -> Self {
        let terminal = std::io::stderr().is_terminal();
        let bar = (!quiet && terminal).then(|| {
            let b = ProgressBar::with_draw_target(Some(total), ProgressDrawTarget::stderr());
            let style = ProgressStyle::with_template(&format!(
                "{{prefix:>10}} [{{bar:30}}] {{pos}}/{{len}} {unit} {{per_sec}} ETA {{eta}}"
            ))
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> ");
            b.set_style(style);
            b.set_prefix(label.to_string());
            b
        });
        let lines = (!quiet && !terminal).then(|| LineState {
            last: Mutex::new(Instant::now()),
        });
        Progress {
            bar,
            lines,
            done: AtomicU64::new(0),
            total,
            unit,
            label: label.to_string(),
            start: Instant::now(),
        }
    }

    /// Records `n` more items done.
    pub(crate) fn inc(&self, n: u64) {
        let done = self.done.fetch_add(n, Ordering::Relaxed) + n;
        if let Some(b) = &self.bar {
            b.inc(n);
        }
        if let Some(l) = &self.lines {
            if let Ok(mut last) = l.last.lock() {
                if last.elapsed() >= LINE_INTERVAL {
                    *last = Instant::now();
                    eprintln!("{}", self.line(done));
                }
            }
        }
    }

    fn line(&self, done: u64) -> String {
        let secs = self.start.elapsed().as_secs_f64().max(1e-9);
        let rate = done as f64 / secs;
        let eta = if rate > 0.0 {
            (self.total.saturating_sub(done)) as f64 / rate
        } else {
            f64::NAN
        };
        format!(
            "{}: {done}/{} {} ({} {}/s, ETA {eta:.0} s)",
            self.label,
            self.total,
            self.unit,
            format_rate(rate),
            self.unit
        )
    }

    /// Prints a line about the work (e.g. an intermediate result) above the bar, or as a plain
    /// line; nothing when quiet.
    pub(crate) fn note(&self, message: &str) {
        if let Some(b) = &self.bar {
            b.println(format!("{}: {message}", self.label));
        } else if self.lines.is_some() {
            eprintln!("{}: {message}", self.label);
        }
    }

    /// Items done so far.
    pub(crate) fn done(&self) -> u64 {
        self.done.load(Ordering::Relaxed)
    }

    /// Seconds since the reporter was created.
    pub(crate) fn elapsed_s(&self) -> f64 {
        self.start.elapsed().as_secs_f64()
    }

    /// Ends the bar and returns a summary line (also printed unless quiet).
    pub(crate) fn finish(&self) -> String {
        let done = self.done();
        let secs = self.elapsed_s();
        let msg = format!(
            "{}: {done} {} in {secs:.1} s ({} {}/s)",
            self.label,
            self.unit,
            format_rate(done as f64 / secs.max(1e-9)),
            self.unit
        );
        if let Some(b) = &self.bar {
            b.finish_and_clear();
        }
        if self.bar.is_some() || self.lines.is_some() {
            eprintln!("{msg}");
        }
        msg
    }
}

/// A rate with about three significant figures (`2901`, `24.3`, `0.154`).
fn format_rate(rate: f64) -> String {
    if rate >= 100.0 {
        format!("{rate:.0}")
    } else if rate >= 1.0 {
        format!("{rate:.1}")
    } else {
        format!("{rate:.3}")
    }
}
