//! fovea's small neural-network layer, in candle-nn's spirit: the layers the paper's CNN is made
//! of as candle custom ops with hand-written CPU kernels, the initialisers and the optimiser.
//!
//! Why not candle-nn: its CPU convolution backward is 10-100x slower than it needs to be, its
//! `max_pool2d` backward is wrong, its optimisers make ~10 tensor passes per parameter and its
//! initialisers draw from an unseedable RNG (the project's crate notes).
//!
//! * [`conv`]: 3x3 'same' convolution + bias + ReLU + 2x2 max-pool as one op, NHWC.
//! * [`dense`]: `y = x W + b` (+ ReLU) as one op.
//! * [`optim`]: Adam fused into one pass per parameter buffer, and the soft-update lerp.
//! * [`init`]: PyTorch's default initialisation from fovea's seeded RNG.
//! * [`kernels`]: the loops behind the ops (im2col, pooling, gemm), which dispatch to
//!   instruction-set variants (`kernels::avx512`); the variants are leaves and call nothing
//!   back.
//! * `storage`: borrowing the CPU buffer behind a tensor.
//!
//! This module knows nothing of reinforcement learning, scenes or files: `crate::agent` builds
//! the Q-network from it.

pub(crate) mod conv;
pub(crate) mod dense;
pub(crate) mod init;
pub(crate) mod kernels;
pub(crate) mod optim;
mod storage;

pub use kernels::Precision;
pub(crate) use optim::{Adam, AdamConfig};

/// Errors of the neural-network layer.
#[derive(Debug, thiserror::Error)]
pub enum NnError {
    #[error("invalid optimiser configuration: {0}")]
    Config(String),
    #[error("tensor computation failed: {0}")]
    Candle(#[from] candle_core::Error),
}

pub(crate) type Result<T> = std::result::Result<T, NnError>;
