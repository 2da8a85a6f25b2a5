//! V4L2 cameras (UVC webcams on a real rig), with the `v4l` crate: [`V4l2Cameras`] opens each
//! camera by device path, negotiates Motion-JPEG or YUYV at the requested size and frame rate,
//! and captures on one thread per camera into a latest-frame slot ([`super::capture`]).
//! [`list_devices`] enumerates `/dev/video*` with their formats, sizes and rates.
//!
//! Use stable paths in configurations (`/dev/v4l/by-id/...` or `/dev/v4l/by-path/...`):
//! `/dev/videoN` numbers change with plug order. Three UVC cameras on one USB 2 bus only fit
//! in MJPEG; YUYV is for one camera per bus, or small sizes.
//!
//! **Timestamps.** A frame's `time` is when the driver stamped the buffer, on the rig clock:
//! the kernel's `CLOCK_MONOTONIC` buffer timestamp (uvcvideo takes it when the first packet of
//! the frame arrives) is mapped by reading the rig clock and `CLOCK_MONOTONIC` together at
//! dequeue, `time = rig_now - (monotonic_now - buffer_timestamp)`. Transfer, dequeue and decode
//! latency are therefore not counted as image age. A driver without monotonic timestamps, or a
//! buffer stamp that is in the future or more than a second old, falls back to the rig clock
//! at dequeue.
//!
//! **Errors.** A missing device, a node that is not a capture device, a format, size or rate
//! the device does not offer, are [`CameraError::Open`] naming the camera and saying what the
//! device offers instead. While running, a device that disappears (unplugged: `ENODEV`, `EIO`)
//! ends that camera with [`CameraError::Device`]; a camera silent for the timeout, or sending
//! only corrupt frames, is reported as a `Device` error until frames return.

use super::capture::{CaptureSettings, FrameGrabber, Grab, ThreadedCameras};
use super::decode::{yuyv_to_rgb, MjpegDecoder, PixelFormat, YuvRange};
use super::{CameraError, CameraSource, Frame};
use crate::clock::Clock;
use serde::{Deserialize, Serialize};
use std::mem::ManuallyDrop;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;
use v4l::buffer::{Flags as BufferFlags, Metadata, Type};
use v4l::capability::Flags as CapFlags;
use v4l::format::Quantization;
use v4l::frameinterval::FrameIntervalEnum;
use v4l::framesize::FrameSizeEnum;
use v4l::io::mmap::Stream;
use v4l::io::traits::CaptureStream;
use v4l::video::capture::Parameters;
use v4l::video::Capture;
use v4l::{Device, Format, FourCC};

/// Driver buffers per camera (mmap). Four lets the driver fill while one is being decoded.
pub const BUFFERS: u32 = 4;

/// How long one wait for a buffer lasts before the capture thread checks for shutdown.
const WAIT_STEP: Duration = Duration::from_millis(100);

/// Which pixel format to negotiate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FormatChoice {
    /// MJPEG if the device offers it at the requested size, else YUYV.
    #[default]
    Auto,
    /// Motion-JPEG only.
    Mjpeg,
    /// YUYV only.
    Yuyv,
}

/// One camera to open.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct V4l2Config {
    /// The camera's name (the policy package's camera name).
    pub name: String,
    /// Device node, e.g. `/dev/v4l/by-id/usb-...-video-index0` or `/dev/video0`.
    pub device: PathBuf,
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Frames per second.
    pub fps: u32,
    /// Pixel format to negotiate.
    #[serde(default)]
    pub format: FormatChoice,
}

impl V4l2Config {
    /// A camera at `device` with `width x height` at `fps`, format chosen automatically.
    pub fn new(name: &str, device: impl Into<PathBuf>, width: u32, height: u32, fps: u32) -> Self {
        V4l2Config {
            name: name.to_string(),
            device: device.into(),
            width,
            height,
            fps,
            format: FormatChoice::Auto,
        }
    }
}

