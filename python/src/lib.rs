//! `fovea._fovea`: the native half of the `fovea` Python package, a thin binding of the
//! library's [`fovea::gym`] API. Frames cross as `bytearray`s (numpy views them without a copy,
//! writable); labels as dicts. Every step and evaluation runs with the GIL released, so a batch
//! steps on the pipeline's rayon pool while Python waits, and an evaluation's worker threads can
//! call back into a Python policy. The Gymnasium classes are in `fovea/__init__.py`.
//!
//! Errors: whatever fovea refuses is a `fovea.FoveaError` (a `ValueError`) carrying fovea's
//! message; an exception raised by a Python policy during `evaluate` is re-raised as itself.

use fovea::gym::{
    self, batch::Batch, Env as GymEnv, EnvSpec, ExternalDecision, ExternalPolicy, Frame, GymError,
    Labels,
};
use pyo3::create_exception;
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::{PyByteArray, PyDict, PyList};
use std::path::PathBuf;
use std::sync::{Arc, Mutex};

create_exception!(
    _fovea,
    FoveaError,
    PyValueError,
    "An argument or call that fovea refuses, with fovea's message."
);

fn refused(e: impl std::fmt::Display) -> PyErr {
    FoveaError::new_err(e.to_string())
}

/// An episode index from Python (Gymnasium's `seed`): 0 ..= u32::MAX.
fn episode_index(seed: Option<u64>) -> PyResult<Option<u32>> {
    seed.map(|s| {
        u32::try_from(s).map_err(|_| {
            refused(format!(
                "seed {s}: the seed picks an episode of the scene stream, 0..={}",
                u32::MAX
            ))
        })
    })
    .transpose()
}

fn lock<T>(m: &Mutex<T>) -> PyResult<std::sync::MutexGuard<'_, T>> {
    m.lock()
        .map_err(|_| refused("an earlier call panicked while holding this environment"))
}

/// The labels of one frame as a dict (vectors as tuples).
fn labels_dict<'py>(py: Python<'py>, l: &Labels) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    // Not "episode": Gymnasium's RecordEpisodeStatistics and SB3's Monitor put the episode's
    // return and length under that key.
    d.set_item("episode_index", l.episode)?;
    d.set_item("step", l.step)?;
    d.set_item("time_s", l.time_s)?;
    d.set_item("marker_offset_mm", l.marker_offset_mm)?;
    d.set_item("marker_offset_px", l.marker_offset_px)?;
    d.set_item("centring_error_mm", l.centring_error_mm)?;
    d.set_item("marker_visible", l.marker_visible)?;
    d.set_item("oracle_action", l.oracle_action)?;
    d.set_item("tip_mm", l.tip_mm)?;
    d.set_item("tip_retina_distance_mm", l.tip_retina_distance_mm)?;
    d.set_item("retina_contact", l.retina_contact)?;
    Ok(d)
}

/// The labels of many frames as one dict of lists (key -> one value per frame).
fn labels_columns<'py>(py: Python<'py>, ls: &[&Labels]) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item(
        "episode_index",
        PyList::new(py, ls.iter().map(|l| l.episode))?,
    )?;
    macro_rules! column {
        ($($field:ident),*) => {$(
            d.set_item(
                stringify!($field),
                PyList::new(py, ls.iter().map(|l| l.$field))?,
            )?;
        )*};
    }
    column!(
        step,
        time_s,
        marker_offset_mm,
        marker_offset_px,
        centring_error_mm,
        marker_visible,
        oracle_action,
        tip_mm,
        tip_retina_distance_mm,
        retina_contact
    );
    Ok(d)
}

/// A pipeline's scene for one split (`fovea::gym::EnvSpec`).
#[pyclass(module = "fovea._fovea", frozen)]
struct Spec {
    inner: Arc<EnvSpec>,
}

#[pymethods]
impl Spec {
    /// `overrides`: `PATH=VALUE` strings, as after `fovea run -S`.
    #[new]
    #[pyo3(signature = (pipeline, split="train", stage=None, overrides=Vec::new(), lost_marker_penalty=false))]
    fn new(
        pipeline: PathBuf,
        split: &str,
        stage: Option<&str>,
        overrides: Vec<String>,
        lost_marker_penalty: bool,
    ) -> PyResult<Self> {
        let p = gym::load_pipeline(&pipeline, &overrides).map_err(refused)?;
        let inner = EnvSpec::new(&p, split, stage, lost_marker_penalty).map_err(refused)?;
        Ok(Spec {
            inner: Arc::new(inner),
        })
    }

