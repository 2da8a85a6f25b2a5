//! What the report plots of one rollout, taken from its recording alone (the recording is the
//! single source of truth): the monitor's evaluations, who executed each step, the authority
//! switches, the simulator's ground-truth world events and the camera frames at each switch.

use super::ReportError;
use engine::monitor::Mode;
use robot::operator::Outcome;
use robot::rig::Authority;
use runtime::recording::Recording;
use serde::Serialize;
use std::path::PathBuf;
use std::time::Duration;

/// One recorded monitor evaluation, on the episode's clock (seconds since its start).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EvaluationPoint {
    /// When the decision was made (seconds since the episode's start).
    pub time: f64,
    /// The step it decides (the proposal's observation step).
    pub frame: u64,
    /// The mode it was evaluated in.
    pub mode: Mode,
    /// Visual support `s`.
    pub visual_support: Option<f64>,
    /// Smoothed action risk `r_bar`.
    pub action_risk_smoothed: Option<f64>,
    /// `theta_s` of the mode in force.
    pub threshold_support: Option<f64>,
    /// `theta_r` of the mode in force.
    pub threshold_risk: Option<f64>,
    /// Whether the proposal was accepted.
    pub accepted: bool,
    /// Whether the decision switched authority.
    pub switched: bool,
    /// Whether the loop acted on it (false when authority was forced in between).
    pub applied: bool,
    /// The top reference of `P_{g*}`: `(trajectory, u)`.
    pub reference: Option<(String, u64)>,
}

/// A run of consecutive steps executed by one authority (from the `/step` rows).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AuthorityInterval {
    /// Who executed the steps.
    pub authority: Authority,
    /// First step of the run.
    pub first_step: u64,
    /// One past its last step.
    pub end_step: u64,
    /// Start time of `first_step` (seconds since the episode's start).
    pub start: f64,
    /// Start time of `end_step`, or the episode's end for the last run.
    pub end: f64,
}

/// A recorded change of authority during the episode (`/authority` records other than the
/// episode's start and end).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Switch {
    /// When it happened (seconds since the episode's start).
    pub time: f64,
    /// The first step the new authority executes.
    pub step: u64,
    /// The new authority.
    pub to: Authority,
    /// `monitor`, `operator` or `fault`.
    pub cause: String,
}

/// A ground-truth world event (`/world`: `perturbation`, `failure_visible`, `recovered`,
/// `subtask`, ...).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct WorldMark {
    /// When it happened (seconds since the episode's start).
    pub time: f64,
    /// Its kind.
    pub kind: String,
    /// Its details, as compact JSON.
    pub detail: String,
}

/// Everything the report draws of one rollout.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Timeline {
    /// The recording.
    pub path: PathBuf,
    /// Episode index.
    pub episode: u64,
    /// Task label.
    pub task: String,
    /// The environment's seed.
    pub seed: Option<u64>,
    /// How it ended.
    pub outcome: Outcome,
    /// Steps executed.
    pub steps: u64,
    /// Length of the episode in seconds (start record to end record).
    pub duration: f64,
    /// Evaluations, in recorded order.
    pub evaluations: Vec<EvaluationPoint>,
    /// Who executed which steps, in order, covering every recorded step.
    pub intervals: Vec<AuthorityInterval>,
    /// Authority switches during the episode, in order.
    pub switches: Vec<Switch>,
    /// Ground-truth world events, in order.
    pub events: Vec<WorldMark>,
}

impl Timeline {
    /// Seconds the operator executed (the sum of its intervals).
    pub fn operator_seconds(&self) -> f64 {
        self.intervals
            .iter()
            .filter(|i| i.authority == Authority::Operator)
            .map(|i| i.end - i.start)
            .sum()
    }
}

fn since(t: Duration, t0: Duration) -> f64 {
    t.as_secs_f64() - t0.as_secs_f64()
}