/// What a camera agreed to.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Negotiated {
    /// The camera's name.
    pub name: String,
    /// Its device node.
    pub device: PathBuf,
    /// Driver, card and bus of the device.
    pub card: String,
    /// Pixel format on the wire.
    pub format: PixelFormat,
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Frame rate the driver set.
    pub fps: f64,
    /// YUYV quantization (as the driver reports it; limited by default).
    pub range: YuvRange,
}

/// `C` V4L2 cameras (see the module docs).
pub struct V4l2Cameras {
    inner: ThreadedCameras,
    negotiated: Vec<Negotiated>,
}

impl V4l2Cameras {
    /// Opens every camera with default settings (1 s timeout, 3 s for the first frames).
    pub fn open(configs: &[V4l2Config], clock: Arc<dyn Clock>) -> Result<Self, CameraError> {
        Self::open_with(configs, clock, CaptureSettings::default())
    }

    /// Opens every camera, starts their capture threads and waits for each one's first frame.
    pub fn open_with(
        configs: &[V4l2Config],
        clock: Arc<dyn Clock>,
        settings: CaptureSettings,
    ) -> Result<Self, CameraError> {
        for (i, c) in configs.iter().enumerate() {
            for d in &configs[..i] {
                if d.name == c.name {
                    return Err(open_error(c, "the name is used by two cameras".into()));
                }
                if d.device == c.device {
                    return Err(open_error(
                        c,
                        format!("{} is also camera {}", c.device.display(), d.name),
                    ));
                }
            }
        }
        let mut grabbers = Vec::with_capacity(configs.len());
        let mut negotiated = Vec::with_capacity(configs.len());
        for c in configs {
            let (g, n) = V4l2Grabber::open(c, clock.clone())?;
            grabbers.push((c.name.clone(), g));
            negotiated.push(n);
        }
        for n in &negotiated {
            tracing::info!(
                camera = %n.name,
                device = %n.device.display(),
                card = %n.card,
                "{} {}x{} at {:.2} fps",
                n.format,
                n.width,
                n.height,
                n.fps
            );
        }
        let inner = ThreadedCameras::start(grabbers, settings)?;
        inner.wait_first_frames(settings.start_timeout)?;
        Ok(V4l2Cameras { inner, negotiated })
    }

    /// What each camera agreed to, in camera order.
    pub fn negotiated(&self) -> &[Negotiated] {
        &self.negotiated
    }
}

impl CameraSource for V4l2Cameras {
    fn names(&self) -> &[String] {
        self.inner.names()
    }
    fn capture(&mut self, now: Duration, out: &mut [Frame]) -> Result<(), CameraError> {
        self.inner.capture(now, out)
    }
}

fn open_error(c: &V4l2Config, reason: String) -> CameraError {
    CameraError::Open {
        camera: c.name.clone(),
        reason,
    }
}

fn fourcc_str(f: FourCC) -> String {
    f.repr
        .iter()
        .map(|&b| if b.is_ascii_graphic() { b as char } else { '?' })
        .collect()
}

/// The kernel's `CLOCK_MONOTONIC` now, in nanoseconds.
fn monotonic_ns() -> i128 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes into the timespec we own.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    i128::from(ts.tv_sec) * 1_000_000_000 + i128::from(ts.tv_nsec)
}

/// The rig time of a buffer: the rig clock at dequeue minus the buffer's age on
/// `CLOCK_MONOTONIC`, when it has a plausible monotonic stamp (see the module docs).
pub fn buffer_time(rig_now: Duration, monotonic_now_ns: i128, stamp_ns: Option<i128>) -> Duration {
    match stamp_ns.map(|s| monotonic_now_ns - s) {
        Some(age) if (0..=1_000_000_000).contains(&age) => {
            rig_now.saturating_sub(Duration::from_nanos(age as u64))
        }
        _ => rig_now,
    }
}

