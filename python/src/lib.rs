//! `fovea._fovea`: the native half of the `fovea` Python package, a thin binding of the
//! library's [`fovea::gym`] API. Frames cross as `bytearray`s (numpy views them without a copy,
//! writable); labels as dicts. Every step and evaluation runs with the GIL released, so a batch
//! steps on the pipeline's rayon pool while Python waits, and an evaluation's worker threads can
//! call back into a Python policy. The Gymnasium classes are in `fovea/__init__.py`.
//!
//! Errors: whatever fovea refuses is a `fovea.FoveaError` (a `ValueError`) carrying fovea's
//! message; an exception raised by a Python policy during `evaluate` is re-raised as itself.
//! Arguments arrive as Python objects and are converted here ([`whole`], [`text`], ...), so a
//! wrong type or an integer out of range (a seed of 2**64, an action of -2**70) is a
//! `FoveaError` naming the argument too, never pyo3's `OverflowError` or `TypeError`.
//!
//! `close()` frees an environment's scenes and frames; any later call but `close()` is a
//! `FoveaError`.

use fovea::gym::{
    self, batch, batch::Batch, Env as GymEnv, EnvSpec, ExternalDecision, ExternalPolicy, Frame,
    GymError, Labels,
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

/// `v`'s `repr()`, for a message about it.
fn shown(v: &Bound<'_, PyAny>) -> String {
    v.repr()
        .map_or_else(|_| "<unprintable>".to_string(), |r| r.to_string())
}

/// A whole number from Python in `0..=max`, or a `FoveaError` saying what `what` is (`what`
/// follows the value in the message: "seed -1: the seed picks ...").
fn whole(v: &Bound<'_, PyAny>, max: u64, name: &str, what: &str) -> PyResult<u64> {
    v.extract::<i128>()
        .ok()
        .and_then(|x| u64::try_from(x).ok())
        .filter(|&x| x <= max)
        .ok_or_else(|| refused(format!("{name} {}: {what}, 0..={max}", shown(v))))
}

/// An episode index from Python (Gymnasium's `seed`): 0 ..= u32::MAX.
fn episode_index(seed: Option<&Bound<'_, PyAny>>) -> PyResult<Option<u32>> {
    let what = "the seed picks an episode of the scene stream";
    seed.filter(|s| !s.is_none())
        .map(|s| whole(s, u32::MAX.into(), "seed", what).map(|e| e as u32))
        .transpose()
}

/// A count or an episode index from Python that fovea keeps as a `u32`.
fn index_u32(v: &Bound<'_, PyAny>, name: &str, what: &str) -> PyResult<u32> {
    whole(v, u32::MAX.into(), name, what).map(|x| x as u32)
}

/// An action from Python: any integer, which [`GymEnv::step`] checks against the action set;
/// one too large for an `i64` is refused here with the same words.
fn action(v: &Bound<'_, PyAny>, spec: &EnvSpec) -> PyResult<i64> {
    v.extract::<i64>().map_err(|_| {
        let names = spec.action_names();
        refused(format!(
            "action {}: an action is an integer index into the scene's {} actions, 0..{} ({})",
            shown(v),
            names.len(),
            names.len() - 1,
            names.join(", ")
        ))
    })
}

/// A string argument from Python.
fn text(v: &Bound<'_, PyAny>, name: &str) -> PyResult<String> {
    v.extract::<String>()
        .map_err(|_| refused(format!("{name} {}: expected a string", shown(v))))
}

/// An optional string argument from Python (`None`: absent).
fn optional_text(v: &Bound<'_, PyAny>, name: &str) -> PyResult<Option<String>> {
    (!v.is_none()).then(|| text(v, name)).transpose()
}

/// A path argument from Python (a string or an `os.PathLike`).
fn path(v: &Bound<'_, PyAny>, name: &str) -> PyResult<PathBuf> {
    v.extract::<PathBuf>()
        .map_err(|_| refused(format!("{name} {}: expected a path", shown(v))))
}

/// `-S` settings from Python: a list of `PATH=VALUE` strings.
fn settings(v: &Bound<'_, PyAny>) -> PyResult<Vec<String>> {
    v.extract::<Vec<String>>().map_err(|_| {
        refused(format!(
            "overrides {}: expected a list of PATH=VALUE strings",
            shown(v)
        ))
    })
}

/// `f` on the environment behind `m`, or a `FoveaError` once `close()` has freed it.
fn with_open<T, R>(m: &Mutex<Option<T>>, f: impl FnOnce(&mut T) -> PyResult<R>) -> PyResult<R> {
    let mut guard = m
        .lock()
        .map_err(|_| refused("an earlier call panicked while holding this environment"))?;
    match guard.as_mut() {
        Some(env) => f(env),
        None => Err(refused(
            "this environment is closed: make a new one to step or reset",
        )),
    }
}

/// Frees the environment behind `m` (a second close is a no-op).
fn close<T>(m: &Mutex<Option<T>>) {
    // A poisoned lock still holds the environment; free it all the same.
    let mut guard = m.lock().unwrap_or_else(|p| p.into_inner());
    guard.take();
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
    fn new(
        pipeline: &Bound<'_, PyAny>,
        split: &Bound<'_, PyAny>,
        stage: &Bound<'_, PyAny>,
        overrides: &Bound<'_, PyAny>,
        lost_marker_penalty: bool,
    ) -> PyResult<Self> {
        let (pipeline, split) = (path(pipeline, "pipeline")?, text(split, "split")?);
        let stage = optional_text(stage, "stage")?;
        let p = gym::load_pipeline(&pipeline, &settings(overrides)?).map_err(refused)?;
        let inner =
            EnvSpec::new(&p, &split, stage.as_deref(), lost_marker_penalty).map_err(refused)?;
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

    /// Estimated peak memory of `n` environments stepped together, bytes
    /// (`fovea::gym::batch::memory_bytes`).
    fn vector_memory_bytes(&self, n: &Bound<'_, PyAny>) -> PyResult<u128> {
        let n = whole(n, u64::MAX, "num_envs", "a count of environments")?;
        Ok(batch::memory_bytes(&self.inner, n))
    }

    /// Steps per second of `n_envs` environments stepped `steps` times in Rust alone (the
    /// baseline of the Python overhead; `fovea::gym::rust_steps_per_second`).
    fn rust_steps_per_second(
        &self,
        py: Python<'_>,
        n_envs: &Bound<'_, PyAny>,
        steps: &Bound<'_, PyAny>,
    ) -> PyResult<f64> {
        let n_envs = index_u32(n_envs, "n_envs", "a count of environments")? as usize;
        let steps = index_u32(steps, "steps", "a count of steps")?;
        let spec = self.inner.clone();
        py.detach(move || gym::rust_steps_per_second(&spec, n_envs, steps))
            .map_err(refused)
    }
}

/// One environment (`fovea::gym::Env`); `None` once closed.
#[pyclass(module = "fovea._fovea", frozen)]
struct Env {
    inner: Mutex<Option<GymEnv>>,
}

#[pymethods]
impl Env {
    /// Episodes `first, first + stride, ...` of `spec`'s scene stream.
    #[new]
    fn new(spec: &Spec, first: &Bound<'_, PyAny>, stride: &Bound<'_, PyAny>) -> PyResult<Self> {
        let first = index_u32(
            first,
            "seed",
            "the seed picks an episode of the scene stream",
        )?;
        let stride = index_u32(stride, "stride", "episodes between two resets")?;
        Ok(Env {
            inner: Mutex::new(Some(GymEnv::new(spec.inner.clone(), first, stride))),
        })
    }

    /// Starts episode `seed` (or the next one): `(rgb bytearray, labels)`.
    #[pyo3(signature = (seed=None))]
    fn reset<'py>(
        &self,
        py: Python<'py>,
        seed: Option<&Bound<'py, PyAny>>,
    ) -> PyResult<(Bound<'py, PyByteArray>, Bound<'py, PyDict>)> {
        let episode = episode_index(seed)?;
        let o = with_open(&self.inner, |env| {
            py.detach(|| env.reset(episode)).map_err(refused)
        })?;
        Ok((PyByteArray::new(py, &o.rgb), labels_dict(py, &o.labels)?))
    }

    /// `(rgb, reward_mm, terminated, truncated, labels)`.
    #[allow(clippy::type_complexity)]
    fn step<'py>(
        &self,
        py: Python<'py>,
        action: &Bound<'py, PyAny>,
    ) -> PyResult<(Bound<'py, PyByteArray>, f64, bool, bool, Bound<'py, PyDict>)> {
        let s = with_open(&self.inner, |env| {
            let a = self::action(action, env.spec())?;
            py.detach(|| env.step(a)).map_err(refused)
        })?;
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
        with_open(&self.inner, |env| {
            Ok(env.frame().map(|f| PyByteArray::new(py, f)))
        })
    }

    /// Frees the scene and its frames; later calls but `close()` raise `FoveaError`.
    fn close(&self) {
        close(&self.inner);
    }
}

