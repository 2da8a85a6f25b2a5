//! `candump -L` log files: read, write, and play back as a transport.
//!
//! One record per line: `(SECONDS.MICROS) IFACE ID#DATA`, e.g.
//! `(1765650000.000100) can_left 2A5#0000271000004E20`. IDs of 3 hex digits are standard, of 8
//! extended; `ID#R` (optionally `ID#R<dlc>`) is a remote frame. CAN FD records (`ID##...`) and
//! error frames (CAN_ERR_FLAG set) are refused with the line number, since PiPER uses neither.
//! A trailing direction field (`R` / `T`, as python-can's canutils writer adds) is accepted.
//! Timestamps are kept to the microsecond exactly (parsed as integers, not floats).

use super::{CanTransport, TransportError};
use crate::frame::{CanFrame, TimedFrame};
use std::fs::File;
use std::io::{BufRead, BufReader, BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::Duration;

/// Why a log line could not be read, with where it is.
#[derive(Debug, thiserror::Error)]
pub enum CandumpError {
    /// A line that is not a `candump -L` record.
    #[error("{file}:{line}: {reason}: {text:?}")]
    BadLine {
        /// The log file (or `-` for standard input).
        file: String,
        /// 1-based line number.
        line: usize,
        /// What is wrong.
        reason: String,
        /// The line.
        text: String,
    },
    /// The file could not be read or written.
    #[error("{file}: {cause}")]
    Io {
        /// The file.
        file: String,
        /// The OS error.
        cause: std::io::Error,
    },
}

/// One log record.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LogRecord {
    /// The recorded time (seconds since the Unix epoch as candump writes it, exact to 1 µs).
    pub time: Duration,
    /// The interface the frame was seen on.
    pub iface: String,
    /// The frame.
    pub frame: CanFrame,
}

impl LogRecord {
    /// The record as one `candump -L` line (without the newline).
    pub fn to_line(&self) -> String {
        format!(
            "({}.{:06}) {} {}",
            self.time.as_secs(),
            self.time.subsec_micros(),
            self.iface,
            self.frame
        )
    }
}

