//! The training set of a manifest: every step of every recording (demonstrations and
//! intervention segments) as one row (the camera images resized to the network's input, the
//! 28-dim state, the executed 14-dim action), the training examples the manifest's rule makes
//! valid, each with its sampling weight, and the normalisation statistics.
//!
//! Images are resized exactly as the deployed adapter resizes them
//! ([`policy_adapters::preprocess::ImagePreprocessor`], bilinear, PyTorch's pixel centres) and
//! kept as u8 (the resized `[0, 1]` value rounded to 1/255; the adapter feeds the network the
//! unrounded value, at most 0.002 away), so one row costs `C * 3 * h * w` bytes.

use crate::error::TrainError;
use policy_adapters::preprocess::{ChannelOrder, ImagePreprocessor, Normalization, Resize};
use policy_adapters::{Pixels, STATE_DIM};
use rayon::prelude::*;
use runtime::adapt::{Entry, Examples, Manifest, Set};
use runtime::recording::{Kind, Recording};
use std::ops::Range;
use std::path::{Path, PathBuf};

/// One trajectory of the training set.
#[derive(Debug, Clone, PartialEq)]
pub struct Trajectory {
    /// The recording.
    pub path: PathBuf,
    /// `D(k)` or `ΔD(k)`.
    pub set: Set,
    /// Demonstration or segment (or rollout).
    pub kind: Kind,
    /// Task label.
    pub task: String,
    /// Its rows in the data set.
    pub rows: Range<usize>,
    /// Valid examples (the first `examples` rows).
    pub examples: usize,
    /// Idle steps of the recording left out (see [`idle_steps`]).
    pub idle_dropped: usize,
    /// Sampling weight of each of its examples: the manifest's, times the recording's
    /// examples over the examples left after dropping idle steps (so the trajectory, and with
    /// it each collection, keeps the total weight the manifest gave it).
    pub sample_weight: f64,
}

/// The decoded training set.
#[derive(Debug, Clone, PartialEq)]
pub struct Dataset {
    /// Camera names, in package order (the first recording's).
    pub cameras: Vec<String>,
    /// Network input height.
    pub height: usize,
    /// Network input width.
    pub width: usize,
    /// `[rows, C, 3, h, w]` u8 images.
    pub images: Vec<u8>,
    /// `[rows, 28]` states.
    pub states: Vec<f32>,
    /// `[rows, 14]` executed actions.
    pub actions: Vec<f32>,
    /// For each row: one past the last row of its trajectory (chunks are padded there).
    pub row_end: Vec<usize>,
    /// The trajectories, in manifest order.
    pub trajectories: Vec<Trajectory>,
    /// Each example's row.
    pub example_rows: Vec<usize>,
    /// Each example's sampling weight.
    pub example_weights: Vec<f64>,
    /// Each example's collection.
    pub example_sets: Vec<Set>,
}

/// One decoded recording.
struct Loaded {
    /// Steps of the recording (before idle steps were dropped).
    steps: usize,
    images: Vec<u8>,
    states: Vec<f32>,
    actions: Vec<f32>,
    kind: Kind,
    task: String,
}

/// Where a manifest path points: as written (relative to the working directory, as `adapt
/// plan` writes them), else relative to the manifest's directory.
pub fn resolve(path: &Path, manifest: &Path) -> Result<PathBuf, TrainError> {
    if path.is_absolute() || path.exists() {
        return Ok(path.to_path_buf());
    }
    let beside = manifest.parent().unwrap_or(Path::new(".")).join(path);
    if beside.exists() {
        return Ok(beside);
    }
    Err(TrainError::Data(format!(
        "{}: recording {} not found (neither in the working directory nor at {})",
        manifest.display(),
        path.display(),
        beside.display()
    )))
}

impl Dataset {
    /// Number of rows (steps).
    pub fn rows(&self) -> usize {
        self.row_end.len()
    }

    /// Bytes of one row's images.
    pub fn image_len(&self) -> usize {
        self.cameras.len() * 3 * self.height * self.width
    }

