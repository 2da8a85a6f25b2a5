//! `Thresholds`, `Evaluation`, `Monitor`, `calibrate` and `replay`.

use std::path::PathBuf;
use std::sync::{Arc, Mutex};

use engine::monitor::{HandoffMonitor, Mode, ModeThresholds};
use engine::replay::Event;
use engine::retrieval::{open_backend, BackendChoice, CpuOptions};
use engine::trajectory::Role;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

use crate::memory::{boxed_err, inputs, load_inputs, Config, Memory};
use crate::{bad_arg, engine_err, floats, json_to_py, lock, parse_mode, shape_str};

type BoxError = Box<dyn std::error::Error + Send + Sync>;

/// Calibrated thresholds of both modes (SPEC section 7): the JSON of `autointervene
/// calibrate`.
#[pyclass(module = "autointervene", frozen, eq)]
#[derive(Clone, PartialEq)]
pub struct Thresholds {
    pub(crate) inner: engine::Thresholds,
}

fn mode_dict<'py>(py: Python<'py>, m: &ModeThresholds) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("visual_support", m.visual_support)?;
    d.set_item("action_risk", m.action_risk)?;
    d.set_item("samples", m.samples)?;
    Ok(d)
}

#[pymethods]
impl Thresholds {
    /// Thresholds given by hand: `theta_s` and `theta_r` of each mode.
    #[new]
    #[pyo3(signature = (policy_visual_support, policy_action_risk, operator_visual_support, operator_action_risk))]
    fn new(
        policy_visual_support: f64,
        policy_action_risk: f64,
        operator_visual_support: f64,
        operator_action_risk: f64,
    ) -> PyResult<Self> {
        for (name, v) in [
            ("policy_visual_support", policy_visual_support),
            ("policy_action_risk", policy_action_risk),
            ("operator_visual_support", operator_visual_support),
            ("operator_action_risk", operator_action_risk),
        ] {
            if !v.is_finite() {
                return Err(bad_arg(name, format!("must be a finite number, got {v}")));
            }
        }
        let m = |s, r| ModeThresholds {
            visual_support: s,
            action_risk: r,
            samples: 0,
        };
        Ok(Thresholds {
            inner: engine::Thresholds {
                policy: m(policy_visual_support, policy_action_risk),
                operator: m(operator_visual_support, operator_action_risk),
            },
        })
    }

    /// Reads a thresholds JSON file (the `calibrate` output).
    #[staticmethod]
    fn load(path: PathBuf) -> PyResult<Self> {
        engine::Thresholds::load(&path)
            .map(|inner| Thresholds { inner })
            .map_err(|e| engine_err(&e))
    }

    /// Parses thresholds JSON text.
    #[staticmethod]
    #[pyo3(signature = (text, origin = "<string>"))]
    fn parse(text: &str, origin: &str) -> PyResult<Self> {
        engine::Thresholds::parse(text, origin)
            .map(|inner| Thresholds { inner })
            .map_err(|e| engine_err(&e))
    }

    /// The JSON `autointervene calibrate` writes, byte for byte.
    fn to_json(&self) -> PyResult<String> {
        let mut s = serde_json::to_string_pretty(&self.inner)
            .map_err(|e| bad_arg("thresholds", format!("cannot serialise: {e}")))?;
        s.push('\n');
        Ok(s)
    }

    /// Writes the JSON file (whole or not at all).
    fn save(&self, path: PathBuf) -> PyResult<()> {
        let text = self.to_json()?;
        fileio::write_atomic(&path, text.as_bytes()).map_err(|e| {
            crate::AutoInterveneError::new_err(format!("cannot write {}: {e}", path.display()))
        })
    }

