//! AutoIntervene from Python (module `autointervene`): the visual-action memory, the monitor,
//! calibration, thresholds and policy packages, over the same engine as the command line.
//!
//! The classes are thin: every number comes from `engine` and `policy_adapters`, so a Python
//! caller gets exactly the command line's thresholds and events. What this crate adds is the
//! boundary: numpy arrays are checked (dtype, shape, finiteness) and refused with a
//! `ValueError` naming the argument; engine errors become `AutoInterveneError` with the
//! engine's message; retrieval, memory builds, calibration and policy inference run with the
//! GIL released.
//!
//! Locking: every mutable object keeps its state in a `Mutex` that is only ever taken with the
//! GIL released (inside `Python::detach`), so a thread waiting for it never holds the GIL that
//! the holder needs.

use numpy::{
    PyArrayDescrMethods, PyArrayMethods, PyReadonlyArrayDyn, PyUntypedArray, PyUntypedArrayMethods,
};
use pyo3::exceptions::{PyException, PyValueError};
use pyo3::prelude::*;

#[cfg(feature = "sim")]
mod evaluate;
mod memory;
mod monitor;
mod policy;

pyo3::create_exception!(
    autointervene,
    AutoInterveneError,
    PyException,
    "An error of the engine (a file, a config, a memory, a policy package): the message is \
     the command line's."
);

/// The engine's error as a Python exception: the message and every cause after it, joined by
/// `": "` (as the command line prints it).
pub(crate) fn engine_err(e: &(dyn std::error::Error + 'static)) -> PyErr {
    let mut msg = e.to_string();
    let mut source = e.source();
    while let Some(s) = source {
        msg.push_str(": ");
        msg.push_str(&s.to_string());
        source = s.source();
    }
    AutoInterveneError::new_err(msg)
}

/// A `ValueError` about argument `name`.
pub(crate) fn bad_arg(name: &str, what: impl std::fmt::Display) -> PyErr {
    PyValueError::new_err(format!("`{name}`: {what}"))
}

/// The values of a float array argument as `f32`: borrowed from the numpy buffer when it is
/// C-contiguous float32 (no copy), converted otherwise (float64, float16, strided).
pub(crate) struct Floats<'py> {
    /// The array's shape.
    pub shape: Vec<usize>,
    data: FloatData<'py>,
}

enum FloatData<'py> {
    Borrowed(PyReadonlyArrayDyn<'py, f32>),
    Owned(Vec<f32>),
}

impl Floats<'_> {
    /// The values, row-major.
    pub fn values(&self) -> &[f32] {
        match &self.data {
            FloatData::Borrowed(a) => a.as_slice().expect("checked contiguous"),
            FloatData::Owned(v) => v,
        }
    }

    /// Moves the values out (copies a borrowed buffer).
    pub fn into_vec(self) -> Vec<f32> {
        match self.data {
            FloatData::Borrowed(a) => a.as_slice().expect("checked contiguous").to_vec(),
            FloatData::Owned(v) => v,
        }
    }
}

/// The shape as `[a, b, c]`.
pub(crate) fn shape_str(shape: &[usize]) -> String {
    let parts: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    format!("[{}]", parts.join(", "))
}