    /// Reads every recording of `manifest` (read from `manifest_path`), resizing images to
    /// `height x width` and, with `idle_tolerance > 0`, leaving out each recording's idle steps
    /// ([`idle_steps`]); `progress(done, total)` after each recording.
    pub fn load(
        manifest: &Manifest,
        manifest_path: &Path,
        height: usize,
        width: usize,
        idle_tolerance: f32,
        progress: &(dyn Fn(usize, usize) + Sync),
    ) -> Result<Dataset, TrainError> {
        if manifest.trajectories.is_empty() {
            return Err(TrainError::Data(format!(
                "{}: the manifest lists no trajectories",
                manifest_path.display()
            )));
        }
        let paths: Vec<PathBuf> = manifest
            .trajectories
            .iter()
            .map(|e| resolve(&e.path, manifest_path))
            .collect::<Result<_, _>>()?;
        let cameras = Recording::open(&paths[0])?.start.cameras.clone();
        if cameras.is_empty() {
            return Err(TrainError::Data(format!(
                "{}: a recording without cameras",
                paths[0].display()
            )));
        }
        let done = std::sync::atomic::AtomicUsize::new(0);
        let total = paths.len();
        let loaded: Vec<Loaded> = manifest
            .trajectories
            .par_iter()
            .zip(&paths)
            .map(|(entry, path)| {
                let l = load_one(entry, path, &cameras, height, width, idle_tolerance)?;
                let n = done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
                progress(n, total);
                Ok(l)
            })
            .collect::<Result<_, TrainError>>()?;

        let rows: usize = loaded.iter().map(|l| l.states.len() / STATE_DIM).sum();
        let mut ds = Dataset {
            cameras,
            height,
            width,
            images: Vec::with_capacity(loaded.iter().map(|l| l.images.len()).sum()),
            states: Vec::with_capacity(rows * STATE_DIM),
            actions: Vec::with_capacity(rows * crate::ACTION_DIM),
            row_end: Vec::with_capacity(rows),
            trajectories: Vec::new(),
            example_rows: Vec::new(),
            example_weights: Vec::new(),
            example_sets: Vec::new(),
        };
        for ((entry, path), l) in manifest.trajectories.iter().zip(paths).zip(loaded) {
            let start = ds.row_end.len();
            let t = l.states.len() / STATE_DIM;
            let end = start + t;
            let rule = |t: usize| match manifest.examples {
                Examples::EveryStep => t,
                Examples::FullWindows { horizon } => {
                    (t + 1).saturating_sub(horizon.max(1) as usize)
                }
            };
            let recorded = rule(l.steps);
            if recorded as u64 != entry.examples {
                return Err(TrainError::Data(format!(
                    "{}: the manifest counts {} examples of {}, its rule gives {recorded}",
                    manifest_path.display(),
                    entry.examples,
                    path.display()
                )));
            }
            let examples = rule(t);
            let sample_weight = if examples == 0 {
                0.0
            } else {
                entry.sample_weight * recorded as f64 / examples as f64
            };
            ds.images.extend_from_slice(&l.images);
            ds.states.extend_from_slice(&l.states);
            ds.actions.extend_from_slice(&l.actions);
            ds.row_end.extend(std::iter::repeat_n(end, t));
            for r in start..start + examples {
                ds.example_rows.push(r);
                ds.example_weights.push(sample_weight);
                ds.example_sets.push(entry.set);
            }
            ds.trajectories.push(Trajectory {
                path,
                set: entry.set,
                kind: l.kind,
                task: l.task,
                rows: start..end,
                examples,
                idle_dropped: l.steps - t,
                sample_weight,
            });
        }
        if ds.example_weights.iter().all(|w| *w <= 0.0) {
            return Err(TrainError::Data(format!(
                "{}: no training example has a positive sampling weight",
                manifest_path.display()
            )));
        }
        Ok(ds)
    }
}

