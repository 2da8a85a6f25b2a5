//! Reading recordings back: [`Recording::open`].

use super::image::{decode_compressed_image, decode_jpeg};
use super::{topics, RecordingError, SegmentInfo, PROFILE};
use crate::record::{
    AuthorityRecord, CommandRecord, EpisodeEnd, EpisodeStart, EvaluationRecord, FaultRecord,
    FrameSet, OperatorRecord, ProposalRecord, Record, StepRecord,
};
use robot::camera::Frame;
use robot::environment::WorldEvent;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

/// One camera's frame in the `/frames` index.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FrameInfo {
    /// Camera name.
    pub camera: String,
    /// The camera's frame counter.
    pub seq: u64,
    /// Exposure time (rig clock).
    #[serde(with = "robot::secs")]
    pub time: Duration,
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
}

/// One `/frames` message: the images of one step, one per camera in camera order. Image `k` of
/// each camera channel belongs to the `k`-th `/frames` message.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FrameSetInfo {
    /// Policy step.
    pub step: u64,
    /// The frames, in camera order.
    pub frames: Vec<FrameInfo>,
}

/// What a recording holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Kind {
    /// An operator-only episode (no policy): a demonstration.
    Demonstration,
    /// An episode with a policy.
    Rollout,
    /// An intervention segment cut from a rollout (`/segment` present).
    Segment,
}

/// A recording read back (everything but the images, which [`Recording::frames`] decodes on
/// demand from the mapped file).
pub struct Recording {
    /// The file.
    pub path: PathBuf,
    /// The first message.
    pub start: EpisodeStart,
    /// The last message.
    pub end: EpisodeEnd,
    /// Where a segment came from (segment files only).
    pub segment: Option<SegmentInfo>,
    /// The `/frames` index, in order.
    pub frame_sets: Vec<FrameSetInfo>,
    /// `/step`.
    pub steps: Vec<StepRecord>,
    /// `/command`.
    pub commands: Vec<CommandRecord>,
    /// `/proposal`.
    pub proposals: Vec<ProposalRecord>,
    /// `/evaluation`.
    pub evaluations: Vec<EvaluationRecord>,
    /// `/fault`.
    pub faults: Vec<FaultRecord>,
    /// `/operator`.
    pub operator: Vec<OperatorRecord>,
    /// `/authority`.
    pub authority: Vec<AuthorityRecord>,
    /// `/world`.
    pub world: Vec<WorldEvent>,
    /// Messages per topic (every channel, zeros included).
    pub counts: BTreeMap<String, u64>,
    map: memmap2::Mmap,
}

impl std::fmt::Debug for Recording {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Recording")
            .field("path", &self.path)
            .field("episode", &self.start.episode)
            .field("steps", &self.steps.len())
            .field("counts", &self.counts)
            .finish()
    }
}

const MAGIC: &[u8] = b"\x89MCAP0\r\n";

enum Item {
    Record(Record),
    Segment(SegmentInfo),
    Index(FrameSetInfo),
    Encoded(EncodedFrameSet),
}

/// One step's camera images as stored: the `/frames` entry and each camera's
/// `foxglove.CompressedImage` message bytes (copied into segments without re-encoding).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EncodedFrameSet {
    /// The `/frames` entry.
    pub info: FrameSetInfo,
    /// The protobuf messages, in camera order.
    pub messages: Vec<Vec<u8>>,
}

/// The messages of an MCAP file in file order, read with a bound on every record's length.
///
/// `mcap::MessageStream` reads the records inside chunks with no length limit: a chunk whose
/// records claim an absurd length (a corrupted or hostile file) makes it reserve that many
/// bytes and abort the process (found by the fuzz target `recording`). This drives the
/// crate's sans-io reader over the mapped bytes with `record_length_limit`, so such a length is
/// an error.
pub(crate) struct Messages<'a> {
    bytes: &'a [u8],
    pos: usize,
    reader: mcap::sans_io::MessageReader,
}