/// Reads argument `name` as a float array of `ndim` dimensions (`expected` describes the
/// shape in messages, e.g. `[C, D]`): numpy arrays and anything `numpy.asarray` takes (lists,
/// CPU torch tensors). Refuses other dtypes, other ranks, empty arrays and any NaN or
/// infinity, naming the argument and the offending index.
pub(crate) fn floats<'py>(
    obj: &Bound<'py, PyAny>,
    name: &str,
    ndim: usize,
    expected: &str,
) -> PyResult<Floats<'py>> {
    let py = obj.py();
    let array: Bound<'py, PyUntypedArray> = match obj.cast::<PyUntypedArray>() {
        Ok(a) => a.clone(),
        Err(_) => {
            let np = py.import("numpy")?;
            let converted = np.call_method1("asarray", (obj,)).map_err(|e| {
                bad_arg(
                    name,
                    format!("expected a float array of shape {expected}, got a value numpy cannot read ({e})"),
                )
            })?;
            converted
                .cast::<PyUntypedArray>()
                .map_err(|_| bad_arg(name, "numpy.asarray did not give an array"))?
                .clone()
        }
    };
    let shape = array.shape().to_vec();
    if shape.len() != ndim {
        return Err(bad_arg(
            name,
            format!(
                "expected {ndim} dimensions {expected}, got shape {}",
                shape_str(&shape)
            ),
        ));
    }
    if shape.contains(&0) {
        return Err(bad_arg(
            name,
            format!(
                "expected {expected}, got the empty shape {}",
                shape_str(&shape)
            ),
        ));
    }
    let dtype = array.dtype();
    let kind = dtype.kind();
    let itemsize = dtype.itemsize();
    let data = match (kind, itemsize) {
        (b'f', 4) => {
            let typed: PyReadonlyArrayDyn<'py, f32> = array
                .cast::<numpy::PyArrayDyn<f32>>()?
                .try_readonly()
                .map_err(|e| bad_arg(name, e))?;
            if typed.is_c_contiguous() {
                FloatData::Borrowed(typed)
            } else {
                FloatData::Owned(typed.as_array().iter().copied().collect())
            }
        }
        (b'f', 8) => {
            let typed = array
                .cast::<numpy::PyArrayDyn<f64>>()?
                .try_readonly()
                .map_err(|e| bad_arg(name, e))?;
            FloatData::Owned(typed.as_array().iter().map(|&x| x as f32).collect())
        }
        (b'f', 2) => {
            let typed = array
                .cast::<numpy::PyArrayDyn<half::f16>>()?
                .try_readonly()
                .map_err(|e| bad_arg(name, e))?;
            FloatData::Owned(typed.as_array().iter().map(|x| x.to_f32()).collect())
        }
        _ => {
            let dtype_name = dtype.str()?.to_string();
            return Err(bad_arg(
                name,
                format!(
                    "expected a float array (float32, float64 or float16), got dtype {dtype_name}"
                ),
            ));
        }
    };
    let out = Floats { shape, data };
    if let Some(i) = out.values().iter().position(|v| !v.is_finite()) {
        return Err(bad_arg(
            name,
            format!(
                "holds {} at index {}",
                out.values()[i],
                shape_str(&unravel(i, &out.shape))
            ),
        ));
    }
    Ok(out)
}

/// The multi-index of flat index `i` in a row-major array of `shape`.
fn unravel(mut i: usize, shape: &[usize]) -> Vec<usize> {
    let mut idx = vec![0; shape.len()];
    for (k, &d) in shape.iter().enumerate().rev() {
        idx[k] = i % d;
        i /= d;
    }
    idx
}

/// Locks a mutex whose holder may have panicked: the state is still the last one written
/// (every method leaves it consistent before anything that can panic).
pub(crate) fn lock<T>(m: &std::sync::Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// Parses a mode argument.
pub(crate) fn parse_mode(name: &str, s: &str) -> PyResult<engine::Mode> {
    s.parse::<engine::Mode>().map_err(|_| {
        bad_arg(
            name,
            format!("expected \"policy\" or \"operator\", got {s:?}"),
        )
    })
}

/// JSON text as Python objects (`json.loads`).
pub(crate) fn json_to_py<'py>(py: Python<'py>, text: &str) -> PyResult<Bound<'py, PyAny>> {
    py.import("json")?.call_method1("loads", (text,))
}

#[pymodule]
fn autointervene(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
    // As the command line does: Mesa's implicit Vulkan layer VK_LAYER_MESA_device_select looks
    // for a display when a Vulkan instance is created (the GPU backend's probe) and prints an
    // error on a headless machine; it only reorders adapters, which the backend does itself.
    // Set through os.environ (Python's own record of the environment) unless the user set it.
    py.import("os")?
        .getattr("environ")?
        .call_method1("setdefault", ("NODEVICE_SELECT", "1"))?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add("AutoInterveneError", py.get_type::<AutoInterveneError>())?;
    m.add_class::<memory::Config>()?;
    m.add_class::<memory::Trajectory>()?;
    m.add_class::<memory::Memory>()?;
    m.add_class::<monitor::Thresholds>()?;
    m.add_class::<monitor::Evaluation>()?;
    m.add_class::<monitor::Monitor>()?;
    m.add_function(wrap_pyfunction!(monitor::calibrate, m)?)?;
    m.add_function(wrap_pyfunction!(monitor::replay, m)?)?;
    m.add_class::<policy::Policy>()?;
    #[cfg(feature = "sim")]
    m.add_function(wrap_pyfunction!(evaluate::evaluate, m)?)?;
    Ok(())
}
