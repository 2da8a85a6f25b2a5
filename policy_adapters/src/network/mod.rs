//! The `Network` seam: named tensors in, named tensors out. A runtime (ONNX Runtime, libtorch)
//! implements [`Network`]; heads never see which one runs them.
//!
//! [`BoundNetwork`] wraps a runtime network with the tensor names and shapes a head expects, so
//! that every call checks shapes and rejects NaN or infinity in the outputs, whatever the
//! runtime.

use std::fmt;
use std::path::Path;

use crate::error::{PolicyError, Result};

pub mod ort;
#[cfg(feature = "tch")]
pub mod tch;

/// Element type of a tensor crossing the [`Network`] seam.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DType {
    /// 32-bit float: images, states, samples, outputs.
    F32,
    /// 64-bit integer: diffusion timesteps.
    I64,
}

impl fmt::Display for DType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            DType::F32 => "f32",
            DType::I64 => "i64",
        })
    }
}

/// Borrowed element data of an input tensor.
#[derive(Clone, Copy, Debug)]
pub enum TensorData<'a> {
    /// f32 elements, row-major.
    F32(&'a [f32]),
    /// i64 elements, row-major.
    I64(&'a [i64]),
}

impl TensorData<'_> {
    /// The element type.
    pub fn dtype(&self) -> DType {
        match self {
            TensorData::F32(_) => DType::F32,
            TensorData::I64(_) => DType::I64,
        }
    }

    /// Number of elements.
    pub fn len(&self) -> usize {
        match self {
            TensorData::F32(d) => d.len(),
            TensorData::I64(d) => d.len(),
        }
    }

    /// Whether there are no elements.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// One named input tensor: a view of caller-owned memory, never copied by the seam itself.
#[derive(Clone, Copy, Debug)]
pub struct NamedInput<'a> {
    /// The model's tensor name.
    pub name: &'a str,
    /// Dimensions, outermost first.
    pub shape: &'a [usize],
    /// Elements, row-major; `shape.iter().product() == data.len()`.
    pub data: TensorData<'a>,
}

/// One named output tensor: the runtime writes its shape and f32 elements into caller-owned
/// buffers, which keep their capacity from call to call (no allocation in the steady state).
#[derive(Debug)]
pub struct NamedOutput<'a> {
    /// The model's tensor name.
    pub name: &'a str,
    /// Receives the dimensions.
    pub shape: &'a mut Vec<usize>,
    /// Receives the elements, row-major.
    pub data: &'a mut Vec<f32>,
}

/// What a runtime knows of one of a model's tensors before running it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TensorInfo {
    /// The tensor's name.
    pub name: String,
    /// Its element type, if it is one the seam carries; otherwise the runtime's name for it.
    pub dtype: Result<DType, String>,
    /// Its dimensions; `None` for a dynamic (symbolic) dimension.
    pub shape: Vec<Option<usize>>,
}

/// A neural network as the heads see it: named tensors in, named tensors out.
///
/// A runtime implements this once (see [`ort::OrtNetwork`] and, with feature `tch`,
/// `tch::TchNetwork`). Implementations must be `Send` so that the control loop can own the
/// adapter on its own thread.
pub trait Network: Send {
    /// The runtime's name, for messages (`ort`, `tch`).
    fn runtime(&self) -> &'static str;

    /// The model's declared inputs, or `None` where the runtime cannot tell before a run
    /// (TorchScript does not expose argument names through libtorch's C API).
    fn declared_inputs(&self) -> Option<&[TensorInfo]>;

    /// The model's declared outputs, or `None` where the runtime cannot tell before a run.
    fn declared_outputs(&self) -> Option<&[TensorInfo]>;

    /// Runs the model once. `inputs` are given in the order the head documents for this network
    /// (runtimes that bind by position, like TorchScript, rely on it); `outputs` name the tensors
    /// to fetch, and are filled in place.
    fn run(&mut self, inputs: &[NamedInput<'_>], outputs: &mut [NamedOutput<'_>]) -> Result<()>;
}

/// Where a network runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Device {
    /// The CPU (default).
    Cpu,
    /// A CUDA device by ordinal (ONNX Runtime's CUDA execution provider, or libtorch CUDA).
    Cuda(usize),
}

impl Device {
    /// Parses `cpu`, `cuda` (device 0) or `cuda:N`.
    pub fn parse(text: &str) -> Option<Device> {
        match text {
            "cpu" => Some(Device::Cpu),
            "cuda" => Some(Device::Cuda(0)),
            _ => text
                .strip_prefix("cuda:")
                .and_then(|n| n.parse().ok())
                .map(Device::Cuda),
        }
    }
}

impl std::str::FromStr for Device {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        Device::parse(s).ok_or_else(|| format!("`{s}` is not `cpu`, `cuda` or `cuda:N`"))
    }
}

impl fmt::Display for Device {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Device::Cpu => f.write_str("cpu"),
            Device::Cuda(n) => write!(f, "cuda:{n}"),
        }
    }
}

