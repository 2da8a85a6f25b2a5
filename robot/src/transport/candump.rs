//! `candump -L` log files: read, write, and play back as a transport.
//!
//! One record per line: `(SECONDS.MICROS) IFACE ID#DATA`, e.g.
//! `(1765650000.000100) can_left 2A5#0000271000004E20`. IDs of 3 hex digits are standard, of 8
//! extended; `ID#R` (optionally `ID#R<dlc>`) is a remote frame. CAN FD records (`ID##...`) and
//! error frames (CAN_ERR_FLAG set) are refused with the line number, since PiPER uses neither.
//! A trailing direction field (`R` / `T`, as python-can's canutils writer adds) is accepted.
//! Timestamps are kept to the microsecond exactly (parsed as integers, not floats).
//!
//! Interface names follow Linux's rules for network interfaces ([`check_iface`]): 1 to 15
//! printable ASCII characters, no `/`, no whitespace; the reader and the writer check the same
//! grammar, so whatever [`CandumpWriter`] writes, [`parse_line`] reads back. Lines longer than
//! [`MAX_LINE`] bytes are refused without being held in memory, errors quote at most
//! [`ECHO_CHARS`] characters of a line, and the first read error ends a [`CandumpReader`].

use super::{CanTransport, TransportError};
use crate::frame::{CanFrame, TimedFrame};
use std::fs::File;
use std::io::{BufRead, BufReader, BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::Duration;

/// The longest line read (the longest record is under 100 bytes).
pub const MAX_LINE: usize = 4096;

/// How much of a bad line an error quotes.
pub const ECHO_CHARS: usize = 80;

/// The longest interface name (Linux's IFNAMSIZ less the NUL).
pub const MAX_IFACE: usize = 15;

/// Check an interface name against the candump grammar: 1 to [`MAX_IFACE`] printable ASCII
/// characters (no whitespace, no control characters), no `/`, not `.` or `..`.
pub fn check_iface(name: &str) -> Result<(), String> {
    if name.is_empty() {
        return Err("interface name is empty".into());
    }
    if name.len() > MAX_IFACE {
        return Err(format!(
            "interface name {:?} is longer than {MAX_IFACE} bytes",
            echo(name)
        ));
    }
    if let Some(c) = name.chars().find(|c| !c.is_ascii_graphic() || *c == '/') {
        return Err(format!(
            "interface name {name:?} contains {c:?} (allowed: printable ASCII without '/' or spaces)"
        ));
    }
    if name == "." || name == ".." {
        return Err(format!("interface name {name:?} is not allowed"));
    }
    Ok(())
}

/// At most [`ECHO_CHARS`] characters of `text`, with how much was cut.
pub fn echo(text: &str) -> String {
    match text.char_indices().nth(ECHO_CHARS) {
        None => text.to_string(),
        Some((i, _)) => format!("{}... ({} bytes in all)", &text[..i], text.len()),
    }
}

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
        /// The line, cut to [`ECHO_CHARS`] characters (see [`echo`]).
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
        text: echo(text),
    };
    let mut parts = text.split_ascii_whitespace();
    let ts = parts.next().ok_or_else(|| bad("empty line"))?;
    let iface = parts.next().ok_or_else(|| bad("no interface name"))?;
    check_iface(iface).map_err(|r| bad(&r))?;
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

/// Reads records from any line source; blank lines are skipped. The first read error is the
/// last item (a directory or a broken device is one error, not an endless stream of them).
pub struct CandumpReader<R> {
    src: R,
    buf: Vec<u8>,
    done: bool,
    file: String,
    line: usize,
}