fn monotonic_stamp(meta: &Metadata) -> Option<i128> {
    if meta.flags & BufferFlags::TIMESTAMP_MASK != BufferFlags::TIMESTAMP_MONOTONIC {
        return None;
    }
    let (s, us) = (meta.timestamp.sec, meta.timestamp.usec);
    if s == 0 && us == 0 {
        return None;
    }
    Some(i128::from(s) * 1_000_000_000 + i128::from(us) * 1_000)
}

/// One open, streaming-ready V4L2 camera.
struct V4l2Grabber {
    name: String,
    path: PathBuf,
    // Declared before the device; dropped by hand (see Drop).
    stream: ManuallyDrop<Stream<'static>>,
    _device: Device,
    format: PixelFormat,
    width: usize,
    height: usize,
    stride: usize,
    range: YuvRange,
    mjpeg: MjpegDecoder,
    clock: Arc<dyn Clock>,
    last_sequence: Option<u32>,
}

impl V4l2Grabber {
    fn open(c: &V4l2Config, clock: Arc<dyn Clock>) -> Result<(Self, Negotiated), CameraError> {
        let path = c.device.as_path();
        let shown = path.display();
        if !path.exists() {
            let present: Vec<String> = video_nodes()
                .iter()
                .map(|p| p.display().to_string())
                .collect();
            let present = if present.is_empty() {
                "none".to_string()
            } else {
                present.join(", ")
            };
            return Err(open_error(
                c,
                format!(
                    "{shown}: no such device (is it plugged in? video devices present: {present})"
                ),
            ));
        }
        let device = Device::with_path(path).map_err(|e| open_error(c, format!("{shown}: {e}")))?;
        let caps = device.query_caps().map_err(|e| {
            open_error(
                c,
                format!("{shown}: not a V4L2 device (VIDIOC_QUERYCAP: {e})"),
            )
        })?;
        let card = format!("{} ({}, {})", caps.card, caps.driver, caps.bus);
        let flags = caps.capabilities;
        if !flags.contains(CapFlags::VIDEO_CAPTURE) || !flags.contains(CapFlags::STREAMING) {
            return Err(open_error(
                c,
                format!(
                    "{shown} ({card}) is not a video capture node with streaming I/O \
                     (a UVC camera's second node carries metadata only; try the other one)"
                ),
            ));
        }
        let offered = offered_formats(&device);
        let offers = |f: PixelFormat| offered.iter().any(|d| d.fourcc.repr == f.fourcc());
        let sizes_of = |f: PixelFormat| frame_sizes(&device, FourCC::new(&f.fourcc()));
        let has_size = |f: PixelFormat| sizes_of(f).iter().any(|s| s.contains(c.width, c.height));
        let offered_list = || {
            offered
                .iter()
                .map(|d| fourcc_str(d.fourcc))
                .collect::<Vec<_>>()
                .join(", ")
        };
        let format = match c.format {
            FormatChoice::Mjpeg | FormatChoice::Yuyv => {
                let f = if c.format == FormatChoice::Mjpeg {
                    PixelFormat::Mjpeg
                } else {
                    PixelFormat::Yuyv
                };
                if !offers(f) {
                    return Err(open_error(
                        c,
                        format!(
                            "{shown} ({card}) does not offer {f} (it offers: {})",
                            offered_list()
                        ),
                    ));
                }
                f
            }
            FormatChoice::Auto => {
                if offers(PixelFormat::Mjpeg) && has_size(PixelFormat::Mjpeg) {
                    PixelFormat::Mjpeg
                } else if offers(PixelFormat::Yuyv) {
                    PixelFormat::Yuyv
                } else if offers(PixelFormat::Mjpeg) {
                    PixelFormat::Mjpeg
                } else {
                    return Err(open_error(
                        c,
                        format!(
                            "{shown} ({card}) offers neither MJPG nor YUYV (it offers: {})",
                            offered_list()
                        ),
                    ));
                }
            }
        };
        let want = Format::new(c.width, c.height, FourCC::new(&format.fourcc()));
        let got = device
            .set_format(&want)
            .map_err(|e| open_error(c, format!("{shown}: VIDIOC_S_FMT {format}: {e}")))?;
        if got.fourcc != want.fourcc || got.width != c.width || got.height != c.height {
            let sizes: Vec<String> = sizes_of(format).iter().map(|s| s.to_string()).collect();
            return Err(open_error(
                c,
                format!(
                    "{shown}: asked for {format} {}x{}, the driver chose {} {}x{} \
                     ({format} sizes offered: {})",
                    c.width,
                    c.height,
                    fourcc_str(got.fourcc),
                    got.width,
                    got.height,
                    sizes.join(", ")
                ),
            ));
        }
        if c.fps == 0 {
            return Err(open_error(c, "fps must be positive".into()));
        }
        let params = device
            .set_params(&Parameters::with_fps(c.fps))
            .map_err(|e| open_error(c, format!("{shown}: VIDIOC_S_PARM {} fps: {e}", c.fps)))?;
        let fps = fraction_rate(params.interval.numerator, params.interval.denominator);
        if (fps - f64::from(c.fps)).abs() > 0.01 * f64::from(c.fps) {
            let rates = frame_rates(&device, want.fourcc, c.width, c.height);
            return Err(open_error(
                c,
                format!(
                    "{shown}: asked for {} fps at {format} {}x{}, the driver set {fps:.2} \
                     (rates offered there: {rates})",
                    c.fps, c.width, c.height
                ),
            ));
        }
        let range = match got.quantization {
            Quantization::FullRange => YuvRange::Full,
            _ => YuvRange::Limited,
        };
        let stride = if got.stride == 0 {
            2 * c.width as usize
        } else {
            got.stride as usize
        };
        let mut stream = Stream::with_buffers(&device, Type::VideoCapture, BUFFERS)
            .map_err(|e| open_error(c, format!("{shown}: cannot map {BUFFERS} buffers: {e}")))?;
        stream.set_timeout(WAIT_STEP);
        let negotiated = Negotiated {
            name: c.name.clone(),
            device: c.device.clone(),
            card,
            format,
            width: c.width,
            height: c.height,
            fps,
            range,
        };
        Ok((
            V4l2Grabber {
                name: c.name.clone(),
                path: c.device.clone(),
                stream: ManuallyDrop::new(stream),
                _device: device,
                format,
                width: c.width as usize,
                height: c.height as usize,
                stride,
                range,
                mjpeg: MjpegDecoder::new(),
                clock,
                last_sequence: None,
            },
            negotiated,
        ))
    }
}