impl<'a> Messages<'a> {
    /// The longest record accepted: the file's length (a record, or a chunk's decompressed
    /// record, larger than the whole file only arises from a corrupted length), at least 4 MiB.
    pub(crate) fn new(bytes: &'a [u8]) -> Messages<'a> {
        let limit = bytes.len().max(4 << 20);
        Messages {
            bytes,
            pos: 0,
            reader: mcap::sans_io::MessageReader::new_with_options(
                mcap::sans_io::LinearReaderOptions::default().with_record_length_limit(limit),
            ),
        }
    }
}

impl Iterator for Messages<'_> {
    type Item = mcap::McapResult<mcap::Message<'static>>;

    fn next(&mut self) -> Option<Self::Item> {
        loop {
            match self.reader.next_event()? {
                Ok(mcap::sans_io::MessageReadEvent::ReadRequest(n)) => {
                    let n = n.min(self.bytes.len() - self.pos);
                    self.reader
                        .insert(n)
                        .copy_from_slice(&self.bytes[self.pos..self.pos + n]);
                    self.reader.notify_read(n);
                    self.pos += n;
                }
                Ok(mcap::sans_io::MessageReadEvent::Message(m)) => return Some(Ok(m)),
                Err(e) => return Some(Err(e)),
            }
        }
    }
}

/// Checks, before `mcap`'s record parser sees them, that the length prefixes inside every
/// record (strings, byte arrays, maps) fit in their record: the parser reserves a claimed
/// length before reading it (up to 4 GiB for a string, unbounded for an attachment's data), so
/// a corrupted prefix would cost that much memory or abort (found by the fuzz target
/// `recording`). Reads every record once, chunks decompressed, with the same record length
/// bound as [`Messages`].
fn check_record_lengths(bytes: &[u8]) -> Result<(), String> {
    let limit = bytes.len().max(4 << 20);
    let mut reader = mcap::sans_io::LinearReader::new_with_options(
        mcap::sans_io::LinearReaderOptions::default()
            .with_record_length_limit(limit)
            .with_emit_chunks(false),
    );
    let mut pos = 0;
    while let Some(event) = reader.next_event() {
        match event.map_err(|e| e.to_string())? {
            mcap::sans_io::LinearReadEvent::ReadRequest(n) => {
                let n = n.min(bytes.len() - pos);
                reader.insert(n).copy_from_slice(&bytes[pos..pos + n]);
                reader.notify_read(n);
                pos += n;
            }
            mcap::sans_io::LinearReadEvent::Record { data, opcode } => {
                record_lengths_fit(opcode, data).map_err(|what| {
                    format!("a record (opcode 0x{opcode:02x}) has {what} longer than the record")
                })?;
            }
        }
    }
    Ok(())
}

