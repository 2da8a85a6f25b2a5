//! Choosing a retrieval backend at run time (`--backend auto|gpu|cpu`), and the CPU fall-back
//! that `auto` wraps around a GPU backend.

use std::ops::Range;
use std::sync::Arc;

use super::{CpuBackend, CpuOptions, Hit, RetrievalBackend, RetrievalError, Scope};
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

fn cpu(memory: Arc<Memory>, options: CpuOptions, why: &str) -> Result<Selected, RetrievalError> {
    let b = CpuBackend::new(memory, options)?;
    let reason = format!("cpu backend ({}, {} threads): {why}", b.isa(), b.threads());
    Ok(Selected {
        backend: Box::new(b),
        reason,
    })
}

/// Opens the backend `choice` asks for over `memory`.
///
/// - `cpu`: the CPU backend.
/// - `gpu`: the GPU backend on the best adapter, a software one (lavapipe) if nothing else;
///   an error when there is none or it cannot hold the memory.
/// - `auto`: the GPU backend on a hardware adapter, wrapped in a [`FallbackBackend`] so that
///   a device failure mid-run switches to the CPU backend with a logged warning; the CPU
///   backend when there is no hardware GPU (software adapters are not taken) or the GPU
///   cannot be opened or cannot hold the memory.
pub fn open_backend(
    choice: BackendChoice,
    memory: Arc<Memory>,
    cpu_options: CpuOptions,
) -> Result<Selected, RetrievalError> {
    match choice {
        BackendChoice::Cpu => cpu(memory, cpu_options, "as requested"),
        BackendChoice::Gpu => open_gpu(memory),
        BackendChoice::Auto => open_auto(memory, cpu_options),
    }
}

#[cfg(feature = "gpu")]
fn describe(b: &super::GpuBackend) -> String {
    let (chunks, _) = b.chunks();
    format!(
        "gpu backend on {} ({} rows{}, {} chunk{}, {:.1} MiB resident)",
        b.adapter(),
        b.row_format(),
        if b.uses_subgroups() {
            ", subgroups"
        } else {
            ""
        },
        chunks,
        if chunks == 1 { "" } else { "s" },
        b.resident_bytes() as f64 / (1 << 20) as f64
    )
}

#[cfg(feature = "gpu")]
fn open_gpu(memory: Arc<Memory>) -> Result<Selected, RetrievalError> {
    let b = super::GpuBackend::new(memory, super::GpuOptions::default())?;
    let software = if b.adapter().software {
        " (a software adapter: correct but slow)"
    } else {
        ""
    };
    let reason = format!("{} as requested{software}", describe(&b));
    Ok(Selected {
        backend: Box::new(b),
        reason,
    })
}

#[cfg(not(feature = "gpu"))]
fn open_gpu(_memory: Arc<Memory>) -> Result<Selected, RetrievalError> {
    Err(RetrievalError::Backend {
        backend: "gpu".into(),
        message: "this build has no GPU backend (engine feature `gpu`)".into(),
    })
}

#[cfg(feature = "gpu")]
fn open_auto(memory: Arc<Memory>, cpu_options: CpuOptions) -> Result<Selected, RetrievalError> {
    use super::gpu::GpuError;
    let options = super::GpuOptions {
        allow_software: false,
        ..super::GpuOptions::default()
    };
    match super::GpuBackend::new(memory.clone(), options) {
        Ok(b) => {
            let reason = format!(
                "{}: a hardware GPU is present (falls back to the CPU backend if the device fails)",
                describe(&b)
            );
            Ok(Selected {
                backend: Box::new(FallbackBackend::new(Box::new(b), cpu_options)),
                reason,
            })
        }
        Err(GpuError::NoAdapter { found, .. }) => {
            let why = if found.is_empty() {
                "no GPU adapter found".to_string()
            } else {
                format!("no hardware GPU adapter (found only {})", found.join(", "))
            };
            cpu(memory, cpu_options, &why)
        }
        Err(e) => cpu(
            memory,
            cpu_options,
            &format!("the GPU backend could not start: {e}"),
        ),
    }
}

#[cfg(not(feature = "gpu"))]
fn open_auto(memory: Arc<Memory>, cpu_options: CpuOptions) -> Result<Selected, RetrievalError> {
    cpu(memory, cpu_options, "this build has no GPU backend")
}

/// A backend that answers with `primary` until it fails with a backend error (device lost,
/// out of memory, an unsupported `k`), then logs a warning, switches to the CPU backend over
/// the same memory and answers the failed call and every later one there.
///
/// Caller errors (a wrong query shape, a scope past the end) are returned as they are: the
/// CPU backend would refuse them too. A failed call never returns a partial result: the GPU
/// backend reports errors instead of results, and the retried call starts afresh.
pub struct FallbackBackend {
    primary: Box<dyn RetrievalBackend>,
    options: CpuOptions,
    fell_back: Option<String>,
}

