//! Cameras as the intervention loop sees them: a set of `C` RGB cameras, in the policy
//! package's camera order, each delivering timestamped frames. Real rigs capture over V4L2,
//! the simulator renders, and a recording replays; the runtime cannot tell them apart.
//!
//! A [`CameraSource`] is polled by the control thread once per policy step (30 Hz). Capture
//! itself (a device's read loop, a renderer) may run elsewhere; `capture` only hands over the
//! newest complete frame of each camera and never waits for the next one on real hardware.
//!
//! Submodules: [`decode`] (YUYV and Motion-JPEG to RGB), [`capture`] (one capture thread per
//! camera into a latest-frame slot, behind any [`capture::FrameGrabber`]) and, on Linux,
//! [`v4l2`] (`V4l2Cameras`: UVC/V4L2 devices by path, and `list_devices` for `/dev/video*`).

pub mod capture;
pub mod decode;
#[cfg(target_os = "linux")]
pub mod v4l2;

use std::time::Duration;

/// One RGB frame: `height x width x 3` bytes, row-major, interleaved, row 0 at the top.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Frame {
    /// When the image was exposed (or rendered), on the rig's clock.
    pub time: Duration,
    /// Frame counter of this camera (increments with every new image).
    pub seq: u64,
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// `[height][width][3]` RGB bytes.
    pub rgb: Vec<u8>,
}

impl Frame {
    /// A black frame of the given size.
    pub fn black(width: usize, height: usize) -> Self {
        Frame {
            time: Duration::ZERO,
            seq: 0,
            width,
            height,
            rgb: vec![0; width * height * 3],
        }
    }

    /// Checks that the buffer holds exactly `height * width * 3` bytes.
    pub fn check(&self) -> Result<(), CameraError> {
        let want = self.width * self.height * 3;
        if self.rgb.len() != want || want == 0 {
            return Err(CameraError::BadFrame {
                reason: format!(
                    "{}x{} frame holds {} bytes, expected {want}",
                    self.width,
                    self.height,
                    self.rgb.len()
                ),
            });
        }
        Ok(())
    }
}

/// Why a camera could not deliver.
#[derive(Debug, thiserror::Error)]
pub enum CameraError {
    /// The device or file could not be opened or configured.
    #[error("camera {camera}: cannot open: {reason}")]
    Open {
        /// Which camera.
        camera: String,
        /// Why.
        reason: String,
    },
    /// The device stopped delivering or reported an error.
    #[error("camera {camera}: {reason}")]
    Device {
        /// Which camera.
        camera: String,
        /// Why.
        reason: String,
    },
    /// A frame could not be decoded or has the wrong size.
    #[error("bad frame: {reason}")]
    BadFrame {
        /// Why.
        reason: String,
    },
    /// A replayed source has no more frames.
    #[error("camera source ended")]
    Ended,
}

/// `C` cameras, polled together (see the module docs).
pub trait CameraSource {
    /// Camera names in order (the policy package's camera order).
    fn names(&self) -> &[String];
    /// Fill `out` (one slot per camera) with each camera's newest frame at or before `now`.
    /// Slots are reused across calls so that the steady state does not allocate; a camera with
    /// no new image keeps its previous frame (same `seq`, old `time`): staleness is the
    /// caller's judgement, from `Frame::time`.
    fn capture(&mut self, now: Duration, out: &mut [Frame]) -> Result<(), CameraError>;
}