impl FrameGrabber for V4l2Grabber {
    fn grab(&mut self, frame: &mut Frame) -> Result<Grab, CameraError> {
        let (buf, meta) = match self.stream.next() {
            Ok(x) => x,
            Err(e) if e.kind() == std::io::ErrorKind::TimedOut => return Ok(Grab::Idle),
            Err(e)
                if e.kind() == std::io::ErrorKind::Interrupted
                    || e.raw_os_error() == Some(libc::EAGAIN) =>
            {
                std::thread::sleep(Duration::from_millis(5));
                return Ok(Grab::Idle);
            }
            Err(e) => {
                let gone = matches!(e.raw_os_error(), Some(libc::ENODEV) | Some(libc::EIO));
                return Err(CameraError::Device {
                    camera: self.name.clone(),
                    reason: format!(
                        "{}: capture failed: {e}{}",
                        self.path.display(),
                        if gone {
                            " (device gone: unplugged?)"
                        } else {
                            ""
                        }
                    ),
                });
            }
        };
        let time = buffer_time(self.clock.now(), monotonic_ns(), monotonic_stamp(meta));
        if let Some(prev) = self.last_sequence {
            let lost = meta.sequence.wrapping_sub(prev).wrapping_sub(1);
            if lost > 0 && lost < 1 << 16 {
                tracing::debug!(camera = %self.name, lost, "driver dropped frames");
            }
        }
        self.last_sequence = Some(meta.sequence);
        if meta.flags.contains(BufferFlags::ERROR) {
            return Ok(Grab::Skipped(
                "the driver flagged the buffer as corrupt".into(),
            ));
        }
        let used = (meta.bytesused as usize).min(buf.len());
        let data = &buf[..used];
        let decoded = match self.format {
            PixelFormat::Yuyv => yuyv_to_rgb(
                data,
                self.width,
                self.height,
                self.stride,
                self.range,
                &mut frame.rgb,
            )
            .map(|()| (self.width, self.height)),
            PixelFormat::Mjpeg => self.mjpeg.decode(data, &mut frame.rgb),
        };
        match decoded {
            Ok((w, h)) if (w, h) == (self.width, self.height) => {
                frame.width = w;
                frame.height = h;
                frame.time = time;
                Ok(Grab::Frame)
            }
            Ok((w, h)) => Ok(Grab::Skipped(format!(
                "a {w}x{h} frame in a {}x{} stream",
                self.width, self.height
            ))),
            Err(e) => Ok(Grab::Skipped(e.to_string())),
        }
    }
}

