//! Writing recordings: [`RecordingWriter`] (one file) and [`McapSink`] (the loop's sink).

use super::image::{encode_compressed_image, encode_jpeg, COMPRESSED_IMAGE_DESCRIPTOR};
use super::reader::{FrameInfo, FrameSetInfo};
use super::{camera_topic, schemas, topics, RecordingError, SegmentInfo, FORMAT_VERSION, PROFILE};
use crate::record::{
    EpisodeEnd, EpisodeStart, EpisodeStats, FrameSet, Record, RecordError, RecordSink,
};
use robot::operator::Outcome;
use serde::Serialize;
use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Write as _};
use std::path::{Path, PathBuf};
use std::time::Duration;

/// Settings of the writer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WriterOptions {
    /// JPEG quality of camera frames (1-100).
    pub jpeg_quality: u8,
    /// Target uncompressed MCAP chunk size in bytes.
    pub chunk_size: u64,
    /// zstd level of chunk compression (0: zstd's default, 3).
    pub compression_level: u32,
}

impl Default for WriterOptions {
    fn default() -> Self {
        WriterOptions {
            jpeg_quality: 90,
            chunk_size: 4 << 20,
            compression_level: 1,
        }
    }
}

struct Channels {
    start: u16,
    end: u16,
    segment: u16,
    frames: u16,
    step: u16,
    command: u16,
    proposal: u16,
    evaluation: u16,
    fault: u16,
    operator: u16,
    authority: u16,
    world: u16,
    cameras: Vec<u16>,
}

/// Writes one recording (see the module docs of [`super`]). Created with the episode's
/// [`EpisodeStart`], fed its records, finished with its [`EpisodeEnd`].
pub struct RecordingWriter {
    path: PathBuf,
    tmp: Option<fileio::AtomicFile>,
    writer: Option<mcap::Writer<BufWriter<File>>>,
    channels: Channels,
    topics: BTreeMap<u16, String>,
    sequence: BTreeMap<u16, u32>,
    counts: BTreeMap<String, u64>,
    start: EpisodeStart,
    options: WriterOptions,
    last_time: Duration,
    jpeg: Vec<u8>,
    proto: Vec<u8>,
    json: Vec<u8>,
}

fn ns(d: Duration) -> u64 {
    u64::try_from(d.as_nanos()).unwrap_or(u64::MAX)
}

