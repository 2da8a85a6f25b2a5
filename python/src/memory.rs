//! `Config`, `Trajectory` and `Memory`.

use std::path::PathBuf;
use std::sync::Arc;

use engine::memory::{BuildOptions, Dtype};
use engine::trajectory::{expand_paths, Role, Source, TrajectoryMeta};
use numpy::{PyArray1, PyArray2, PyArray3, PyArrayMethods};
use pyo3::prelude::*;
use pyo3::types::PyList;

use crate::{bad_arg, engine_err, floats, json_to_py, shape_str};

/// A monitor configuration (SPEC section 8): `Config()` gives the paper's defaults,
/// `Config.load(path)` reads the TOML file the command line takes.
#[pyclass(module = "autointervene", frozen)]
#[derive(Clone)]
pub struct Config {
    pub(crate) inner: engine::Config,
    /// Where it came from, for messages (`check_memory`).
    pub(crate) origin: String,
}

#[pymethods]
impl Config {
    /// The paper's defaults.
    #[new]
    fn new() -> Self {
        Config {
            inner: engine::Config::default(),
            origin: "<default config>".into(),
        }
    }

    /// Reads and validates a config TOML file.
    #[staticmethod]
    fn load(path: PathBuf) -> PyResult<Self> {
        let inner = engine::Config::load(&path).map_err(|e| engine_err(&e))?;
        Ok(Config {
            inner,
            origin: path.display().to_string(),
        })
    }

    /// Parses and validates config TOML text (`origin` names it in errors).
    #[staticmethod]
    #[pyo3(signature = (text, origin = "<string>"))]
    fn parse(text: &str, origin: &str) -> PyResult<Self> {
        let inner = engine::Config::parse(text, origin).map_err(|e| engine_err(&e))?;
        Ok(Config {
            inner,
            origin: origin.into(),
        })
    }

    /// `C`: camera views.
    #[getter]
    fn views(&self) -> usize {
        self.inner.monitor.views
    }

    /// `H_r`: actions per memory entry.
    #[getter]
    fn chunk_steps(&self) -> usize {
        self.inner.monitor.chunk_steps
    }

    /// Every setting, as nested dicts (`monitor`, `schedule`, `calibration`).
    fn to_dict<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let text = serde_json::to_string(&self.inner)
            .map_err(|e| bad_arg("config", format!("cannot serialise: {e}")))?;
        json_to_py(py, &text)
    }

    fn __repr__(&self) -> String {
        let m = &self.inner.monitor;
        format!(
            "Config(views={}, chunk_steps={}, k={}, j={}, b={}, m={}, w={}, origin={:?})",
            m.views, m.chunk_steps, m.k, m.j, m.b, m.m, m.w, self.origin
        )
    }
}

impl Config {
    /// A `Config` argument: a `Config`, or the path of a TOML file.
    pub(crate) fn from_arg(obj: &Bound<'_, PyAny>) -> PyResult<Config> {
        if let Ok(c) = obj.cast::<Config>() {
            return Ok(c.get().clone());
        }
        match obj.extract::<PathBuf>() {
            Ok(p) => Config::load(p),
            Err(_) => Err(bad_arg(
                "config",
                "expected an autointervene.Config or the path of a config TOML file",
            )),
        }
    }
}

/// A trajectory from numpy arrays (SPEC section 1): `embeddings [T, C, D]`, `actions [T, A]`
/// (memory inputs), `proposals [T, H', A]` (calibration and replay inputs), with the same
/// checks as a file.
#[pyclass(module = "autointervene", frozen)]
pub struct Trajectory {
    pub(crate) inner: Arc<engine::Trajectory>,
}

