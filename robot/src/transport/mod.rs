//! Transports: anything that sends and receives CAN frames, behind [`CanTransport`].
//!
//! * [`socketcan::SocketCanTransport`]: a Linux SocketCAN interface (one per arm pair / side).
//! * [`bus::VirtualBus`]: an in-process bus for the simulator and the tests.
//! * [`candump::CandumpReplay`]: a `candump -L` log played back; [`candump::CandumpWriter`]
//!   records one.
//!
//! Adding a transport is one file: implement [`CanTransport`] and the driver, the rig and the
//! `piper` commands run over it unchanged.

pub mod bus;
pub mod candump;
#[cfg(target_os = "linux")]
pub mod socketcan;

use crate::frame::{CanFrame, TimedFrame};
use std::time::Duration;

/// Why a transport could not send or receive.
#[derive(Debug, thiserror::Error)]
pub enum TransportError {
    /// An operating-system error on an interface.
    #[error("CAN interface {iface}: {cause}")]
    Io {
        /// The interface (or file) name.
        iface: String,
        /// The OS error.
        cause: std::io::Error,
    },
    /// The controller went bus-off (too many errors); frames are no longer sent or received
    /// until the interface restarts (`ip link set IFACE type can restart-ms 100`).
    #[error("CAN interface {iface} is bus-off")]
    BusOff {
        /// The interface.
        iface: String,
    },
    /// The other end is gone (the in-process bus was dropped).
    #[error("transport {name} is closed")]
    Closed {
        /// The transport's name.
        name: String,
    },
    /// A frame the transport cannot carry (CAN FD, an oversize frame).
    #[error("transport {name} cannot carry frame {frame}: {reason}")]
    Unsupported {
        /// The transport's name.
        name: String,
        /// The frame, in candump form.
        frame: String,
        /// Why.
        reason: &'static str,
    },
    /// A log line that is not a `candump -L` record.
    #[error(transparent)]
    Log(#[from] candump::CandumpError),
}

/// Send and receive classic CAN frames. One transport is one bus: for the PiPER rig, one side's
/// leader and follower arm.
///
/// Received frames are timestamped on the transport's clock ([`crate::clock::Clock`]). A
/// transport does not hear its own frames (as piper_sdk opens SocketCAN with
/// `receive_own_messages=False`).
pub trait CanTransport: Send {
    /// A name for messages and logs (the interface name for SocketCAN).
    fn name(&self) -> &str;

    /// Queue one frame for the bus.
    fn send(&mut self, frame: &CanFrame) -> Result<(), TransportError>;

    /// The next received frame, if one is waiting; never blocks.
    fn try_recv(&mut self) -> Result<Option<TimedFrame>, TransportError>;

    /// The next received frame, waiting up to `timeout` for one.
    fn recv_timeout(&mut self, timeout: Duration) -> Result<Option<TimedFrame>, TransportError>;
}

impl<T: CanTransport + ?Sized> CanTransport for Box<T> {
    fn name(&self) -> &str {
        (**self).name()
    }
    fn send(&mut self, frame: &CanFrame) -> Result<(), TransportError> {
        (**self).send(frame)
    }
    fn try_recv(&mut self) -> Result<Option<TimedFrame>, TransportError> {
        (**self).try_recv()
    }
    fn recv_timeout(&mut self, timeout: Duration) -> Result<Option<TimedFrame>, TransportError> {
        (**self).recv_timeout(timeout)
    }
}
