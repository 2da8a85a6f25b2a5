//! The libtorch runtime, through `tch` (cargo feature `tch`): TorchScript modules saved with
//! `torch.jit.save`.
//!
//! TorchScript binds `forward` arguments by position, and libtorch's C API does not expose their
//! names, so inputs are passed in the order the head documents for the network. A module may
//! return a `Dict[str, Tensor]` (outputs found by name: preferred, since names are checked), a
//! tuple of tensors (taken in the head's documented output order), or a single tensor.

use std::path::Path;

use tch::{CModule, Device as TchDevice, IValue, Kind, Tensor};

use super::{Device, NamedInput, NamedOutput, Network, RuntimeOptions, TensorData, TensorInfo};
use crate::error::{PolicyError, Result};

/// A TorchScript module loaded by libtorch.
pub struct TchNetwork {
    name: String,
    module: CModule,
    device: TchDevice,
}

impl std::fmt::Debug for TchNetwork {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TchNetwork")
            .field("name", &self.name)
            .field("device", &self.device)
            .finish()
    }
}

impl TchNetwork {
    /// Loads a TorchScript file onto the device `options` names, in eval mode.
    pub fn open(name: &str, path: &Path, options: &RuntimeOptions) -> Result<TchNetwork> {
        let device = match options.device {
            Device::Cpu => TchDevice::Cpu,
            Device::Cuda(n) => {
                if !tch::Cuda::is_available() || n >= tch::Cuda::device_count().max(0) as usize {
                    return Err(PolicyError::RuntimeUnavailable {
                        runtime: "tch",
                        reason: format!(
                            "CUDA device {n} requested but libtorch sees {} CUDA device(s)",
                            tch::Cuda::device_count()
                        ),
                    });
                }
                TchDevice::Cuda(n)
            }
        };
        if options.threads > 0 {
            tch::set_num_threads(i32::try_from(options.threads).unwrap_or(i32::MAX));
        }
        let mut module =
            CModule::load_on_device(path, device).map_err(|e| PolicyError::Runtime {
                runtime: "tch",
                network: name.to_string(),
                message: format!("{}: {e}", path.display()),
            })?;
        module.set_eval();
        Ok(TchNetwork {
            name: name.to_string(),
            module,
            device,
        })
    }

    fn fail(&self, message: impl Into<String>) -> PolicyError {
        PolicyError::Runtime {
            runtime: "tch",
            network: self.name.clone(),
            message: message.into(),
        }
    }

    fn copy_out(&self, tensor: &Tensor, out: &mut NamedOutput<'_>) -> Result<()> {
        let host = tensor
            .f_to_device(TchDevice::Cpu)
            .and_then(|t| t.f_to_kind(Kind::Float))
            .and_then(|t| t.f_contiguous())
            .map_err(|e| self.fail(format!("output `{}`: {e}", out.name)))?;
        let n = host.numel();
        out.shape.clear();
        out.shape
            .extend(host.size().iter().map(|&d| d.max(0) as usize));
        out.data.clear();
        out.data.resize(n, 0.0);
        host.f_copy_data(out.data.as_mut_slice(), n)
            .map_err(|e| self.fail(format!("output `{}`: {e}", out.name)))
    }
}

fn kind_of(value: &IValue) -> &'static str {
    match value {
        IValue::Tensor(_) => "tensor",
        IValue::Tuple(_) => "tuple",
        IValue::GenericList(_) | IValue::TensorList(_) => "list",
        IValue::GenericDict(_) => "dict",
        IValue::None => "None",
        _ => "non-tensor value",
    }
}

fn dims(shape: &[usize]) -> Vec<i64> {
    shape.iter().map(|&d| d as i64).collect()
}

impl Network for TchNetwork {
    fn runtime(&self) -> &'static str {
        "tch"
    }

    fn declared_inputs(&self) -> Option<&[TensorInfo]> {
        None
    }

    fn declared_outputs(&self) -> Option<&[TensorInfo]> {
        None
    }

    fn run(&mut self, inputs: &[NamedInput<'_>], outputs: &mut [NamedOutput<'_>]) -> Result<()> {
        let _guard = tch::no_grad_guard();
        let mut args = Vec::with_capacity(inputs.len());
        for input in inputs {
            let t = match input.data {
                TensorData::F32(d) => Tensor::f_from_slice(d),
                TensorData::I64(d) => Tensor::f_from_slice(d),
            }
            .and_then(|t| t.f_reshape(dims(input.shape)))
            .and_then(|t| t.f_to_device(self.device))
            .map_err(|e| self.fail(format!("input `{}`: {e}", input.name)))?;
            args.push(IValue::Tensor(t));
        }
        let result = self
            .module
            .forward_is(&args)
            .map_err(|e| self.fail(e.to_string()))?;
        match result {
            IValue::Tensor(t) if outputs.len() == 1 => self.copy_out(&t, &mut outputs[0]),
            IValue::TensorList(items) if items.len() == outputs.len() => {
                for (t, out) in items.iter().zip(outputs.iter_mut()) {
                    self.copy_out(t, out)?;
                }
                Ok(())
            }
            IValue::Tuple(items) | IValue::GenericList(items) if items.len() == outputs.len() => {
                for (item, out) in items.iter().zip(outputs.iter_mut()) {
                    match item {
                        IValue::Tensor(t) => self.copy_out(t, out)?,
                        other => {
                            return Err(self.fail(format!(
                                "output `{}` is a {}, not a tensor",
                                out.name,
                                kind_of(other)
                            )))
                        }
                    }
                }
                Ok(())
            }
            IValue::GenericDict(entries) => {
                let names: Vec<String> = entries
                    .iter()
                    .filter_map(|(k, _)| match k {
                        IValue::String(s) => Some(s.clone()),
                        _ => None,
                    })
                    .collect();
                for out in outputs.iter_mut() {
                    let found = entries
                        .iter()
                        .find(|(k, _)| matches!(k, IValue::String(s) if s == out.name));
                    match found {
                        Some((_, IValue::Tensor(t))) => self.copy_out(t, out)?,
                        Some((_, other)) => {
                            return Err(self.fail(format!(
                                "output `{}` is a {}, not a tensor",
                                out.name,
                                kind_of(other)
                            )))
                        }
                        None => {
                            return Err(PolicyError::TensorName {
                                network: self.name.clone(),
                                direction: "output",
                                tensor: out.name.to_string(),
                                available: names.join(", "),
                            })
                        }
                    }
                }
                Ok(())
            }
            other => Err(self.fail(format!(
                "forward returned a {} but the head reads {} output(s); return a Dict[str, Tensor] \
                 keyed by the output names, a tuple in the documented order, or one tensor",
                kind_of(&other),
                outputs.len()
            ))),
        }
    }
}