    #[getter]
    fn resolution(&self) -> u32 {
        self.inner.resolution()
    }
    #[getter]
    fn action_names(&self) -> Vec<String> {
        self.inner.action_names()
    }
    #[getter]
    fn steps_per_episode(&self) -> u32 {
        self.inner.steps_per_episode()
    }
    #[getter]
    fn control_period_s(&self) -> f64 {
        self.inner.control_period_s()
    }
    #[getter]
    fn threads(&self) -> usize {
        self.inner.threads()
    }
    #[getter]
    fn penalty_mm(&self) -> f64 {
        self.inner.penalty_mm()
    }
    #[getter]
    fn split(&self) -> &'static str {
        self.inner.split()
    }
    #[getter]
    fn episodes(&self) -> u32 {
        self.inner.episodes()
    }
    #[getter]
    fn stage(&self) -> String {
        self.inner.stage().to_string()
    }

    /// Steps per second of `n_envs` environments stepped `steps` times in Rust alone (the
    /// baseline of the Python overhead; `fovea::gym::rust_steps_per_second`).
    fn rust_steps_per_second(&self, py: Python<'_>, n_envs: usize, steps: u32) -> PyResult<f64> {
        let spec = self.inner.clone();
        py.detach(move || gym::rust_steps_per_second(&spec, n_envs, steps))
            .map_err(refused)
    }
}

/// One environment (`fovea::gym::Env`).
#[pyclass(module = "fovea._fovea", frozen)]
struct Env {
    inner: Mutex<GymEnv>,
}

#[pymethods]
impl Env {
    #[new]
    #[pyo3(signature = (spec, first=0, stride=1))]
    fn new(spec: &Spec, first: u32, stride: u32) -> Self {
        Env {
            inner: Mutex::new(GymEnv::new(spec.inner.clone(), first, stride)),
        }
    }

    /// Starts episode `seed` (or the next one): `(rgb bytearray, labels)`.
    #[pyo3(signature = (seed=None))]
    fn reset<'py>(
        &self,
        py: Python<'py>,
        seed: Option<u64>,
    ) -> PyResult<(Bound<'py, PyByteArray>, Bound<'py, PyDict>)> {
        let episode = episode_index(seed)?;
        let mut guard = lock(&self.inner)?;
        let env: &mut GymEnv = &mut guard;
        let o = py.detach(|| env.reset(episode)).map_err(refused)?;
        Ok((PyByteArray::new(py, &o.rgb), labels_dict(py, &o.labels)?))
    }

    /// `(rgb, reward_mm, terminated, truncated, labels)`.
    #[allow(clippy::type_complexity)]
    fn step<'py>(
        &self,
        py: Python<'py>,
        action: i64,
    ) -> PyResult<(Bound<'py, PyByteArray>, f64, bool, bool, Bound<'py, PyDict>)> {
        let mut guard = lock(&self.inner)?;
        let env: &mut GymEnv = &mut guard;
        let s = py.detach(|| env.step(action)).map_err(refused)?;
        Ok((
            PyByteArray::new(py, &s.observation.rgb),
            s.reward_mm,
            s.terminated,
            s.truncated,
            labels_dict(py, &s.observation.labels)?,
        ))
    }

    /// The latest frame, or None before the first reset.
    fn frame<'py>(&self, py: Python<'py>) -> PyResult<Option<Bound<'py, PyByteArray>>> {
        let env = lock(&self.inner)?;
        Ok(env.frame().map(|f| PyByteArray::new(py, f)))
    }
}

/// N environments stepped together on the pipeline's rayon pool (`fovea::gym::batch::Batch`).
#[pyclass(module = "fovea._fovea", frozen)]
struct VecEnv {
    inner: Mutex<Batch>,
}

#[pymethods]
impl VecEnv {
    #[new]
    #[pyo3(signature = (spec, n, first=0))]
    fn new(spec: &Spec, n: usize, first: u32) -> PyResult<Self> {
        let b = Batch::new(spec.inner.clone(), n, first).map_err(refused)?;
        Ok(VecEnv {
            inner: Mutex::new(b),
        })
    }

    /// `(rgb of all N frames, labels columns)`.
    #[pyo3(signature = (seed=None))]
    fn reset<'py>(
        &self,
        py: Python<'py>,
        seed: Option<u64>,
    ) -> PyResult<(Bound<'py, PyByteArray>, Bound<'py, PyDict>)> {
        let first = episode_index(seed)?;
        let mut guard = lock(&self.inner)?;
        let b: &mut Batch = &mut guard;
        let (rgb, labels) = py
            .detach(|| {
                b.reset(first).map(|obs| {
                    let rgb = obs.iter().flat_map(|o| o.rgb.iter().copied()).collect();
                    (rgb, obs.into_iter().map(|o| o.labels).collect::<Vec<_>>())
                })
            })
            .map_err(refused)?;
        let rgb: Vec<u8> = rgb;
        let refs: Vec<&Labels> = labels.iter().collect();
        Ok((PyByteArray::new(py, &rgb), labels_columns(py, &refs)?))
    }

    /// `(rgb, rewards_mm, terminated, truncated, reset, labels columns)`: `reset[i]` says step
    /// `i` reset that environment (next-step autoreset) instead of acting.
    #[allow(clippy::type_complexity)]
    fn step<'py>(
        &self,
        py: Python<'py>,
        actions: Vec<i64>,
    ) -> PyResult<(
        Bound<'py, PyByteArray>,
        Vec<f64>,
        Vec<bool>,
        Vec<bool>,
        Vec<bool>,
        Bound<'py, PyDict>,
    )> {
        let mut guard = lock(&self.inner)?;
        let b: &mut Batch = &mut guard;
        let (steps, rgb) = py
            .detach(|| {
                b.step(&actions).map(|steps| {
                    let rgb: Vec<u8> = steps
                        .iter()
                        .flat_map(|s| s.transition.observation.rgb.iter().copied())
                        .collect();
                    (steps, rgb)
                })
            })
            .map_err(refused)?;
        let labels: Vec<&Labels> = steps
            .iter()
            .map(|s| &s.transition.observation.labels)
            .collect();
        Ok((
            PyByteArray::new(py, &rgb),
            steps.iter().map(|s| s.transition.reward_mm).collect(),
            steps.iter().map(|s| s.transition.terminated).collect(),
            steps.iter().map(|s| s.transition.truncated).collect(),
            steps.iter().map(|s| s.reset).collect(),
            labels_columns(py, &labels)?,
        ))
    }
}

