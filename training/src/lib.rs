//! Training the three policy heads of AutoIntervene from recordings: ACT-style chunk
//! regression, Diffusion Policy and Flow Matching, each with its own visual encoder whose pooled
//! per-camera features are the embeddings the monitor compares.
//!
//! [`train`] reads an `autointervene adapt plan` manifest (demonstrations and intervention
//! segments with per-example sampling weights), decodes its recordings ([`data`]), draws every
//! batch from the manifest's weights ([`sampler`]), runs the networks in PyTorch
//! (`scripts/train_policy.py`, embedded, run by the Python given in the options) and writes an
//! ordinary policy package (`policy.toml` + TorchScript and ONNX networks, [`package`]) that
//! [`policy_adapters::Policy::load`] validates; the run's log, weights, loss curve
//! ([`plot`]) and summary go to `PKG/training/`. ARCHITECTURE.md says why the networks run in
//! Python torch rather than in `tch`.

#![warn(missing_docs)]

pub mod config;
pub mod data;
pub mod error;
pub mod package;
pub mod plot;
pub mod run;
pub mod sampler;

pub use config::{Architecture, Backbone, HeadKind, NetworkSize, TrainOptions};
pub use error::TrainError;
pub use run::{train, Event, Report};

/// Dimension of the actions: per side six joint angles and the gripper width.
pub const ACTION_DIM: usize = 14;