/// Whether the length-prefixed fields of one record (MCAP specification, "Records") fit in it.
fn record_lengths_fit(opcode: u8, body: &[u8]) -> Result<(), &'static str> {
    struct Cur<'a>(&'a [u8]);
    impl Cur<'_> {
        fn skip(&mut self, n: usize) -> Result<(), &'static str> {
            if n > self.0.len() {
                return Err("a field");
            }
            self.0 = &self.0[n..];
            Ok(())
        }
        fn len(&mut self, width: usize) -> Result<usize, &'static str> {
            if width > self.0.len() {
                return Err("a length prefix");
            }
            let mut b = [0u8; 8];
            b[..width].copy_from_slice(&self.0[..width]);
            self.0 = &self.0[width..];
            let n = u64::from_le_bytes(b);
            if n > self.0.len() as u64 {
                return Err("a length-prefixed field");
            }
            Ok(n as usize)
        }
        /// A string or u32-prefixed byte array.
        fn string(&mut self) -> Result<(), &'static str> {
            let n = self.len(4)?;
            self.skip(n)
        }
        /// A map of strings to strings.
        fn string_map(&mut self) -> Result<(), &'static str> {
            let n = self.len(4)?;
            let mut inner = Cur(&self.0[..n]);
            while !inner.0.is_empty() {
                inner.string()?;
                inner.string()?;
            }
            self.skip(n)
        }
        /// A map or array of fixed-size entries.
        fn fixed(&mut self) -> Result<(), &'static str> {
            let n = self.len(4)?;
            self.skip(n)
        }
    }
    let mut c = Cur(body);
    match opcode {
        0x01 => {
            c.string()?; // profile
            c.string()?; // library
        }
        0x03 => {
            c.skip(2)?;
            c.string()?; // name
            c.string()?; // encoding
            c.string()?; // data (u32 length)
        }
        0x04 => {
            c.skip(4)?;
            c.string()?; // topic
            c.string()?; // message_encoding
            c.string_map()?; // metadata
        }
        0x07 => {
            c.skip(2)?;
            c.fixed()?; // records
        }
        0x08 => {
            c.skip(32)?;
            c.fixed()?; // message_index_offsets
            c.skip(8)?;
            c.string()?; // compression
        }
        0x09 => {
            c.skip(16)?;
            c.string()?; // name
            c.string()?; // media_type
            let n = c.len(8)?; // data (u64 length)
            c.skip(n)?;
        }
        0x0A => {
            c.skip(40)?;
            c.string()?; // name
            c.string()?; // media_type
        }
        0x0B => {
            c.skip(8 + 2 + 4 + 4 + 4 + 4 + 8 + 8)?;
            c.fixed()?; // channel_message_counts
        }
        0x0C => {
            c.string()?; // name
            c.string_map()?; // metadata
        }
        0x0D => {
            c.skip(16)?;
            c.string()?; // name
        }
        _ => {}
    }
    Ok(())
}

/// Walks the messages of a recording in file order, decoding JSON channels always and camera
/// images of the steps in `decode`.
struct Stream<'a> {
    path: String,
    inner: Messages<'a>,
    cameras: BTreeMap<String, usize>,
    index: Vec<FrameSetInfo>,
    images: Vec<usize>,
    pending: BTreeMap<usize, Vec<Option<Frame>>>,
    pending_raw: BTreeMap<usize, Vec<Option<Vec<u8>>>>,
    per_topic: BTreeMap<String, u64>,
    decode: Option<Range<u64>>,
    raw: bool,
}

impl<'a> Stream<'a> {
    fn new(
        path: &Path,
        map: &'a [u8],
        cameras: &[String],
        decode: Option<Range<u64>>,
    ) -> Result<Self, RecordingError> {
        let inner = Messages::new(map);
        Ok(Stream {
            path: path.display().to_string(),
            inner,
            cameras: cameras
                .iter()
                .enumerate()
                .map(|(i, c)| (super::camera_topic(c), i))
                .collect(),
            index: Vec::new(),
            images: vec![0; cameras.len()],
            pending: BTreeMap::new(),
            pending_raw: BTreeMap::new(),
            per_topic: BTreeMap::new(),
            decode,
            raw: false,
        })
    }

    fn bad(&self, topic: &str, index: u64, reason: String) -> RecordingError {
        RecordingError::BadMessage {
            path: self.path.clone(),
            topic: topic.to_string(),
            index,
            reason,
        }
    }

