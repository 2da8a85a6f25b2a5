//! The per-joint MIT frame (0x15A..0x15F): five quantised fields and, on firmware up to
//! S-V1.8-7, a 4-bit XOR checksum.
//!
//! Quantisation reproduces piper_sdk's `FloatToUint` bit for bit (f64,
//! `((x - min) * (2^bits - 1)) / (max - min)`, truncated toward zero), but every input is first
//! clamped into its range: piper_sdk wraps out-of-range velocity, gains and torque silently
//! (t = 10 N·m goes out as about -6.1 N·m); this codec never does.

use serde::{Deserialize, Serialize};

/// Which MIT frame layout the arm's firmware expects.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MitFormat {
    /// Firmware before S-V1.8-8 (what piper_sdk 0.6.2 implements): 8-bit torque over
    /// [-8, 8] N·m and a 4-bit XOR checksum in the low nibble of B7.
    #[default]
    Legacy,
    /// Firmware S-V1.8-8 and later (pyAgxArm's v188 driver): 12-bit torque over [-16, 16] N·m
    /// and no checksum.
    V188,
}

/// A quantised field: its bit width and range.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Quant {
    /// Width of the raw field in bits.
    pub bits: u32,
    /// Value of raw 0.
    pub min: f64,
    /// Value of the largest raw code.
    pub max: f64,
}

impl Quant {
    /// The largest raw code, `2^bits - 1`.
    pub fn top(&self) -> u32 {
        (1u32 << self.bits) - 1
    }

    /// Clamp `x` into range and quantise it exactly as piper_sdk's `FloatToUint` does.
    /// `x` must be finite (the caller checks).
    pub fn encode(&self, x: f64) -> u32 {
        let x = x.clamp(self.min, self.max);
        let raw = ((x - self.min) * f64::from(self.top())) / (self.max - self.min);
        // x is clamped, so raw lies in [0, top]; the cast truncates toward zero as Python's int().
        (raw as u32).min(self.top())
    }

    /// The value a raw code stands for. The sender truncates, so code `r` covers the cell
    /// `[min + r q, min + (r+1) q)` with `q = span / top`; this returns the cell's centre (the
    /// unbiased estimate, and the value that encodes back to `r`), except that code 0 is `min`
    /// and the top code is `max`, the only values that map there exactly.
    pub fn decode(&self, raw: u32) -> f64 {
        let top = self.top();
        if raw == 0 {
            self.min
        } else if raw >= top {
            self.max
        } else {
            (f64::from(raw) + 0.5) * (self.max - self.min) / f64::from(top) + self.min
        }
    }
}

/// Position reference, rad.
pub const POS: Quant = Quant {
    bits: 16,
    min: -12.5,
    max: 12.5,
};
/// Velocity reference, rad/s.
pub const VEL: Quant = Quant {
    bits: 12,
    min: -45.0,
    max: 45.0,
};
/// Stiffness gain.
pub const KP: Quant = Quant {
    bits: 12,
    min: 0.0,
    max: 500.0,
};
/// Damping gain.
pub const KD: Quant = Quant {
    bits: 12,
    min: -5.0,
    max: 5.0,
};
/// Feed-forward torque on legacy firmware, N·m (piper_sdk PR #57 changed this from ±18 to ±8).
pub const TORQUE_LEGACY: Quant = Quant {
    bits: 8,
    min: -8.0,
    max: 8.0,
};
/// Feed-forward torque on firmware >= S-V1.8-8, N·m.
pub const TORQUE_V188: Quant = Quant {
    bits: 12,
    min: -16.0,
    max: 16.0,
};

impl MitFormat {
    /// The torque field's quantisation for this layout.
    pub fn torque(self) -> Quant {
        match self {
            MitFormat::Legacy => TORQUE_LEGACY,
            MitFormat::V188 => TORQUE_V188,
        }
    }
}

/// The five raw codes of one MIT frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MitRaw {
    /// Position code (16 bits).
    pub p: u32,
    /// Velocity code (12 bits).
    pub v: u32,
    /// Stiffness code (12 bits).
    pub kp: u32,
    /// Damping code (12 bits).
    pub kd: u32,
    /// Torque code (8 or 12 bits).
    pub t: u32,
}

/// The legacy checksum: XOR of B0..B6, low nibble.
pub fn checksum(b: &[u8; 8]) -> u8 {
    (b[0] ^ b[1] ^ b[2] ^ b[3] ^ b[4] ^ b[5] ^ b[6]) & 0x0F
}