impl Drop for V4l2Grabber {
    fn drop(&mut self) {
        // `v4l`'s stream panics in its Drop when VIDIOC_STREAMOFF fails for any reason but
        // ENODEV; stop it here first and leak the mapping rather than panic on a broken device.
        use v4l::io::traits::Stream as _;
        match self.stream.stop() {
            Ok(()) => {}
            Err(e) if e.raw_os_error() == Some(libc::ENODEV) => {}
            Err(e) => {
                tracing::warn!(camera = %self.name, error = %e, "VIDIOC_STREAMOFF failed; buffers leaked");
                return;
            }
        }
        // Unmapping (VIDIOC_REQBUFS 0) panics in `v4l` on errors too: contain it to this camera.
        let stream = &mut self.stream;
        let released = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            // SAFETY: the stream is dropped exactly once, here, and not used afterwards.
            unsafe { ManuallyDrop::drop(stream) }
        }));
        if released.is_err() {
            tracing::warn!(camera = %self.name, "releasing the V4L2 buffers failed");
        }
    }
}

fn fraction_rate(num: u32, den: u32) -> f64 {
    if num == 0 {
        0.0
    } else {
        f64::from(den) / f64::from(num)
    }
}

/// A frame size a device offers for one format.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum SizeInfo {
    /// One size, with its frame rates.
    Discrete {
        /// Width in pixels.
        width: u32,
        /// Height in pixels.
        height: u32,
        /// Frame rates offered at this size (frames per second), or empty if not enumerable.
        fps: Vec<f64>,
    },
    /// Any size in a range, on a step.
    Stepwise {
        /// Smallest width.
        min_width: u32,
        /// Largest width.
        max_width: u32,
        /// Width step.
        step_width: u32,
        /// Smallest height.
        min_height: u32,
        /// Largest height.
        max_height: u32,
        /// Height step.
        step_height: u32,
    },
}

impl SizeInfo {
    fn contains(&self, w: u32, h: u32) -> bool {
        match *self {
            SizeInfo::Discrete { width, height, .. } => (width, height) == (w, h),
            SizeInfo::Stepwise {
                min_width,
                max_width,
                step_width,
                min_height,
                max_height,
                step_height,
            } => {
                (min_width..=max_width).contains(&w)
                    && (min_height..=max_height).contains(&h)
                    && (w - min_width).is_multiple_of(step_width.max(1))
                    && (h - min_height).is_multiple_of(step_height.max(1))
            }
        }
    }
}

