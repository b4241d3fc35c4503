//! The report's figures, by family: training curves and distributions (`training`), test-set
//! classification (`evaluation`), closed-loop behaviour on the test scenes (`behaviour`), the
//! visual-servo baseline's detector and calibration (`servo`) and the strip of sample test
//! frames (`frames`). Each returns blocks: a drawn figure, or a note
//! saying which input was missing (never a figure made up to fill the gap).

pub(crate) mod behaviour;
pub(crate) mod evaluation;
pub(crate) mod frames;
pub(crate) mod robustness;
pub(crate) mod servo;
pub(crate) mod training;

use super::doc::{Block, Figure};
use super::plot::PlotError;
use super::ReportError;

/// A drawn figure block; `file` is the name under `figures/`.
pub(crate) fn figure(
    file: &str,
    title: &str,
    caption: String,
    png: Result<Vec<u8>, PlotError>,
) -> Result<Block, ReportError> {
    let png = png.map_err(|source| ReportError::Plot {
        figure: file.to_string(),
        source,
    })?;
    Ok(Block::Figure(Figure {
        file: format!("figures/{file}"),
        title: title.to_string(),
        caption,
        png,
    }))
}

/// A figure that this run's outputs cannot give, and why.
pub(crate) fn missing(title: &str, reason: impl Into<String>) -> Block {
    Block::Missing {
        title: title.to_string(),
        reason: reason.into(),
    }
}