/// The runtimes a package can name.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RuntimeKind {
    /// ONNX Runtime through `ort` (`.onnx` files).
    Ort,
    /// libtorch through `tch` (TorchScript `.pt` files; cargo feature `tch`).
    Tch,
}

impl RuntimeKind {
    /// The name used in `policy.toml` and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            RuntimeKind::Ort => "ort",
            RuntimeKind::Tch => "tch",
        }
    }

    /// Parses `ort` or `tch`.
    pub fn parse(text: &str) -> Option<RuntimeKind> {
        match text {
            "ort" => Some(RuntimeKind::Ort),
            "tch" => Some(RuntimeKind::Tch),
            _ => None,
        }
    }
}

impl std::str::FromStr for RuntimeKind {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        RuntimeKind::parse(s).ok_or_else(|| format!("`{s}` is not `ort` or `tch`"))
    }
}

impl fmt::Display for RuntimeKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// How to open a model file.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RuntimeOptions {
    /// Which runtime.
    pub kind: RuntimeKind,
    /// Where to run.
    pub device: Device,
    /// Intra-op threads; 0 leaves the runtime's default. For libtorch this sets the process-wide
    /// thread count (libtorch has no per-module pool).
    pub threads: usize,
    /// Let ONNX Runtime's intra-op workers spin (busy-wait) after each parallel section, its
    /// own default. That pays for back-to-back batch work (encoding a memory's recordings:
    /// 10-15% less wall time on 2 cores); beside a control loop and retrieval threads it only
    /// takes cores from them, so a policy in the loop runs with it off. libtorch ignores it.
    pub spin: bool,
}

/// Opens `path` with the runtime `options` name. `network` names it in errors.
pub fn open(network: &str, path: &Path, options: &RuntimeOptions) -> Result<Box<dyn Network>> {
    // The runtimes open the file themselves: a FIFO would block them, a directory give an odd
    // error. Refuse anything but a regular file first (issue 15, class 3).
    fileio::check_input(path).map_err(|source| PolicyError::Io {
        action: "open",
        path: path.to_path_buf(),
        source,
    })?;
    match options.kind {
        RuntimeKind::Ort => Ok(Box::new(ort::OrtNetwork::open(network, path, options)?)),
        #[cfg(feature = "tch")]
        RuntimeKind::Tch => Ok(Box::new(tch::TchNetwork::open(network, path, options)?)),
        #[cfg(not(feature = "tch"))]
        RuntimeKind::Tch => Err(PolicyError::RuntimeUnavailable {
            runtime: "tch",
            reason: "this build has no libtorch runtime; rebuild with cargo feature `tch`"
                .to_string(),
        }),
    }
}

/// One tensor a head exchanges with a network: its role in the head, the model's name for it,
/// its element type and its exact shape (batch of one included).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TensorBinding {
    /// The head's name for the tensor (`images`, `sample`, ...), as used in `policy.toml`.
    pub role: &'static str,
    /// The model's tensor name.
    pub name: String,
    /// Element type.
    pub dtype: DType,
    /// Exact shape.
    pub shape: Vec<usize>,
}

/// A network together with the bindings a head expects: the only way heads call networks.
///
/// Checks at construction that the declared tensors exist with compatible types and shapes
/// (where the runtime declares them), and at every run that the outputs have the expected shape
/// and hold only finite values.
pub struct BoundNetwork {
    name: String,
    network: Box<dyn Network>,
    inputs: Vec<TensorBinding>,
    outputs: Vec<TensorBinding>,
    shapes: Vec<Vec<usize>>,
}

impl fmt::Debug for BoundNetwork {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("BoundNetwork")
            .field("name", &self.name)
            .field("runtime", &self.network.runtime())
            .field("inputs", &self.inputs)
            .field("outputs", &self.outputs)
            .finish()
    }
}

fn shape_text(shape: &[Option<usize>]) -> String {
    let dims: Vec<String> = shape
        .iter()
        .map(|d| d.map_or_else(|| "?".to_string(), |d| d.to_string()))
        .collect();
    format!("[{}]", dims.join(", "))
}

fn exact_text(shape: &[usize]) -> String {
    shape_text(&shape.iter().map(|&d| Some(d)).collect::<Vec<_>>())
}

fn check_declared(
    network: &str,
    direction: &'static str,
    declared: &[TensorInfo],
    binding: &TensorBinding,
) -> Result<()> {
    let Some(info) = declared.iter().find(|t| t.name == binding.name) else {
        return Err(PolicyError::TensorName {
            network: network.to_string(),
            direction,
            tensor: binding.name.clone(),
            available: declared
                .iter()
                .map(|t| t.name.as_str())
                .collect::<Vec<_>>()
                .join(", "),
        });
    };
    match &info.dtype {
        Ok(dtype) if *dtype == binding.dtype => {}
        found => {
            return Err(PolicyError::TensorType {
                network: network.to_string(),
                direction,
                tensor: binding.name.clone(),
                expected: binding.dtype.to_string(),
                found: match found {
                    Ok(d) => d.to_string(),
                    Err(s) => s.clone(),
                },
            })
        }
    }
    let fits = info.shape.len() == binding.shape.len()
        && info
            .shape
            .iter()
            .zip(&binding.shape)
            .all(|(d, &want)| d.is_none_or(|d| d == want));
    if !fits {
        return Err(PolicyError::TensorShape {
            network: network.to_string(),
            direction,
            tensor: binding.name.clone(),
            expected: exact_text(&binding.shape),
            found: shape_text(&info.shape),
        });
    }
    Ok(())
}

