//! The simulated bimanual PiPER rig on MuJoCo (issue 10).

#![warn(missing_docs)]
// Kinematics and per-arm bookkeeping index parallel fixed-size arrays (joints, axes, sides).
#![allow(clippy::needless_range_loop, clippy::too_many_arguments)]

pub mod camera;
pub mod env;
pub mod expert;
pub mod kin;
pub mod mjcf;
pub mod snapshot;
pub mod task;
pub mod world;

pub use env::{build, PerturbationPlan, SimConfig, SimEnv, SimError, SimRig};
pub use expert::{Expert, ExpertMode, HumanDelays};
pub use task::{PerturbationKind, TaskKind};
pub mod run;