/// The timeline of a recording. Fails (naming the file) on a recording whose steps are not in
/// increasing order or whose times run backwards, which the plots could not draw honestly.
pub fn timeline(rec: &Recording) -> Result<Timeline, ReportError> {
    let t0 = rec.start.time;
    let bad = |reason: String| ReportError::Recording {
        path: rec.path.display().to_string(),
        reason,
    };
    let end = since(rec.end.time, t0);
    let mut intervals: Vec<AuthorityInterval> = Vec::new();
    let mut previous: Option<(u64, f64)> = None;
    for s in &rec.steps {
        let t = since(s.time, t0);
        if let Some((step, time)) = previous {
            if s.step <= step || t < time {
                return Err(bad(format!(
                    "/step {} at {t:.3} s follows step {step} at {time:.3} s",
                    s.step
                )));
            }
        }
        previous = Some((s.step, t));
        match intervals.last_mut() {
            Some(last) if last.authority == s.authority && last.end_step == s.step => {
                last.end_step = s.step + 1;
            }
            last => {
                if let Some(last) = last {
                    last.end = t;
                }
                intervals.push(AuthorityInterval {
                    authority: s.authority,
                    first_step: s.step,
                    end_step: s.step + 1,
                    start: t,
                    end: t,
                });
            }
        }
    }
    if let Some(last) = intervals.last_mut() {
        last.end = end.max(last.start);
    }
    let switches = rec
        .authority
        .iter()
        .filter(|a| !a.cause.starts_with("episode_"))
        .map(|a| Switch {
            time: since(a.time, t0),
            step: a.step,
            to: a.to,
            cause: a.cause.clone(),
        })
        .collect();
    let evaluations = rec
        .evaluations
        .iter()
        .map(|e| EvaluationPoint {
            time: since(e.time, t0),
            frame: e.frame,
            mode: e.mode,
            visual_support: e.visual_support.filter(|v| v.is_finite()),
            action_risk_smoothed: e.action_risk_smoothed.filter(|v| v.is_finite()),
            threshold_support: e.threshold_support.filter(|v| v.is_finite()),
            threshold_risk: e.threshold_risk.filter(|v| v.is_finite()),
            accepted: e.accepted,
            switched: e.switched,
            applied: e.applied,
            reference: e.references.first().cloned(),
        })
        .collect();
    let events = rec
        .world
        .iter()
        .map(|w| WorldMark {
            time: since(w.time, t0),
            kind: w.kind.clone(),
            detail: w.detail.to_string(),
        })
        .collect();
    Ok(Timeline {
        path: rec.path.clone(),
        episode: rec.start.episode,
        task: rec.start.setup.task.clone(),
        seed: rec.start.setup.seed,
        outcome: rec.end.outcome,
        steps: rec.end.steps,
        duration: end,
        evaluations,
        intervals,
        switches,
        events,
    })
}

/// One camera image at a switch, re-encoded small for the page.
#[derive(Debug, Clone, PartialEq)]
pub struct Thumbnail {
    /// Camera name.
    pub camera: String,
    /// Width of the thumbnail in pixels.
    pub width: usize,
    /// Height of the thumbnail in pixels.
    pub height: usize,
    /// Baseline JPEG.
    pub jpeg: Vec<u8>,
}

/// The frames shown at a switch.
#[derive(Debug, Clone, PartialEq)]
pub struct SwitchFrames {
    /// The recorded step the frames were taken at (the first step at or after the switch's
    /// step that has frames).
    pub step: u64,
    /// One thumbnail per camera, in camera order.
    pub images: Vec<Thumbnail>,
}

/// Thumbnails are at most this wide (pixels); larger frames are shrunk by an integer factor
/// (box filter).
pub const THUMBNAIL_WIDTH: usize = 160;
/// JPEG quality of thumbnails.
pub const THUMBNAIL_QUALITY: u8 = 80;

/// Shrinks `rgb` (`width x height`) by the smallest integer factor that makes it at most
/// `max_width` wide, averaging each factor x factor block; returns `(width, height, rgb)`.
pub fn shrink(
    rgb: &[u8],
    width: usize,
    height: usize,
    max_width: usize,
) -> (usize, usize, Vec<u8>) {
    let f = width.div_ceil(max_width.max(1)).max(1);
    if f == 1 {
        return (width, height, rgb.to_vec());
    }
    let (w, h) = ((width / f).max(1), (height / f).max(1));
    let mut out = vec![0u8; w * h * 3];
    for y in 0..h {
        for x in 0..w {
            for c in 0..3 {
                let mut sum = 0u32;
                let mut n = 0u32;
                for dy in 0..f {
                    for dx in 0..f {
                        let (sx, sy) = (x * f + dx, y * f + dy);
                        if sx < width && sy < height {
                            sum += u32::from(rgb[(sy * width + sx) * 3 + c]);
                            n += 1;
                        }
                    }
                }
                out[(y * w + x) * 3 + c] = ((sum + n / 2) / n.max(1)) as u8;
            }
        }
    }
    (w, h, out)
}