/// A Python callable as fovea's external policy: `decide(frames: bytes, n, resolution,
/// labels: dict | None) -> (actions: list[int], scores: list[list[float]] | None)`
/// (`fovea/__init__.py` wraps the user's policy into that form).
struct PyPolicy {
    decide: Py<PyAny>,
    with_labels: bool,
    /// The first exception the callable raised, re-raised by `evaluate`.
    raised: Mutex<Option<PyErr>>,
}

impl ExternalPolicy for PyPolicy {
    fn decide(&self, frames: &[Frame<'_>]) -> Result<Vec<ExternalDecision>, String> {
        Python::attach(|py| {
            let call = || -> PyResult<Vec<ExternalDecision>> {
                let res = frames.first().map_or(0, |f| f.resolution);
                let rgb: Vec<u8> = frames.iter().flat_map(|f| f.rgb.iter().copied()).collect();
                let labels = if self.with_labels {
                    let ls: Vec<&Labels> = frames.iter().map(|f| &f.labels).collect();
                    Some(labels_columns(py, &ls)?)
                } else {
                    None
                };
                let out = self
                    .decide
                    .call1(py, (PyByteArray::new(py, &rgb), frames.len(), res, labels))?;
                let (actions, scores): (Vec<i64>, Option<Vec<Vec<f64>>>) =
                    out.bind(py).extract()?;
                if let Some(s) = &scores {
                    if s.len() != actions.len() {
                        return Err(refused(format!(
                            "the policy returned {} actions but {} rows of scores",
                            actions.len(),
                            s.len()
                        )));
                    }
                }
                let mut scores = scores.map(|s| s.into_iter());
                Ok(actions
                    .into_iter()
                    .map(|action| ExternalDecision {
                        action,
                        scores: scores.as_mut().and_then(|s| s.next()),
                    })
                    .collect())
            };
            call().map_err(|e| {
                let msg = e.to_string();
                if let Ok(mut slot) = self.raised.lock() {
                    slot.get_or_insert(e);
                }
                msg
            })
        })
    }
}

/// Plays `decide` on the evaluate stage's test scenes and frames (`fovea::gym::evaluate`);
/// returns `{"stage", "metrics", "predictions", "rows"}`.
#[pyfunction]
#[pyo3(signature = (decide, pipeline, out, root=PathBuf::from("."), stage=None, name="python", overrides=Vec::new(), with_labels=false))]
#[allow(clippy::too_many_arguments)]
fn evaluate<'py>(
    py: Python<'py>,
    decide: Py<PyAny>,
    pipeline: PathBuf,
    out: PathBuf,
    root: PathBuf,
    stage: Option<&str>,
    name: &str,
    overrides: Vec<String>,
    with_labels: bool,
) -> PyResult<Bound<'py, PyDict>> {
    let p = gym::load_pipeline(&pipeline, &overrides).map_err(refused)?;
    let policy = Arc::new(PyPolicy {
        decide,
        with_labels,
        raised: Mutex::new(None),
    });
    let external: Arc<dyn ExternalPolicy> = policy.clone();
    let stage = stage.map(str::to_string);
    let name = name.to_string();
    let result: Result<gym::evaluate::Evaluated, GymError> =
        py.detach(|| gym::evaluate::evaluate(&p, &root, stage.as_deref(), &name, external, &out));
    let done = match result {
        Ok(done) => done,
        Err(e) => {
            let raised = policy.raised.lock().ok().and_then(|mut r| r.take());
            return Err(raised.unwrap_or_else(|| refused(e)));
        }
    };
    let d = PyDict::new(py);
    d.set_item("stage", done.stage)?;
    d.set_item("metrics", done.metrics)?;
    d.set_item("predictions", done.predictions)?;
    d.set_item("rows", done.rows)?;
    Ok(d)
}

#[pymodule]
fn _fovea(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("FoveaError", m.py().get_type::<FoveaError>())?;
    m.add_class::<Spec>()?;
    m.add_class::<Env>()?;
    m.add_class::<VecEnv>()?;
    m.add_function(wrap_pyfunction!(evaluate, m)?)?;
    Ok(())
}
