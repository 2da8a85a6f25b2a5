//! Classic CAN 2.0 frames as the rest of the crate sees them, independent of any transport.
//!
//! A [`CanFrame`] carries what the bus carried: the identifier, whether it is a 29-bit extended
//! identifier, whether it is a remote (RTR) frame, and 0..=8 data bytes. The PiPER protocol only
//! ever uses standard 11-bit identifiers and 8 data bytes; a frame that breaks either rule still
//! exists here so that the decoder can name what is wrong with it.

use serde::{Deserialize, Serialize};
use std::fmt;
use std::time::Duration;

/// The largest standard (11-bit) CAN identifier.
pub const MAX_STANDARD_ID: u32 = 0x7FF;
/// The largest extended (29-bit) CAN identifier.
pub const MAX_EXTENDED_ID: u32 = 0x1FFF_FFFF;

/// Why a [`CanFrame`] could not be built.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum FrameError {
    /// The identifier does not fit the 11 or 29 bits its kind allows.
    #[error("CAN id 0x{id:X} does not fit a {} identifier (max 0x{max:X})", if *.extended { "29-bit extended" } else { "11-bit standard" })]
    IdOutOfRange {
        /// The identifier that was given.
        id: u32,
        /// Whether it was meant as an extended identifier.
        extended: bool,
        /// The largest identifier of that kind.
        max: u32,
    },
    /// More than 8 data bytes for a classic CAN frame.
    #[error("a classic CAN frame carries at most 8 data bytes, got {len}")]
    TooLong {
        /// The number of bytes that was given.
        len: usize,
    },
}

/// One classic CAN frame: identifier, flags and up to 8 data bytes.
#[derive(Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct CanFrame {
    id: u32,
    extended: bool,
    remote: bool,
    len: u8,
    data: [u8; 8],
}

impl CanFrame {
    /// A standard-identifier data frame with the given payload (0..=8 bytes).
    pub fn new(id: u32, data: &[u8]) -> Result<Self, FrameError> {
        Self::with_flags(id, false, false, data)
    }

    /// A standard-identifier data frame with exactly 8 bytes, the form every PiPER frame takes.
    /// Panics only if `id` is not an 11-bit identifier, which for the crate's own constant IDs is
    /// an internal invariant.
    pub(crate) fn std8(id: u16, data: [u8; 8]) -> Self {
        assert!(u32::from(id) <= MAX_STANDARD_ID, "PiPER ids are 11-bit");
        CanFrame {
            id: u32::from(id),
            extended: false,
            remote: false,
            len: 8,
            data,
        }
    }

    /// A frame with every flag spelled out. `remote` frames keep `data.len()` as their DLC and
    /// carry no payload bytes.
    pub fn with_flags(
        id: u32,
        extended: bool,
        remote: bool,
        data: &[u8],
    ) -> Result<Self, FrameError> {
        let max = if extended {
            MAX_EXTENDED_ID
        } else {
            MAX_STANDARD_ID
        };
        if id > max {
            return Err(FrameError::IdOutOfRange { id, extended, max });
        }
        if data.len() > 8 {
            return Err(FrameError::TooLong { len: data.len() });
        }
        let mut buf = [0u8; 8];
        if !remote {
            buf[..data.len()].copy_from_slice(data);
        }
        Ok(CanFrame {
            id,
            extended,
            remote,
            len: data.len() as u8,
            data: buf,
        })
    }

    /// The identifier (11 or 29 bits, see [`CanFrame::is_extended`]).
    pub fn id(&self) -> u32 {
        self.id
    }

    /// Whether the identifier is a 29-bit extended one.
    pub fn is_extended(&self) -> bool {
        self.extended
    }

    /// Whether this is a remote-transmission-request frame (no payload).
    pub fn is_remote(&self) -> bool {
        self.remote
    }

    /// The data length code (number of payload bytes, 0..=8).
    pub fn len(&self) -> usize {
        usize::from(self.len)
    }

    /// Whether the frame carries no data bytes.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The payload bytes (empty for a remote frame).
    pub fn data(&self) -> &[u8] {
        if self.remote {
            &[]
        } else {
            &self.data[..usize::from(self.len)]
        }
    }

    /// The payload as 8 bytes, zero-padded past the DLC.
    pub fn data8(&self) -> [u8; 8] {
        self.data
    }
}

impl fmt::Debug for CanFrame {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        fmt::Display::fmt(self, f)
    }
}

impl fmt::Display for CanFrame {
    /// `candump`'s compact form: `2A5#0000271000004E20`, `12345678#..` for extended, `123#R` for
    /// remote frames.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.extended {
            write!(f, "{:08X}#", self.id)?;
        } else {
            write!(f, "{:03X}#", self.id)?;
        }
        if self.remote {
            write!(f, "R")?;
            if self.len > 0 {
                write!(f, "{}", self.len)?;
            }
            return Ok(());
        }
        for b in self.data() {
            write!(f, "{b:02X}")?;
        }
        Ok(())
    }
}

/// A frame with the time it was received (or, for a log, recorded), on the transport's clock.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TimedFrame {
    /// Time since the clock's epoch (see [`crate::clock::Clock`]).
    pub time: Duration,
    /// The frame.
    pub frame: CanFrame,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn display_matches_candump_compact_form() {
        let f = CanFrame::new(0x2A5, &[0, 0, 0x27, 0x10, 0, 0, 0x4E, 0x20]).unwrap();
        assert_eq!(f.to_string(), "2A5#0000271000004E20");
        let e = CanFrame::with_flags(0x1234_5678, true, false, &[1]).unwrap();
        assert_eq!(e.to_string(), "12345678#01");
        let r = CanFrame::with_flags(0x123, false, true, &[0; 4]).unwrap();
        assert_eq!(r.to_string(), "123#R4");
        assert!(r.data().is_empty());
    }

    #[test]
    fn refuses_ids_and_lengths_that_do_not_fit() {
        assert_eq!(
            CanFrame::new(0x800, &[]),
            Err(FrameError::IdOutOfRange {
                id: 0x800,
                extended: false,
                max: 0x7FF
            })
        );
        assert_eq!(
            CanFrame::new(0x100, &[0; 9]),
            Err(FrameError::TooLong { len: 9 })
        );
    }
}