impl RecordingWriter {
    /// Starts the recording that will appear at `path` (a temporary file beside it until
    /// [`finish`](Self::finish)); registers every channel and writes `start`.
    pub fn create(
        path: &Path,
        start: &EpisodeStart,
        options: WriterOptions,
    ) -> Result<Self, RecordingError> {
        let shown = path.display().to_string();
        let io = |source| RecordingError::Io {
            path: shown.clone(),
            source,
        };
        // Recordings are never replaced: refuse an existing path before recording anything.
        if std::fs::symlink_metadata(path).is_ok() {
            return Err(io(std::io::Error::new(
                std::io::ErrorKind::AlreadyExists,
                "exists; a recording is never replaced",
            )));
        }
        // A temporary file beside it (removed if the writer is dropped, on SIGINT/SIGTERM, and
        // by the next write to the directory after a kill), with the usual mode.
        let tmp = fileio::AtomicFile::create(path).map_err(io)?;
        let file = tmp.file().try_clone().map_err(io)?;
        let mcap_err = |e: mcap::McapError| RecordingError::Write {
            path: shown.clone(),
            reason: format!("MCAP writer: {e}"),
        };
        let mut w = mcap::WriteOptions::new()
            .profile(PROFILE)
            .library(concat!("autointervene ", env!("CARGO_PKG_VERSION")))
            .compression(Some(mcap::Compression::Zstd))
            .compression_level(options.compression_level)
            .compression_threads(0)
            .chunk_size(Some(options.chunk_size))
            .create(BufWriter::with_capacity(1 << 20, file))
            .map_err(mcap_err)?;
        let mut topics = BTreeMap::new();
        let mut json_channel = |w: &mut mcap::Writer<_>, topic: &str, schema: serde_json::Value| {
            let name = schema["title"]
                .as_str()
                .expect("schemas have titles")
                .to_string();
            let data = serde_json::to_vec(&schema).expect("schemas serialise");
            let sid = w.add_schema(&name, "jsonschema", &data)?;
            let id = w.add_channel(sid, topic, "json", &BTreeMap::new())?;
            topics.insert(id, topic.to_string());
            Ok::<u16, mcap::McapError>(id)
        };
        let mut ch = Channels {
            start: json_channel(&mut w, topics::EPISODE_START, schemas::episode_start())
                .map_err(mcap_err)?,
            end: json_channel(&mut w, topics::EPISODE_END, schemas::episode_end())
                .map_err(mcap_err)?,
            segment: json_channel(&mut w, topics::SEGMENT, schemas::segment()).map_err(mcap_err)?,
            frames: json_channel(&mut w, topics::FRAMES, schemas::frame_set()).map_err(mcap_err)?,
            step: json_channel(&mut w, topics::STEP, schemas::step()).map_err(mcap_err)?,
            command: json_channel(&mut w, topics::COMMAND, schemas::command()).map_err(mcap_err)?,
            proposal: json_channel(&mut w, topics::PROPOSAL, schemas::proposal())
                .map_err(mcap_err)?,
            evaluation: json_channel(&mut w, topics::EVALUATION, schemas::evaluation())
                .map_err(mcap_err)?,
            fault: json_channel(&mut w, topics::FAULT, schemas::fault()).map_err(mcap_err)?,
            operator: json_channel(&mut w, topics::OPERATOR, schemas::operator())
                .map_err(mcap_err)?,
            authority: json_channel(&mut w, topics::AUTHORITY, schemas::authority_change())
                .map_err(mcap_err)?,
            world: json_channel(&mut w, topics::WORLD, schemas::world()).map_err(mcap_err)?,
            cameras: Vec::new(),
        };
        let image_schema = w
            .add_schema(
                "foxglove.CompressedImage",
                "protobuf",
                COMPRESSED_IMAGE_DESCRIPTOR,
            )
            .map_err(mcap_err)?;
        for name in &start.cameras {
            let topic = camera_topic(name);
            let meta = BTreeMap::from([("camera".to_string(), name.clone())]);
            let id = w
                .add_channel(image_schema, &topic, "protobuf", &meta)
                .map_err(mcap_err)?;
            if ch.cameras.contains(&id) {
                return Err(RecordingError::Write {
                    path: shown,
                    reason: format!("camera {name:?} is named twice"),
                });
            }
            topics.insert(id, topic);
            ch.cameras.push(id);
        }
        w.write_metadata(&mcap::records::Metadata {
            name: "autointervene".into(),
            metadata: BTreeMap::from([("format_version".to_string(), FORMAT_VERSION.to_string())]),
        })
        .map_err(mcap_err)?;
        let counts = topics.values().map(|t| (t.clone(), 0)).collect();
        let mut out = RecordingWriter {
            path: path.to_path_buf(),
            tmp: Some(tmp),
            writer: Some(w),
            channels: ch,
            topics,
            sequence: BTreeMap::new(),
            counts,
            start: start.clone(),
            options,
            last_time: start.time,
            jpeg: Vec::new(),
            proto: Vec::new(),
            json: Vec::new(),
        };
        let id = out.channels.start;
        out.json_message(id, start.time, start)?;
        Ok(out)
    }

    /// The file this writer will produce.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Messages written so far, per topic (every channel listed, zeros included).
    pub fn counts(&self) -> &BTreeMap<String, u64> {
        &self.counts
    }

    /// The latest time seen in any record.
    pub fn last_time(&self) -> Duration {
        self.last_time
    }

    fn err(&self, reason: String) -> RecordingError {
        RecordingError::Write {
            path: self.path.display().to_string(),
            reason,
        }
    }