#[pymethods]
impl Trajectory {
    #[new]
    #[pyo3(signature = (embeddings, actions = None, proposals = None, *, name = "trajectory", task = None, source = None, success = None))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        embeddings: &Bound<'_, PyAny>,
        actions: Option<&Bound<'_, PyAny>>,
        proposals: Option<&Bound<'_, PyAny>>,
        name: &str,
        task: Option<String>,
        source: Option<&str>,
        success: Option<bool>,
    ) -> PyResult<Self> {
        let e = floats(embeddings, "embeddings", 3, "[T, C, D]")?;
        let (t, c, d) = (e.shape[0], e.shape[1], e.shape[2]);
        let mut action_dim = None;
        let actions = match actions {
            None => None,
            Some(a) => {
                let a = floats(a, "actions", 2, "[T, A]")?;
                if a.shape[0] != t {
                    return Err(bad_arg(
                        "actions",
                        format!(
                            "shape {} has T = {} but `embeddings` has T = {t}",
                            shape_str(&a.shape),
                            a.shape[0]
                        ),
                    ));
                }
                action_dim = Some(a.shape[1]);
                Some(a.into_vec())
            }
        };
        let proposals = match proposals {
            None => None,
            Some(p) => {
                let p = floats(p, "proposals", 3, "[T, H', A]")?;
                if p.shape[0] != t {
                    return Err(bad_arg(
                        "proposals",
                        format!(
                            "shape {} has T = {} but `embeddings` has T = {t}",
                            shape_str(&p.shape),
                            p.shape[0]
                        ),
                    ));
                }
                if let Some(a) = action_dim {
                    if p.shape[2] != a {
                        return Err(bad_arg(
                            "proposals",
                            format!(
                                "shape {} has A = {} but `actions` has A = {a}",
                                shape_str(&p.shape),
                                p.shape[2]
                            ),
                        ));
                    }
                }
                action_dim = Some(p.shape[2]);
                let h = p.shape[1];
                Some((h, p.into_vec()))
            }
        };
        let Some(action_dim) = action_dim else {
            return Err(bad_arg(
                "actions",
                "a trajectory needs `actions` (memory inputs) or `proposals` (calibration and replay inputs), or both",
            ));
        };
        let source = match source {
            None => None,
            Some("demo") => Some(Source::Demo),
            Some("intervention") => Some(Source::Intervention),
            Some(s) => {
                return Err(bad_arg(
                    "source",
                    format!("expected \"demo\" or \"intervention\", got {s:?}"),
                ))
            }
        };
        let meta = TrajectoryMeta {
            task,
            source,
            success,
        };
        let inner = engine::Trajectory::from_parts(
            name,
            meta,
            t,
            c,
            d,
            action_dim,
            e.into_vec(),
            actions,
            proposals,
        )
        .map_err(|e| engine_err(&e))?;
        Ok(Trajectory {
            inner: Arc::new(inner),
        })
    }

    /// Reads a trajectory file (`role` "memory" needs `actions`, "query" needs `proposals`
    /// of at least `chunk_steps` steps).
    #[staticmethod]
    #[pyo3(signature = (path, role = "memory", chunk_steps = 1))]
    fn load(path: PathBuf, role: &str, chunk_steps: usize) -> PyResult<Self> {
        let role = parse_role(role, chunk_steps)?;
        let inner = engine::Trajectory::load(&path, role).map_err(|e| engine_err(&e))?;
        Ok(Trajectory {
            inner: Arc::new(inner),
        })
    }

    /// Writes the trajectory as a safetensors file the command line reads (embeddings as
    /// float16 when `embeddings_f16`).
    #[pyo3(signature = (path, embeddings_f16 = false))]
    fn save(&self, py: Python<'_>, path: PathBuf, embeddings_f16: bool) -> PyResult<()> {
        let t = self.inner.clone();
        py.detach(move || t.save(&path, embeddings_f16))
            .map_err(|e| engine_err(&e))
    }

    /// The name (the file stem, for a file).
    #[getter]
    fn name(&self) -> &str {
        &self.inner.name
    }

    /// `T`: recorded steps.
    #[getter]
    fn steps(&self) -> usize {
        self.inner.steps
    }

    /// `C`.
    #[getter]
    fn views(&self) -> usize {
        self.inner.views
    }

    /// `D`.
    #[getter]
    fn dim(&self) -> usize {
        self.inner.dim
    }

    /// `A`.
    #[getter]
    fn action_dim(&self) -> usize {
        self.inner.action_dim
    }

    /// `task` metadata.
    #[getter]
    fn task(&self) -> Option<&str> {
        self.inner.meta.task.as_deref()
    }

    /// `[T, C, D]` float32 (a copy).
    #[getter]
    fn embeddings<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray3<f32>>> {
        let t = &self.inner;
        PyArray1::from_slice(py, &t.embeddings).reshape([t.steps, t.views, t.dim])
    }

    /// `[T, A]` float32 (a copy), or `None`.
    #[getter]
    fn actions<'py>(&self, py: Python<'py>) -> PyResult<Option<Bound<'py, PyArray2<f32>>>> {
        let t = &self.inner;
        t.actions
            .as_ref()
            .map(|a| PyArray1::from_slice(py, a).reshape([t.steps, t.action_dim]))
            .transpose()
    }

    /// `[T, H', A]` float32 (a copy), or `None`.
    #[getter]
    fn proposals<'py>(&self, py: Python<'py>) -> PyResult<Option<Bound<'py, PyArray3<f32>>>> {
        let t = &self.inner;
        t.proposals
            .as_ref()
            .map(|(h, p)| PyArray1::from_slice(py, p).reshape([t.steps, *h, t.action_dim]))
            .transpose()
    }

    fn __repr__(&self) -> String {
        let t = &self.inner;
        format!(
            "Trajectory(name={:?}, T={}, C={}, D={}, A={}, proposals={})",
            t.name,
            t.steps,
            t.views,
            t.dim,
            t.action_dim,
            t.proposals
                .as_ref()
                .map(|(h, _)| format!("H'={h}"))
                .unwrap_or_else(|| "none".into())
        )
    }
}