    /// `{"policy": {...}, "operator": {...}}`.
    fn to_dict<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        d.set_item("policy", mode_dict(py, &self.inner.policy)?)?;
        d.set_item("operator", mode_dict(py, &self.inner.operator)?)?;
        Ok(d)
    }

    /// The policy mode's thresholds, a dict.
    #[getter]
    fn policy<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        mode_dict(py, &self.inner.policy)
    }

    /// The operator mode's thresholds, a dict.
    #[getter]
    fn operator<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        mode_dict(py, &self.inner.operator)
    }

    fn __repr__(&self) -> String {
        let (p, o) = (&self.inner.policy, &self.inner.operator);
        format!(
            "Thresholds(policy: s >= {}, r <= {} ({} samples); operator: s >= {}, r <= {} ({} samples))",
            p.visual_support, p.action_risk, p.samples, o.visual_support, o.action_risk, o.samples
        )
    }
}

impl Thresholds {
    fn from_arg(obj: &Bound<'_, PyAny>) -> PyResult<engine::Thresholds> {
        if let Ok(t) = obj.cast::<Thresholds>() {
            return Ok(t.get().inner);
        }
        match obj.extract::<PathBuf>() {
            Ok(p) => Ok(Thresholds::load(p)?.inner),
            Err(_) => Err(bad_arg(
                "thresholds",
                "expected an autointervene.Thresholds, the path of a thresholds JSON file, or None",
            )),
        }
    }
}

/// One evaluation: the fields of a line of `autointervene replay` (SPEC section 9), plus
/// whether authority changed and what the windows did.
#[pyclass(module = "autointervene", frozen)]
pub struct Evaluation {
    event: Event,
    switched: bool,
    windows_initialised: bool,
    windows_updated: bool,
}

impl Evaluation {
    fn new(e: &engine::Evaluation, memory: &engine::Memory) -> Self {
        Evaluation {
            event: Event::new(e, memory),
            switched: e.switched,
            windows_initialised: e.windows_initialised,
            windows_updated: e.windows_updated,
        }
    }
}

#[pymethods]
impl Evaluation {
    /// The step `t` decided.
    #[getter]
    fn frame(&self) -> u64 {
        self.event.frame
    }

    /// The mode evaluated in (`"policy"` or `"operator"`).
    #[getter]
    fn mode(&self) -> &'static str {
        self.event.mode.as_str()
    }

    /// `s`, or `None` (reason `empty`).
    #[getter]
    fn visual_support(&self) -> Option<f64> {
        self.event.visual_support
    }

    /// `r`, or `None`.
    #[getter]
    fn action_risk(&self) -> Option<f64> {
        self.event.action_risk
    }

    /// `r_bar`, or `None`.
    #[getter]
    fn action_risk_smoothed(&self) -> Option<f64> {
        self.event.action_risk_smoothed
    }

    /// `g*` (0-based group index), or `None`.
    #[getter]
    fn group(&self) -> Option<usize> {
        self.event.group
    }

    /// `P_{g*}` as `(trajectory_name, u)`, ascending `d_{g*}`.
    #[getter]
    fn references<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyList>> {
        PyList::new(
            py,
            self.event.references.iter().map(|(n, u)| (n.as_str(), *u)),
        )
    }

    /// Whether the proposal was accepted.
    #[getter]
    fn accepted(&self) -> bool {
        self.event.accepted
    }

    /// `"accepted"`, `"rejected"`, `"empty"` or `"exhausted"`.
    #[getter]
    fn reason(&self) -> &'static str {
        self.event.reason
    }

    /// The persistence counter after the decision.
    #[getter]
    fn counter(&self) -> usize {
        self.event.counter
    }

    /// Authority after the decision (`"policy"` or `"operator"`).
    #[getter]
    fn authority(&self) -> &'static str {
        self.event.authority.as_str()
    }

    /// Whether authority changed at this evaluation.
    #[getter]
    fn switched(&self) -> bool {
        self.switched
    }

    /// Whether the phase-local windows were (re)initialised here.
    #[getter]
    fn windows_initialised(&self) -> bool {
        self.windows_initialised
    }

    /// Whether the windows were advanced here.
    #[getter]
    fn windows_updated(&self) -> bool {
        self.windows_updated
    }

    /// The line `autointervene replay` prints for this evaluation, byte for byte.
    fn to_json(&self) -> PyResult<String> {
        serde_json::to_string(&self.event)
            .map_err(|e| bad_arg("evaluation", format!("cannot serialise: {e}")))
    }

    /// The replay line's fields as a dict.
    fn to_dict<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        json_to_py(py, &self.to_json()?)
    }

    fn __repr__(&self) -> String {
        let e = &self.event;
        format!(
            "Evaluation(frame={}, mode={}, visual_support={:?}, action_risk_smoothed={:?}, reason={}, authority={})",
            e.frame,
            e.mode.as_str(),
            e.visual_support,
            e.action_risk_smoothed,
            e.reason,
            e.authority.as_str()
        )
    }
}

