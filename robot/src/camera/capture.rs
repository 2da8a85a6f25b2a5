//! Capture threads with a latest-frame slot each: the machinery behind device cameras (V4L2),
//! independent of where frames come from.
//!
//! One thread per camera calls its [`FrameGrabber`] in a loop: the grabber waits (briefly) for
//! the device's next image, decodes it and stamps it on the rig clock. Each complete frame is
//! published into the camera's slot, replacing any frame the control thread has not taken yet
//! (the newest complete frame wins; older ones are dropped, never queued). Publishing and
//! taking swap buffers under a mutex held for O(1) work, so the steady state does not
//! allocate, and [`ThreadedCameras::capture`] only ever `try_lock`s: the control thread never
//! waits for a capture thread (if the slot is being written at that instant, the camera keeps
//! its previous frame for this poll).
//!
//! `seq` counts the frames a camera published (1, 2, ...), so a changed `seq` means a new image.
//! Errors are per camera and name it: a grabber's error ends that camera's thread and is
//! reported by every later `capture`; a camera that delivers nothing for its timeout (or only
//! undecodable frames for that long) is reported as an error until frames come again.

use super::{CameraError, CameraSource, Frame};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, TryLockError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// What one call of [`FrameGrabber::grab`] produced.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Grab {
    /// A complete new image is in the frame (pixels, size and time set; `seq` is the thread's).
    Frame,
    /// Nothing arrived within the grabber's wait step (the thread checks for shutdown and for
    /// the camera's timeout, then calls again).
    Idle,
    /// An image arrived but is unusable (corrupt transfer, undecodable JPEG): skipped.
    Skipped(String),
}

/// One camera's device side, driven by its capture thread.
pub trait FrameGrabber: Send + 'static {
    /// Wait at most a short step (about 100 ms, so that shutdown is prompt) for the next image
    /// and decode it into `frame` (`rgb`, `width`, `height`, `time` on the rig clock). An `Err`
    /// is final: the device is gone or broken, and the thread stops.
    fn grab(&mut self, frame: &mut Frame) -> Result<Grab, CameraError>;
}

#[derive(Debug, Default)]
struct Slot {
    frame: Frame,
    fresh: bool,
    published: u64,
    /// The current problem, if any: (final, reason).
    problem: Option<(bool, String)>,
}

struct Shared {
    slot: Mutex<Slot>,
    stop: AtomicBool,
}

impl Shared {
    fn lock(&self) -> std::sync::MutexGuard<'_, Slot> {
        self.slot.lock().unwrap_or_else(|e| e.into_inner())
    }
}

struct Camera {
    name: String,
    shared: Arc<Shared>,
    thread: Option<JoinHandle<()>>,
}

/// Settings shared by the capture threads.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CaptureSettings {
    /// A camera that delivers no usable frame for this long is in error (until frames return).
    pub timeout: Duration,
    /// How long opening waits for every camera's first frame (UVC cameras take a while to
    /// start streaming, longer with automatic exposure).
    pub start_timeout: Duration,
}

impl Default for CaptureSettings {
    fn default() -> Self {
        CaptureSettings {
            timeout: Duration::from_secs(1),
            start_timeout: Duration::from_secs(3),
        }
    }
}

/// `C` cameras, each captured on its own thread into a latest-frame slot (see the module docs).
pub struct ThreadedCameras {
    names: Vec<String>,
    cameras: Vec<Camera>,
}

impl ThreadedCameras {
    /// Starts one capture thread per `(name, grabber)`.
    pub fn start<G: FrameGrabber>(
        grabbers: Vec<(String, G)>,
        settings: CaptureSettings,
    ) -> Result<Self, CameraError> {
        // Built in place so that, should a later thread fail to start, dropping it stops the
        // threads already running.
        let mut this = ThreadedCameras {
            names: grabbers.iter().map(|(n, _)| n.clone()).collect(),
            cameras: Vec::with_capacity(grabbers.len()),
        };
        for (name, grabber) in grabbers {
            let shared = Arc::new(Shared {
                slot: Mutex::new(Slot::default()),
                stop: AtomicBool::new(false),
            });
            let s = shared.clone();
            let n = name.clone();
            let thread = std::thread::Builder::new()
                .name(format!("camera {name}"))
                .spawn(move || run(&n, grabber, &s, settings))
                .map_err(|e| CameraError::Open {
                    camera: name.clone(),
                    reason: format!("cannot start the capture thread: {e}"),
                })?;
            this.cameras.push(Camera {
                name,
                shared,
                thread: Some(thread),
            });
        }
        Ok(this)
    }