/// Parse one `candump -L` line. `file` and `line` only label errors.
pub fn parse_line(text: &str, file: &str, line: usize) -> Result<LogRecord, CandumpError> {
    let bad = |reason: &str| CandumpError::BadLine {
        file: file.to_string(),
        line,
        reason: reason.to_string(),
        text: text.to_string(),
    };
    let mut parts = text.split_ascii_whitespace();
    let ts = parts.next().ok_or_else(|| bad("empty line"))?;
    let iface = parts.next().ok_or_else(|| bad("no interface name"))?;
    let body = parts.next().ok_or_else(|| bad("no frame"))?;
    // python-can's canutils writer (and can-utils with -x) append the direction, R or T.
    match parts.next() {
        None | Some("R") | Some("T") => {}
        Some(_) => return Err(bad("extra fields after the frame")),
    }
    if parts.next().is_some() {
        return Err(bad("extra fields after the frame"));
    }
    let ts = ts
        .strip_prefix('(')
        .and_then(|t| t.strip_suffix(')'))
        .ok_or_else(|| bad("timestamp is not (SECONDS.MICROS)"))?;
    let (secs, frac) = ts
        .split_once('.')
        .ok_or_else(|| bad("timestamp has no fractional part"))?;
    if secs.is_empty() || !secs.bytes().all(|b| b.is_ascii_digit()) || frac.len() != 6 {
        return Err(bad("timestamp is not SECONDS.MICROS with 6 digits"));
    }
    let secs: u64 = secs
        .parse()
        .map_err(|_| bad("timestamp seconds too large"))?;
    let micros: u32 = frac
        .parse()
        .map_err(|_| bad("timestamp microseconds are not digits"))?;
    let time = Duration::new(secs, micros * 1000);
    let (id_txt, data_txt) = body
        .split_once('#')
        .ok_or_else(|| bad("frame has no '#'"))?;
    if data_txt.starts_with('#') {
        return Err(bad("CAN FD frame (##); PiPER uses classic CAN"));
    }
    if !id_txt.bytes().all(|b| b.is_ascii_hexdigit()) {
        return Err(bad("id is not hexadecimal"));
    }
    let extended = match id_txt.len() {
        3 => false,
        8 => true,
        _ => return Err(bad("id must have 3 (standard) or 8 (extended) hex digits")),
    };
    let id = u32::from_str_radix(id_txt, 16).map_err(|_| bad("id is not hexadecimal"))?;
    if extended && id & 0x2000_0000 != 0 {
        return Err(bad("error frame (CAN_ERR_FLAG set)"));
    }
    let frame = if let Some(r) = data_txt.strip_prefix('R') {
        let dlc = match r {
            "" => 0,
            d if d.len() == 1 && d.as_bytes()[0].is_ascii_digit() => {
                usize::from(d.as_bytes()[0] - b'0')
            }
            _ => return Err(bad("remote frame DLC must be one digit 0..8")),
        };
        if dlc > 8 {
            return Err(bad("remote frame DLC must be one digit 0..8"));
        }
        CanFrame::with_flags(id, extended, true, &[0u8; 8][..dlc])
    } else {
        if data_txt.len() % 2 != 0 || !data_txt.bytes().all(|b| b.is_ascii_hexdigit()) {
            return Err(bad("data is not an even number of hex digits"));
        }
        let data: Vec<u8> = (0..data_txt.len())
            .step_by(2)
            .map(|i| u8::from_str_radix(&data_txt[i..i + 2], 16).unwrap_or(0))
            .collect();
        CanFrame::with_flags(id, extended, false, &data)
    }
    .map_err(|e| bad(&e.to_string()))?;
    Ok(LogRecord {
        time,
        iface: iface.to_string(),
        frame,
    })
}

/// Reads records from any line source; blank lines are skipped.
pub struct CandumpReader<R> {
    lines: std::io::Lines<R>,
    file: String,
    line: usize,
}

impl CandumpReader<BufReader<File>> {
    /// Open a log file.
    pub fn open(path: &Path) -> Result<Self, CandumpError> {
        let f = File::open(path).map_err(|source| CandumpError::Io {
            file: path.display().to_string(),
            cause: source,
        })?;
        Ok(Self::new(BufReader::new(f), &path.display().to_string()))
    }
}

impl<R: BufRead> CandumpReader<R> {
    /// Read from `src`; `name` labels errors.
    pub fn new(src: R, name: &str) -> Self {
        CandumpReader {
            lines: src.lines(),
            file: name.to_string(),
            line: 0,
        }
    }
}

impl<R: BufRead> Iterator for CandumpReader<R> {
    type Item = Result<LogRecord, CandumpError>;

    fn next(&mut self) -> Option<Self::Item> {
        loop {
            self.line += 1;
            let text = match self.lines.next()? {
                Ok(t) => t,
                Err(source) => {
                    return Some(Err(CandumpError::Io {
                        file: self.file.clone(),
                        cause: source,
                    }))
                }
            };
            if text.trim().is_empty() {
                continue;
            }
            return Some(parse_line(text.trim_end(), &self.file, self.line));
        }
    }
}

/// Writes a log to a temporary name beside `path` and renames it into place on
/// [`CandumpWriter::finish`], so a crash never leaves half a log under the real name. Dropping
/// an unfinished writer removes the temporary file.
pub struct CandumpWriter {
    out: Option<BufWriter<File>>,
    tmp: PathBuf,
    path: PathBuf,
}

impl CandumpWriter {
    /// Start a log that will appear at `path`.
    pub fn create(path: &Path) -> Result<Self, CandumpError> {
        let mut name = path.file_name().unwrap_or_default().to_os_string();
        name.push(format!(".{}.tmp", std::process::id()));
        let tmp = path.with_file_name(name);
        let f = File::create(&tmp).map_err(|source| CandumpError::Io {
            file: tmp.display().to_string(),
            cause: source,
        })?;
        Ok(CandumpWriter {
            out: Some(BufWriter::new(f)),
            tmp,
            path: path.to_path_buf(),
        })
    }