/// N environments stepped together on the pipeline's rayon pool (`fovea::gym::batch::Batch`);
/// `None` once closed.
#[pyclass(module = "fovea._fovea", frozen)]
struct VecEnv {
    inner: Mutex<Option<Batch>>,
}

#[pymethods]
impl VecEnv {
    /// `n` environments, the first playing episode `first` (refused past the memory cap,
    /// `fovea::gym::batch::memory_bytes`, before anything is allocated).
    #[new]
    fn new(spec: &Spec, n: &Bound<'_, PyAny>, first: &Bound<'_, PyAny>) -> PyResult<Self> {
        let what = "a count of environments";
        let n = whole(n, u64::MAX, "num_envs", what)?;
        let first = index_u32(
            first,
            "seed",
            "the seed picks an episode of the scene stream",
        )?;
        let n = usize::try_from(n).map_err(refused)?;
        let b = Batch::new(spec.inner.clone(), n, first).map_err(refused)?;
        Ok(VecEnv {
            inner: Mutex::new(Some(b)),
        })
    }

    /// Frees the environments and their frames; later calls but `close()` raise `FoveaError`.
    fn close(&self) {
        close(&self.inner);
    }

    /// `(rgb of all N frames, labels columns)`.
    #[pyo3(signature = (seed=None))]
    fn reset<'py>(
        &self,
        py: Python<'py>,
        seed: Option<&Bound<'py, PyAny>>,
    ) -> PyResult<(Bound<'py, PyByteArray>, Bound<'py, PyDict>)> {
        let first = episode_index(seed)?;
        let (rgb, labels) = with_open(&self.inner, |b| {
            py.detach(|| {
                b.reset(first).map(|obs| {
                    let rgb = obs.iter().flat_map(|o| o.rgb.iter().copied()).collect();
                    (rgb, obs.into_iter().map(|o| o.labels).collect::<Vec<_>>())
                })
            })
            .map_err(refused)
        })?;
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
        actions: &Bound<'py, PyAny>,
    ) -> PyResult<(
        Bound<'py, PyByteArray>,
        Vec<f64>,
        Vec<bool>,
        Vec<bool>,
        Vec<bool>,
        Bound<'py, PyDict>,
    )> {
        let (steps, rgb) = with_open(&self.inner, |b| {
            let actions = actions
                .try_iter()
                .map_err(|_| refused(format!("actions {}: expected a list", shown(actions))))?
                .map(|a| self::action(&a?, b.spec()))
                .collect::<PyResult<Vec<i64>>>()?;
            py.detach(|| {
                b.step(&actions).map(|steps| {
                    let rgb: Vec<u8> = steps
                        .iter()
                        .flat_map(|s| s.transition.observation.rgb.iter().copied())
                        .collect();
                    (steps, rgb)
                })
            })
            .map_err(refused)
        })?;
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
#[allow(clippy::too_many_arguments)]
fn evaluate<'py>(
    py: Python<'py>,
    decide: Py<PyAny>,
    pipeline: &Bound<'py, PyAny>,
    out: &Bound<'py, PyAny>,
    root: &Bound<'py, PyAny>,
    stage: &Bound<'py, PyAny>,
    name: &Bound<'py, PyAny>,
    overrides: &Bound<'py, PyAny>,
    with_labels: bool,
) -> PyResult<Bound<'py, PyDict>> {
    let (pipeline, out, root) = (
        path(pipeline, "pipeline")?,
        path(out, "out")?,
        path(root, "root")?,
    );
    let (stage, name) = (optional_text(stage, "stage")?, text(name, "name")?);
    let p = gym::load_pipeline(&pipeline, &settings(overrides)?).map_err(refused)?;
    let policy = Arc::new(PyPolicy {
        decide,
        with_labels,
        raised: Mutex::new(None),
    });
    let external: Arc<dyn ExternalPolicy> = policy.clone();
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