fn load_one(
    entry: &Entry,
    path: &Path,
    cameras: &[String],
    height: usize,
    width: usize,
    idle_tolerance: f32,
) -> Result<Loaded, TrainError> {
    let rec = Recording::open(path)?;
    rec.require_frames_every_step("a training set")?;
    let bad = |reason: String| TrainError::Data(format!("{}: {reason}", path.display()));
    if rec.steps.len() as u64 != entry.steps {
        return Err(bad(format!(
            "the manifest says {} steps, the recording has {} (re-plan the round)",
            entry.steps,
            rec.steps.len()
        )));
    }
    if rec.kind() != entry.kind {
        return Err(bad(format!(
            "the manifest says {:?}, the recording is a {:?}",
            entry.kind,
            rec.kind()
        )));
    }
    if rec.steps.is_empty() {
        return Err(bad("no steps".into()));
    }
    let order: Vec<usize> = cameras
        .iter()
        .map(|c| {
            rec.start
                .cameras
                .iter()
                .position(|r| r == c)
                .ok_or_else(|| {
                    bad(format!(
                        "camera {c:?} of the training set is not recorded (cameras: {:?})",
                        rec.start.cameras
                    ))
                })
        })
        .collect::<Result<_, _>>()?;
    let first = rec.steps[0].step;
    for (i, s) in rec.steps.iter().enumerate() {
        if s.step != first + i as u64 {
            return Err(bad(format!(
                "step {} follows step {} (steps must be consecutive)",
                s.step,
                first + i as u64 - 1
            )));
        }
        if s.state.len() != STATE_DIM || s.action.len() != crate::ACTION_DIM {
            return Err(bad(format!(
                "step {}: state has {} values and action {} (expected {STATE_DIM} and {})",
                s.step,
                s.state.len(),
                s.action.len(),
                crate::ACTION_DIM
            )));
        }
        let finite = s.state.iter().chain(&s.action).all(|v| v.is_finite());
        if !finite {
            return Err(bad(format!(
                "step {}: a state or action value is not finite",
                s.step
            )));
        }
    }
    let t = rec.steps.len();
    let c = cameras.len();
    let row_len = c * 3 * height * width;
    let mut images = vec![0u8; t * row_len];
    let mut seen = vec![false; t];
    let mut pre = ImagePreprocessor::new(
        Resize::Bilinear,
        ChannelOrder::Rgb,
        [0.0; 3],
        [1.0; 3],
        height,
        width,
    );
    let mut planar = Vec::new();
    let mut resized = vec![0f32; row_len];
    for set in rec.frames(first..first + t as u64)? {
        let set = set?;
        let row = (set.step - first) as usize;
        if seen[row] {
            return Err(bad(format!("two frame sets for step {}", set.step)));
        }
        seen[row] = true;
        let f0 = &set.frames[order[0]];
        let (h, w) = (f0.height, f0.width);
        planar.clear();
        for &k in &order {
            let f = &set.frames[k];
            if (f.height, f.width) != (h, w) || f.rgb.len() != h * w * 3 {
                return Err(bad(format!(
                    "step {}: camera {:?} delivers {}x{}, camera {:?} {w}x{h} (one size needed)",
                    set.step, rec.start.cameras[k], f.width, f.height, cameras[0]
                )));
            }
            for ch in 0..3 {
                planar.extend(f.rgb.iter().skip(ch).step_by(3));
            }
        }
        pre.run(Pixels::U8(&planar), c, h, w, &mut resized);
        for (d, v) in images[row * row_len..][..row_len].iter_mut().zip(&resized) {
            *d = (v * 255.0).round().clamp(0.0, 255.0) as u8;
        }
    }
    if let Some(row) = seen.iter().position(|s| !s) {
        return Err(bad(format!(
            "step {} has no camera frames",
            first + row as u64
        )));
    }
    let states: Vec<f32> = rec
        .steps
        .iter()
        .flat_map(|s| s.state.iter().copied())
        .collect();
    let actions: Vec<f32> = rec
        .steps
        .iter()
        .flat_map(|s| s.action.iter().copied())
        .collect();
    let idle = idle_steps(&states, &actions, idle_tolerance);
    let keep = |i: &usize| !idle[*i];
    let pick = |v: &[f32], dim: usize| -> Vec<f32> {
        (0..t)
            .filter(keep)
            .flat_map(|i| v[i * dim..][..dim].iter().copied())
            .collect()
    };
    let images = if idle.iter().any(|d| *d) {
        (0..t)
            .filter(keep)
            .flat_map(|i| images[i * row_len..][..row_len].iter().copied())
            .collect()
    } else {
        images
    };
    Ok(Loaded {
        steps: t,
        images,
        states: pick(&states, STATE_DIM),
        actions: pick(&actions, crate::ACTION_DIM),
        kind: rec.kind(),
        task: rec.start.setup.task.clone(),
    })
}

/// Which steps of a trajectory (`[T, 28]` states, `[T, 14]` executed actions) are idle: step
/// `i > 0` is idle when neither the executed action nor the 14 joint-and-gripper positions
/// moved by more than `tolerance` (radians, or metres for the grippers) in any dimension since
/// step `i - 1`. `tolerance <= 0` marks nothing.
///
/// Why training leaves them out: an operator's pause (the simulator's expert pauses 0.08-0.4 s
/// after its moves and grasps, as people do) makes chunks that hold still for a while and then
/// move, from observations that look the same throughout the pause. A policy cannot tell how
/// long it has waited, so it learns "hold, then go" from every frame of the pause, and a
/// deployment that executes fewer actions than the hold lasts re-plans from the same
/// observation into the same hold: a fixed point. Without the idle steps the chunks continue
/// the motion; steps in which the arm still settles toward a held command (a gripper closing
/// on an object) are not idle and stay.
pub fn idle_steps(states: &[f32], actions: &[f32], tolerance: f32) -> Vec<bool> {
    let t = states.len() / STATE_DIM;
    let mut idle = vec![false; t];
    if tolerance <= 0.0 {
        return idle;
    }
    let a = crate::ACTION_DIM;
    for i in 1..t {
        let still = |v: &[f32], dim: usize, n: usize| {
            v[i * dim..][..n]
                .iter()
                .zip(&v[(i - 1) * dim..][..n])
                .all(|(x, y)| (x - y).abs() <= tolerance)
        };
        idle[i] = still(actions, a, a) && still(states, STATE_DIM, 14);
    }
    idle
}