fn parse_backend(s: &str) -> PyResult<BackendChoice> {
    s.parse::<BackendChoice>()
        .map_err(|e| bad_arg("backend", e))
}

/// Opens the retrieval backend and the monitor the way the command line does (config checked
/// against the memory, optional task restriction).
fn open_monitor(
    memory: &Arc<engine::Memory>,
    config: &Config,
    thresholds: Option<engine::Thresholds>,
    backend: BackendChoice,
    threads: Option<usize>,
    task: Option<&str>,
    start: Mode,
) -> Result<(engine::Monitor, String), BoxError> {
    config.inner.check_memory(
        &config.origin,
        memory.path().unwrap_or(std::path::Path::new("<memory>")),
        memory.views(),
        memory.chunk_steps(),
        memory.action_dim(),
    )?;
    let selected = open_backend(
        backend,
        memory.clone(),
        CpuOptions {
            threads: threads.unwrap_or(0),
            ..CpuOptions::default()
        },
    )?;
    let mut monitor =
        engine::Monitor::new(selected.backend, &config.inner.monitor, thresholds, start)?;
    if let Some(task) = task {
        monitor.restrict_to_task(task)?;
    }
    Ok((monitor, selected.reason))
}

struct MonitorState {
    monitor: engine::Monitor,
}

/// The AutoIntervene monitor (SPEC sections 3 to 5) over a memory: one `evaluate` per
/// scheduled step decides who executes it. Thread-safe; the GIL is released while it
/// retrieves and scores.
#[pyclass(module = "autointervene", frozen)]
pub struct Monitor {
    memory: Arc<engine::Memory>,
    shape: (usize, usize, usize, usize),
    backend_name: String,
    backend_reason: String,
    state: Mutex<MonitorState>,
}