impl FallbackBackend {
    /// Wraps `primary`; the CPU backend, if needed, is built with `options`.
    pub fn new(primary: Box<dyn RetrievalBackend>, options: CpuOptions) -> Self {
        Self {
            primary,
            options,
            fell_back: None,
        }
    }

    /// The error that caused the switch to the CPU backend, if it happened.
    pub fn fell_back(&self) -> Option<&str> {
        self.fell_back.as_deref()
    }

    /// On a backend error of the primary, switches to the CPU backend over `memory` and
    /// returns `Ok` (the caller retries there); otherwise returns the error.
    fn switch(&mut self, error: RetrievalError, memory: Arc<Memory>) -> Result<(), RetrievalError> {
        match error {
            RetrievalError::Backend { .. } if self.fell_back.is_none() => {
                let message = error.to_string();
                let cpu = CpuBackend::new(memory, self.options)?;
                tracing::warn!(
                    "{message}; falling back to the CPU backend ({}, {} threads)",
                    cpu.isa(),
                    cpu.threads()
                );
                self.primary = Box::new(cpu);
                self.fell_back = Some(message);
                Ok(())
            }
            e => Err(e),
        }
    }
}

impl RetrievalBackend for FallbackBackend {
    fn name(&self) -> String {
        self.primary.name()
    }

    fn memory(&self) -> &Arc<Memory> {
        self.primary.memory()
    }

    fn top_k(
        &mut self,
        queries: &[f32],
        scope: Scope<'_>,
        k: usize,
        out: &mut Vec<Vec<Hit>>,
    ) -> Result<(), RetrievalError> {
        match self.primary.top_k(queries, scope, k, out) {
            Err(e) => {
                let memory = self.primary.memory().clone();
                self.switch(e, memory)?;
                self.primary.top_k(queries, scope, k, out)
            }
            ok => ok,
        }
    }

    fn top_k_above(
        &mut self,
        queries: &[f32],
        scope: Scope<'_>,
        k: usize,
        floor: f32,
        out: &mut Vec<Vec<Hit>>,
    ) -> Result<(), RetrievalError> {
        match self.primary.top_k_above(queries, scope, k, floor, out) {
            Err(e) => {
                let memory = self.primary.memory().clone();
                self.switch(e, memory)?;
                self.primary.top_k_above(queries, scope, k, floor, out)
            }
            ok => ok,
        }
    }

    fn top_k_per_segment(
        &mut self,
        query: &[f32],
        segments: &[Range<u32>],
        k: usize,
        out: &mut Vec<Vec<Hit>>,
    ) -> Result<(), RetrievalError> {
        match self.primary.top_k_per_segment(query, segments, k, out) {
            Err(e) => {
                let memory = self.primary.memory().clone();
                self.switch(e, memory)?;
                self.primary.top_k_per_segment(query, segments, k, out)
            }
            ok => ok,
        }
    }

    fn bytes_scored(&self) -> Option<u64> {
        self.primary.bytes_scored()
    }

