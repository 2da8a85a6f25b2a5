//! Re-encoding a recording with a policy package: every recorded step's camera frames and
//! state through the package's adapter, giving a trajectory with that encoder's embeddings
//! (a memory input, each adaptation round) and, on request, its proposals (calibration input).
//!
//! Each recording starts a fresh episode for the adapter (`reset`), so a package with an
//! observation history sees the steps in order, as it would have in the loop. A memory needs
//! only the embeddings: [`PolicyAdapter::embed`] runs just the observation encoder of the
//! iterative heads (Diffusion Policy, Flow Matching: no sampler steps) and ACT's one network
//! pass; calibration needs the proposals too, so it runs `propose`.

use super::{Kind, Recording, RecordingError};
use engine::trajectory::{Source, Trajectory, TrajectoryMeta};
use policy_adapters::{Observation, Pixels, PolicyAdapter};

/// Why a recording could not be re-encoded.
#[derive(Debug, thiserror::Error)]
pub enum EncodeError {
    /// The recording could not be read.
    #[error(transparent)]
    Recording(#[from] RecordingError),
    /// The recording does not fit the package, or the package failed.
    #[error("{path}: {reason}")]
    Mismatch {
        /// The recording.
        path: String,
        /// Why.
        reason: String,
    },
}

/// What to keep of each proposal.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Keep {
    /// Embeddings and the recorded actions (a memory trajectory).
    Memory,
    /// Embeddings, the recorded actions and the proposed chunks (a calibration trajectory).
    Proposals,
}

/// Re-encodes `rec` with `policy`, whose cameras are `cameras` (the package's order; the
/// recording's frames are matched by name). Actions are the recorded `/step` actions.
pub fn encode(
    rec: &Recording,
    policy: &mut dyn PolicyAdapter,
    cameras: &[String],
    keep: Keep,
) -> Result<Trajectory, EncodeError> {
    rec.require_frames_every_step("a memory or calibration trajectory")?;
    let path = rec.path.display().to_string();
    let bad = |reason: String| EncodeError::Mismatch {
        path: path.clone(),
        reason,
    };
    let order: Vec<usize> = cameras
        .iter()
        .map(|c| {
            rec.start
                .cameras
                .iter()
                .position(|r| r == c)
                .ok_or_else(|| {
                    bad(format!(
                        "the package's camera {c:?} is not recorded (cameras: {:?})",
                        rec.start.cameras
                    ))
                })
        })
        .collect::<Result<_, _>>()?;
    let steps: std::collections::HashMap<u64, usize> = rec
        .steps
        .iter()
        .enumerate()
        .map(|(i, s)| (s.step, i))
        .collect();
    policy.reset();
    let (mut embeddings, mut actions, mut proposals) = (Vec::new(), Vec::new(), Vec::new());
    let (mut views, mut dim, mut horizon, mut action_dim) = (0, 0, 0, 0);
    let mut pixels = Vec::new();
    let mut n = 0usize;
    let mut last_step = None;
    for set in rec.frames(0..u64::MAX)? {
        let set = set?;
        let Some(&row) = steps.get(&set.step) else {
            return Err(bad(format!(
                "frames of step {} without its /step row",
                set.step
            )));
        };
        if last_step.is_some_and(|l| set.step != l + 1) {
            return Err(bad(format!(
                "frames of step {} follow step {} (steps must be consecutive)",
                set.step,
                last_step.unwrap_or(0)
            )));
        }
        last_step = Some(set.step);
        let first = &set.frames[order[0]];
        let (h, w) = (first.height, first.width);
        pixels.clear();
        for &k in &order {
            let f = &set.frames[k];
            if (f.height, f.width) != (h, w) {
                return Err(bad(format!(
                    "step {}: camera {:?} is {}x{}, camera {:?} {}x{} (the package takes one size)",
                    set.step,
                    rec.start.cameras[k],
                    f.width,
                    f.height,
                    rec.start.cameras[order[0]],
                    w,
                    h
                )));
            }
            // HWC -> CHW.
            for c in 0..3 {
                pixels.extend(f.rgb.iter().skip(c).step_by(3));
            }
        }
        let step = &rec.steps[row];
        let obs = Observation {
            cameras: order.len(),
            height: h,
            width: w,
            pixels: Pixels::U8(&pixels),
            state: &step.state,
        };
        match keep {
            Keep::Memory => {
                let e = policy
                    .embed(&obs)
                    .map_err(|e| bad(format!("step {}: {e}", set.step)))?;
                if n == 0 {
                    (views, dim) = (order.len(), e.len() / order.len());
                }
                embeddings.extend_from_slice(e);
            }
            Keep::Proposals => {
                let p = policy
                    .propose(&obs)
                    .map_err(|e| bad(format!("step {}: {e}", set.step)))?;
                if n == 0 {
                    (views, dim, horizon, action_dim) =
                        (p.views(), p.embedding_dim(), p.horizon(), p.action_dim());
                }
                embeddings.extend_from_slice(p.embeddings());
                proposals.extend_from_slice(p.actions());
            }
        }
        actions.extend_from_slice(&step.action);
        n += 1;
    }
    if n == 0 {
        return Err(bad("no frames to encode".into()));
    }
    let a = rec.steps.first().map(|s| s.action.len()).unwrap_or(0);
    if actions.len() != n * a {
        return Err(bad("recorded actions of different sizes".into()));
    }
    if keep == Keep::Proposals && action_dim != a {
        return Err(bad(format!(
            "the package proposes {action_dim}-dim actions, the recording executed {a}-dim ones"
        )));
    }
    let name = recording_stem(rec);
    let meta = TrajectoryMeta {
        task: Some(rec.start.setup.task.clone()).filter(|t| !t.is_empty()),
        source: Some(match rec.kind() {
            Kind::Segment => Source::Intervention,
            _ => Source::Demo,
        }),
        success: Some(rec.end.outcome.is_success()),
    };
    let trajectory = Trajectory::from_parts(
        &name,
        meta,
        n,
        views,
        dim,
        a,
        embeddings,
        Some(actions),
        (keep == Keep::Proposals).then_some((horizon, proposals)),
    )
    .map_err(|e| bad(e.to_string()))?;
    Ok(trajectory)
}

