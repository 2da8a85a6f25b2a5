//! Robot IO for AgileX PiPER arms (issue 5): the CAN protocol as typed messages, transports
//! behind one trait, an arm driver, the bimanual leader-follower rig with authority transfer,
//! and the safety layer every motion command passes through.
//!
//! Layers, lowest first: [`frame`] (a CAN frame), [`protocol`] (PiPER messages, encode/decode),
//! [`transport`] ([`transport::CanTransport`]: SocketCAN, in-process bus, candump logs),
//! [`sim_arm`] (simulated arms that answer like the firmware), [`driver`] (one arm),
//! [`safety`] (limits, watchdog), [`rig`] ([`rig::Rig`]: the four-arm bimanual rig).
//! Nothing here knows of `engine` or `policy_adapters`: plain data crosses (the 28-dim state,
//! `[14]` f32 commands).

#![warn(missing_docs)]

pub mod camera;
pub mod clock;
pub mod driver;
pub mod environment;
pub mod frame;
pub mod jsonl;
pub mod kinematics;
pub mod operator;
pub mod protocol;
pub mod rig;
pub mod safety;
#[doc(hidden)]
pub mod secs;
pub mod sim_arm;

pub use frame::{CanFrame, FrameError, TimedFrame};
pub mod transport;