#[pymethods]
impl Monitor {
    #[new]
    #[pyo3(signature = (memory, config, thresholds = None, *, backend = "auto", task = None, start = "policy", threads = None, switching = true))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        py: Python<'_>,
        memory: &Bound<'_, PyAny>,
        config: &Bound<'_, PyAny>,
        thresholds: Option<&Bound<'_, PyAny>>,
        backend: &str,
        task: Option<String>,
        start: &str,
        threads: Option<usize>,
        switching: bool,
    ) -> PyResult<Self> {
        let memory = Memory::from_arg(py, memory)?;
        let config = Config::from_arg(config)?;
        let thresholds = thresholds.map(Thresholds::from_arg).transpose()?;
        let backend = parse_backend(backend)?;
        let start = parse_mode("start", start)?;
        let mem = memory.clone();
        let (mut monitor, reason) = py
            .detach(move || {
                open_monitor(
                    &mem,
                    &config,
                    thresholds,
                    backend,
                    threads,
                    task.as_deref(),
                    start,
                )
            })
            .map_err(boxed_err)?;
        monitor.set_switching(switching);
        Ok(Monitor {
            shape: (
                memory.views(),
                memory.dim(),
                memory.chunk_steps(),
                memory.action_dim(),
            ),
            memory,
            backend_name: monitor.backend_name(),
            backend_reason: reason,
            state: Mutex::new(MonitorState { monitor }),
        })
    }

    /// Evaluates the proposal deciding step `step`: `embeddings [C, D]` (the policy's
    /// per-camera features, any scale) and `chunk [H, A]` with `H >= H_r` (robot units; the
    /// first `H_r` steps are compared, every value must be finite).
    fn evaluate(
        &self,
        py: Python<'_>,
        embeddings: &Bound<'_, PyAny>,
        chunk: &Bound<'_, PyAny>,
        step: u64,
    ) -> PyResult<Evaluation> {
        let (c, d, h, a) = self.shape;
        let e = floats(embeddings, "embeddings", 2, "[C, D]")?;
        if e.shape != [c, d] {
            return Err(bad_arg(
                "embeddings",
                format!(
                    "expected shape [C, D] = [{c}, {d}] (the memory's), got {}",
                    shape_str(&e.shape)
                ),
            ));
        }
        let k = floats(chunk, "chunk", 2, "[H, A]")?;
        if k.shape[1] != a || k.shape[0] < h {
            return Err(bad_arg(
                "chunk",
                format!(
                    "expected shape [H, A] with H >= H_r = {h} and A = {a} (the memory's), got {}",
                    shape_str(&k.shape)
                ),
            ));
        }
        // Read straight from the numpy buffers into the query (normalised there).
        let query = engine::Query::new(e.values(), k.values(), c, d, h, a)
            .map_err(|err| engine_err(&err))?;
        let memory = &self.memory;
        let state = &self.state;
        py.detach(|| {
            let mut s = lock(state);
            s.monitor
                .evaluate(&query, step)
                .map(|ev| Evaluation::new(ev, memory))
        })
        .map_err(|e| engine_err(&e))
    }

    /// Benchmark helper: runs the Rust `evaluate` on one query `repeats` times in a row
    /// (no Python in between) and returns each call's seconds, to set against the same call
    /// from Python (BENCHMARKS.md, "Python").
    fn _time_rust_evaluate(
        &self,
        py: Python<'_>,
        embeddings: &Bound<'_, PyAny>,
        chunk: &Bound<'_, PyAny>,
        step: u64,
        repeats: usize,
    ) -> PyResult<Vec<f64>> {
        let (c, d, h, a) = self.shape;
        let e = floats(embeddings, "embeddings", 2, "[C, D]")?;
        let k = floats(chunk, "chunk", 2, "[H, A]")?;
        let query = engine::Query::new(e.values(), k.values(), c, d, h, a)
            .map_err(|err| engine_err(&err))?;
        let state = &self.state;
        py.detach(|| {
            let mut s = lock(state);
            let mut out = Vec::with_capacity(repeats);
            for _ in 0..repeats {
                let t0 = std::time::Instant::now();
                let ev = s.monitor.evaluate(&query, step)?;
                std::hint::black_box(ev);
                out.push(t0.elapsed().as_secs_f64());
            }
            Ok(out)
        })
        .map_err(|e: engine::monitor::MonitorError| engine_err(&e))
    }

    /// Who controls the robot now: `"policy"` or `"operator"`.
    #[getter]
    fn authority(&self, py: Python<'_>) -> &'static str {
        py.detach(|| lock(&self.state).monitor.authority().as_str())
    }

    /// Starts a new episode with `start` in control (windows, counter and history cleared).
    #[pyo3(signature = (start = "policy"))]
    fn reset(&self, py: Python<'_>, start: &str) -> PyResult<()> {
        let start = parse_mode("start", start)?;
        py.detach(|| lock(&self.state).monitor.reset(start));
        Ok(())
    }

    /// Forces authority (an operator's manual take-over or release); behaves like a switch.
    fn force_authority(&self, py: Python<'_>, mode: &str) -> PyResult<()> {
        let mode = parse_mode("mode", mode)?;
        py.detach(|| lock(&self.state).monitor.force_authority(mode));
        Ok(())
    }

    /// Turns switching on or off (off: authority never changes by itself, as in calibration
    /// and `replay --forced`).
    fn set_switching(&self, py: Python<'_>, on: bool) {
        py.detach(|| lock(&self.state).monitor.set_switching(on));
    }

    /// The retrieval backend (`cpu-avx2`, `gpu-...`).
    #[getter]
    fn backend(&self) -> &str {
        &self.backend_name
    }

    /// Why that backend was chosen.
    #[getter]
    fn backend_reason(&self) -> &str {
        &self.backend_reason
    }

    /// The memory.
    #[getter]
    fn memory(&self) -> Memory {
        Memory {
            inner: self.memory.clone(),
        }
    }

    fn __repr__(&self, py: Python<'_>) -> String {
        format!(
            "Monitor(backend={}, entries={}, authority={})",
            self.backend_name,
            self.memory.len(),
            self.authority(py)
        )
    }
}