/// The recorded step whose frames stand for `step`: `step` itself, else the last one before it
/// with frames (the capture in force there, in a recording captured on demand), else the first
/// one after it; `None` past the recording's last step.
fn frame_step(rec: &Recording, step: u64) -> Option<u64> {
    if rec.steps.last().is_none_or(|last| step > last.step) {
        return None;
    }
    let before = rec.frame_sets.iter().rev().find(|f| f.step <= step);
    before
        .or_else(|| rec.frame_sets.iter().find(|f| f.step >= step))
        .map(|f| f.step)
}

/// The camera frames in force at `step` (those of `step`, else of the last step before it with
/// frames, else of the first after it), as thumbnails; `None` when the recording has no frames
/// or ends before `step`.
pub fn frames_at(rec: &Recording, step: u64) -> Result<Option<SwitchFrames>, ReportError> {
    let Some(at) = frame_step(rec, step) else {
        return Ok(None);
    };
    let path = rec.path.display().to_string();
    let set = match rec.frames(at..at + 1)?.next() {
        Some(set) => set?,
        None => return Ok(None),
    };
    let mut images = Vec::new();
    for (camera, frame) in rec.start.cameras.iter().zip(set.frames.iter()) {
        let (w, h, rgb) = shrink(&frame.rgb, frame.width, frame.height, THUMBNAIL_WIDTH);
        let mut jpeg = Vec::new();
        runtime::recording::encode_jpeg(&mut jpeg, &rgb, w, h, THUMBNAIL_QUALITY).map_err(
            |reason| ReportError::Recording {
                path: path.clone(),
                reason: format!("camera {camera} at step {at}: {reason}"),
            },
        )?;
        images.push(Thumbnail {
            camera: camera.clone(),
            width: w,
            height: h,
            jpeg,
        });
    }
    Ok(Some(SwitchFrames { step: at, images }))
}

/// [`frames_at`] for many steps in one pass over the recording (the stored images are read
/// without decoding, and only the chosen ones are decoded): entry `k` is the frames at
/// `steps[k]`, or `None` when the recording has no frames or ends before it.
pub fn frames_at_steps(
    rec: &Recording,
    steps: &[u64],
) -> Result<Vec<Option<SwitchFrames>>, ReportError> {
    let path = rec.path.display().to_string();
    // The recorded step whose frames each request shows.
    let chosen: Vec<Option<u64>> = steps.iter().map(|s| frame_step(rec, *s)).collect();
    let (Some(lo), Some(hi)) = (
        chosen.iter().flatten().min().copied(),
        chosen.iter().flatten().max().copied(),
    ) else {
        return Ok(vec![None; steps.len()]);
    };
    let mut found: std::collections::BTreeMap<u64, SwitchFrames> = Default::default();
    for set in rec.encoded_frames(lo..hi + 1)? {
        let set = set?;
        let step = set.info.step;
        if found.contains_key(&step) || !chosen.contains(&Some(step)) {
            continue;
        }
        let mut images = Vec::new();
        for ((camera, info), message) in rec
            .start
            .cameras
            .iter()
            .zip(&set.info.frames)
            .zip(&set.messages)
        {
            let bad = |reason: String| ReportError::Recording {
                path: path.clone(),
                reason: format!("camera {camera} at step {step}: {reason}"),
            };
            let image = runtime::recording::decode_compressed_image(message).map_err(bad)?;
            let (w, h, rgb) = runtime::recording::decode_jpeg(&image.data).map_err(bad)?;
            if (w, h) != (info.width, info.height) {
                return Err(bad(format!(
                    "a {w}x{h} image where /frames says {}x{}",
                    info.width, info.height
                )));
            }
            let (tw, th, small) = shrink(&rgb, w, h, THUMBNAIL_WIDTH);
            let mut jpeg = Vec::new();
            runtime::recording::encode_jpeg(&mut jpeg, &small, tw, th, THUMBNAIL_QUALITY)
                .map_err(bad)?;
            images.push(Thumbnail {
                camera: camera.clone(),
                width: tw,
                height: th,
                jpeg,
            });
        }
        found.insert(step, SwitchFrames { step, images });
    }
    Ok(chosen
        .iter()
        .map(|c| c.and_then(|s| found.get(&s).cloned()))
        .collect())
}