    fn image(
        &mut self,
        cam: usize,
        topic: &str,
        index: u64,
        data: &[u8],
    ) -> Result<Option<Item>, RecordingError> {
        let k = self.images[cam];
        self.images[cam] += 1;
        let Some(info) = self.index.get(k) else {
            return Err(self.bad(topic, index, "an image without its /frames entry".into()));
        };
        let step = info.step;
        if !self.decode.as_ref().is_some_and(|r| r.contains(&step)) {
            return Ok(None);
        }
        let n = self.cameras.len();
        if self.raw {
            let slots = self.pending_raw.entry(k).or_insert_with(|| vec![None; n]);
            slots[cam] = Some(data.to_vec());
            if slots.iter().all(Option::is_some) {
                let slots = self.pending_raw.remove(&k).expect("present");
                return Ok(Some(Item::Encoded(EncodedFrameSet {
                    info: self.index[k].clone(),
                    messages: slots.into_iter().map(|m| m.expect("all some")).collect(),
                })));
            }
            return Ok(None);
        }
        let fi = &info.frames[cam];
        let msg = decode_compressed_image(data).map_err(|e| self.bad(topic, index, e))?;
        if msg.format != "jpeg" || msg.frame_id != fi.camera {
            return Err(self.bad(
                topic,
                index,
                format!(
                    "format {:?}, frame_id {:?}; expected \"jpeg\", {:?}",
                    msg.format, msg.frame_id, fi.camera
                ),
            ));
        }
        let (w, h, rgb) = decode_jpeg(&msg.data).map_err(|e| self.bad(topic, index, e))?;
        if (w, h) != (fi.width, fi.height) {
            return Err(self.bad(
                topic,
                index,
                format!("image is {w}x{h}, /frames says {}x{}", fi.width, fi.height),
            ));
        }
        let frame = Frame {
            time: fi.time,
            seq: fi.seq,
            width: w,
            height: h,
            rgb,
        };
        let slots = self.pending.entry(k).or_insert_with(|| vec![None; n]);
        slots[cam] = Some(frame);
        if slots.iter().all(Option::is_some) {
            let slots = self.pending.remove(&k).expect("present");
            let frames: Vec<Frame> = slots.into_iter().map(|f| f.expect("all some")).collect();
            return Ok(Some(Item::Record(Record::Frames(FrameSet {
                step,
                frames: Arc::new(frames),
            }))));
        }
        Ok(None)
    }

    fn decode(&mut self, msg: mcap::Message<'_>) -> Result<Option<Item>, RecordingError> {
        let topic = msg.channel.topic.as_str();
        let counter = self.per_topic.entry(topic.to_string()).or_insert(0);
        let index = *counter;
        *counter += 1;
        if let Some(&cam) = self.cameras.get(topic) {
            let topic = topic.to_string();
            return self.image(cam, &topic, index, &msg.data);
        }
        fn json<T: for<'de> Deserialize<'de>>(data: &[u8]) -> Result<T, String> {
            serde_json::from_slice(data).map_err(|e| e.to_string())
        }
        let data = &msg.data[..];
        let item = match topic {
            topics::EPISODE_START => {
                json(data).map(|r| Some(Item::Record(Record::EpisodeStart(Box::new(r)))))
            }
            topics::EPISODE_END => {
                json(data).map(|r| Some(Item::Record(Record::EpisodeEnd(Box::new(r)))))
            }
            topics::SEGMENT => json(data).map(|r| Some(Item::Segment(r))),
            topics::FRAMES => json::<FrameSetInfo>(data).and_then(|r| {
                if r.frames.len() != self.cameras.len()
                    || r.frames.iter().enumerate().any(|(i, f)| {
                        self.cameras.get(&super::camera_topic(&f.camera)) != Some(&i)
                    })
                {
                    return Err(format!(
                        "frames of cameras {:?} do not match the recording's cameras",
                        r.frames.iter().map(|f| &f.camera).collect::<Vec<_>>()
                    ));
                }
                self.index.push(r.clone());
                Ok(Some(Item::Index(r)))
            }),
            topics::STEP => json(data).map(|r| Some(Item::Record(Record::Step(r)))),
            topics::COMMAND => json(data).map(|r| Some(Item::Record(Record::Command(r)))),
            topics::PROPOSAL => {
                json::<ProposalRecord>(data).and_then(|r| {
                    if r.embeddings.len() != r.views * r.dim
                        || r.actions.len() != r.horizon * r.action_dim
                    {
                        return Err(format!(
                            "proposal {} holds {} embedding values for C*D = {}*{} and {} actions for H*A = {}*{}",
                            r.id, r.embeddings.len(), r.views, r.dim, r.actions.len(), r.horizon, r.action_dim
                        ));
                    }
                    Ok(Some(Item::Record(Record::Proposal(Box::new(r)))))
                })
            }
            topics::EVALUATION => {
                json(data).map(|r| Some(Item::Record(Record::Evaluation(Box::new(r)))))
            }
            topics::FAULT => json(data).map(|r| Some(Item::Record(Record::Fault(r)))),
            topics::OPERATOR => json(data).map(|r| Some(Item::Record(Record::Operator(r)))),
            topics::AUTHORITY => json(data).map(|r| Some(Item::Record(Record::Authority(r)))),
            topics::WORLD => json(data).map(|r| Some(Item::Record(Record::World(r)))),
            _ => Ok(None),
        };
        item.map_err(|e| self.bad(topic, index, e))
    }
}

