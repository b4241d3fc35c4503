//! The tabular agent's state: the marker's image offset from the frame centre, binned.

use super::{param, TabularError};
use crate::dataset::{PixelLabels, StateRecord};
use crate::pipeline::limits::TABULAR_BINS_PER_AXIS;
use serde::{Deserialize, Serialize};

/// The state discretisation: the marker's offset from the image centre, `(du, dv)` px (u right,
/// v down), cut into `bins_per_axis` equal bins per axis over `[-range_px, range_px]`; offsets
/// beyond the range fall in the edge bins. State `iv * bins_per_axis + iu`; the last state,
/// `bins_per_axis^2`, is "lost" (marker not visible, or its projection undefined). An odd bin
/// count gives a centre bin.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct StateBins {
    pub bins_per_axis: u32,
    /// Half-width of the binned square, px.
    pub range_px: f64,
}

impl StateBins {
    pub(crate) fn new(bins_per_axis: u32, range_px: f64) -> Result<Self, TabularError> {
        let b = StateBins {
            bins_per_axis,
            range_px,
        };
        b.validate()?;
        Ok(b)
    }

    pub(crate) fn validate(&self) -> Result<(), TabularError> {
        param(
            "bins_per_axis",
            self.bins_per_axis as f64,
            TABULAR_BINS_PER_AXIS.allows_int(self.bins_per_axis.into()),
            format!("must be {}", TABULAR_BINS_PER_AXIS.describe()),
        )?;
        param(
            "range_px",
            self.range_px,
            self.range_px.is_finite() && self.range_px > 0.0,
            "must be positive and finite",
        )
    }

    /// Number of states: the grid plus "lost".
    pub(crate) fn n_states(&self) -> usize {
        let b = self.bins_per_axis as usize;
        b * b + 1
    }

    pub(crate) fn lost_state(&self) -> usize {
        self.n_states() - 1
    }

    fn axis_bin(&self, d: f64) -> usize {
        let b = self.bins_per_axis as f64;
        let x = ((d + self.range_px) / (2.0 * self.range_px) * b).floor();
        x.clamp(0.0, b - 1.0) as usize
    }

    /// The state of an offset from the image centre, px; non-finite offsets are "lost".
    pub(crate) fn state_of_offset(&self, du_px: f64, dv_px: f64) -> usize {
        if !(du_px.is_finite() && dv_px.is_finite()) {
            return self.lost_state();
        }
        self.axis_bin(dv_px) * self.bins_per_axis as usize + self.axis_bin(du_px)
    }

    /// The state of a frame of side `resolution` px whose marker images at `pixels` (the
    /// principal point is the image centre, see `geometry::Pinhole`).
    pub(crate) fn state(
        &self,
        pixels: &PixelLabels,
        marker_visible: bool,
        resolution: u32,
    ) -> usize {
        if !marker_visible {
            return self.lost_state();
        }
        let c = resolution as f64 / 2.0;
        self.state_of_offset(pixels.marker_u_px - c, pixels.marker_v_px - c)
    }

    /// [`StateBins::state`] for a dataset or environment row.
    pub(crate) fn state_of_record(
        &self,
        s: &StateRecord,
        pixels: &PixelLabels,
        resolution: u32,
    ) -> usize {
        self.state(pixels, s.marker_visible, resolution)
    }
}
