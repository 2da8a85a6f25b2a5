//! `Policy`: a policy package (policy_adapters/README.md) run from Python.

use std::path::PathBuf;
use std::sync::Mutex;

use numpy::{
    PyArray1, PyArray2, PyArrayDescrMethods, PyArrayMethods, PyReadonlyArrayDyn, PyUntypedArray,
    PyUntypedArrayMethods,
};
use policy_adapters::{Device, LoadOptions, Observation, Pixels, PolicyAdapter, RuntimeKind};
use pyo3::prelude::*;

use crate::{bad_arg, engine_err, floats, lock, shape_str};

/// A loaded policy package: `propose(images, state)` gives the per-camera embeddings the
/// monitor compares and the action chunk, as the intervention loop runs it. The wheel runs
/// packages through ONNX Runtime (`runtime = "ort"`, `ORT_DYLIB_PATH` naming
/// libonnxruntime); TorchScript packages need the command line built with `tch`.
#[pyclass(module = "autointervene", frozen)]
pub struct Policy {
    state: Mutex<policy_adapters::Policy>,
    cameras: Vec<String>,
    shape: (usize, usize, usize, usize),
    image: (usize, usize),
    describe: String,
}

/// Pixels of an `images` argument: uint8 (0..=255, no copy when C-contiguous) or float in
/// [0, 1].
enum Images<'py> {
    U8(PyReadonlyArrayDyn<'py, u8>),
    U8Owned(Vec<u8>),
    F32(crate::Floats<'py>),
}

impl Images<'_> {
    fn pixels(&self) -> Pixels<'_> {
        match self {
            Images::U8(a) => Pixels::U8(a.as_slice().expect("checked contiguous")),
            Images::U8Owned(v) => Pixels::U8(v),
            Images::F32(f) => Pixels::F32(f.values()),
        }
    }
}

#[pymethods]
impl Policy {
    /// Loads and validates a package directory (or its `policy.toml`); `runtime`, `device`
    /// (`"cpu"`, `"cuda"`, `"cuda:N"`), `threads` and `seed` override the package's.
    #[staticmethod]
    #[pyo3(signature = (path, *, runtime = None, device = None, threads = None, seed = None))]
    fn load(
        py: Python<'_>,
        path: PathBuf,
        runtime: Option<&str>,
        device: Option<&str>,
        threads: Option<usize>,
        seed: Option<u64>,
    ) -> PyResult<Policy> {
        let runtime = runtime
            .map(|r| {
                RuntimeKind::parse(r).ok_or_else(|| {
                    bad_arg("runtime", format!("expected \"ort\" or \"tch\", got {r:?}"))
                })
            })
            .transpose()?;
        let device = device
            .map(|d| {
                Device::parse(d).ok_or_else(|| {
                    bad_arg(
                        "device",
                        format!("expected \"cpu\", \"cuda\" or \"cuda:N\", got {d:?}"),
                    )
                })
            })
            .transpose()?;
        let options = LoadOptions {
            runtime,
            device,
            threads,
            seed,
            spin: false,
        };
        let policy = py
            .detach(move || policy_adapters::Policy::load(&path, &options))
            .map_err(|e| engine_err(&e))?;
        let cfg = policy.config();
        Ok(Policy {
            cameras: cfg.cameras.clone(),
            shape: (
                cfg.cameras.len(),
                cfg.embedding_dim,
                cfg.proposed_steps,
                cfg.action_dim,
            ),
            image: (cfg.image.height, cfg.image.width),
            describe: policy.describe(),
            state: Mutex::new(policy),
        })
    }