impl Iterator for Stream<'_> {
    type Item = Result<Item, RecordingError>;
    fn next(&mut self) -> Option<Self::Item> {
        loop {
            let msg = match self.inner.next()? {
                Ok(m) => m,
                Err(e) => {
                    return Some(Err(RecordingError::Truncated {
                        path: self.path.clone(),
                        reason: fileio::shorten(&e.to_string()),
                    }))
                }
            };
            match self.decode(msg) {
                Ok(Some(item)) => return Some(Ok(item)),
                Ok(None) => continue,
                Err(e) => return Some(Err(e)),
            }
        }
    }
}

impl Recording {
    /// Opens and checks a recording: an MCAP file with its footer (not truncated), the
    /// `autointervene` profile, one `/episode/start` and one `/episode/end`, every JSON message
    /// decoding into its record, and one image per camera for each `/frames` entry. Images are
    /// not decoded here ([`frames`](Self::frames) does).
    pub fn open(path: &Path) -> Result<Recording, RecordingError> {
        let shown = path.display().to_string();
        let io = |source| RecordingError::Io {
            path: shown.clone(),
            source,
        };
        let file = fileio::open_input(path).map_err(io)?;
        let len = file.metadata().map_err(io)?.len();
        if len < MAGIC.len() as u64 {
            return Err(RecordingError::NotMcap { path: shown });
        }
        // SAFETY: the file is opened read-only and recordings are never modified in place
        // (writers rename whole files into place).
        let map = unsafe { memmap2::Mmap::map(&file) }.map_err(io)?;
        if !map.starts_with(MAGIC) {
            return Err(RecordingError::NotMcap { path: shown });
        }
        let truncated = |reason: String| RecordingError::Truncated {
            path: shown.clone(),
            reason,
        };
        let foreign = |reason: String| RecordingError::Foreign {
            path: shown.clone(),
            reason,
        };
        check_record_lengths(&map).map_err(&truncated)?;
        let summary = mcap::Summary::read(&map)
            .map_err(|e| truncated(format!("{e} (no valid footer and summary)")))?
            .ok_or_else(|| foreign("it has no summary section".into()))?;
        let profile = match mcap::read::LinearReader::new(&map)
            .map_err(|e| truncated(e.to_string()))?
            .next()
        {
            Some(Ok(mcap::records::Record::Header(h))) => h.profile,
            Some(Err(e)) => return Err(truncated(e.to_string())),
            _ => return Err(truncated("no header record".into())),
        };
        if profile != PROFILE {
            return Err(foreign(format!(
                "its profile is {profile:?}, not {PROFILE:?}"
            )));
        }
        let mut counts: BTreeMap<String, u64> = summary
            .channels
            .values()
            .map(|c| (c.topic.clone(), 0))
            .collect();
        for t in [topics::EPISODE_START, topics::EPISODE_END, topics::FRAMES] {
            if !counts.contains_key(t) {
                return Err(foreign(format!("it has no {t} channel")));
            }
        }
        // The cameras come from the start message; find it first.
        let start: EpisodeStart = {
            let mut found = None;
            let stream = Messages::new(&map);
            for m in stream {
                let m = m.map_err(|e| truncated(e.to_string()))?;
                if m.channel.topic == topics::EPISODE_START {
                    found = Some(serde_json::from_slice(&m.data).map_err(|e| {
                        RecordingError::BadMessage {
                            path: shown.clone(),
                            topic: topics::EPISODE_START.into(),
                            index: 0,
                            reason: fileio::shorten(&e.to_string()),
                        }
                    })?);
                    break;
                }
            }
            found.ok_or_else(|| foreign("no /episode/start message".into()))?
        };
        for c in &start.cameras {
            let t = super::camera_topic(c);
            if !counts.contains_key(&t) {
                return Err(foreign(format!("camera {c:?} has no {t} channel")));
            }
        }
        let mut rec = Recording {
            path: path.to_path_buf(),
            start: start.clone(),
            end: EpisodeEnd {
                episode: 0,
                time: Duration::ZERO,
                steps: 0,
                outcome: robot::operator::Outcome::Aborted,
                judged_by: String::new(),
                stats: Default::default(),
            },
            segment: None,
            frame_sets: Vec::new(),
            steps: Vec::new(),
            commands: Vec::new(),
            proposals: Vec::new(),
            evaluations: Vec::new(),
            faults: Vec::new(),
            operator: Vec::new(),
            authority: Vec::new(),
            world: Vec::new(),
            counts: BTreeMap::new(),
            map,
        };
        let (mut starts, mut ends) = (0, 0);
        let mut stream = Stream::new(path, &rec.map, &start.cameras, None)?;
        let mut items = Vec::new();
        for item in stream.by_ref() {
            items.push(item?);
        }
        let images = stream.images.clone();
        for (t, n) in std::mem::take(&mut stream.per_topic) {
            counts.insert(t, n);
        }
        drop(stream);
        for item in items {
            match item {
                Item::Record(r) => match r {
                    Record::EpisodeStart(_) => starts += 1,
                    Record::EpisodeEnd(e) => {
                        ends += 1;
                        rec.end = *e;
                    }
                    Record::Frames(_) => unreachable!("images are not decoded on open"),
                    Record::Step(r) => rec.steps.push(r),
                    Record::Command(r) => rec.commands.push(r),
                    Record::Proposal(r) => rec.proposals.push(*r),
                    Record::Evaluation(r) => rec.evaluations.push(*r),
                    Record::Fault(r) => rec.faults.push(r),
                    Record::Operator(r) => rec.operator.push(r),
                    Record::Authority(r) => rec.authority.push(r),
                    Record::World(r) => rec.world.push(r),
                },
                Item::Segment(s) => {
                    if rec.segment.replace(s).is_some() {
                        return Err(foreign("two /segment messages".into()));
                    }
                }
                Item::Index(i) => rec.frame_sets.push(i),
                Item::Encoded(_) => unreachable!("images are not copied on open"),
            }
        }
        if starts != 1 || ends != 1 {
            return Err(foreign(format!(
                "{starts} /episode/start and {ends} /episode/end messages (one each expected)"
            )));
        }
        for (c, n) in start.cameras.iter().zip(images) {
            if n != rec.frame_sets.len() {
                return Err(foreign(format!(
                    "camera {c:?} has {n} images for {} /frames entries",
                    rec.frame_sets.len()
                )));
            }
        }
        rec.counts = counts;
        Ok(rec)
    }

