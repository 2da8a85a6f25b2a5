//! The arm's firmware version (0x4AF reply) and the wire behaviour that depends on it
//! (piper_protocol.md §9).

use super::mit::MitFormat;
use serde::{Deserialize, Serialize};
use std::fmt;

/// A main-controller software version such as `S-V1.8-6` (major 1, minor 8, build 6).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub struct FirmwareVersion {
    /// The number after `S-V`.
    pub major: u8,
    /// The number after the dot.
    pub minor: u8,
    /// The number after the dash.
    pub build: u8,
}

/// Why a firmware string could not be read.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum FirmwareError {
    /// The text is not of the form `S-V<major>.<minor>-<build>`.
    #[error("firmware version {text:?} is not of the form S-V<major>.<minor>-<build>")]
    BadFormat {
        /// The text that was read.
        text: String,
    },
    /// The reply bytes contain no `S-V` marker.
    #[error("firmware reply ({len} bytes) contains no \"S-V\" version marker")]
    NoMarker {
        /// How many reply bytes were collected.
        len: usize,
    },
    /// Two different versions were found in one reply window (two arms answered and disagree).
    #[error("firmware replies disagree: {first} and {second}")]
    Disagree {
        /// The first version found.
        first: FirmwareVersion,
        /// A different one found later.
        second: FirmwareVersion,
    },
}

impl FirmwareVersion {
    /// A version from its three numbers.
    pub const fn new(major: u8, minor: u8, build: u8) -> Self {
        FirmwareVersion {
            major,
            minor,
            build,
        }
    }

    /// Parse `S-V1.8-6` (trailing NULs and spaces are ignored).
    pub fn parse(text: &str) -> Result<Self, FirmwareError> {
        let bad = || FirmwareError::BadFormat {
            text: text.to_string(),
        };
        let t = text.trim_end_matches(['\0', ' ']);
        let rest = t.strip_prefix("S-V").ok_or_else(bad)?;
        let (major, rest) = rest.split_once('.').ok_or_else(bad)?;
        let (minor, build) = rest.split_once('-').ok_or_else(bad)?;
        let num = |s: &str| -> Result<u8, FirmwareError> {
            if s.is_empty() || !s.bytes().all(|b| b.is_ascii_digit()) {
                return Err(bad());
            }
            s.parse().map_err(|_| bad())
        };
        Ok(FirmwareVersion::new(num(major)?, num(minor)?, num(build)?))
    }

    /// Find every `S-V` version in a 0x4AF reply blob, as piper_sdk does (the 8 bytes from the
    /// marker on), and return it; two different versions in one blob are an error.
    pub fn from_reply(blob: &[u8]) -> Result<Self, FirmwareError> {
        let mut found: Option<FirmwareVersion> = None;
        let mut i = 0;
        while i + 3 <= blob.len() {
            if &blob[i..i + 3] == b"S-V" {
                // The version field is 8 bytes from the marker (piper_sdk reads 8 bytes;
                // pyAgxArm's layout gives the field as [60:68], followed by the date).
                let end = (i + 8).min(blob.len());
                let text = String::from_utf8_lossy(&blob[i..end]).into_owned();
                let v = Self::parse(&text)?;
                match found {
                    Some(prev) if prev != v => {
                        return Err(FirmwareError::Disagree {
                            first: prev,
                            second: v,
                        })
                    }
                    _ => found = Some(v),
                }
                i = end;
            } else {
                i += 1;
            }
        }
        found.ok_or(FirmwareError::NoMarker { len: blob.len() })
    }

    /// Per-joint MIT frames exist (V1.5-2 and later).
    pub fn supports_mit(self) -> bool {
        self >= FirmwareVersion::new(1, 5, 2)
    }

    /// The MIT frame layout this firmware expects.
    pub fn mit_format(self) -> MitFormat {
        if self >= FirmwareVersion::new(1, 8, 8) {
            MitFormat::V188
        } else {
            MitFormat::Legacy
        }
    }

    /// The 0x151 B1 code for MIT mode: 0x04, or 0x06 from S-V1.8-8 on.
    pub fn mit_move_mode(self) -> super::MoveMode {
        match self.mit_format() {
            MitFormat::Legacy => super::MoveMode::Mit,
            MitFormat::V188 => super::MoveMode::MitV188,
        }
    }