    /// One proposal: `images [C, 3, H, W]` RGB (uint8, or float in [0, 1]) in the package's
    /// camera order, `state [28]` (14 joint-and-gripper positions, then 14 torques). Returns
    /// `(embeddings [C, D], chunk [H, A])` float32.
    #[allow(clippy::type_complexity)]
    fn propose<'py>(
        &self,
        py: Python<'py>,
        images: &Bound<'py, PyAny>,
        state: &Bound<'py, PyAny>,
    ) -> PyResult<(Bound<'py, PyArray2<f32>>, Bound<'py, PyArray2<f32>>)> {
        let (c, d, h, a) = self.shape;
        let (emb, actions) = self.with_observation(py, images, state, |p, obs| {
            p.propose(obs)
                .map(|prop| (prop.embeddings().to_vec(), prop.actions().to_vec()))
        })?;
        Ok((
            PyArray1::from_vec(py, emb).reshape([c, d])?,
            PyArray1::from_vec(py, actions).reshape([h, a])?,
        ))
    }

    /// The `[C, D]` embeddings alone (the encoder only where the head allows it).
    fn embed<'py>(
        &self,
        py: Python<'py>,
        images: &Bound<'py, PyAny>,
        state: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyArray2<f32>>> {
        let (c, d, _, _) = self.shape;
        let emb =
            self.with_observation(py, images, state, |p, obs| p.embed(obs).map(|e| e.to_vec()))?;
        PyArray1::from_vec(py, emb).reshape([c, d])
    }

    /// Forgets the observation history (call on every return of control to the policy).
    fn reset(&self, py: Python<'_>) {
        py.detach(|| lock(&self.state).reset());
    }

    /// Restarts the sampler's noise stream from `seed` (`None`: the load seed).
    #[pyo3(signature = (seed = None))]
    fn reseed(&self, py: Python<'_>, seed: Option<u64>) {
        py.detach(|| lock(&self.state).reseed(seed));
    }

    /// Camera names, in the order `images` takes them.
    #[getter]
    fn cameras(&self) -> Vec<String> {
        self.cameras.clone()
    }

    /// `D`: embedding width per camera.
    #[getter]
    fn embedding_dim(&self) -> usize {
        self.shape.1
    }

    /// `H`: proposed steps per chunk.
    #[getter]
    fn horizon(&self) -> usize {
        self.shape.2
    }

    /// `A`: action width.
    #[getter]
    fn action_dim(&self) -> usize {
        self.shape.3
    }

    /// The network's input image size `(height, width)`.
    #[getter]
    fn image_size(&self) -> (usize, usize) {
        self.image
    }

    fn __repr__(&self) -> String {
        format!(
            "Policy({}, cameras={:?}, D={}, H={}, A={})",
            self.describe, self.cameras, self.shape.1, self.shape.2, self.shape.3
        )
    }
}

impl Policy {
    /// Checks `images` and `state`, then runs `f` on that observation with the GIL released.
    fn with_observation<T: Send>(
        &self,
        py: Python<'_>,
        images: &Bound<'_, PyAny>,
        state: &Bound<'_, PyAny>,
        f: impl FnOnce(&mut policy_adapters::Policy, &Observation<'_>) -> policy_adapters::Result<T>
            + Send,
    ) -> PyResult<T> {
        let (images, dims) = self.images(images)?;
        let state = self.state_arg(state)?;
        let (pixels, values) = (images.pixels(), state.values());
        py.detach(|| {
            let obs = Observation {
                cameras: dims.0,
                height: dims.1,
                width: dims.2,
                pixels,
                state: values,
            };
            f(&mut lock(&self.state), &obs)
        })
        .map_err(|e| engine_err(&e))
    }

    /// Checks and borrows the `images` argument; returns its `(C, H, W)`.
    fn images<'py>(
        &self,
        obj: &Bound<'py, PyAny>,
    ) -> PyResult<(Images<'py>, (usize, usize, usize))> {
        let c = self.cameras.len();
        let expect = format!("[C, 3, H, W] with C = {c} ({})", self.cameras.join(", "));
        let shape_ok = |shape: &[usize]| -> PyResult<(usize, usize, usize)> {
            if shape.len() != 4 || shape[0] != c || shape[1] != 3 || shape[2] == 0 || shape[3] == 0
            {
                let hint = if shape.len() == 4 && shape[3] == 3 {
                    " (channel-last images: pass images.transpose(0, 3, 1, 2))"
                } else {
                    ""
                };
                return Err(bad_arg(
                    "images",
                    format!("expected shape {expect}, got {}{hint}", shape_str(shape)),
                ));
            }
            Ok((shape[0], shape[2], shape[3]))
        };
        if let Ok(arr) = obj.cast::<PyUntypedArray>() {
            let dt = arr.dtype();
            if dt.kind() == b'u' && dt.itemsize() == 1 {
                let dims = shape_ok(arr.shape())?;
                let typed = arr
                    .cast::<numpy::PyArrayDyn<u8>>()?
                    .try_readonly()
                    .map_err(|e| bad_arg("images", e))?;
                let images = if typed.is_c_contiguous() {
                    Images::U8(typed)
                } else {
                    Images::U8Owned(typed.as_array().iter().copied().collect())
                };
                return Ok((images, dims));
            }
        }
        let f = floats(obj, "images", 4, &expect)?;
        let dims = shape_ok(&f.shape)?;
        if let Some(v) = f.values().iter().find(|v| !(0.0..=1.0).contains(*v)) {
            return Err(bad_arg(
                "images",
                format!("float images must lie in [0, 1] (uint8 images take 0..=255), found {v}"),
            ));
        }
        Ok((Images::F32(f), dims))
    }

    fn state_arg<'py>(&self, obj: &Bound<'py, PyAny>) -> PyResult<crate::Floats<'py>> {
        let s = floats(obj, "state", 1, "[28]")?;
        if s.shape[0] != policy_adapters::STATE_DIM {
            return Err(bad_arg(
                "state",
                format!(
                    "expected shape [{}] (14 positions, then 14 torques), got {}",
                    policy_adapters::STATE_DIM,
                    shape_str(&s.shape)
                ),
            ));
        }
        Ok(s)
    }
}