    /// Refuses a recording without the frames of every step (one captured with
    /// `runtime.capture = "on_demand"`, or cut short), naming the first step without them
    /// and `what` needed them: a memory, a training set or a segment built from it would
    /// otherwise pair steps with another step's images.
    pub fn require_frames_every_step(&self, what: &str) -> Result<(), RecordingError> {
        self.require_frames_of(0..u64::MAX, what)
    }

    /// [`require_frames_every_step`](Self::require_frames_every_step) for the recorded steps
    /// in `steps` only (an operator interval of a collection captured with
    /// `capture = "operator_steps"`).
    pub fn require_frames_of(&self, steps: Range<u64>, what: &str) -> Result<(), RecordingError> {
        let mut sets = self
            .frame_sets
            .iter()
            .map(|f| f.step)
            .filter(|s| steps.contains(s))
            .peekable();
        let mut wanted = self.steps.iter().filter(|s| steps.contains(&s.step));
        let (mut have, mut need) = (0usize, 0usize);
        let mut missing = None;
        for s in wanted.by_ref() {
            need += 1;
            // Frame sets are in step order, one per captured step.
            while sets.peek().is_some_and(|f| *f < s.step) {
                sets.next();
                have += 1;
            }
            if sets.peek() == Some(&s.step) {
                sets.next();
                have += 1;
            } else if missing.is_none() {
                missing = Some(s.step);
            }
        }
        have += sets.count();
        if missing.is_none() && have == need {
            return Ok(());
        }
        // The recorded configuration is `DeployConfig::to_toml`'s text; one that does not
        // parse (a foreign writer) just gets no hint.
        let capture = toml::from_str::<toml::Table>(&self.start.config)
            .ok()
            .and_then(|t| {
                let capture = t.get("runtime")?.get("capture")?.clone();
                capture.try_into::<crate::config::Capture>().ok()
            });
        let hint = match capture {
            Some(crate::config::Capture::OnDemand) => {
                "; it was captured on demand ([runtime] capture = \"on_demand\"): record with \
                 capture = \"every_step\""
            }
            Some(crate::config::Capture::OperatorSteps) => {
                "; it was captured at the operator's steps only ([runtime] capture = \
                 \"operator_steps\"): record with capture = \"every_step\""
            }
            _ => "",
        };
        Err(RecordingError::Unfit {
            path: self.path.display().to_string(),
            reason: format!(
                "{what} needs the camera frames of every step{}, and this recording has {have} \
                 frame sets for {need} steps{}{hint}",
                if steps == (0..u64::MAX) {
                    String::new()
                } else {
                    format!(" in {}..{}", steps.start, steps.end)
                },
                missing.map_or(String::new(), |s| format!(
                    " (the first step without its own: {s})"
                )),
            ),
        })
    }