impl std::fmt::Display for SizeInfo {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            SizeInfo::Discrete { width, height, fps } => {
                write!(f, "{width}x{height}")?;
                if !fps.is_empty() {
                    let r: Vec<String> = fps.iter().map(|r| format!("{r:.4}").trim_end_matches('0').trim_end_matches('.').to_string()).collect();
                    write!(f, " @ {}", r.join("/"))?;
                }
                Ok(())
            }
            SizeInfo::Stepwise {
                min_width,
                max_width,
                step_width,
                min_height,
                max_height,
                step_height,
            } => write!(
                f,
                "{min_width}..{max_width} (step {step_width}) x {min_height}..{max_height} (step {step_height})"
            ),
        }
    }
}

/// One pixel format a device offers.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FormatInfo {
    /// Four-character code (`MJPG`, `YUYV`, ...).
    pub fourcc: String,
    /// The driver's description.
    pub description: String,
    /// Frame sizes.
    pub sizes: Vec<SizeInfo>,
}

/// A `/dev/video*` node, as [`list_devices`] sees it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DeviceInfo {
    /// The node.
    pub path: PathBuf,
    /// Stable aliases of the node (`/dev/v4l/by-id/...`, `/dev/v4l/by-path/...`).
    pub aliases: Vec<PathBuf>,
    /// Card name.
    pub card: String,
    /// Driver name.
    pub driver: String,
    /// Bus location.
    pub bus: String,
    /// Whether it is a video capture node with streaming I/O (what [`V4l2Cameras`] opens).
    pub capture: bool,
    /// Pixel formats (capture nodes only).
    pub formats: Vec<FormatInfo>,
    /// Why the node could not be queried, if it could not (busy, permissions).
    pub error: Option<String>,
}

impl std::fmt::Display for DeviceInfo {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}", self.path.display())?;
        if let Some(e) = &self.error {
            return writeln!(f, ": {e}");
        }
        writeln!(f, ": {} ({}, {})", self.card, self.driver, self.bus)?;
        for a in &self.aliases {
            writeln!(f, "  alias {}", a.display())?;
        }
        if !self.capture {
            return writeln!(f, "  not a video capture node");
        }
        for fmt in &self.formats {
            let sizes: Vec<String> = fmt.sizes.iter().map(|s| s.to_string()).collect();
            writeln!(
                f,
                "  {} ({}): {}",
                fmt.fourcc,
                fmt.description,
                sizes.join(", ")
            )?;
        }
        Ok(())
    }
}

/// `/dev/video*` nodes, in numeric order.
fn video_nodes() -> Vec<PathBuf> {
    let mut nodes: Vec<(u32, PathBuf)> = std::fs::read_dir("/dev")
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|e| {
            let name = e.file_name().into_string().ok()?;
            let n: u32 = name.strip_prefix("video")?.parse().ok()?;
            Some((n, e.path()))
        })
        .collect();
    nodes.sort();
    nodes.into_iter().map(|(_, p)| p).collect()
}

fn aliases_of(node: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for dir in ["/dev/v4l/by-id", "/dev/v4l/by-path"] {
        for e in std::fs::read_dir(dir).into_iter().flatten().flatten() {
            if std::fs::canonicalize(e.path()).ok().as_deref() == Some(node) {
                out.push(e.path());
            }
        }
    }
    out.sort();
    out
}

fn offered_formats(device: &Device) -> Vec<v4l::format::Description> {
    device.enum_formats().unwrap_or_default()
}

fn frame_sizes(device: &Device, fourcc: FourCC) -> Vec<SizeInfo> {
    let sizes = device.enum_framesizes(fourcc).unwrap_or_default();
    sizes
        .into_iter()
        .map(|s| match s.size {
            FrameSizeEnum::Discrete(d) => SizeInfo::Discrete {
                width: d.width,
                height: d.height,
                fps: discrete_rates(device, fourcc, d.width, d.height),
            },
            FrameSizeEnum::Stepwise(s) => SizeInfo::Stepwise {
                min_width: s.min_width,
                max_width: s.max_width,
                step_width: s.step_width,
                min_height: s.min_height,
                max_height: s.max_height,
                step_height: s.step_height,
            },
        })
        .collect()
}