/// Calibrates both modes' thresholds on held-out trajectories (files, directories or
/// `Trajectory` objects with proposals), exactly as `autointervene calibrate`.
#[pyfunction]
#[pyo3(signature = (memory, config, trajectories, *, backend = "auto", task = None, threads = None))]
pub fn calibrate(
    py: Python<'_>,
    memory: &Bound<'_, PyAny>,
    config: &Bound<'_, PyAny>,
    trajectories: &Bound<'_, PyAny>,
    backend: &str,
    task: Option<String>,
    threads: Option<usize>,
) -> PyResult<Thresholds> {
    let memory = Memory::from_arg(py, memory)?;
    let config = Config::from_arg(config)?;
    let inputs = inputs(trajectories, "trajectories")?;
    let backend = parse_backend(backend)?;
    py.detach(move || -> Result<Thresholds, BoxError> {
        let (mut monitor, _) = open_monitor(
            &memory,
            &config,
            None,
            backend,
            threads,
            task.as_deref(),
            Mode::Policy,
        )?;
        let ts = load_inputs(
            inputs,
            Role::Query {
                chunk_steps: memory.chunk_steps(),
            },
        )?;
        for t in &ts {
            engine::replay::check_trajectory(t, &memory)?;
        }
        let inner =
            engine::calibration::calibrate(&mut monitor, &config.inner, &ts, &mut |_, _| {})?;
        Ok(Thresholds { inner })
    })
    .map_err(boxed_err)
}

/// Replays a trajectory with proposals through a fresh monitor on the fixed schedule (SPEC
/// section 6), exactly as `autointervene replay`: one `Evaluation` per line it would print.
#[pyfunction]
#[pyo3(signature = (memory, config, thresholds, trajectory, *, start = "policy", forced = false, backend = "auto", task = None, threads = None))]
#[allow(clippy::too_many_arguments)]
pub fn replay(
    py: Python<'_>,
    memory: &Bound<'_, PyAny>,
    config: &Bound<'_, PyAny>,
    thresholds: &Bound<'_, PyAny>,
    trajectory: &Bound<'_, PyAny>,
    start: &str,
    forced: bool,
    backend: &str,
    task: Option<String>,
    threads: Option<usize>,
) -> PyResult<Vec<Evaluation>> {
    let memory = Memory::from_arg(py, memory)?;
    let config = Config::from_arg(config)?;
    let thresholds = Thresholds::from_arg(thresholds)?;
    let mut inputs = inputs(trajectory, "trajectory")?;
    if inputs.len() != 1 {
        return Err(bad_arg("trajectory", "expected one trajectory"));
    }
    let input = inputs.pop().expect("one");
    let backend = parse_backend(backend)?;
    let start = parse_mode("start", start)?;
    py.detach(move || -> Result<Vec<Evaluation>, BoxError> {
        let (mut monitor, _) = open_monitor(
            &memory,
            &config,
            Some(thresholds),
            backend,
            threads,
            task.as_deref(),
            start,
        )?;
        monitor.set_switching(!forced);
        let mut ts = load_inputs(
            vec![input],
            Role::Query {
                chunk_steps: memory.chunk_steps(),
            },
        )?;
        if ts.len() != 1 {
            return Err(format!("expected one trajectory, the argument holds {}", ts.len()).into());
        }
        let t = ts.pop().expect("one");
        let mut query = monitor.new_query();
        let mut out = Vec::new();
        engine::replay::replay(
            &mut monitor,
            &memory,
            &t,
            &config.inner.schedule,
            start,
            &mut query,
            &mut |e| out.push(Evaluation::new(e, &memory)),
        )?;
        Ok(out)
    })
    .map_err(boxed_err)
}
