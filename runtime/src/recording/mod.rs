//! Recordings: one MCAP file per episode (the format is `docs/recording.md`).
//!
//! * [`RecordingWriter`] writes one file: to a temporary name beside it, renamed into place by
//!   [`RecordingWriter::finish`] (dropping an unfinished writer deletes the temporary file, so a
//!   recording is whole or absent);
//! * [`McapSink`] is the loop's [`crate::record::RecordSink`]: a directory of recordings, one
//!   per episode, an episode cut short finished as aborted;
//! * [`Recording::open`] reads one back into the typed records, with an error naming the file
//!   for anything that is not a whole AutoIntervene recording.
//!
//! Camera frames are `foxglove.CompressedImage` (protobuf, JPEG data); every other channel is
//! JSON with a JSON Schema ([`schemas`]), so Foxglove opens a recording as it is.

mod cameras;
pub mod encode;
mod image;
mod reader;
pub mod replay;
pub mod schemas;
pub mod synthetic;
mod writer;

pub use cameras::ReplayCameras;
pub use image::{
    decode_compressed_image, decode_jpeg, encode_compressed_image, encode_jpeg, CompressedImage,
    COMPRESSED_IMAGE_DESCRIPTOR,
};
pub use reader::{EncodedFrameSet, FrameInfo, FrameSetInfo, Kind, Recording};
pub use writer::{Finished, McapSink, RecordingWriter, WriterOptions};

use engine::trajectory::Source;
use serde::{Deserialize, Serialize};

/// The MCAP header's `profile` of every recording.
pub const PROFILE: &str = "autointervene";
/// Version of the recording format (MCAP metadata `autointervene`, key `format_version`).
pub const FORMAT_VERSION: u32 = 1;

/// Expands recording arguments: a directory means every `*.mcap` in it, sorted by file name;
/// arguments keep their order.
pub fn expand_paths<P: AsRef<std::path::Path>>(
    args: &[P],
) -> Result<Vec<std::path::PathBuf>, RecordingError> {
    let mut out = Vec::new();
    for arg in args {
        let path = arg.as_ref();
        let io = |source| RecordingError::Io {
            path: path.display().to_string(),
            source,
        };
        if std::fs::metadata(path).map_err(io)?.is_dir() {
            let mut files = Vec::new();
            for entry in std::fs::read_dir(path).map_err(io)? {
                let p = entry.map_err(io)?.path();
                if p.extension().is_some_and(|e| e == "mcap") && p.is_file() {
                    files.push(p);
                }
            }
            if files.is_empty() {
                return Err(RecordingError::Foreign {
                    path: path.display().to_string(),
                    reason: "a directory without *.mcap files".into(),
                });
            }
            files.sort_by(|a, b| a.file_name().cmp(&b.file_name()));
            out.extend(files);
        } else {
            out.push(path.to_path_buf());
        }
    }
    Ok(out)
}

/// Topic of camera `name`'s images.
pub fn camera_topic(name: &str) -> String {
    format!("/camera/{name}")
}

/// Topic names of the JSON channels.
pub mod topics {
    /// [`crate::record::EpisodeStart`], the first message.
    pub const EPISODE_START: &str = "/episode/start";
    /// [`crate::record::EpisodeEnd`], the last message.
    pub const EPISODE_END: &str = "/episode/end";
    /// [`super::SegmentInfo`] (segment files only).
    pub const SEGMENT: &str = "/segment";
    /// The index of each step's camera images ([`super::FrameSetInfo`]).
    pub const FRAMES: &str = "/frames";
    /// [`crate::record::StepRecord`].
    pub const STEP: &str = "/step";
    /// [`crate::record::CommandRecord`].
    pub const COMMAND: &str = "/command";
    /// [`crate::record::ProposalRecord`].
    pub const PROPOSAL: &str = "/proposal";
    /// [`crate::record::EvaluationRecord`].
    pub const EVALUATION: &str = "/evaluation";
    /// [`crate::record::FaultRecord`].
    pub const FAULT: &str = "/fault";
    /// [`crate::record::OperatorRecord`].
    pub const OPERATOR: &str = "/operator";
    /// [`crate::record::AuthorityRecord`].
    pub const AUTHORITY: &str = "/authority";
    /// [`robot::environment::WorldEvent`].
    pub const WORLD: &str = "/world";
}

/// Where an intervention segment was cut from (the `/segment` channel of a segment file).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SegmentInfo {
    /// Always `intervention`.
    pub source: Source,
    /// The recording it was cut from (file name).
    pub recording: String,
    /// Episode index of that recording.
    pub episode: u64,
    /// First step (the cut-in step: the first step the operator executed).
    pub first_step: u64,
    /// One past the last step (the cut-out step, or the episode's step count).
    pub end_step: u64,
    /// Cause of the cut-in (`monitor`, `operator`, `fault`, `episode_start`).
    pub cut_in: String,
    /// Cause of the cut-out (`monitor`, `operator`, or `episode_end`).
    pub cut_out: String,
}

/// Why a recording could not be written or read. Every variant names the file. Reasons and
/// topics may quote the file's own bytes (an MCAP parser's or a JSON parser's message), so the
/// messages cut them short (`fileio::shorten`) whoever built the error.
#[derive(Debug, thiserror::Error)]
pub enum RecordingError {
    /// Filesystem trouble.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The cause.
        source: std::io::Error,
    },
    /// Not an MCAP file at all.
    #[error("{path}: not an MCAP file (no MCAP magic at its start)")]
    NotMcap {
        /// The file.
        path: String,
    },
    /// An MCAP file that ends early (a crashed writer, a partial copy).
    #[error("{path}: truncated or damaged MCAP file: {}", fileio::shorten(reason))]
    Truncated {
        /// The file.
        path: String,
        /// What the MCAP reader said.
        reason: String,
    },
    /// A whole MCAP file that is not an AutoIntervene recording.
    #[error("{path}: not an AutoIntervene recording: {}", fileio::shorten(reason))]
    Foreign {
        /// The file.
        path: String,
        /// What is missing or different.
        reason: String,
    },
    /// A message that does not decode.
    #[error(
        "{path}: message {index} on {}: {}",
        fileio::shorten(topic),
        fileio::shorten(reason)
    )]
    BadMessage {
        /// The file.
        path: String,
        /// Its channel.
        topic: String,
        /// Its index on that channel (0-based).
        index: u64,
        /// Why.
        reason: String,
    },
    /// A whole recording that lacks what its use needs (the camera frames of every step).
    #[error("{path}: {reason}")]
    Unfit {
        /// The file.
        path: String,
        /// What is missing and what needed it.
        reason: String,
    },
    /// The writer was used out of order or given a bad record.
    #[error("{path}: {reason}")]
    Write {
        /// The file.
        path: String,
        /// Why.
        reason: String,
    },
}

impl From<RecordingError> for crate::record::RecordError {
    fn from(e: RecordingError) -> Self {
        match e {
            RecordingError::Io { path, source } => crate::record::RecordError::Io { path, source },
            other => crate::record::RecordError::Other {
                path: match &other {
                    RecordingError::NotMcap { path }
                    | RecordingError::Truncated { path, .. }
                    | RecordingError::Foreign { path, .. }
                    | RecordingError::Unfit { path, .. }
                    | RecordingError::BadMessage { path, .. }
                    | RecordingError::Write { path, .. } => path.clone(),
                    RecordingError::Io { .. } => unreachable!(),
                },
                reason: match &other {
                    RecordingError::Write { reason, .. } => reason.clone(),
                    o => o.to_string(),
                },
            },
        }
    }
}

#[cfg(test)]
mod tests;