    fn raw_message(&mut self, channel: u16, time: Duration) -> Result<(), RecordingError> {
        let seq = self.sequence.entry(channel).or_insert(0);
        let header = mcap::records::MessageHeader {
            channel_id: channel,
            sequence: *seq,
            log_time: ns(time),
            publish_time: ns(time),
        };
        *seq = seq.wrapping_add(1);
        self.last_time = self.last_time.max(time);
        let data = if self.channels.cameras.contains(&channel) {
            &self.proto
        } else {
            &self.json
        };
        let w = self.writer.as_mut().expect("open until finish");
        if let Err(e) = w.write_to_known_channel(&header, data) {
            return Err(self.err(format!("MCAP writer: {e}")));
        }
        *self
            .counts
            .get_mut(&self.topics[&channel])
            .expect("every channel counted") += 1;
        Ok(())
    }

    fn json_message<T: Serialize>(
        &mut self,
        channel: u16,
        time: Duration,
        value: &T,
    ) -> Result<(), RecordingError> {
        self.json.clear();
        serde_json::to_writer(&mut self.json, value)
            .map_err(|e| self.err(format!("{}: {e}", self.topics[&channel])))?;
        self.raw_message(channel, time)
    }

    fn frames(&mut self, set: &FrameSet) -> Result<(), RecordingError> {
        let cams = self.start.cameras.len();
        if set.frames.len() != cams {
            return Err(self.err(format!(
                "step {}: {} frames for {cams} cameras",
                set.step,
                set.frames.len()
            )));
        }
        let mut info = FrameSetInfo {
            step: set.step,
            frames: Vec::with_capacity(cams),
        };
        for (frame, name) in set.frames.iter().zip(&self.start.cameras) {
            frame
                .check()
                .map_err(|e| self.err(format!("step {}, camera {name}: {e}", set.step)))?;
            info.frames.push(FrameInfo {
                camera: name.clone(),
                seq: frame.seq,
                time: frame.time,
                width: frame.width,
                height: frame.height,
            });
        }
        let time = set
            .frames
            .iter()
            .map(|f| f.time)
            .max()
            .unwrap_or(self.last_time);
        self.json_message(self.channels.frames, time, &info)?;
        for k in 0..cams {
            let frame = &set.frames[k];
            encode_jpeg(
                &mut self.jpeg,
                &frame.rgb,
                frame.width,
                frame.height,
                self.options.jpeg_quality,
            )
            .map_err(|e| self.err(format!("step {}: {e}", set.step)))?;
            encode_compressed_image(
                &mut self.proto,
                frame.time,
                &self.start.cameras[k],
                &self.jpeg,
                "jpeg",
            );
            self.raw_message(self.channels.cameras[k], frame.time)?;
        }
        Ok(())
    }

    /// Writes one step's images as stored elsewhere (a segment cut from a recording): the
    /// `/frames` entry and each camera's `foxglove.CompressedImage` bytes, unchanged.
    pub fn write_encoded_frames(
        &mut self,
        set: &super::EncodedFrameSet,
    ) -> Result<(), RecordingError> {
        let cams = &self.start.cameras;
        if set.messages.len() != cams.len()
            || set.info.frames.len() != cams.len()
            || set
                .info
                .frames
                .iter()
                .zip(cams)
                .any(|(f, c)| &f.camera != c)
        {
            return Err(self.err(format!(
                "step {}: images of cameras {:?} for cameras {cams:?}",
                set.info.step,
                set.info
                    .frames
                    .iter()
                    .map(|f| &f.camera)
                    .collect::<Vec<_>>()
            )));
        }
        let time = set
            .info
            .frames
            .iter()
            .map(|f| f.time)
            .max()
            .unwrap_or(self.last_time);
        self.json_message(self.channels.frames, time, &set.info)?;
        for (k, msg) in set.messages.iter().enumerate() {
            self.proto.clear();
            self.proto.extend_from_slice(msg);
            self.raw_message(self.channels.cameras[k], set.info.frames[k].time)?;
        }
        Ok(())
    }