fn discrete_rates(device: &Device, fourcc: FourCC, w: u32, h: u32) -> Vec<f64> {
    device
        .enum_frameintervals(fourcc, w, h)
        .unwrap_or_default()
        .into_iter()
        .filter_map(|i| match i.interval {
            FrameIntervalEnum::Discrete(f) => Some(fraction_rate(f.numerator, f.denominator)),
            FrameIntervalEnum::Stepwise(_) => None,
        })
        .collect()
}

fn frame_rates(device: &Device, fourcc: FourCC, w: u32, h: u32) -> String {
    let ivals = device.enum_frameintervals(fourcc, w, h).unwrap_or_default();
    if ivals.is_empty() {
        return "none enumerated".into();
    }
    ivals
        .iter()
        .map(|i| match &i.interval {
            FrameIntervalEnum::Discrete(f) => {
                format!("{:.2}", fraction_rate(f.numerator, f.denominator))
            }
            FrameIntervalEnum::Stepwise(s) => format!(
                "{:.2}..{:.2}",
                fraction_rate(s.max.numerator, s.max.denominator),
                fraction_rate(s.min.numerator, s.min.denominator)
            ),
        })
        .collect::<Vec<_>>()
        .join(", ")
}

/// Describes one device node (capabilities, formats, sizes, rates).
pub fn describe(path: &Path) -> DeviceInfo {
    let mut info = DeviceInfo {
        path: path.to_path_buf(),
        aliases: aliases_of(path),
        card: String::new(),
        driver: String::new(),
        bus: String::new(),
        capture: false,
        formats: Vec::new(),
        error: None,
    };
    let device = match Device::with_path(path) {
        Ok(d) => d,
        Err(e) => {
            info.error = Some(format!("cannot open: {e}"));
            return info;
        }
    };
    let caps = match device.query_caps() {
        Ok(c) => c,
        Err(e) => {
            info.error = Some(format!("not a V4L2 device (VIDIOC_QUERYCAP: {e})"));
            return info;
        }
    };
    info.card = caps.card;
    info.driver = caps.driver;
    info.bus = caps.bus;
    info.capture = caps.capabilities.contains(CapFlags::VIDEO_CAPTURE)
        && caps.capabilities.contains(CapFlags::STREAMING);
    if info.capture {
        info.formats = offered_formats(&device)
            .into_iter()
            .map(|d| FormatInfo {
                fourcc: fourcc_str(d.fourcc),
                description: d.description,
                sizes: frame_sizes(&device, d.fourcc),
            })
            .collect();
    }
    info
}