    /// Waits until every camera has published a frame, or one fails, or `timeout` passes (a
    /// start-up check: the control loop itself never waits).
    pub fn wait_first_frames(&self, timeout: Duration) -> Result<(), CameraError> {
        let deadline = Instant::now() + timeout;
        loop {
            let mut missing = None;
            for c in &self.cameras {
                let slot = c.shared.lock();
                if let Some((true, reason)) = &slot.problem {
                    return Err(CameraError::Device {
                        camera: c.name.clone(),
                        reason: reason.clone(),
                    });
                }
                if slot.published == 0 && missing.is_none() {
                    missing = Some(c.name.clone());
                }
            }
            let Some(camera) = missing else {
                return Ok(());
            };
            if Instant::now() >= deadline {
                return Err(CameraError::Device {
                    camera,
                    reason: format!("no first frame within {} ms", timeout.as_millis()),
                });
            }
            std::thread::sleep(Duration::from_millis(2));
        }
    }

    /// Frames camera `i` has published so far.
    pub fn published(&self, i: usize) -> u64 {
        self.cameras[i].shared.lock().published
    }
}

fn run<G: FrameGrabber>(name: &str, mut grabber: G, shared: &Shared, settings: CaptureSettings) {
    let mut scratch = Frame::default();
    let mut seq = 0;
    let mut last_good = Instant::now();
    let mut last_skip: Option<String> = None;
    let set_problem = |problem: Option<(bool, String)>| shared.lock().problem = problem;
    while !shared.stop.load(Ordering::Relaxed) {
        let grabbed =
            std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| grabber.grab(&mut scratch)));
        match grabbed {
            Ok(Ok(Grab::Frame)) => {
                if let Err(e) = scratch.check() {
                    last_skip = Some(e.to_string());
                } else {
                    seq += 1;
                    scratch.seq = seq;
                    let mut slot = shared.lock();
                    std::mem::swap(&mut slot.frame, &mut scratch);
                    slot.fresh = true;
                    slot.published = seq;
                    slot.problem = None;
                    drop(slot);
                    last_good = Instant::now();
                    last_skip = None;
                    continue;
                }
            }
            Ok(Ok(Grab::Idle)) => {}
            Ok(Ok(Grab::Skipped(reason))) => {
                tracing::debug!(camera = name, %reason, "frame skipped");
                last_skip = Some(reason);
            }
            Ok(Err(e)) => {
                tracing::error!(camera = name, error = %e, "camera stopped");
                set_problem(Some((true, reason_of(e))));
                return;
            }
            Err(panic) => {
                let what = panic
                    .downcast_ref::<&str>()
                    .map(|s| s.to_string())
                    .or_else(|| panic.downcast_ref::<String>().cloned())
                    .unwrap_or_default();
                set_problem(Some((true, format!("capture thread panicked: {what}"))));
                return;
            }
        }
        let quiet = last_good.elapsed();
        if quiet >= settings.timeout {
            let reason = match &last_skip {
                Some(r) => format!(
                    "no usable frame for {} ms (last frame skipped: {r})",
                    quiet.as_millis()
                ),
                None => format!("no frame for {} ms", quiet.as_millis()),
            };
            set_problem(Some((false, reason)));
        }
    }
}

/// The reason of a grabber's error (its camera is named by the slot's owner).
fn reason_of(e: CameraError) -> String {
    match e {
        CameraError::Open { reason, .. } | CameraError::Device { reason, .. } => reason,
        CameraError::BadFrame { reason } => reason,
        CameraError::Ended => "source ended".into(),
    }
}

impl CameraSource for ThreadedCameras {
    fn names(&self) -> &[String] {
        &self.names
    }

    fn capture(&mut self, now: Duration, out: &mut [Frame]) -> Result<(), CameraError> {
        if out.len() != self.cameras.len() {
            return Err(CameraError::BadFrame {
                reason: format!(
                    "capture into {} slots for {} cameras",
                    out.len(),
                    self.cameras.len()
                ),
            });
        }
        let mut first_error = None;
        for (c, dst) in self.cameras.iter().zip(out.iter_mut()) {
            let mut slot = match c.shared.slot.try_lock() {
                Ok(s) => s,
                Err(TryLockError::Poisoned(p)) => p.into_inner(),
                // The capture thread is swapping a frame in right now: keep the previous one.
                Err(TryLockError::WouldBlock) => continue,
            };
            if let Some((_, reason)) = &slot.problem {
                first_error.get_or_insert_with(|| CameraError::Device {
                    camera: c.name.clone(),
                    reason: reason.clone(),
                });
                continue;
            }
            if slot.fresh && slot.frame.time <= now {
                std::mem::swap(&mut slot.frame, dst);
                slot.fresh = false;
            }
        }
        match first_error {
            Some(e) => Err(e),
            None => Ok(()),
        }
    }
}