/// Pack raw codes into 8 bytes (the legacy layout computes and appends its checksum).
pub fn pack(r: MitRaw, format: MitFormat) -> [u8; 8] {
    let mut b = [0u8; 8];
    b[0] = (r.p >> 8) as u8;
    b[1] = r.p as u8;
    b[2] = (r.v >> 4) as u8;
    b[3] = (((r.v & 0xF) << 4) | ((r.kp >> 8) & 0xF)) as u8;
    b[4] = r.kp as u8;
    b[5] = (r.kd >> 4) as u8;
    match format {
        MitFormat::Legacy => {
            b[6] = (((r.kd & 0xF) << 4) | ((r.t >> 4) & 0xF)) as u8;
            b[7] = ((r.t & 0xF) << 4) as u8;
            b[7] |= checksum(&b);
        }
        MitFormat::V188 => {
            b[6] = (((r.kd & 0xF) << 4) | ((r.t >> 8) & 0xF)) as u8;
            b[7] = r.t as u8;
        }
    }
    b
}

/// Unpack the raw codes; for the legacy layout also return the (received, computed) checksum.
pub fn unpack(b: &[u8; 8], format: MitFormat) -> (MitRaw, Option<(u8, u8)>) {
    let p = (u32::from(b[0]) << 8) | u32::from(b[1]);
    let v = (u32::from(b[2]) << 4) | (u32::from(b[3]) >> 4);
    let kp = ((u32::from(b[3]) & 0xF) << 8) | u32::from(b[4]);
    let kd = (u32::from(b[5]) << 4) | (u32::from(b[6]) >> 4);
    match format {
        MitFormat::Legacy => {
            let t = ((u32::from(b[6]) & 0xF) << 4) | (u32::from(b[7]) >> 4);
            (MitRaw { p, v, kp, kd, t }, Some((b[7] & 0x0F, checksum(b))))
        }
        MitFormat::V188 => {
            let t = ((u32::from(b[6]) & 0xF) << 8) | u32::from(b[7]);
            (MitRaw { p, v, kp, kd, t }, None)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zero_codes_match_the_reference_table() {
        // piper_protocol.md §3.8: raw for x = 0.
        assert_eq!(POS.encode(0.0), 32767);
        assert_eq!(VEL.encode(0.0), 2047);
        assert_eq!(KP.encode(0.0), 0);
        assert_eq!(KD.encode(0.0), 2047);
        assert_eq!(TORQUE_LEGACY.encode(0.0), 127);
    }

    #[test]
    fn reference_vector_six_by_hand() {
        // JointMitCtrl(1, 0.5, 0.0, 10.0, 0.8, 1.0): p = 34078, v = 2047, kp = 81, kd = 2375,
        // t = 143, crc = 9 -> 85 1E 7F F0 51 94 78 F9 (piper_protocol.md §13.1 #6).
        let r = MitRaw {
            p: POS.encode(0.5),
            v: VEL.encode(0.0),
            kp: KP.encode(10.0),
            kd: KD.encode(0.8),
            t: TORQUE_LEGACY.encode(1.0),
        };
        assert_eq!(
            r,
            MitRaw {
                p: 34078,
                v: 2047,
                kp: 81,
                kd: 2375,
                t: 143
            }
        );
        assert_eq!(
            pack(r, MitFormat::Legacy),
            [0x85, 0x1E, 0x7F, 0xF0, 0x51, 0x94, 0x78, 0xF9]
        );
    }

    #[test]
    fn v188_vector_by_hand() {
        // §13.3: t = int((1+16)*4095/32) = 2175 -> 85 1E 7F F0 51 94 78 7F.
        let r = MitRaw {
            p: POS.encode(0.5),
            v: VEL.encode(0.0),
            kp: KP.encode(10.0),
            kd: KD.encode(0.8),
            t: TORQUE_V188.encode(1.0),
        };
        assert_eq!(r.t, 2175);
        assert_eq!(
            pack(r, MitFormat::V188),
            [0x85, 0x1E, 0x7F, 0xF0, 0x51, 0x94, 0x78, 0x7F]
        );
    }

    #[test]
    fn out_of_range_clamps_instead_of_wrapping() {
        // piper_sdk sends t = 10 as raw 0x1E (about -6.1 N·m); clamped it is the top code.
        assert_eq!(TORQUE_LEGACY.encode(10.0), 255);
        assert_eq!(VEL.encode(50.0), 4095);
        assert_eq!(KP.encode(-1.0), 0);
        assert_eq!(POS.encode(-13.0), 0);
    }

    #[test]
    fn every_code_decodes_to_a_value_that_encodes_back() {
        for q in [POS, VEL, KP, KD, TORQUE_LEGACY, TORQUE_V188] {
            for raw in 0..=q.top() {
                assert_eq!(q.encode(q.decode(raw)), raw, "{q:?} code {raw}");
            }
        }
    }
}