fn parse_role(role: &str, chunk_steps: usize) -> PyResult<Role> {
    match role {
        "memory" => Ok(Role::Memory),
        "query" => Ok(Role::Query { chunk_steps }),
        _ => Err(bad_arg(
            "role",
            format!("expected \"memory\" or \"query\", got {role:?}"),
        )),
    }
}

/// Trajectory arguments: one path or `Trajectory`, or a list of them (a directory means every
/// `*.safetensors` in it, sorted by name; order kept, SPEC section 1).
pub(crate) enum Input {
    Path(PathBuf),
    Array(Arc<engine::Trajectory>),
}

pub(crate) fn inputs(obj: &Bound<'_, PyAny>, name: &str) -> PyResult<Vec<Input>> {
    let one = |item: &Bound<'_, PyAny>| -> PyResult<Input> {
        if let Ok(t) = item.cast::<Trajectory>() {
            return Ok(Input::Array(t.get().inner.clone()));
        }
        if let Ok(p) = item.extract::<PathBuf>() {
            return Ok(Input::Path(p));
        }
        Err(bad_arg(
            name,
            format!(
                "expected trajectory files, directories or autointervene.Trajectory objects, got {}",
                item.get_type().name()?
            ),
        ))
    };
    if obj.cast::<Trajectory>().is_ok() || obj.extract::<PathBuf>().is_ok() {
        return Ok(vec![one(obj)?]);
    }
    let list = obj
        .try_iter()
        .map_err(|_| bad_arg(name, "expected a list of trajectories"))?;
    let mut out = Vec::new();
    for item in list {
        out.push(one(&item?)?);
    }
    if out.is_empty() {
        return Err(bad_arg(name, "no trajectories given"));
    }
    Ok(out)
}

/// Loads every input for `role` (paths expanded in order), in the caller's order.
pub(crate) fn load_inputs(
    inputs: Vec<Input>,
    role: Role,
) -> Result<Vec<engine::Trajectory>, Box<dyn std::error::Error + Send + Sync>> {
    let mut out = Vec::new();
    for input in inputs {
        match input {
            Input::Path(p) => {
                for path in expand_paths(&[p])? {
                    out.push(engine::Trajectory::load(&path, role)?);
                }
            }
            Input::Array(t) => out.push((*t).clone()),
        }
    }
    Ok(out)
}

/// The error of a boxed engine error.
pub(crate) fn boxed_err(e: Box<dyn std::error::Error + Send + Sync>) -> PyErr {
    engine_err(e.as_ref())
}

/// The visual-action memory (SPEC section 2): built from demonstrations, saved and opened
/// (memory-mapped) as the command line's memory files.
#[pyclass(module = "autointervene", frozen)]
pub struct Memory {
    pub(crate) inner: Arc<engine::Memory>,
}

fn parse_dtype(s: &str) -> PyResult<Dtype> {
    match s {
        "f32" | "float32" => Ok(Dtype::F32),
        "f16" | "float16" => Ok(Dtype::F16),
        _ => Err(bad_arg(
            "dtype",
            format!("expected \"f32\" or \"f16\", got {s:?}"),
        )),
    }
}

#[pymethods]
impl Memory {
    /// Builds a memory from trajectories (files, directories or `Trajectory` objects) with
    /// the config's `H_r`; writes it to `out` when given (whole or not at all). `compact_tier`
    /// also stores the int8 tier that pruned CPU searches scan first (`memory build
    /// --compact-tier`).
    #[staticmethod]
    #[pyo3(signature = (trajectories, config, *, dtype = "f32", shard_entries = None, compact_tier = false, out = None))]
    #[allow(clippy::too_many_arguments)]
    fn build(
        py: Python<'_>,
        trajectories: &Bound<'_, PyAny>,
        config: &Bound<'_, PyAny>,
        dtype: &str,
        shard_entries: Option<u32>,
        compact_tier: bool,
        out: Option<PathBuf>,
    ) -> PyResult<Memory> {
        let config = Config::from_arg(config)?;
        let inputs = inputs(trajectories, "trajectories")?;
        let dtype = parse_dtype(dtype)?;
        let opts = BuildOptions {
            chunk_steps: config.inner.monitor.chunk_steps,
            dtype,
            shard_entries,
            compact: compact_tier,
        };
        let memory = py.detach(
            move || -> Result<engine::Memory, Box<dyn std::error::Error + Send + Sync>> {
                let ts = load_inputs(inputs, Role::Memory)?;
                if let Some(first) = ts.first() {
                    config
                        .inner
                        .check_action_dim(first.action_dim, &config.origin)?;
                    if first.views != config.inner.monitor.views {
                        return Err(format!(
                            "{}: C = {} views but monitor.views = {}; nothing written",
                            first.path.display(),
                            first.views,
                            config.inner.monitor.views
                        )
                        .into());
                    }
                }
                let memory = engine::Memory::build(&ts, opts)?;
                if let Some(out) = &out {
                    memory.save(out)?;
                }
                Ok(memory)
            },
        );
        Ok(Memory {
            inner: Arc::new(memory.map_err(boxed_err)?),
        })
    }

