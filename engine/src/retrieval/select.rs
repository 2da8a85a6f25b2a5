//! Choosing a retrieval backend at run time (`--backend auto|gpu|cpu`).

use std::sync::Arc;

use super::{CpuBackend, CpuOptions, RetrievalBackend, RetrievalError};
use crate::memory::Memory;

/// Which backend a command asked for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum BackendChoice {
    /// A hardware GPU when one is present, otherwise the CPU backend.
    #[default]
    Auto,
    /// The GPU backend; an error when no usable adapter exists.
    Gpu,
    /// The CPU backend.
    Cpu,
}

impl std::str::FromStr for BackendChoice {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "auto" => Ok(Self::Auto),
            "gpu" => Ok(Self::Gpu),
            "cpu" => Ok(Self::Cpu),
            _ => Err(format!("unknown backend {s:?}, expected auto, gpu or cpu")),
        }
    }
}

/// A backend and why it was chosen (for the log line every retrieving command prints).
pub struct Selected {
    /// The backend.
    pub backend: Box<dyn RetrievalBackend>,
    /// A sentence saying which backend was taken and why.
    pub reason: String,
}

/// Opens the backend `choice` asks for over `memory`.
pub fn open_backend(
    choice: BackendChoice,
    memory: Arc<Memory>,
    cpu: CpuOptions,
) -> Result<Selected, RetrievalError> {
    match choice {
        BackendChoice::Cpu => {
            let b = CpuBackend::new(memory, cpu)?;
            let reason = format!("cpu backend ({}, {} threads) as requested", b.isa(), b.threads());
            Ok(Selected {
                backend: Box::new(b),
                reason,
            })
        }
        BackendChoice::Gpu => Err(RetrievalError::Backend {
            backend: "gpu".into(),
            message: "this build has no GPU backend".into(),
        }),
        BackendChoice::Auto => {
            let b = CpuBackend::new(memory, cpu)?;
            let reason = format!(
                "cpu backend ({}, {} threads): this build has no GPU backend",
                b.isa(),
                b.threads()
            );
            Ok(Selected {
                backend: Box::new(b),
                reason,
            })
        }
    }
}