    /// Writes one record. `EpisodeStart` and `EpisodeEnd` are refused: they are
    /// [`create`](Self::create)'s and [`finish`](Self::finish)'s.
    pub fn write(&mut self, record: &Record) -> Result<(), RecordingError> {
        let c = &self.channels;
        match record {
            Record::EpisodeStart(_) => Err(self
                .err("a second EpisodeStart in one recording (finish the episode first)".into())),
            Record::EpisodeEnd(_) => {
                Err(self.err("EpisodeEnd goes through RecordingWriter::finish".into()))
            }
            Record::Frames(set) => self.frames(set),
            Record::Step(r) => self.json_message(c.step, r.time, r),
            Record::Command(r) => self.json_message(c.command, r.time, r),
            Record::Proposal(r) => self.json_message(c.proposal, r.ready, r.as_ref()),
            Record::Evaluation(r) => self.json_message(c.evaluation, r.time, r.as_ref()),
            Record::Fault(r) => self.json_message(c.fault, r.time, r),
            Record::Operator(r) => self.json_message(c.operator, r.time, r),
            Record::Authority(r) => self.json_message(c.authority, r.time, r),
            Record::World(r) => self.json_message(c.world, r.time, r),
        }
    }

    /// Writes the `/segment` message of a segment file.
    pub fn write_segment(&mut self, info: &SegmentInfo) -> Result<(), RecordingError> {
        let t = self.start.time;
        self.json_message(self.channels.segment, t, info)
    }

    /// Writes `end` and the `episode` metadata record, closes the MCAP file, syncs it and
    /// renames it into place. Refuses to replace an existing file. Returns the message counts.
    pub fn finish(mut self, end: &EpisodeEnd) -> Result<BTreeMap<String, u64>, RecordingError> {
        let id = self.channels.end;
        self.json_message(id, end.time.max(self.last_time), end)?;
        let s = &self.start;
        let ident = |i: &Option<crate::record::Identity>| {
            i.as_ref()
                .map(|i| (i.path.clone(), i.hash.clone()))
                .unwrap_or_default()
        };
        let (policy, policy_hash) = ident(&s.policy);
        let (memory, memory_hash) = ident(&s.memory);
        let meta = BTreeMap::from(
            [
                ("episode", end.episode.to_string()),
                ("task", s.setup.task.clone()),
                ("outcome", json_word(&end.outcome)),
                ("success", end.outcome.is_success().to_string()),
                ("judged_by", end.judged_by.clone()),
                ("steps", end.steps.to_string()),
                ("start", json_word(&s.start)),
                ("policy", policy),
                ("policy_hash", policy_hash),
                ("memory", memory),
                ("memory_hash", memory_hash),
            ]
            .map(|(k, v)| (k.to_string(), v)),
        );
        let path = self.path.display().to_string();
        let mcap_err = |e: mcap::McapError| RecordingError::Write {
            path: path.clone(),
            reason: format!("MCAP writer: {e}"),
        };
        let mut w = self.writer.take().expect("open until finish");
        w.write_metadata(&mcap::records::Metadata {
            name: "episode".into(),
            metadata: meta,
        })
        .map_err(mcap_err)?;
        w.finish().map_err(mcap_err)?;
        let io = |source| RecordingError::Io {
            path: path.clone(),
            source,
        };
        let mut buf = w.into_inner();
        buf.flush().map_err(io)?;
        let file = buf.into_inner().map_err(|e| io(e.into_error()))?;
        file.sync_all().map_err(io)?;
        drop(file);
        let tmp = self.tmp.take().expect("open until finish");
        tmp.commit_new().map_err(|source| RecordingError::Io {
            path: path.clone(),
            source,
        })?;
        Ok(std::mem::take(&mut self.counts))
    }
}

fn json_word<T: Serialize>(v: &T) -> String {
    match serde_json::to_value(v) {
        Ok(serde_json::Value::String(s)) => s,
        Ok(other) => other.to_string(),
        Err(_) => String::new(),
    }
}

/// One finished recording of a [`McapSink`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Finished {
    /// The file.
    pub path: PathBuf,
    /// Messages per topic.
    pub counts: BTreeMap<String, u64>,
    /// How it ended.
    pub outcome: Outcome,
}