impl CandumpReader<BufReader<File>> {
    /// Open a log file.
    /// Anything but a regular file (a directory, a FIFO, a device) is refused.
    pub fn open(path: &Path) -> Result<Self, CandumpError> {
        let f = fileio::open_input(path).map_err(|source| CandumpError::Io {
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
            src,
            buf: Vec::new(),
            done: false,
            file: name.to_string(),
            line: 0,
        }
    }

    /// Read the next line into `self.buf` (without its newline); `Ok(false)` at the end, an
    /// error for a line over [`MAX_LINE`] bytes (whose rest is skipped without keeping it).
    fn read_line(&mut self) -> std::io::Result<Result<bool, usize>> {
        use std::io::Read;
        self.buf.clear();
        let n = (&mut self.src)
            .take(MAX_LINE as u64 + 1)
            .read_until(b'\n', &mut self.buf)?;
        if n == 0 {
            return Ok(Ok(false));
        }
        if self.buf.last() == Some(&b'\n') {
            self.buf.pop();
            return Ok(Ok(true));
        }
        if self.buf.len() <= MAX_LINE {
            return Ok(Ok(true)); // the last line, without a newline
        }
        // Too long: skip to the end of the line, counting.
        let mut total = self.buf.len();
        loop {
            let chunk = self.src.fill_buf()?;
            if chunk.is_empty() {
                break;
            }
            match chunk.iter().position(|&b| b == b'\n') {
                Some(i) => {
                    total += i;
                    self.src.consume(i + 1);
                    break;
                }
                None => {
                    let l = chunk.len();
                    total += l;
                    self.src.consume(l);
                }
            }
        }
        Ok(Err(total))
    }
}

impl<R: BufRead> Iterator for CandumpReader<R> {
    type Item = Result<LogRecord, CandumpError>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.done {
            return None;
        }
        loop {
            self.line += 1;
            let file = self.file.clone();
            let bad = move |line, reason: String, text: &[u8]| {
                Some(Err(CandumpError::BadLine {
                    file: file.clone(),
                    line,
                    reason,
                    text: echo(&String::from_utf8_lossy(
                        &text[..text.len().min(4 * ECHO_CHARS)],
                    )),
                }))
            };
            match self.read_line() {
                Ok(Ok(true)) => {}
                Ok(Ok(false)) => {
                    self.done = true;
                    return None;
                }
                Ok(Err(len)) => {
                    return bad(
                        self.line,
                        format!("line of {len} bytes is longer than {MAX_LINE}"),
                        &self.buf,
                    )
                }
                Err(source) => {
                    self.done = true;
                    return Some(Err(CandumpError::Io {
                        file: self.file.clone(),
                        cause: source,
                    }));
                }
            }
            let Ok(text) = std::str::from_utf8(&self.buf) else {
                return bad(self.line, "line is not UTF-8".into(), &self.buf);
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
/// an unfinished writer removes the temporary file (see [`fileio::AtomicFile`]: only a regular
/// file is replaced, the usual mode, cleanup on SIGINT/SIGTERM). Records whose interface name
/// the reader would refuse are refused.
pub struct CandumpWriter {
    out: Option<BufWriter<fileio::AtomicFile>>,
    tmp: PathBuf,
    path: PathBuf,
}

impl CandumpWriter {
    /// Start a log that will appear at `path`.
    pub fn create(path: &Path) -> Result<Self, CandumpError> {
        let f = fileio::AtomicFile::create(path).map_err(|source| CandumpError::Io {
            file: path.display().to_string(),
            cause: source,
        })?;
        let tmp = f.tmp_path().to_path_buf();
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
        check_iface(&rec.iface).map_err(|reason| CandumpError::Io {
            file: self.path.display().to_string(),
            cause: std::io::Error::new(std::io::ErrorKind::InvalidInput, reason),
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
            f.commit().map_err(|e| io(&self.path, e))?;
        }
        Ok(())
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
    fn interface_names_follow_the_linux_grammar() {
        for ok in ["can0", "can_left", "vcan-1.2", "a", "abcdefghijklmno"] {
            assert_eq!(check_iface(ok), Ok(()), "{ok}");
        }
        for (bad, why) in [
            ("", "interface name is empty"),
            (
                "abcdefghijklmnop",
                "interface name \"abcdefghijklmnop\" is longer than 15 bytes",
            ),
            (
                "can 0",
                "interface name \"can 0\" contains ' ' (allowed: printable ASCII without '/' or spaces)",
            ),
            (
                "a\nb",
                "interface name \"a\\nb\" contains '\\n' (allowed: printable ASCII without '/' or spaces)",
            ),
            (
                "a/b",
                "interface name \"a/b\" contains '/' (allowed: printable ASCII without '/' or spaces)",
            ),
            ("..", "interface name \"..\" is not allowed"),
        ] {
            assert_eq!(check_iface(bad).unwrap_err(), why);
        }
        let e = parse_line("(1.000000) can/0 2A5#00", "log", 3).unwrap_err();
        assert!(
            e.to_string()
                .starts_with("log:3: interface name \"can/0\" contains '/'"),
            "{e}"
        );
    }

    #[test]
    fn a_read_error_ends_the_reader_and_special_files_are_refused() {
        struct Broken(usize);
        impl std::io::Read for Broken {
            fn read(&mut self, _: &mut [u8]) -> std::io::Result<usize> {
                self.0 += 1;
                Err(std::io::Error::other("broken"))
            }
        }
        let mut r = CandumpReader::new(BufReader::new(Broken(0)), "dev");
        assert!(matches!(r.next(), Some(Err(CandumpError::Io { .. }))));
        assert!(r.next().is_none(), "one error, then the end");
        let dir = tempfile::tempdir().unwrap();
        let e = CandumpReader::open(dir.path()).err().unwrap().to_string();
        assert!(e.ends_with(": is a directory, not a regular file"), "{e}");
        // Reading a directory opened by hand fails with EISDIR on every read: one error.
        let f = File::open(dir.path()).unwrap();
        let n = CandumpReader::new(BufReader::new(f), "d").take(10).count();
        assert_eq!(n, 1);
    }

    #[test]
    fn long_lines_are_refused_without_being_kept_and_errors_quote_a_prefix() {
        let long = format!(
            "(1.000000) can0 2A5#{}\n(2.000000) can0 2A5#00\n",
            "0".repeat(1 << 20)
        );
        let mut r = CandumpReader::new(BufReader::new(long.as_bytes()), "big");
        let e = r.next().unwrap().unwrap_err().to_string();
        assert!(
            e.starts_with(
                "big:1: line of 1048596 bytes is longer than 4096: \"(1.000000) can0 2A5#000"
            ),
            "{e}"
        );
        assert!(e.len() < 200, "{e}");
        assert_eq!(r.next().unwrap().unwrap().time, Duration::from_secs(2));
        assert!(r.next().is_none());
        let line = format!("(1.000000) can0 2A5#{}", "0".repeat(3000));
        let e = parse_line(&line, "f", 1).unwrap_err().to_string();
        assert!(e.contains("... (3020 bytes in all)"), "{e}");
        assert!(e.len() < 250, "{e}");
        let e = CandumpReader::new(BufReader::new(&b"\xff\xfe\n"[..]), "u")
            .next()
            .unwrap()
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("u:1: line is not UTF-8"), "{e}");
    }

    #[test]
    fn writer_refuses_names_its_reader_would_refuse() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bus.log");
        let mut rec = parse_line("(2.000003) can1 151#0101320000000000", "t", 1).unwrap();
        rec.iface = "x\n(3) c 1#".into();
        let mut w = CandumpWriter::create(&path).unwrap();
        let e = w.write(&rec).unwrap_err().to_string();
        assert!(e.contains("contains '\\n'"), "{e}");
    }

    proptest::proptest! {
        /// Whatever record the writer accepts, the reader reads back unchanged; whatever it
        /// refuses, the reader refuses too.
        #[test]
        fn written_records_read_back(
            iface in proptest::prelude::any::<String>(),
            secs in 0u64..=u64::MAX / 2,
            micros in 0u32..1_000_000,
            id in 0u32..0x1FFF_FFFF,
            ext in proptest::prelude::any::<bool>(),
            rtr in proptest::prelude::any::<bool>(),
            data in proptest::collection::vec(proptest::prelude::any::<u8>(), 0..=8),
        ) {
            let id = if ext { id & 0x1FFF_FFFF } else { id & 0x7FF };
            let frame = if rtr {
                CanFrame::with_flags(id, ext, true, &[0u8; 8][..data.len()])
            } else {
                CanFrame::with_flags(id, ext, false, &data)
            }.unwrap();
            let rec = LogRecord { time: Duration::new(secs, micros * 1000), iface, frame };
            let line = rec.to_line();
            match check_iface(&rec.iface) {
                Ok(()) => {
                    proptest::prop_assert!(!line.contains('\n'));
                    proptest::prop_assert_eq!(parse_line(&line, "p", 1).unwrap(), rec);
                }
                Err(_) => {
                    let parsed = parse_line(&line, "p", 1);
                    proptest::prop_assert!(parsed.is_err() || parsed.unwrap().iface != rec.iface);
                }
            }
        }

        /// The line reader never panics and never yields more items than lines.
        #[test]
        fn reader_survives_arbitrary_bytes(bytes in proptest::collection::vec(proptest::prelude::any::<u8>(), 0..2000)) {
            let lines = bytes.split(|&b| b == b'\n').count();
            let n = CandumpReader::new(BufReader::new(&bytes[..]), "fuzz").count();
            proptest::prop_assert!(n <= lines);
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