    /// Append one record.
    pub fn write(&mut self, rec: &LogRecord) -> Result<(), CandumpError> {
        let out = self.out.as_mut().ok_or_else(|| CandumpError::Io {
            file: self.path.display().to_string(),
            cause: std::io::Error::other("writer already finished"),
        })?;
        writeln!(out, "{}", rec.to_line()).map_err(|source| CandumpError::Io {
            file: self.tmp.display().to_string(),
            cause: source,
        })
    }

    /// Flush, sync and rename the log into place.
    pub fn finish(mut self) -> Result<(), CandumpError> {
        let io = |file: &Path, source| CandumpError::Io {
            file: file.display().to_string(),
            cause: source,
        };
        if let Some(out) = self.out.take() {
            let f = out
                .into_inner()
                .map_err(|e| io(&self.tmp, e.into_error()))?;
            f.sync_all().map_err(|e| io(&self.tmp, e))?;
        }
        std::fs::rename(&self.tmp, &self.path).map_err(|e| io(&self.path, e))
    }
}

impl Drop for CandumpWriter {
    fn drop(&mut self) {
        if self.out.is_some() {
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
}

/// A recorded bus played back as a transport: [`CanTransport::try_recv`] returns the log's
/// frames in order with their recorded times; frames sent to it are kept in
/// [`CandumpReplay::sent`] (what a driver would have put on the bus). Only records of one
/// interface are played when `iface` is given.
pub struct CandumpReplay {
    name: String,
    records: std::iter::Peekable<std::vec::IntoIter<LogRecord>>,
    sent: Vec<CanFrame>,
    pace: Option<Pace>,
}

/// Real-time (or simulated-time) playback: a record is due once as much clock time has passed
/// since the first receive as log time since the first record.
struct Pace {
    clock: std::sync::Arc<dyn crate::clock::Clock>,
    start: Option<(Duration, Duration)>,
}

impl CandumpReplay {
    /// Load a whole log (any bad line is an error naming it).
    pub fn open(path: &Path, iface: Option<&str>) -> Result<Self, CandumpError> {
        let recs = CandumpReader::open(path)?.collect::<Result<Vec<_>, _>>()?;
        Ok(Self::from_records(
            recs,
            iface,
            &format!("candump:{}", path.display()),
        ))
    }

    /// Play back records already in memory.
    pub fn from_records(recs: Vec<LogRecord>, iface: Option<&str>, name: &str) -> Self {
        let recs: Vec<LogRecord> = recs
            .into_iter()
            .filter(|r| iface.is_none_or(|i| r.iface == i))
            .collect();
        CandumpReplay {
            name: name.to_string(),
            records: recs.into_iter().peekable(),
            sent: Vec::new(),
            pace: None,
        }
    }

    /// Release records at the pace they were recorded, on `clock` (without this, every record
    /// is available at once, which suits decoding).
    pub fn paced(mut self, clock: std::sync::Arc<dyn crate::clock::Clock>) -> Self {
        self.pace = Some(Pace { clock, start: None });
        self
    }

    /// Frames sent to the replay.
    pub fn sent(&self) -> &[CanFrame] {
        &self.sent
    }

    /// Whether every record has been played.
    pub fn is_exhausted(&mut self) -> bool {
        self.records.peek().is_none()
    }
}

impl CanTransport for CandumpReplay {
    fn name(&self) -> &str {
        &self.name
    }
    fn send(&mut self, frame: &CanFrame) -> Result<(), TransportError> {
        self.sent.push(*frame);
        Ok(())
    }
    fn try_recv(&mut self) -> Result<Option<TimedFrame>, TransportError> {
        if let Some(p) = &mut self.pace {
            let Some(next) = self.records.peek() else {
                return Ok(None);
            };
            let now = p.clock.now();
            let (clock0, log0) = *p.start.get_or_insert((now, next.time));
            if next.time.saturating_sub(log0) > now.saturating_sub(clock0) {
                return Ok(None);
            }
        }
        Ok(self.records.next().map(|r| TimedFrame {
            time: r.time,
            frame: r.frame,
        }))
    }
    fn recv_timeout(&mut self, _timeout: Duration) -> Result<Option<TimedFrame>, TransportError> {
        self.try_recv()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_the_candump_forms() {
        let r = parse_line("(1765650000.000100) can0 2A5#0000271000004E20", "t", 1).unwrap();
        assert_eq!(r.time, Duration::new(1_765_650_000, 100_000));
        assert_eq!(r.iface, "can0");
        assert_eq!(r.frame.id(), 0x2A5);
        assert_eq!(r.frame.data(), &[0, 0, 0x27, 0x10, 0, 0, 0x4E, 0x20]);
        assert_eq!(r.to_line(), "(1765650000.000100) can0 2A5#0000271000004E20");
        let e = parse_line("(0.000001) vcan0 12345678#", "t", 1).unwrap();
        assert!(e.frame.is_extended() && e.frame.is_empty());
        let rtr = parse_line("(0.000001) vcan0 123#R3", "t", 1).unwrap();
        assert!(rtr.frame.is_remote() && rtr.frame.len() == 3);
        assert_eq!(rtr.to_line(), "(0.000001) vcan0 123#R3");
    }

    #[test]
    fn bad_lines_name_the_line_and_the_reason() {
        for (text, reason) in [
            (
                "1765650000.000100 can0 2A5#00",
                "timestamp is not (SECONDS.MICROS)",
            ),
            (
                "(1.5) can0 2A5#00",
                "timestamp is not SECONDS.MICROS with 6 digits",
            ),
            (
                "(1.000000) can0 2A5#0",
                "data is not an even number of hex digits",
            ),
            (
                "(1.000000) can0 2A5#001122334455667788",
                "a classic CAN frame carries at most 8 data bytes, got 9",
            ),
            (
                "(1.000000) can0 2A5##100",
                "CAN FD frame (##); PiPER uses classic CAN",
            ),
            (
                "(1.000000) can0 20000040#0000000000000000",
                "error frame (CAN_ERR_FLAG set)",
            ),
            ("(1.000000) can0 2A5", "frame has no '#'"),
            (
                "(1.000000) can0 2A55#00",
                "id must have 3 (standard) or 8 (extended) hex digits",
            ),
            (
                "(1.000000) can0 800#00",
                "CAN id 0x800 does not fit a 11-bit standard identifier (max 0x7FF)",
            ),
        ] {
            match parse_line(text, "log", 7) {
                Err(CandumpError::BadLine {
                    line: 7, reason: r, ..
                }) => assert_eq!(r, reason, "{text}"),
                other => panic!("{text}: {other:?}"),
            }
        }
    }

    #[test]
    fn writer_renames_into_place_and_cleans_up_when_dropped() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bus.log");
        let rec = parse_line("(2.000003) can1 151#0101320000000000", "t", 1).unwrap();
        let mut w = CandumpWriter::create(&path).unwrap();
        w.write(&rec).unwrap();
        assert!(!path.exists(), "nothing under the real name before finish");
        w.finish().unwrap();
        let back: Vec<_> = CandumpReader::open(&path)
            .unwrap()
            .collect::<Result<_, _>>()
            .unwrap();
        assert_eq!(back, vec![rec.clone()]);
        let other = dir.path().join("other.log");
        let mut w = CandumpWriter::create(&other).unwrap();
        w.write(&rec).unwrap();
        drop(w);
        assert!(!other.exists());
        assert_eq!(
            std::fs::read_dir(dir.path()).unwrap().count(),
            1,
            "temp file removed"
        );
    }
}
