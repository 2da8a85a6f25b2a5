//! Intervention segments (the paper's Stage II): the operator-controlled intervals of
//! successful rollouts, cut out as recordings of their own (`docs/recording.md`, "Intervention
//! segments") so that they can join the next round's memory and training set.
//!
//! An interval is a maximal run of consecutive recorded steps executed by the operator. It
//! starts at the cut-in step (the first step the operator executed) and ends at the cut-out
//! step (the first step the policy executed again, exclusive) or at the episode's end.
//! Demonstrations (no policy), failed, timed-out and aborted episodes give no segments.

use crate::record::{EpisodeEnd, EpisodeStats, Record};
use crate::recording::{
    EncodedFrameSet, Kind, Recording, RecordingError, RecordingWriter, SegmentInfo, WriterOptions,
};
use engine::trajectory::Source;
use robot::rig::Authority;
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::time::Duration;

/// One operator-controlled interval of a rollout.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct Interval {
    /// The cut-in step.
    pub first_step: u64,
    /// One past the last operator step.
    pub end_step: u64,
    /// Cause of the cut-in (`monitor`, `operator`, `fault`, `episode_start`, or `unknown` when
    /// no authority record names that step).
    pub cut_in: String,
    /// Cause of the cut-out (`monitor`, `operator`, ...) or `episode_end`.
    pub cut_out: String,
}

/// Why segments could not be extracted.
#[derive(Debug, thiserror::Error)]
pub enum SegmentError {
    /// Reading or writing a recording failed.
    #[error(transparent)]
    Recording(#[from] RecordingError),
    /// The recording's steps are out of order.
    #[error("{path}: {reason}")]
    Steps {
        /// The recording.
        path: String,
        /// What is wrong.
        reason: String,
    },
}

/// The operator intervals of a recording's steps (whatever its kind and outcome).
pub fn intervals(rec: &Recording) -> Result<Vec<Interval>, SegmentError> {
    for w in rec.steps.windows(2) {
        if w[1].step != w[0].step + 1 {
            return Err(SegmentError::Steps {
                path: rec.path.display().to_string(),
                reason: format!(
                    "step {} follows step {} (steps must be consecutive)",
                    w[1].step, w[0].step
                ),
            });
        }
    }
    let cause = |step: u64, to: Authority| {
        rec.authority
            .iter()
            .rev()
            .find(|a| a.step == step && a.to == to)
            .map(|a| a.cause.clone())
    };
    let mut out = Vec::new();
    let mut i = 0;
    let n = rec.steps.len();
    while i < n {
        if rec.steps[i].authority != Authority::Operator {
            i += 1;
            continue;
        }
        let mut j = i;
        while j < n && rec.steps[j].authority == Authority::Operator {
            j += 1;
        }
        let first = rec.steps[i].step;
        let end = rec.steps[j - 1].step + 1;
        let cut_in = cause(first, Authority::Operator).unwrap_or_else(|| {
            if i == 0 && rec.start.start == Authority::Operator {
                "episode_start".into()
            } else {
                "unknown".into()
            }
        });
        let cut_out = if j == n {
            "episode_end".into()
        } else {
            cause(end, Authority::Policy).unwrap_or_else(|| "unknown".into())
        };
        out.push(Interval {
            first_step: first,
            end_step: end,
            cut_in,
            cut_out,
        });
        i = j;
    }
    Ok(out)
}

/// Settings of [`extract`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ExtractOptions {
    /// Intervals shorter than this many steps are left out (a memory stores nothing of a
    /// trajectory shorter than `H_r` anyway).
    pub min_steps: u64,
}

impl Default for ExtractOptions {
    fn default() -> Self {
        ExtractOptions { min_steps: 1 }
    }
}

/// One written segment.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct Extracted {
    /// The segment file.
    pub path: PathBuf,
    /// Its `/segment` message.
    pub info: SegmentInfo,
}

/// What [`extract`] did with a recording.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Extraction {
    /// The segments written (possibly none: a successful rollout without interventions).
    Segments(Vec<Extracted>),
    /// The recording gives no segments, and why.
    Skipped(String),
}

/// The file name of a segment of `recording`: `{stem}.seg{first:06}-{end:06}.mcap`.
pub fn segment_file_name(recording: &Path, iv: &Interval) -> String {
    let stem = recording
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "recording".into());
    format!("{stem}.seg{:06}-{:06}.mcap", iv.first_step, iv.end_step)
}

/// Cuts the intervals of a successful rollout into segment recordings in `out_dir`. Images
/// are copied as stored (no re-encoding). Existing files are never replaced.
pub fn extract(
    rec: &Recording,
    out_dir: &Path,
    options: &ExtractOptions,
) -> Result<Extraction, SegmentError> {
    match rec.kind() {
        Kind::Rollout => {}
        k => {
            return Ok(Extraction::Skipped(format!(
                "a {} recording, not a rollout",
                serde_json::to_value(k)
                    .expect("serialises")
                    .as_str()
                    .unwrap_or("?")
            )))
        }
    }
    if !rec.end.outcome.is_success() {
        return Ok(Extraction::Skipped(format!(
            "the episode ended {:?}, not in success",
            rec.end.outcome
        )));
    }
    let intervals = intervals(rec)?;
    for iv in &intervals {
        rec.require_frames_of(iv.first_step..iv.end_step, "an intervention segment")?;
    }
    std::fs::create_dir_all(out_dir).map_err(|source| RecordingError::Io {
        path: out_dir.display().to_string(),
        source,
    })?;
    let mut out = Vec::new();
    for iv in intervals {
        if iv.end_step - iv.first_step < options.min_steps {
            continue;
        }
        let path = out_dir.join(segment_file_name(&rec.path, &iv));
        out.push(write_segment(rec, &iv, &path)?);
    }
    Ok(Extraction::Segments(out))
}