/// Every `/dev/video*` node, described (the `--list` of camera configuration).
pub fn list_devices() -> Vec<DeviceInfo> {
    video_nodes().iter().map(|p| describe(p)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::clock::ManualClock;

    fn clock() -> Arc<dyn Clock> {
        Arc::new(ManualClock::new())
    }

    #[test]
    fn a_missing_device_is_a_clear_open_error() {
        let cfg = V4l2Config::new("wrist_left", "/nonexistent/video7", 640, 480, 30);
        let e = V4l2Cameras::open(&[cfg], clock()).err().unwrap();
        let msg = e.to_string();
        assert!(
            msg.starts_with("camera wrist_left: cannot open: /nonexistent/video7: no such device"),
            "{msg}"
        );
        assert!(msg.contains("video devices present:"), "{msg}");
        assert!(matches!(e, CameraError::Open { .. }));
    }

    #[test]
    fn a_file_that_is_not_a_v4l2_device_is_named() {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("video0");
        std::fs::write(&f, b"not a camera").unwrap();
        let e = V4l2Cameras::open(&[V4l2Config::new("top", &f, 640, 480, 30)], clock())
            .err()
            .unwrap();
        let msg = e.to_string();
        assert!(msg.starts_with("camera top: cannot open: "), "{msg}");
        assert!(msg.contains("not a V4L2 device (VIDIOC_QUERYCAP"), "{msg}");
        // /dev/null: a character device, but not a V4L2 one.
        let e = V4l2Cameras::open(
            &[V4l2Config::new("top", "/dev/null", 640, 480, 30)],
            clock(),
        )
        .err()
        .unwrap();
        assert!(e.to_string().contains("not a V4L2 device"), "{e}");
        let info = describe(Path::new("/dev/null"));
        assert!(info.error.unwrap().contains("not a V4L2 device"));
    }

    #[test]
    fn duplicate_names_and_devices_are_refused_before_opening() {
        let a = V4l2Config::new("top", "/dev/video0", 640, 480, 30);
        let mut b = a.clone();
        b.name = "wrist".into();
        let e = V4l2Cameras::open(&[a.clone(), b], clock()).err().unwrap();
        assert_eq!(
            e.to_string(),
            "camera wrist: cannot open: /dev/video0 is also camera top"
        );
        let mut c = a.clone();
        c.device = "/dev/video1".into();
        let e = V4l2Cameras::open(&[a, c], clock()).err().unwrap();
        assert_eq!(
            e.to_string(),
            "camera top: cannot open: the name is used by two cameras"
        );
    }

    #[test]
    fn buffer_stamps_map_onto_the_rig_clock() {
        let rig = Duration::from_millis(5_000);
        let mono = 90_000_000_000i128; // 90 s
                                       // A buffer stamped 12 ms ago on CLOCK_MONOTONIC was exposed 12 ms ago on the rig.
        assert_eq!(
            buffer_time(rig, mono, Some(mono - 12_000_000)),
            Duration::from_millis(4_988)
        );
        // No stamp, a stamp from the future, or one older than a second: dequeue time.
        assert_eq!(buffer_time(rig, mono, None), rig);
        assert_eq!(buffer_time(rig, mono, Some(mono + 1)), rig);
        assert_eq!(buffer_time(rig, mono, Some(mono - 2_000_000_000)), rig);
        // Early in the rig's life the age saturates at zero.
        assert_eq!(
            buffer_time(Duration::from_millis(3), mono, Some(mono - 10_000_000)),
            Duration::ZERO
        );
    }

    #[test]
    fn config_reads_from_json_with_defaults() {
        let c: V4l2Config = serde_json::from_str(
            r#"{"name": "top", "device": "/dev/v4l/by-id/usb-cam-video-index0",
                "width": 640, "height": 480, "fps": 30}"#,
        )
        .unwrap();
        assert_eq!(c.format, FormatChoice::Auto);
        let e = serde_json::from_str::<V4l2Config>(
            r#"{"name": "top", "device": "/dev/video0", "width": 640, "height": 480, "fps": 30,
                "fromat": "mjpeg"}"#,
        )
        .unwrap_err();
        assert!(e.to_string().contains("unknown field `fromat`"), "{e}");
    }

    #[test]
    fn sizes_list_like_v4l2_ctl() {
        let d = SizeInfo::Discrete {
            width: 1280,
            height: 720,
            fps: vec![30.0, 15.0, 7.5],
        };
        assert_eq!(d.to_string(), "1280x720 @ 30/15/7.5");
        assert!(d.contains(1280, 720) && !d.contains(640, 480));
        let s = SizeInfo::Stepwise {
            min_width: 16,
            max_width: 1920,
            step_width: 16,
            min_height: 16,
            max_height: 1080,
            step_height: 8,
        };
        assert!(s.contains(640, 480) && !s.contains(641, 480) && !s.contains(640, 1088));
    }

    #[test]
    fn listing_never_fails_without_cameras() {
        // Whatever this machine has (usually nothing), every node gets an entry.
        for d in list_devices() {
            assert!(d.path.to_string_lossy().starts_with("/dev/video"));
        }
    }
}