impl Drop for ThreadedCameras {
    fn drop(&mut self) {
        for c in &self.cameras {
            c.shared.stop.store(true, Ordering::Relaxed);
        }
        for c in &mut self.cameras {
            if let Some(t) = c.thread.take() {
                let _ = t.join();
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::mpsc;

    /// What the fake device does next.
    enum Cmd {
        Image { time_ms: u64, value: u8 },
        Corrupt,
        Fail(&'static str),
        Panic,
    }

    /// A device thread fed by the test: images arrive when the test sends them.
    struct FakeDevice {
        rx: mpsc::Receiver<Cmd>,
    }

    impl FrameGrabber for FakeDevice {
        fn grab(&mut self, frame: &mut Frame) -> Result<Grab, CameraError> {
            match self.rx.recv_timeout(Duration::from_millis(5)) {
                Ok(Cmd::Image { time_ms, value }) => {
                    frame.width = 4;
                    frame.height = 2;
                    frame.rgb.clear();
                    frame.rgb.resize(24, value);
                    frame.time = Duration::from_millis(time_ms);
                    Ok(Grab::Frame)
                }
                Ok(Cmd::Corrupt) => Ok(Grab::Skipped("corrupt JPEG".into())),
                Ok(Cmd::Fail(why)) => Err(CameraError::Device {
                    camera: "ignored".into(),
                    reason: why.into(),
                }),
                Ok(Cmd::Panic) => panic!("driver bug"),
                Err(mpsc::RecvTimeoutError::Timeout) => Ok(Grab::Idle),
                Err(mpsc::RecvTimeoutError::Disconnected) => Err(CameraError::Device {
                    camera: "ignored".into(),
                    reason: "fake device unplugged".into(),
                }),
            }
        }
    }

    fn cams(n: usize, timeout_ms: u64) -> (ThreadedCameras, Vec<mpsc::Sender<Cmd>>) {
        let mut txs = Vec::new();
        let mut grabbers = Vec::new();
        for i in 0..n {
            let (tx, rx) = mpsc::channel();
            txs.push(tx);
            grabbers.push((format!("cam{i}"), FakeDevice { rx }));
        }
        let settings = CaptureSettings {
            timeout: Duration::from_millis(timeout_ms),
            ..CaptureSettings::default()
        };
        (ThreadedCameras::start(grabbers, settings).unwrap(), txs)
    }

    fn wait_published(c: &ThreadedCameras, i: usize, n: u64) {
        let t = Instant::now();
        while c.published(i) < n {
            assert!(t.elapsed() < Duration::from_secs(5), "camera {i} stuck");
            std::thread::sleep(Duration::from_millis(1));
        }
    }

    fn wait_error(c: &mut ThreadedCameras, out: &mut [Frame]) -> CameraError {
        let t = Instant::now();
        loop {
            if let Err(e) = c.capture(Duration::MAX, out) {
                return e;
            }
            assert!(t.elapsed() < Duration::from_secs(5), "no error reported");
            std::thread::sleep(Duration::from_millis(1));
        }
    }

    #[test]
    fn newest_complete_frame_wins_and_stays_until_replaced() {
        let (mut c, txs) = cams(2, 10_000);
        for k in 1..=5u8 {
            txs[0]
                .send(Cmd::Image {
                    time_ms: 10 * k as u64,
                    value: k,
                })
                .unwrap();
        }
        txs[1]
            .send(Cmd::Image {
                time_ms: 7,
                value: 99,
            })
            .unwrap();
        wait_published(&c, 0, 5);
        wait_published(&c, 1, 1);
        let mut out = vec![Frame::default(), Frame::default()];
        c.capture(Duration::from_millis(100), &mut out).unwrap();
        // Frames 1..4 were overwritten before anyone looked: only the fifth is handed out.
        assert_eq!(out[0].seq, 5);
        assert_eq!(out[0].time, Duration::from_millis(50));
        assert_eq!(out[0].rgb, vec![5; 24]);
        assert_eq!((out[1].seq, out[1].rgb[0]), (1, 99));
        // No new image: the slot keeps the previous frame (same seq, same pixels), even though
        // its buffer went back to the capture thread.
        c.capture(Duration::from_millis(200), &mut out).unwrap();
        assert_eq!((out[0].seq, out[0].rgb[0]), (5, 5));
        txs[0]
            .send(Cmd::Image {
                time_ms: 60,
                value: 6,
            })
            .unwrap();
        wait_published(&c, 0, 6);
        c.capture(Duration::from_millis(200), &mut out).unwrap();
        assert_eq!((out[0].seq, out[0].rgb.clone()), (6, vec![6; 24]));
        assert_eq!(out[1].seq, 1);
    }

    #[test]
    fn a_frame_stamped_after_now_waits_for_a_later_poll() {
        let (mut c, txs) = cams(1, 10_000);
        txs[0]
            .send(Cmd::Image {
                time_ms: 30,
                value: 1,
            })
            .unwrap();
        wait_published(&c, 0, 1);
        let mut out = vec![Frame::default()];
        c.capture(Duration::from_millis(20), &mut out).unwrap();
        assert_eq!(out[0].seq, 0, "a frame from the future was handed out");
        c.capture(Duration::from_millis(30), &mut out).unwrap();
        assert_eq!(out[0].seq, 1);
    }

    #[test]
    fn device_failure_names_the_camera_and_sticks() {
        let (mut c, txs) = cams(3, 10_000);
        for tx in &txs {
            tx.send(Cmd::Image {
                time_ms: 1,
                value: 1,
            })
            .unwrap();
        }
        c.wait_first_frames(Duration::from_secs(5)).unwrap();
        txs[2]
            .send(Cmd::Fail("VIDIOC_DQBUF: No such device"))
            .unwrap();
        let mut out = vec![Frame::default(); 3];
        let e = wait_error(&mut c, &mut out);
        assert_eq!(
            e.to_string(),
            "camera cam2: VIDIOC_DQBUF: No such device",
            "{e:?}"
        );
        // The other cameras still delivered this poll; the error does not go away.
        assert_eq!((out[0].seq, out[1].seq), (1, 1));
        std::thread::sleep(Duration::from_millis(20));
        assert!(c.capture(Duration::MAX, &mut out).is_err());
    }

    #[test]
    fn a_panicking_driver_is_an_error_not_a_dead_thread() {
        let (mut c, txs) = cams(1, 10_000);
        txs[0].send(Cmd::Panic).unwrap();
        let e = wait_error(&mut c, &mut [Frame::default()]);
        assert!(
            e.to_string()
                .contains("cam0: capture thread panicked: driver bug"),
            "{e}"
        );
    }

    #[test]
    fn silence_and_corrupt_frames_time_out_then_recover() {
        let (mut c, txs) = cams(1, 40);
        txs[0]
            .send(Cmd::Image {
                time_ms: 1,
                value: 1,
            })
            .unwrap();
        wait_published(&c, 0, 1);
        let mut out = vec![Frame::default()];
        c.capture(Duration::MAX, &mut out).unwrap();
        txs[0].send(Cmd::Corrupt).unwrap();
        let e = wait_error(&mut c, &mut out);
        let msg = e.to_string();
        assert!(
            msg.starts_with("camera cam0: no usable frame for "),
            "{msg}"
        );
        assert!(msg.contains("corrupt JPEG"), "{msg}");
        // Frames come again: the error clears with the next published frame.
        txs[0]
            .send(Cmd::Image {
                time_ms: 2,
                value: 2,
            })
            .unwrap();
        wait_published(&c, 0, 2);
        c.capture(Duration::MAX, &mut out).unwrap();
        assert_eq!(out[0].seq, 2);
    }

    #[test]
    fn first_frame_wait_reports_the_silent_camera() {
        let (c, txs) = cams(2, 10_000);
        txs[0]
            .send(Cmd::Image {
                time_ms: 1,
                value: 1,
            })
            .unwrap();
        let e = c.wait_first_frames(Duration::from_millis(50)).unwrap_err();
        assert_eq!(e.to_string(), "camera cam1: no first frame within 50 ms");
    }

    #[test]
    fn wrong_slot_count_is_an_error() {
        let (mut c, _txs) = cams(2, 10_000);
        let e = c
            .capture(Duration::ZERO, &mut [Frame::default()])
            .unwrap_err();
        assert!(e.to_string().contains("1 slots for 2 cameras"), "{e}");
    }
}
