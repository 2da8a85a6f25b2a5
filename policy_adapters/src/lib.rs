//! Policy adapters: a deployed policy turns an observation (camera images and the 28-dim state)
//! into per-view embeddings (the policy's own encoder output, which the monitor compares against
//! memory) and an `H`-step action chunk.
//!
//! Two seams keep heads and runtimes apart:
//! - [`Network`]: named tensors in, named tensors out; runtimes [`network::ort`] (ONNX Runtime)
//!   and, with cargo feature `tch`, `network::tch` (libtorch, TorchScript);
//! - [`Head`]: preprocessed observation -> (embeddings, normalised chunk) over bound networks;
//!   [`heads::act`], [`heads::diffusion`] (DDPM / DDIM) and [`heads::flow_matching`] (Euler,
//!   midpoint, Heun).
//!
//! A [`Policy`] is a package on disk (`policy.toml` plus model files, see the crate README)
//! loaded and validated; it implements [`PolicyAdapter`], which the intervention loop calls.
//! Plain data crosses out of this crate: embeddings `[C][D]` and chunks `[H][A]` as f32.

pub mod adapter;
pub mod bench;
pub mod error;
pub mod heads;
pub mod io;
pub mod network;
pub mod noise;
pub mod observation;
pub mod package;
pub mod preprocess;
pub mod schedule;

pub use adapter::{LoadOptions, Policy, PolicyAdapter};
pub use error::{PolicyError, Result};
pub use heads::Head;
pub use network::{Device, Network, RuntimeKind};
pub use observation::{Observation, Proposal};
pub use preprocess::Pixels;

/// Dimension of the robot state: 14 joint-and-gripper positions, then 14 measured torques.
pub const STATE_DIM: usize = 28;
