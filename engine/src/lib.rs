//! AutoIntervene engine: the visual-action memory, retrieval backends, scoring, phase-local
//! windows, the handoff monitor and calibration (`../shared/SPEC.md` sections 1-8).
//!
//! Modules are named after the paper's concepts; each equation lives where its name says:
//!
//! | module | SPEC.md | what |
//! |---|---|---|
//! | [`trajectory`] | 1 | safetensors trajectories and their validation |
//! | [`memory`] | 2 | the visual-action memory and its file |
//! | [`retrieval`] | 3.1-3.2 | min cross-view cosine top-K: backend trait, CPU backend |
//! | [`scoring`] | 3.3-3.6 | per-group action distances, references, risk and support |
//! | [`windows`] | 4 | phase-local retrieval windows |
//! | [`monitor`] | 3.7, 5 | smoothing, decisions, bidirectional authority |
//! | [`replay`] | 6 | the evaluation schedule over recorded steps |
//! | [`calibration`] | 7 | per-mode quantile thresholds |
//! | [`baselines`] | | LazyDAgger and RND-DAgger behind the same monitor trait |
//! | [`config`] | 8 | the TOML configuration |

pub mod baselines;
pub mod calibration;
pub mod compact;
pub mod config;
pub mod memory;
pub mod monitor;
pub mod prefix;
pub mod query;
pub mod replay;
pub mod retrieval;
pub mod scoring;
pub mod synthetic;
pub mod trajectory;
pub mod windows;

pub use config::Config;
pub use memory::{Dtype, Memory};
pub use monitor::{Evaluation, HandoffMonitor, Mode, Monitor, Reason, Thresholds};
pub use query::Query;
pub use retrieval::{BackendChoice, CpuBackend, CpuOptions, RetrievalBackend};
pub use trajectory::Trajectory;