    /// Before V1.7-3 joints 1, 2, 4 and 6 run with reversed sign in MIT mode (piper_control's
    /// flip map). The crate refuses MIT-based features on such firmware rather than guess.
    pub fn mit_sign_flipped(self) -> bool {
        self < FirmwareVersion::new(1, 7, 3)
    }

    /// Whether the crate drives MIT mode on this firmware: supported by the arm, and not one of
    /// the sign-flipped versions.
    pub fn mit_usable(self) -> bool {
        self.supports_mit() && !self.mit_sign_flipped()
    }

    /// Factor from a desired joint torque to the MIT torque field: up to S-V1.8-2 joints 1..3
    /// execute 4x the commanded value (so 0.25); from S-V1.8-3 the controller applies the gear
    /// factor and joints 4..6 are divided by c = 0.813252 (pyAgxArm). `joint` is 1..=6.
    pub fn mit_torque_factor(self, joint: u8) -> f64 {
        let early = self <= FirmwareVersion::new(1, 8, 2);
        match (early, joint) {
            (true, 1..=3) => 0.25,
            (true, _) => 1.0,
            (false, 1..=3) => 1.0,
            (false, _) => 1.0 / 0.813_252,
        }
    }

    /// Factor from piper_sdk's high-speed "effort" (current x 1.18125 for J1..3, x 0.95844 for
    /// J4..6, in 0.001 N·m) to joint torque: x4 on J1..3 up to S-V1.8-2 (AgileX Q&A after PR
    /// #105), x1 otherwise. `joint` is 1..=6.
    pub fn feedback_torque_factor(self, joint: u8) -> f64 {
        if self <= FirmwareVersion::new(1, 8, 2) && (1..=3).contains(&joint) {
            4.0
        } else {
            1.0
        }
    }

    /// The leader "move to home" request 0x191 exists (V1.7-4 and later).
    pub fn supports_leader_home(self) -> bool {
        self >= FirmwareVersion::new(1, 7, 4)
    }
}

impl fmt::Display for FirmwareVersion {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "S-V{}.{}-{}", self.major, self.minor, self.build)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_and_orders_versions() {
        let v = FirmwareVersion::parse("S-V1.8-6").unwrap();
        assert_eq!(v, FirmwareVersion::new(1, 8, 6));
        assert!(v > FirmwareVersion::new(1, 7, 10));
        assert!(v < FirmwareVersion::new(1, 8, 8));
        assert!(FirmwareVersion::parse("S-V1.x-6").is_err());
        assert!(FirmwareVersion::parse("H-V1.2-1").is_err());
    }

    #[test]
    fn finds_the_version_in_a_split_reply() {
        // piper_protocol.md §13.2: "xxS-V1.8" + "-6\0\0\0\0\0\0" -> S-V1.8-6.
        let mut blob = b"xxS-V1.8".to_vec();
        blob.extend_from_slice(b"-6\0\0\0\0\0\0");
        assert_eq!(
            FirmwareVersion::from_reply(&blob).unwrap(),
            FirmwareVersion::new(1, 8, 6)
        );
        assert_eq!(
            FirmwareVersion::from_reply(b"H-V1.2-1"),
            Err(FirmwareError::NoMarker { len: 8 })
        );
    }

    #[test]
    fn gates_follow_the_firmware_table() {
        let old = FirmwareVersion::new(1, 5, 1);
        assert!(!old.supports_mit());
        let flipped = FirmwareVersion::new(1, 7, 2);
        assert!(flipped.supports_mit() && !flipped.mit_usable());
        let v186 = FirmwareVersion::new(1, 8, 6);
        assert_eq!(v186.mit_format(), MitFormat::Legacy);
        assert_eq!(v186.mit_move_mode().to_u8(), 0x04);
        let v188 = FirmwareVersion::new(1, 8, 8);
        assert_eq!(v188.mit_format(), MitFormat::V188);
        assert_eq!(v188.mit_move_mode().to_u8(), 0x06);
        assert_eq!(FirmwareVersion::new(1, 8, 2).mit_torque_factor(2), 0.25);
        assert_eq!(FirmwareVersion::new(1, 8, 2).feedback_torque_factor(1), 4.0);
        assert_eq!(v186.feedback_torque_factor(1), 1.0);
    }
}