    /// Opens a memory file (memory-mapped, checked).
    #[staticmethod]
    fn open(py: Python<'_>, path: PathBuf) -> PyResult<Memory> {
        let m = py
            .detach(move || engine::Memory::open(&path))
            .map_err(|e| engine_err(&e))?;
        Ok(Memory { inner: Arc::new(m) })
    }

    /// A new memory: this one's entries, then those of `trajectories` (sigma recomputed over
    /// all); written to `out` when given.
    #[pyo3(signature = (trajectories, *, out = None))]
    fn append(
        &self,
        py: Python<'_>,
        trajectories: &Bound<'_, PyAny>,
        out: Option<PathBuf>,
    ) -> PyResult<Memory> {
        let inputs = inputs(trajectories, "trajectories")?;
        let base = self.inner.clone();
        let memory = py.detach(
            move || -> Result<engine::Memory, Box<dyn std::error::Error + Send + Sync>> {
                let ts = load_inputs(inputs, Role::Memory)?;
                let m = base.append(&ts)?;
                if let Some(out) = &out {
                    m.save(out)?;
                }
                Ok(m)
            },
        );
        Ok(Memory {
            inner: Arc::new(memory.map_err(boxed_err)?),
        })
    }

    /// Writes the memory file (whole or not at all).
    fn save(&self, py: Python<'_>, path: PathBuf) -> PyResult<()> {
        let m = self.inner.clone();
        py.detach(move || m.save(&path)).map_err(|e| engine_err(&e))
    }

    /// What `autointervene memory info --json` prints, as a dict.
    fn info<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let text = serde_json::to_string(&self.inner.summary())
            .map_err(|e| bad_arg("memory", format!("cannot serialise: {e}")))?;
        json_to_py(py, &text)
    }

    /// Number of entries.
    fn __len__(&self) -> usize {
        self.inner.len()
    }

    /// `C`.
    #[getter]
    fn views(&self) -> usize {
        self.inner.views()
    }

    /// `D`.
    #[getter]
    fn dim(&self) -> usize {
        self.inner.dim()
    }

    /// `H_r`.
    #[getter]
    fn chunk_steps(&self) -> usize {
        self.inner.chunk_steps()
    }

    /// `A`.
    #[getter]
    fn action_dim(&self) -> usize {
        self.inner.action_dim()
    }

    /// `"f32"` or `"f16"`.
    #[getter]
    fn dtype(&self) -> String {
        self.inner.dtype().to_string()
    }

    /// Trajectory names, in entry order.
    #[getter]
    fn trajectories<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyList>> {
        PyList::new(
            py,
            self.inner.trajectories().iter().map(|t| t.name.as_str()),
        )
    }

    /// Per-dimension action standard deviation `sigma`, `[A]` float64.
    #[getter]
    fn sigma<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_slice(py, self.inner.sigma())
    }

    fn __repr__(&self) -> String {
        let m = &self.inner;
        format!(
            "Memory(entries={}, trajectories={}, C={}, D={}, H_r={}, A={}, dtype={})",
            m.len(),
            m.trajectories().len(),
            m.views(),
            m.dim(),
            m.chunk_steps(),
            m.action_dim(),
            m.dtype()
        )
    }
}

impl Memory {
    /// A `Memory` argument: a `Memory`, or the path of a memory file.
    pub(crate) fn from_arg(
        py: Python<'_>,
        obj: &Bound<'_, PyAny>,
    ) -> PyResult<Arc<engine::Memory>> {
        if let Ok(m) = obj.cast::<Memory>() {
            return Ok(m.get().inner.clone());
        }
        match obj.extract::<PathBuf>() {
            Ok(p) => Ok(Memory::open(py, p)?.inner),
            Err(_) => Err(bad_arg(
                "memory",
                "expected an autointervene.Memory or the path of a memory file",
            )),
        }
    }
}