/// The smallest spread a statistic may have: a dimension that never moved in the data (an
/// idle joint's torque) would otherwise turn any deviation at deployment into a huge input.
pub const MIN_SPREAD: f32 = 1e-2;

/// `mean_std` statistics of `dim`-wide rows, the standard deviation (population) floored at
/// [`MIN_SPREAD`].
pub fn mean_std(rows: &[f32], dim: usize) -> Normalization {
    let n = (rows.len() / dim).max(1) as f64;
    let mut mean = vec![0f64; dim];
    for r in rows.chunks_exact(dim) {
        for (m, v) in mean.iter_mut().zip(r) {
            *m += *v as f64;
        }
    }
    mean.iter_mut().for_each(|m| *m /= n);
    let mut var = vec![0f64; dim];
    for r in rows.chunks_exact(dim) {
        for ((s, v), m) in var.iter_mut().zip(r).zip(&mean) {
            *s += (*v as f64 - m).powi(2);
        }
    }
    Normalization::MeanStd {
        mean: mean.iter().map(|m| *m as f32).collect(),
        std: var
            .iter()
            .map(|s| ((s / n).sqrt() as f32).max(MIN_SPREAD))
            .collect(),
    }
}

/// `min_max` statistics of `dim`-wide rows, each range widened symmetrically to at least
/// `2 * MIN_SPREAD`.
pub fn min_max(rows: &[f32], dim: usize) -> Normalization {
    let mut min = vec![f32::INFINITY; dim];
    let mut max = vec![f32::NEG_INFINITY; dim];
    for r in rows.chunks_exact(dim) {
        for ((lo, hi), v) in min.iter_mut().zip(max.iter_mut()).zip(r) {
            *lo = lo.min(*v);
            *hi = hi.max(*v);
        }
    }
    for (lo, hi) in min.iter_mut().zip(max.iter_mut()) {
        let short = 2.0 * MIN_SPREAD - (*hi - *lo);
        if short > 0.0 {
            *lo -= short / 2.0;
            *hi += short / 2.0;
        }
    }
    Normalization::MinMax { min, max }
}

/// Normalises every `dim`-wide row of `rows` with `norm` (the adapter's own formula).
pub fn normalize_rows(norm: &Normalization, rows: &[f32], dim: usize) -> Vec<f32> {
    let mut out = rows.to_vec();
    for r in out.chunks_exact_mut(dim) {
        norm.normalize(r);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn idle_steps_are_the_pauses_and_not_the_settling() {
        // Five steps of one joint (the other 13 positions and actions stay 0): a move (step
        // 1), a held command while the joint still settles (step 2: not idle), a pause (steps
        // 3, 4: the command and the position both still).
        let q = [0.0f32, 0.1, 0.15, 0.1502, 0.1502];
        let a = [0.0f32, 0.15, 0.15, 0.15, 0.15];
        let mut states = vec![0f32; 5 * STATE_DIM];
        let mut actions = vec![0f32; 5 * crate::ACTION_DIM];
        for i in 0..5 {
            states[i * STATE_DIM + 3] = q[i];
            states[i * STATE_DIM + 20] = 10.0 * i as f32; // a torque: not a position
            actions[i * crate::ACTION_DIM + 3] = a[i];
        }
        let idle = idle_steps(&states, &actions, 1e-3);
        assert_eq!(idle, [false, false, false, true, true]);
        assert_eq!(idle_steps(&states, &actions, 0.0), [false; 5]);
        // A command that moves by more than the tolerance is never idle.
        actions[4 * crate::ACTION_DIM + 3] = 0.152;
        assert_eq!(
            idle_steps(&states, &actions, 1e-3),
            [false, false, false, true, false]
        );
    }

    #[test]
    fn statistics_against_hand_computed_values() {
        // Two dims over three rows: [1, 5], [2, 5], [3, 5].
        let rows = [1.0, 5.0, 2.0, 5.0, 3.0, 5.0];
        let Normalization::MeanStd { mean, std } = mean_std(&rows, 2) else {
            panic!()
        };
        assert_eq!(mean, vec![2.0, 5.0]);
        assert!((std[0] - (2.0f32 / 3.0).sqrt()).abs() < 1e-6);
        assert_eq!(std[1], MIN_SPREAD);
        let Normalization::MinMax { min, max } = min_max(&rows, 2) else {
            panic!()
        };
        assert_eq!((min[0], max[0]), (1.0, 3.0));
        assert!((min[1] - (5.0 - MIN_SPREAD)).abs() < 1e-6);
        assert!((max[1] - (5.0 + MIN_SPREAD)).abs() < 1e-6);
        let n = normalize_rows(&min_max(&rows, 2), &rows, 2);
        assert!((n[0] + 1.0).abs() < 1e-6 && (n[4] - 1.0).abs() < 1e-6);
        assert!(n[1].abs() < 1e-5);
    }
}