/// The intervention loop's [`RecordSink`]: one recording per episode in a directory, named
/// `{prefix}-{episode:06}.mcap`. An existing file is never replaced (the episode's write
/// fails instead). An episode still open at [`close`](RecordSink::close) or drop (a stopped
/// loop) is finished as [`Outcome::Aborted`], judged by `recorder`, with the tally of what
/// was recorded.
pub struct McapSink {
    dir: PathBuf,
    prefix: String,
    options: WriterOptions,
    open: Option<RecordingWriter>,
    finished: Vec<Finished>,
}

impl McapSink {
    /// A sink writing into `dir` (created if missing).
    pub fn new(dir: &Path, prefix: &str, options: WriterOptions) -> Result<Self, RecordingError> {
        std::fs::create_dir_all(dir).map_err(|source| RecordingError::Io {
            path: dir.display().to_string(),
            source,
        })?;
        Ok(McapSink {
            dir: dir.to_path_buf(),
            prefix: prefix.to_string(),
            options,
            open: None,
            finished: Vec::new(),
        })
    }

    /// The path of episode `episode`'s recording.
    pub fn path_of(&self, episode: u64) -> PathBuf {
        self.dir.join(format!("{}-{episode:06}.mcap", self.prefix))
    }

    /// The recordings finished so far, in order.
    pub fn finished(&self) -> &[Finished] {
        &self.finished
    }

    fn finish_open(&mut self, end: Option<&EpisodeEnd>) -> Result<(), RecordingError> {
        let Some(w) = self.open.take() else {
            return Ok(());
        };
        let path = w.path().to_path_buf();
        let end = match end {
            Some(e) => e.clone(),
            None => {
                let n = |t: &str| w.counts().get(t).copied().unwrap_or(0);
                tracing::warn!(
                    "recording {}: episode cut short, finished as aborted",
                    path.display()
                );
                EpisodeEnd {
                    episode: w.start.episode,
                    time: w.last_time(),
                    steps: n(topics::STEP),
                    outcome: Outcome::Aborted,
                    judged_by: "recorder".into(),
                    stats: EpisodeStats {
                        cycles: n(topics::COMMAND),
                        steps: n(topics::STEP),
                        proposals: n(topics::PROPOSAL),
                        evaluations: n(topics::EVALUATION),
                        faults: n(topics::FAULT),
                        ..EpisodeStats::default()
                    },
                }
            }
        };
        let counts = w.finish(&end)?;
        self.finished.push(Finished {
            path,
            counts,
            outcome: end.outcome,
        });
        Ok(())
    }

    fn write_record(&mut self, record: &Record) -> Result<(), RecordingError> {
        match record {
            Record::EpisodeStart(start) => {
                self.finish_open(None)?;
                let path = self.path_of(start.episode);
                if path.exists() {
                    return Err(RecordingError::Write {
                        path: path.display().to_string(),
                        reason: "exists; recordings are never replaced".into(),
                    });
                }
                self.open = Some(RecordingWriter::create(&path, start, self.options)?);
                Ok(())
            }
            Record::EpisodeEnd(end) => {
                if self.open.is_none() {
                    return Err(RecordingError::Write {
                        path: self.dir.display().to_string(),
                        reason: format!(
                            "EpisodeEnd of episode {} with no episode open",
                            end.episode
                        ),
                    });
                }
                self.finish_open(Some(end))
            }
            other => match self.open.as_mut() {
                Some(w) => w.write(other),
                None => Err(RecordingError::Write {
                    path: self.dir.display().to_string(),
                    reason: "a record before any EpisodeStart".into(),
                }),
            },
        }
    }
}

impl RecordSink for McapSink {
    fn write(&mut self, record: &Record) -> Result<(), RecordError> {
        self.write_record(record).map_err(Into::into)
    }
    fn close(&mut self) -> Result<(), RecordError> {
        self.finish_open(None).map_err(Into::into)
    }
}

impl Drop for McapSink {
    fn drop(&mut self) {
        if let Err(e) = self.finish_open(None) {
            tracing::error!("recording: {e}");
        }
    }
}
