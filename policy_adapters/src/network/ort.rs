//! The ONNX Runtime runtime, through `ort` with `load-dynamic`: the shared library is found
//! through `ORT_DYLIB_PATH` (the test command points it at the `onnxruntime` wheel's copy).
//! CPU by default; `cuda:N` selects the CUDA execution provider and fails if it cannot register.

use std::path::Path;
use std::sync::OnceLock;

use ort::execution_providers::CUDAExecutionProvider;
use ort::session::builder::GraphOptimizationLevel;
use ort::session::{Session, SessionInputValue};
use ort::tensor::TensorElementType;
use ort::value::{TensorRef, ValueType};

use super::{
    DType, Device, NamedInput, NamedOutput, Network, RuntimeOptions, TensorData, TensorInfo,
};
use crate::error::{PolicyError, Result};

/// A model loaded into an ONNX Runtime session.
pub struct OrtNetwork {
    name: String,
    session: Session,
    inputs: Vec<TensorInfo>,
    outputs: Vec<TensorInfo>,
}

impl std::fmt::Debug for OrtNetwork {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OrtNetwork")
            .field("name", &self.name)
            .field("inputs", &self.inputs)
            .field("outputs", &self.outputs)
            .finish()
    }
}

static ORT_INIT: OnceLock<std::result::Result<(), String>> = OnceLock::new();

thread_local! {
    static QUIET: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Runs `f`, catching a panic without the panic hook printing it (for this thread; panics of
/// other threads meanwhile are reported as usual). The previous hook is put back afterwards.
fn quietly<T>(f: impl FnOnce() -> T) -> std::thread::Result<T> {
    let prev: std::sync::Arc<dyn Fn(&std::panic::PanicHookInfo<'_>) + Send + Sync> =
        std::sync::Arc::from(std::panic::take_hook());
    let chained = prev.clone();
    std::panic::set_hook(Box::new(move |info| {
        if !QUIET.with(|q| q.get()) {
            chained(info)
        }
    }));
    QUIET.with(|q| q.set(true));
    let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(f));
    QUIET.with(|q| q.set(false));
    let _ = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| prev(info)));
    r
}

/// Loads the ONNX Runtime library once per process. `ort` panics when the library is missing or
/// too old; that panic is caught here and turned into an error, because the library path is
/// outside input.
fn ensure_initialised() -> Result<()> {
    let outcome = ORT_INIT.get_or_init(|| {
        let path = std::env::var_os("ORT_DYLIB_PATH");
        if let Some(p) = &path {
            if !Path::new(p).is_file() {
                return Err(format!(
                    "ORT_DYLIB_PATH={} is not a file; point it at libonnxruntime.so (the \
                     onnxruntime wheel has it under onnxruntime/capi/)",
                    Path::new(p).display()
                ));
            }
        }
        // `ort` panics when the library cannot be loaded; the panic is caught and becomes the
        // error below, so the panic hook must not print it (with RUST_BACKTRACE=1, a
        // backtrace) before the clean error. Only this thread's panics are silenced, and only
        // while loading.
        let attempt = quietly(|| match &path {
            Some(p) => ort::init_from(p.to_string_lossy())
                .with_name("autointervene")
                .commit(),
            None => ort::init().with_name("autointervene").commit(),
        });
        match attempt {
            Ok(Ok(_)) => Ok(()),
            Ok(Err(e)) => Err(e.to_string()),
            Err(panic) => {
                let text = panic
                    .downcast_ref::<String>()
                    .cloned()
                    .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
                    .unwrap_or_else(|| "unknown failure".to_string());
                Err(format!(
                    "{text} (set ORT_DYLIB_PATH to libonnxruntime.so >= 1.22, e.g. by sourcing \
                     scripts/test-env.sh)"
                ))
            }
        }
    });
    outcome
        .clone()
        .map_err(|reason| PolicyError::RuntimeUnavailable {
            runtime: "ort",
            reason,
        })
}