/// [`encode`] for a memory trajectory ([`Keep::Memory`]) through a cache beside the recording,
/// for a package whose encoder does not change from package to package (a frozen pretrained
/// backbone: every adaptation round's package embeds every frame alike, so the paper's "rebuild
/// the memory with the new encoder" re-encodes nothing). `encoder_key` is the package's
/// frozen-encoder identity (`training::run::encoder_key`).
///
/// The cached trajectory is `.embeddings/STEM.KEY-DIGEST.safetensors` beside the recording,
/// KEY the encoder key's first 16 hex digits and DIGEST the recording file's xxh3-128: another
/// encoder or a changed recording looks for another file, so a stale entry is never read. It
/// is a SPEC trajectory file (f32 embeddings), written whole or not at all; one that fails to
/// load is encoded again and replaced. A cache that cannot be written (a read-only folder) is
/// skipped with a warning.
pub fn encode_cached(
    rec: &Recording,
    policy: &mut dyn PolicyAdapter,
    cameras: &[String],
    encoder_key: &str,
) -> Result<Trajectory, EncodeError> {
    use engine::trajectory::Role;
    let path = cache_path(rec, encoder_key)?;
    if path.exists() {
        match Trajectory::load(&path, Role::Memory) {
            Ok(mut t) if t.views == cameras.len() => {
                // The file's stem carries the key; the trajectory is the recording's.
                t.name = recording_stem(rec);
                return Ok(t);
            }
            Ok(_) => tracing::warn!("{}: cached views differ; encoding again", path.display()),
            Err(e) => tracing::warn!("{e}; encoding again"),
        }
    }
    let t = encode(rec, policy, cameras, Keep::Memory)?;
    let write = std::fs::create_dir_all(path.parent().expect("cache file has a folder"))
        .map_err(|e| e.to_string())
        .and_then(|_| t.save(&path, false).map_err(|e| e.to_string()));
    if let Err(e) = write {
        tracing::warn!("{}: embedding cache not written ({e})", path.display());
    }
    Ok(t)
}

/// Where [`encode_cached`] keeps `rec`'s trajectory for `encoder_key`.
pub fn cache_path(rec: &Recording, encoder_key: &str) -> Result<std::path::PathBuf, EncodeError> {
    let digest = crate::identity::file_digest(&rec.path).map_err(|e| EncodeError::Mismatch {
        path: rec.path.display().to_string(),
        reason: format!("cannot read it to hash it: {e}"),
    })?;
    let key: String = encoder_key.chars().take(16).collect();
    Ok(rec
        .path
        .parent()
        .unwrap_or(std::path::Path::new("."))
        .join(".embeddings")
        .join(format!(
            "{}.{key}-{digest}.safetensors",
            recording_stem(rec)
        )))
}

fn recording_stem(rec: &Recording) -> String {
    rec.path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "recording".into())
}