    /// Demonstration, rollout or segment.
    pub fn kind(&self) -> Kind {
        if self.segment.is_some() {
            Kind::Segment
        } else if self.start.policy.is_none() {
            Kind::Demonstration
        } else {
            Kind::Rollout
        }
    }

    /// The camera frames of the steps in `steps`, decoded, in order (sets outside the range
    /// are skipped without decoding).
    pub fn frames(
        &self,
        steps: Range<u64>,
    ) -> Result<impl Iterator<Item = Result<FrameSet, RecordingError>> + '_, RecordingError> {
        let stream = Stream::new(&self.path, &self.map, &self.start.cameras, Some(steps))?;
        Ok(stream.filter_map(|item| match item {
            Ok(Item::Record(Record::Frames(f))) => Some(Ok(f)),
            Ok(_) => None,
            Err(e) => Some(Err(e)),
        }))
    }

    /// The stored images of the steps in `steps`, not decoded, in order.
    pub fn encoded_frames(
        &self,
        steps: Range<u64>,
    ) -> Result<impl Iterator<Item = Result<EncodedFrameSet, RecordingError>> + '_, RecordingError>
    {
        let mut stream = Stream::new(&self.path, &self.map, &self.start.cameras, Some(steps))?;
        stream.raw = true;
        Ok(stream.filter_map(|item| match item {
            Ok(Item::Encoded(f)) => Some(Ok(f)),
            Ok(_) => None,
            Err(e) => Some(Err(e)),
        }))
    }

    /// Every record in file order, images decoded (for tests and small recordings: a long
    /// episode's frames are gigabytes decoded; use [`frames`](Self::frames)).
    pub fn records(&self) -> Result<Vec<Record>, RecordingError> {
        let stream = Stream::new(
            &self.path,
            &self.map,
            &self.start.cameras,
            Some(0..u64::MAX),
        )?;
        let mut out = Vec::new();
        for item in stream {
            if let Item::Record(r) = item? {
                out.push(r);
            }
        }
        Ok(out)
    }
}
