//! Linux SocketCAN through the `socketcan` crate: one interface per side of the rig (leader and
//! follower of that side on it), opened as piper_sdk opens it (raw socket, no kernel filters,
//! own frames not received), plus bus-off detection through error frames, which piper_sdk lacks.

use super::{CanTransport, TransportError};
use crate::clock::Clock;
use crate::frame::{CanFrame, TimedFrame};
use socketcan::{
    CanError, CanSocket, EmbeddedFrame, ErrorCause, ExtendedId, Id, Socket, SocketOptions,
    StandardId,
};
use std::sync::Arc;
use std::time::Duration;

/// A SocketCAN interface such as `can_left`. The interface must be up at 1 Mbit/s
/// (`ip link set can_left up type can bitrate 1000000`).
pub struct SocketCanTransport {
    iface: String,
    socket: CanSocket,
    clock: Arc<dyn Clock>,
}

impl SocketCanTransport {
    /// Open `iface`; received frames are stamped with `clock`.
    pub fn open(iface: &str, clock: Arc<dyn Clock>) -> Result<Self, TransportError> {
        let io = |source| TransportError::Io {
            iface: iface.to_string(),
            cause: source,
        };
        let socket = CanSocket::open(iface).map_err(io)?;
        // Error frames carry bus-off and controller state; data frames of every id are wanted.
        socket.set_error_filter_accept_all().map_err(io)?;
        socket.set_recv_own_msgs(false).map_err(io)?;
        Ok(SocketCanTransport {
            iface: iface.to_string(),
            socket,
            clock,
        })
    }

    fn io(&self, source: std::io::Error) -> TransportError {
        TransportError::Io {
            iface: self.iface.clone(),
            cause: source,
        }
    }

    fn convert(&self, f: socketcan::CanFrame) -> Result<Option<TimedFrame>, TransportError> {
        let time = self.clock.now();
        let (id, extended) = match f.id() {
            Id::Standard(s) => (u32::from(s.as_raw()), false),
            Id::Extended(e) => (e.as_raw(), true),
        };
        let frame = match f {
            socketcan::CanFrame::Data(d) => CanFrame::with_flags(id, extended, false, d.data()),
            socketcan::CanFrame::Remote(r) => {
                CanFrame::with_flags(id, extended, true, &[0u8; 8][..r.dlc().min(8)])
            }
            socketcan::CanFrame::Error(e) => {
                let err = CanError::from(e);
                if err.causes().any(|c| matches!(c, ErrorCause::BusOff)) {
                    return Err(TransportError::BusOff {
                        iface: self.iface.clone(),
                    });
                }
                tracing::warn!(iface = %self.iface, "CAN error frame: {err}");
                return Ok(None);
            }
        };
        let frame = frame.map_err(|e| TransportError::Unsupported {
            name: self.iface.clone(),
            frame: format!("{id:X}"),
            reason: if matches!(e, crate::frame::FrameError::TooLong { .. }) {
                "more than 8 bytes"
            } else {
                "id out of range"
            },
        })?;
        Ok(Some(TimedFrame { time, frame }))
    }
}

fn would_block(e: &std::io::Error) -> bool {
    matches!(
        e.kind(),
        std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
    )
}

impl CanTransport for SocketCanTransport {
    fn name(&self) -> &str {
        &self.iface
    }

    fn send(&mut self, frame: &CanFrame) -> Result<(), TransportError> {
        let id: Id = if frame.is_extended() {
            ExtendedId::new(frame.id()).map(Id::Extended)
        } else {
            u16::try_from(frame.id())
                .ok()
                .and_then(StandardId::new)
                .map(Id::Standard)
        }
        .ok_or_else(|| TransportError::Unsupported {
            name: self.iface.clone(),
            frame: frame.to_string(),
            reason: "id out of range",
        })?;
        let f = if frame.is_remote() {
            socketcan::CanFrame::new_remote(id, frame.len())
        } else {
            socketcan::CanFrame::new(id, frame.data())
        }
        .ok_or_else(|| TransportError::Unsupported {
            name: self.iface.clone(),
            frame: frame.to_string(),
            reason: "not a classic CAN frame",
        })?;
        self.socket.write_frame(&f).map_err(|e| self.io(e))
    }

    fn try_recv(&mut self) -> Result<Option<TimedFrame>, TransportError> {
        self.socket.set_nonblocking(true).map_err(|e| self.io(e))?;
        let r = self.socket.read_frame();
        self.socket.set_nonblocking(false).map_err(|e| self.io(e))?;
        match r {
            Ok(f) => self.convert(f),
            Err(e) if would_block(&e) => Ok(None),
            Err(e) => Err(self.io(e)),
        }
    }

    fn recv_timeout(&mut self, timeout: Duration) -> Result<Option<TimedFrame>, TransportError> {
        match self
            .socket
            .read_frame_timeout(timeout.max(Duration::from_micros(1)))
        {
            Ok(f) => self.convert(f),
            Err(e) if would_block(&e) => Ok(None),
            Err(e) => Err(self.io(e)),
        }
    }
}