    fn sync(&mut self, memory: Arc<Memory>) -> Result<(), RetrievalError> {
        let old = self.primary.memory();
        let same_shape = memory.views() == old.views() && memory.dim() == old.dim();
        match self.primary.sync(memory.clone()) {
            // The CPU backend is built over the new memory directly; a memory of another shape
            // is the caller's error, whichever backend runs.
            Err(e) if same_shape => self.switch(e, memory),
            other => other,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::retrieval::conformance;

    /// A backend whose device "fails" after `ok_calls` calls (a test double for the wrapper;
    /// the real GPU failure path is tested with `GpuBackend::lose_device` below).
    struct Failing {
        memory: Arc<Memory>,
        inner: CpuBackend,
        ok_calls: usize,
    }

    impl Failing {
        fn fail(&mut self) -> Result<(), RetrievalError> {
            if self.ok_calls == 0 {
                return Err(RetrievalError::Backend {
                    backend: "test".into(),
                    message: "device lost".into(),
                });
            }
            self.ok_calls -= 1;
            Ok(())
        }
    }

    impl RetrievalBackend for Failing {
        fn name(&self) -> String {
            "failing".into()
        }
        fn memory(&self) -> &Arc<Memory> {
            &self.memory
        }
        fn top_k(
            &mut self,
            q: &[f32],
            s: Scope<'_>,
            k: usize,
            out: &mut Vec<Vec<Hit>>,
        ) -> Result<(), RetrievalError> {
            self.fail()?;
            // A wrong answer if it were ever returned after a failure.
            self.inner.top_k(q, s, k, out)
        }
        fn top_k_per_segment(
            &mut self,
            q: &[f32],
            s: &[Range<u32>],
            k: usize,
            out: &mut Vec<Vec<Hit>>,
        ) -> Result<(), RetrievalError> {
            self.fail()?;
            self.inner.top_k_per_segment(q, s, k, out)
        }
        fn sync(&mut self, memory: Arc<Memory>) -> Result<(), RetrievalError> {
            self.fail()?;
            self.memory = memory.clone();
            self.inner.sync(memory)
        }
    }

    #[test]
    fn fallback_passes_the_conformance_suite_across_a_failure() {
        for ok_calls in [0usize, 3, 40] {
            conformance::run_small(
                &mut |m| {
                    let inner = CpuBackend::new(m.clone(), CpuOptions::default()).unwrap();
                    Box::new(FallbackBackend::new(
                        Box::new(Failing {
                            memory: m,
                            inner,
                            ok_calls,
                        }),
                        CpuOptions::default(),
                    ))
                },
                48,
            );
        }
    }

    #[test]
    fn caller_errors_do_not_fall_back() {
        let case = &conformance::standard_cases()[0];
        let memory = conformance::build(case);
        let inner = CpuBackend::new(memory.clone(), CpuOptions::default()).unwrap();
        let mut b = FallbackBackend::new(
            Box::new(Failing {
                memory: memory.clone(),
                inner,
                ok_calls: 100,
            }),
            CpuOptions::default(),
        );
        let mut out = Vec::new();
        let err = b.top_k(&[0.0; 3], Scope::All, 4, &mut out).unwrap_err();
        assert!(matches!(err, RetrievalError::QueryShape { .. }));
        assert!(b.fell_back().is_none());
        assert_eq!(b.name(), "failing");
    }

    #[test]
    fn cpu_choice_says_so() {
        let memory = conformance::build(&conformance::standard_cases()[0]);
        let s = open_backend(BackendChoice::Cpu, memory, CpuOptions::default()).unwrap();
        assert!(s.reason.starts_with("cpu backend"), "{}", s.reason);
        assert!(s.reason.contains("as requested"));
    }

    #[cfg(feature = "gpu")]
    mod gpu {
        use super::*;
        use crate::retrieval::gpu::{list_adapters, GpuBackend, GpuOptions};
        use crate::retrieval::{candidates_for, naive_top_k};

        #[test]
        fn auto_takes_a_hardware_gpu_only() {
            let memory = conformance::build(&conformance::standard_cases()[0]);
            let adapters = list_adapters();
            let hardware = adapters.iter().any(|a| !a.software);
            let s = open_backend(BackendChoice::Auto, memory, CpuOptions::default()).unwrap();
            if hardware {
                assert!(s.reason.starts_with("gpu backend on"), "{}", s.reason);
                assert!(s.backend.name().starts_with("gpu-"));
            } else {
                assert!(s.reason.starts_with("cpu backend"), "{}", s.reason);
                assert!(
                    s.reason.contains("no hardware GPU") || s.reason.contains("no GPU adapter"),
                    "{}",
                    s.reason
                );
                for a in adapters.iter().filter(|a| a.software) {
                    assert!(
                        s.reason.contains(&a.name),
                        "{} should name {}",
                        s.reason,
                        a.name
                    );
                }
                assert!(s.backend.name().starts_with("cpu-"));
            }
        }

        #[test]
        fn gpu_choice_takes_any_adapter_or_says_why_not() {
            let memory = conformance::build(&conformance::standard_cases()[0]);
            match open_backend(BackendChoice::Gpu, memory, CpuOptions::default()) {
                Ok(s) => {
                    assert!(s.reason.starts_with("gpu backend on"), "{}", s.reason);
                    assert!(s.reason.contains("as requested"));
                }
                Err(e) => {
                    assert!(list_adapters().is_empty(), "an adapter exists but: {e}");
                    assert!(e.to_string().contains("no GPU adapter"), "{e}");
                }
            }
        }

        /// A real device loss in the middle of a run: the wrapped GPU backend's next call fails,
        /// the wrapper switches to the CPU backend and answers correctly from then on.
        #[test]
        fn device_loss_falls_back_to_the_cpu() {
            if list_adapters().is_empty() {
                eprintln!("no wgpu adapter: skipped");
                return;
            }
            let case = &conformance::standard_cases()[1];
            let memory = conformance::build(case);
            let mut gpu = GpuBackend::new(memory.clone(), GpuOptions::default()).unwrap();
            let (q32, q64) = conformance::queries(case, &memory, 2);
            let cd = memory.views() * memory.dim();
            let mut out = Vec::new();
            gpu.top_k(&q32[..cd], Scope::All, 8, &mut out).unwrap();
            gpu.lose_device();
            let mut b = FallbackBackend::new(Box::new(gpu), CpuOptions::default());
            for j in 0..2 {
                let kc = candidates_for(8);
                b.top_k(&q32[j * cd..(j + 1) * cd], Scope::All, kc, &mut out)
                    .unwrap();
                let want = naive_top_k(&memory, &q64[j * cd..(j + 1) * cd], Scope::All, kc);
                conformance::check_answer(
                    &memory,
                    &q64[j * cd..(j + 1) * cd],
                    Scope::All,
                    8,
                    &out[0],
                    &want,
                    "after fall-back",
                );
            }
            let why = b.fell_back().expect("fell back");
            assert!(why.contains("lost"), "{why}");
            assert!(b.name().starts_with("cpu-"));
        }
    }
}
