//! A recording as a [`CameraSource`]: its camera images served at their recorded times, so a
//! policy (or the whole loop) can be run again on what the cameras of a past episode saw.
//! Time is relative: the first recorded frame plays at the first `capture` call, and each later
//! frame when as much time has passed on the loop's clock as passed between their exposures.
//! The JPEG images stay encoded in memory and are decoded when served.

use super::{decode_compressed_image, decode_jpeg, EncodedFrameSet, Recording, RecordingError};
use robot::camera::{CameraError, CameraSource, Frame};
use std::time::Duration;

/// The cameras of a recording (see the module docs).
pub struct ReplayCameras {
    names: Vec<String>,
    sets: Vec<EncodedFrameSet>,
    next: usize,
    origin: Option<(Duration, Duration)>,
    served: Option<usize>,
}

impl std::fmt::Debug for ReplayCameras {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ReplayCameras")
            .field("names", &self.names)
            .field("sets", &self.sets.len())
            .field("next", &self.next)
            .finish()
    }
}

impl ReplayCameras {
    /// The images of every step of `rec`.
    pub fn new(rec: &Recording) -> Result<Self, RecordingError> {
        rec.require_frames_every_step("a camera replay")?;
        let sets = rec
            .encoded_frames(0..u64::MAX)?
            .collect::<Result<Vec<_>, _>>()?;
        Ok(ReplayCameras {
            names: rec.start.cameras.clone(),
            sets,
            next: 0,
            origin: None,
            served: None,
        })
    }

    /// Steps the recording holds images for.
    pub fn len(&self) -> usize {
        self.sets.len()
    }

    /// Whether it holds none.
    pub fn is_empty(&self) -> bool {
        self.sets.is_empty()
    }

    fn recorded_time(&self, i: usize) -> Duration {
        self.sets[i]
            .info
            .frames
            .iter()
            .map(|f| f.time)
            .max()
            .unwrap_or_default()
    }
}

impl CameraSource for ReplayCameras {
    fn names(&self) -> &[String] {
        &self.names
    }

    fn capture(&mut self, now: Duration, out: &mut [Frame]) -> Result<(), CameraError> {
        if self.sets.is_empty() {
            return Err(CameraError::Ended);
        }
        let (t0, r0) = *self.origin.get_or_insert((now, self.recorded_time(0)));
        let due = r0 + now.saturating_sub(t0);
        while self.next + 1 < self.sets.len() && self.recorded_time(self.next + 1) <= due {
            self.next += 1;
        }
        if self.next + 1 == self.sets.len()
            && self.served == Some(self.next)
            && due > self.recorded_time(self.next) + Duration::from_millis(500)
        {
            return Err(CameraError::Ended);
        }
        if self.served == Some(self.next) {
            return Ok(());
        }
        let set = &self.sets[self.next];
        if out.len() != set.messages.len() {
            return Err(CameraError::BadFrame {
                reason: format!(
                    "the recording has {} cameras, the caller {}",
                    set.messages.len(),
                    out.len()
                ),
            });
        }
        for ((slot, msg), info) in out.iter_mut().zip(&set.messages).zip(&set.info.frames) {
            let bad = |e: String| CameraError::BadFrame {
                reason: format!("{} at step {}: {e}", info.camera, set.info.step),
            };
            let img = decode_compressed_image(msg).map_err(bad)?;
            let (w, h, rgb) = decode_jpeg(&img.data).map_err(bad)?;
            *slot = Frame {
                // Replayed frames are as old as they were when recorded, on the loop's clock.
                time: now.saturating_sub(due.saturating_sub(info.time)),
                seq: info.seq,
                width: w,
                height: h,
                rgb,
            };
        }
        self.served = Some(self.next);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::record::RecordSink;
    use crate::recording::synthetic::SyntheticEpisode;
    use crate::recording::{McapSink, WriterOptions};

    #[test]
    fn frames_play_back_at_their_recorded_pace() {
        let dir = tempfile::tempdir().unwrap();
        let ep = SyntheticEpisode::rollout();
        let (records, _) = ep.records();
        let mut sink = McapSink::new(dir.path(), "r", WriterOptions::default()).unwrap();
        for r in &records {
            sink.write(r).unwrap();
        }
        sink.close().unwrap();
        let rec = Recording::open(&sink.path_of(0)).unwrap();
        let mut cams = ReplayCameras::new(&rec).unwrap();
        assert_eq!(cams.len() as u64, rec.steps.len() as u64);
        let times: Vec<Duration> = (0..cams.len()).map(|i| cams.recorded_time(i)).collect();
        let mut out = vec![Frame::default(); cams.names().len()];
        // Start the replay at an arbitrary loop time; step k must be served once the loop's
        // clock has advanced by times[k] - times[0].
        let base = Duration::from_secs(100);
        let mut served = Vec::new();
        let mut t = base;
        while t <= base + (times[times.len() - 1] - times[0]) {
            cams.capture(t, &mut out).unwrap();
            served.push((t, out[0].seq));
            t += Duration::from_millis(5);
        }
        for (k, want) in times.iter().enumerate().skip(1) {
            let at = base + (*want - times[0]);
            let first = served
                .iter()
                .find(|(_, seq)| *seq == rec.steps[k].frame_seq[0])
                .unwrap();
            assert!(
                first.0 >= at && first.0 < at + Duration::from_millis(5),
                "step {k}"
            );
        }
        // The pixels are the recorded ones (within JPEG error).
        let f = ep.frame(0, rec.steps.len() as u64 - 1, Duration::ZERO);
        let mean = |v: &[u8]| v.iter().map(|&x| x as f64).sum::<f64>() / v.len() as f64;
        assert!((mean(&out[0].rgb) - mean(&f.rgb)).abs() < 2.0);
        // After the last frame the source ends.
        let mut end = Err(CameraError::Ended);
        for i in 0..200 {
            end = cams.capture(t + Duration::from_millis(5 * i), &mut out);
            if end.is_err() {
                break;
            }
        }
        assert!(matches!(end, Err(CameraError::Ended)));
    }
}