impl BoundNetwork {
    /// Binds `network` to the tensors a head exchanges with it, checking them against what the
    /// runtime declares.
    pub fn new(
        name: &str,
        network: Box<dyn Network>,
        inputs: Vec<TensorBinding>,
        outputs: Vec<TensorBinding>,
    ) -> Result<BoundNetwork> {
        if let Some(declared) = network.declared_inputs() {
            for b in &inputs {
                check_declared(name, "input", declared, b)?;
            }
        }
        if let Some(declared) = network.declared_outputs() {
            for b in &outputs {
                check_declared(name, "output", declared, b)?;
            }
        }
        let shapes = outputs
            .iter()
            .map(|b| Vec::with_capacity(b.shape.len()))
            .collect();
        Ok(BoundNetwork {
            name: name.to_string(),
            network,
            inputs,
            outputs,
            shapes,
        })
    }

    /// The network's name in the package.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// The runtime running it.
    pub fn runtime(&self) -> &'static str {
        self.network.runtime()
    }

    /// The input bindings, in the order [`BoundNetwork::run`] takes their data.
    pub fn inputs(&self) -> &[TensorBinding] {
        &self.inputs
    }

    /// The output bindings, in the order [`BoundNetwork::run`] fills the buffers.
    pub fn outputs(&self) -> &[TensorBinding] {
        &self.outputs
    }

    /// Runs the network: `inputs[i]` feeds binding `inputs()[i]`, `outputs[i]` receives binding
    /// `outputs()[i]`. Fails if an output's shape is not the bound one or holds NaN or infinity.
    pub fn run(&mut self, inputs: &[TensorData<'_>], outputs: &mut [&mut Vec<f32>]) -> Result<()> {
        assert_eq!(
            inputs.len(),
            self.inputs.len(),
            "head passed the wrong number of inputs"
        );
        assert_eq!(
            outputs.len(),
            self.outputs.len(),
            "head passed the wrong number of outputs"
        );
        let named_in: Vec<NamedInput<'_>> = self
            .inputs
            .iter()
            .zip(inputs)
            .map(|(b, data)| {
                debug_assert_eq!(b.shape.iter().product::<usize>(), data.len());
                debug_assert_eq!(b.dtype, data.dtype());
                NamedInput {
                    name: &b.name,
                    shape: &b.shape,
                    data: *data,
                }
            })
            .collect();
        let mut named_out: Vec<NamedOutput<'_>> = self
            .outputs
            .iter()
            .zip(self.shapes.iter_mut())
            .zip(outputs.iter_mut())
            .map(|((b, shape), data)| NamedOutput {
                name: &b.name,
                shape,
                data,
            })
            .collect();
        self.network.run(&named_in, &mut named_out)?;
        drop(named_out);
        for ((b, shape), data) in self.outputs.iter().zip(&self.shapes).zip(outputs.iter()) {
            // A squeezed or unsqueezed batch dimension is the same data; anything else is not.
            let squeeze = |s: &[usize]| s.iter().copied().filter(|&d| d != 1).collect::<Vec<_>>();
            if squeeze(shape) != squeeze(&b.shape)
                || data.len() != b.shape.iter().product::<usize>()
            {
                return Err(PolicyError::TensorShape {
                    network: self.name.clone(),
                    direction: "output",
                    tensor: b.name.clone(),
                    expected: exact_text(&b.shape),
                    found: exact_text(shape),
                });
            }
            if let Some((index, &value)) = data.iter().enumerate().find(|(_, v)| !v.is_finite()) {
                return Err(PolicyError::NonFiniteOutput {
                    network: self.name.clone(),
                    tensor: b.name.clone(),
                    index,
                    value,
                });
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod name_tests {
    use super::{Device, RuntimeKind};

    #[test]
    fn devices_and_runtimes_parse_from_their_command_line_names() {
        assert_eq!("cpu".parse::<Device>(), Ok(Device::Cpu));
        assert_eq!("cuda".parse::<Device>(), Ok(Device::Cuda(0)));
        assert_eq!("cuda:1".parse::<Device>(), Ok(Device::Cuda(1)));
        assert_eq!(
            "gpu".parse::<Device>(),
            Err("`gpu` is not `cpu`, `cuda` or `cuda:N`".to_string())
        );
        assert_eq!("tch".parse::<RuntimeKind>(), Ok(RuntimeKind::Tch));
        assert_eq!("ort".parse::<RuntimeKind>(), Ok(RuntimeKind::Ort));
        assert_eq!(
            "onnx".parse::<RuntimeKind>(),
            Err("`onnx` is not `ort` or `tch`".to_string())
        );
    }
}