enum Entry {
    Record(Record),
    Frames(EncodedFrameSet),
}

fn write_segment(rec: &Recording, iv: &Interval, path: &Path) -> Result<Extracted, SegmentError> {
    let steps = iv.first_step..iv.end_step;
    let step_time = |s: u64| rec.steps.iter().find(|r| r.step == s).map(|r| r.time);
    let t_first = step_time(iv.first_step).expect("interval steps are recorded");
    // Commands and world events up to (not including) the cut-out step's time; at the end of
    // the episode, everything to its end.
    let t_end = step_time(iv.end_step).unwrap_or(rec.end.time + Duration::from_nanos(1));
    let in_time = |t: Duration| t >= t_first && t < t_end;
    // (time, rank, entry): stable-sorted, so that a step's images come before its row.
    let mut entries: Vec<(Duration, u8, Entry)> = Vec::new();
    let mut stats = EpisodeStats::default();
    for r in rec.steps.iter().filter(|r| steps.contains(&r.step)) {
        stats.steps += 1;
        stats.operator_steps += (r.authority == Authority::Operator) as u64;
        entries.push((r.time, 2, Entry::Record(Record::Step(r.clone()))));
    }
    for r in rec.commands.iter().filter(|r| in_time(r.time)) {
        stats.cycles += 1;
        entries.push((r.time, 3, Entry::Record(Record::Command(r.clone()))));
    }
    for r in rec.proposals.iter().filter(|r| steps.contains(&r.step)) {
        stats.proposals += 1;
        entries.push((
            r.ready,
            4,
            Entry::Record(Record::Proposal(Box::new(r.clone()))),
        ));
    }
    for r in rec.evaluations.iter().filter(|r| steps.contains(&r.frame)) {
        stats.evaluations += 1;
        entries.push((
            r.time,
            5,
            Entry::Record(Record::Evaluation(Box::new(r.clone()))),
        ));
    }
    for r in rec.faults.iter().filter(|r| steps.contains(&r.step)) {
        stats.faults += 1;
        entries.push((r.time, 6, Entry::Record(Record::Fault(r.clone()))));
    }
    for r in rec.operator.iter().filter(|r| steps.contains(&r.step)) {
        entries.push((r.time, 0, Entry::Record(Record::Operator(r.clone()))));
    }
    // The cut-out's record names the first step the policy executes again (`end_step`).
    for r in rec
        .authority
        .iter()
        .filter(|r| steps.contains(&r.step) || (r.step == iv.end_step && r.to == Authority::Policy))
    {
        if r.to == Authority::Operator && r.step == iv.first_step && r.cause == "monitor" {
            stats.cut_ins += 1;
        }
        entries.push((r.time, 0, Entry::Record(Record::Authority(r.clone()))));
    }
    for r in rec.world.iter().filter(|r| in_time(r.time)) {
        entries.push((r.time, 7, Entry::Record(Record::World(r.clone()))));
    }
    for set in rec.encoded_frames(steps.clone())? {
        let set = set?;
        let t = step_time(set.info.step).unwrap_or(t_first);
        entries.push((t, 1, Entry::Frames(set)));
    }
    entries.sort_by_key(|(t, rank, _)| (*t, *rank));
    // A segment starts under the operator at its cut-in: its `/episode/start` is the
    // rollout's with `start = operator` and the time of its first message, so that it comes
    // first in log time (the cut-in's `/authority` is stamped with the cycle that decided it,
    // which may precede the first step's start).
    let mut start = rec.start.clone();
    start.start = Authority::Operator;
    start.time = entries
        .first()
        .map_or(t_first, |(t, _, _)| (*t).min(t_first));
    let info = SegmentInfo {
        source: Source::Intervention,
        recording: rec
            .path
            .file_name()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default(),
        episode: rec.start.episode,
        first_step: iv.first_step,
        end_step: iv.end_step,
        cut_in: iv.cut_in.clone(),
        cut_out: iv.cut_out.clone(),
    };
    let mut w = RecordingWriter::create(path, &start, WriterOptions::default())?;
    w.write_segment(&info)?;
    let mut last = t_first;
    for (t, _, e) in &entries {
        last = last.max(*t);
        match e {
            Entry::Record(r) => w.write(r)?,
            Entry::Frames(f) => w.write_encoded_frames(f)?,
        }
    }
    let end = EpisodeEnd {
        episode: rec.end.episode,
        time: if iv.cut_out == "episode_end" {
            rec.end.time
        } else {
            last
        },
        steps: iv.end_step - iv.first_step,
        outcome: rec.end.outcome,
        judged_by: rec.end.judged_by.clone(),
        stats,
    };
    w.finish(&end)?;
    Ok(Extracted {
        path: path.to_path_buf(),
        info,
    })
}