fn info(name: &str, ty: &ValueType) -> TensorInfo {
    match ty {
        ValueType::Tensor { ty, shape, .. } => TensorInfo {
            name: name.to_string(),
            dtype: match ty {
                TensorElementType::Float32 => Ok(DType::F32),
                TensorElementType::Int64 => Ok(DType::I64),
                other => Err(other.to_string()),
            },
            shape: shape.iter().map(|&d| usize::try_from(d).ok()).collect(),
        },
        other => TensorInfo {
            name: name.to_string(),
            dtype: Err(format!("{other:?}")),
            shape: Vec::new(),
        },
    }
}

impl OrtNetwork {
    /// Loads an `.onnx` file into a session on the device `options` names.
    pub fn open(name: &str, path: &Path, options: &RuntimeOptions) -> Result<OrtNetwork> {
        ensure_initialised()?;
        let err = |e: ort::Error| PolicyError::Runtime {
            runtime: "ort",
            network: name.to_string(),
            message: format!("{}: {e}", path.display()),
        };
        let mut builder = Session::builder()
            .map_err(err)?
            .with_optimization_level(GraphOptimizationLevel::Level3)
            .map_err(err)?;
        if options.threads > 0 {
            builder = builder.with_intra_threads(options.threads).map_err(err)?;
        }
        // In a simulated rollout on 2 cores (`sim eval --jobs 1`, 2 inference threads) 27% of all
        // CPU samples were ONNX Runtime's spin loop while it spun.
        builder = builder.with_intra_op_spinning(options.spin).map_err(err)?;
        if let Device::Cuda(id) = options.device {
            let id = i32::try_from(id).map_err(|_| PolicyError::Runtime {
                runtime: "ort",
                network: name.to_string(),
                message: format!("CUDA device ordinal {id} is out of range"),
            })?;
            builder = builder
                .with_execution_providers([CUDAExecutionProvider::default()
                    .with_device_id(id)
                    .build()
                    .error_on_failure()])
                .map_err(err)?;
        }
        let session = builder.commit_from_file(path).map_err(err)?;
        let inputs = session
            .inputs
            .iter()
            .map(|i| info(&i.name, &i.input_type))
            .collect();
        let outputs = session
            .outputs
            .iter()
            .map(|o| info(&o.name, &o.output_type))
            .collect();
        Ok(OrtNetwork {
            name: name.to_string(),
            session,
            inputs,
            outputs,
        })
    }
}

impl Network for OrtNetwork {
    fn runtime(&self) -> &'static str {
        "ort"
    }

    fn declared_inputs(&self) -> Option<&[TensorInfo]> {
        Some(&self.inputs)
    }

    fn declared_outputs(&self) -> Option<&[TensorInfo]> {
        Some(&self.outputs)
    }

    fn run(&mut self, inputs: &[NamedInput<'_>], outputs: &mut [NamedOutput<'_>]) -> Result<()> {
        let name = &self.name;
        let err = |e: ort::Error| PolicyError::Runtime {
            runtime: "ort",
            network: name.clone(),
            message: e.to_string(),
        };
        let mut feed: Vec<(&str, SessionInputValue<'_>)> = Vec::with_capacity(inputs.len());
        for input in inputs {
            let value: SessionInputValue<'_> = match input.data {
                TensorData::F32(d) => TensorRef::from_array_view((input.shape, d))
                    .map_err(err)?
                    .into(),
                TensorData::I64(d) => TensorRef::from_array_view((input.shape, d))
                    .map_err(err)?
                    .into(),
            };
            feed.push((input.name, value));
        }
        let results = self.session.run(feed).map_err(err)?;
        for out in outputs.iter_mut() {
            let value = results
                .get(out.name)
                .ok_or_else(|| PolicyError::TensorName {
                    network: name.clone(),
                    direction: "output",
                    tensor: out.name.to_string(),
                    available: results.keys().collect::<Vec<_>>().join(", "),
                })?;
            let (shape, data) =
                value
                    .try_extract_tensor::<f32>()
                    .map_err(|e| PolicyError::TensorType {
                        network: name.clone(),
                        direction: "output",
                        tensor: out.name.to_string(),
                        expected: "f32".to_string(),
                        found: e.to_string(),
                    })?;
            out.shape.clear();
            out.shape.extend(shape.iter().map(|&d| d.max(0) as usize));
            out.data.clear();
            out.data.extend_from_slice(data);
        }
        Ok(())
    }
}
