//! candump records <-> JSON lines, the formats of `autointervene piper decode` and
//! `autointervene piper encode`.
//!
//! A decoded line carries where the frame came from and the message, flattened:
//! `{"line":12,"t":"1765650000.000250","iface":"can0","id":"0x2A5","bank":"base",
//! "type":"joint_feedback","pair":"j1_j2","first_rad":0.17,"second_rad":0.34}`; a frame that
//! does not decode gives `{"line":..,"t":..,"iface":..,"id":..,"data":"0100","error":"..."}`.
//! `encode` reads the same objects (only `type` and the message's fields are required; `bank`,
//! `t` and `iface` are optional), so `decode | encode` reproduces the log's frames.

use crate::frame::CanFrame;
use crate::protocol::{decode, encode, Bank, Message, MitFormat};
use crate::transport::candump::{CandumpError, LogRecord};
use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};
use std::time::Duration;

/// Why an input line of `encode` could not become a frame.
#[derive(Debug, thiserror::Error)]
pub enum JsonlError {
    /// Not JSON, or not a message object.
    #[error("line {line}: {cause}")]
    Json {
        /// 1-based line number.
        line: usize,
        /// The parse error (names the field).
        cause: serde_json::Error,
    },
    /// A message the encoder refuses (a value out of range, ...).
    #[error("line {line}: {cause}")]
    Encode {
        /// 1-based line number.
        line: usize,
        /// Why.
        cause: crate::protocol::EncodeError,
    },
    /// An interface name that is not valid in a candump log (see
    /// [`crate::transport::candump::check_iface`]).
    #[error("line {line}: {reason}")]
    BadIface {
        /// 1-based line number.
        line: usize,
        /// What is wrong with it.
        reason: String,
    },
    /// A `t` that is not `SECONDS.MICROS`.
    #[error("line {line}: t = {text:?} is not SECONDS.MICROS")]
    BadTime {
        /// 1-based line number.
        line: usize,
        /// The text.
        text: String,
    },
    /// The input could not be read.
    #[error("reading {source_name}: {cause}")]
    Read {
        /// The input (a file, or "standard input").
        source_name: String,
        /// The OS error.
        cause: std::io::Error,
    },
}

fn time_text(t: Duration) -> String {
    format!("{}.{:06}", t.as_secs(), t.subsec_micros())
}

fn hex(data: &[u8]) -> String {
    data.iter().map(|b| format!("{b:02X}")).collect()
}

fn head(line: usize, rec: &LogRecord) -> Map<String, Value> {
    let mut m = Map::new();
    m.insert("line".into(), line.into());
    m.insert("t".into(), time_text(rec.time).into());
    m.insert("iface".into(), rec.iface.clone().into());
    let id = if rec.frame.is_extended() {
        format!("0x{:08X}", rec.frame.id())
    } else {
        format!("0x{:03X}", rec.frame.id())
    };
    m.insert("id".into(), id.into());
    m
}

/// The JSON object for one log record: the decoded message, or an `error` naming what is wrong.
pub fn decode_record(line: usize, rec: &LogRecord, mit: MitFormat) -> Value {
    let mut m = head(line, rec);
    match decode(&rec.frame, mit) {
        Ok(d) => {
            if let Ok(Value::Object(body)) = serde_json::to_value(&d) {
                m.extend(body);
            }
        }
        Err(e) => {
            m.insert("data".into(), hex(rec.frame.data()).into());
            m.insert("error".into(), e.to_string().into());
        }
    }
    Value::Object(m)
}

/// The JSON object for a log line that is not a candump record.
pub fn log_error(e: &CandumpError) -> Value {
    let mut m = Map::new();
    if let CandumpError::BadLine { line, .. } = e {
        m.insert("line".into(), (*line).into());
    }
    m.insert("error".into(), e.to_string().into());
    Value::Object(m)
}

#[derive(Debug, Deserialize, Serialize)]
struct EncodeLine {
    #[serde(default)]
    t: Option<String>,
    #[serde(default)]
    iface: Option<String>,
    #[serde(default)]
    bank: Bank,
    #[serde(flatten)]
    message: Message,
}

fn parse_time(line: usize, text: &str) -> Result<Duration, JsonlError> {
    let bad = || JsonlError::BadTime {
        line,
        text: crate::transport::candump::echo(text),
    };
    let (s, us) = text.split_once('.').ok_or_else(bad)?;
    if us.len() != 6 || !us.bytes().all(|b| b.is_ascii_digit()) {
        return Err(bad());
    }
    let s: u64 = s.parse().map_err(|_| bad())?;
    let us: u32 = us.parse().map_err(|_| bad())?;
    Ok(Duration::new(s, us * 1000))
}

/// One `encode` input line as a log record. Lines without `t` get `default_time`, without
/// `iface` get `default_iface`.
pub fn encode_line(
    line: usize,
    text: &str,
    default_iface: &str,
    default_time: Duration,
    mit: MitFormat,
) -> Result<LogRecord, JsonlError> {
    let l: EncodeLine =
        serde_json::from_str(text).map_err(|cause| JsonlError::Json { line, cause })?;
    let frame: CanFrame =
        encode(&l.message, l.bank, mit).map_err(|cause| JsonlError::Encode { line, cause })?;
    let time = match &l.t {
        Some(t) => parse_time(line, t)?,
        None => default_time,
    };
    let iface = l.iface.unwrap_or_else(|| default_iface.to_string());
    crate::transport::candump::check_iface(&iface)
        .map_err(|reason| JsonlError::BadIface { line, reason })?;
    Ok(LogRecord { time, iface, frame })
}

/// Every line of an `encode` input (`name` in errors) as log records, in order: blank lines are
/// skipped, and the `n`-th line without `t` (from 0, counting the lines encoded) is stamped
/// `n * step_us` microseconds. All or nothing: the
/// first line that does not encode is the error.
pub fn encode_log(
    reader: impl std::io::BufRead,
    name: &str,
    default_iface: &str,
    step_us: u64,
    mit: MitFormat,
) -> Result<Vec<LogRecord>, JsonlError> {
    let mut records = Vec::new();
    for (i, line) in reader.lines().enumerate() {
        let line = line.map_err(|cause| JsonlError::Read {
            source_name: name.to_string(),
            cause,
        })?;
        if line.trim().is_empty() {
            continue;
        }
        let t = Duration::from_micros((records.len() as u64).saturating_mul(step_us));
        records.push(encode_line(i + 1, &line, default_iface, t, mit)?);
    }
    Ok(records)
}

/// Decodes every record of a `candump -L` log (`name` in errors) to one JSON line each on
/// `out`, skipping records of interfaces other than `iface` when one is given; returns
/// (decoded, errors). A bad line is an `error` line; a read error ends the decoding with that
/// error, after what was decoded is flushed.
pub fn decode_log(
    reader: impl std::io::BufRead,
    name: &str,
    mit: MitFormat,
    iface: Option<&str>,
    out: &mut impl std::io::Write,
) -> Result<(usize, usize), CandumpError> {
    let write_error = |cause| CandumpError::Io {
        file: "the output".into(),
        cause,
    };
    let (mut ok, mut bad) = (0usize, 0usize);
    for (i, rec) in crate::transport::candump::CandumpReader::new(reader, name).enumerate() {
        let v = match rec {
            Ok(r) if iface.is_some_and(|f| f != r.iface) => continue,
            Ok(r) => decode_record(i + 1, &r, mit),
            Err(e @ CandumpError::Io { .. }) => {
                out.flush().map_err(write_error)?;
                return Err(e);
            }
            Err(e) => log_error(&e),
        };
        if v.get("error").is_some() {
            bad += 1;
        } else {
            ok += 1;
        }
        writeln!(out, "{v}").map_err(write_error)?;
    }
    Ok((ok, bad))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::transport::candump::parse_line;

    #[test]
    fn decode_then_encode_gives_the_same_record() {
        for text in [
            "(1765650000.000250) can_left 2A5#0000271000004E20",
            "(1765650000.000500) can_left 165#FFFE9C6600000000",
            "(1765650000.000750) can_left 15A#851E7FF0519478F9",
        ] {
            let rec = parse_line(text, "t", 1).unwrap();
            let v = decode_record(1, &rec, MitFormat::Legacy);
            assert!(v.get("error").is_none(), "{v}");
            let back =
                encode_line(1, &v.to_string(), "x", Duration::ZERO, MitFormat::Legacy).unwrap();
            assert_eq!(back, rec);
        }
    }

    #[test]
    fn encode_log_stamps_untimed_lines_by_step_and_names_the_bad_line() {
        let msg = r#"{"type":"joint_targets","pair":"j1_j2","first_rad":0.1,"second_rad":0.2}"#;
        let timed = r#"{"type":"joint_targets","pair":"j1_j2","first_rad":0.1,"second_rad":0.2,"t":"7.000001","iface":"can_x"}"#;
        // Blank lines are skipped and do not count as steps: 0 ms, 7.000001 s (its own), 2 ms.
        let text = format!("{msg}\n\n{timed}\n{msg}\n");
        let recs = encode_log(text.as_bytes(), "in", "can0", 1000, MitFormat::Legacy).unwrap();
        let times: Vec<Duration> = recs.iter().map(|r| r.time).collect();
        assert_eq!(
            times,
            [
                Duration::ZERO,
                Duration::new(7, 1000),
                Duration::from_millis(2)
            ]
        );
        assert_eq!(
            recs.iter().map(|r| r.iface.as_str()).collect::<Vec<_>>(),
            ["can0", "can_x", "can0"]
        );
        let bad = format!("{msg}\n\nnot json\n");
        let e = encode_log(bad.as_bytes(), "in", "can0", 1000, MitFormat::Legacy)
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("line 3: "), "{e}");
    }

    #[test]
    fn decode_log_reads_the_candump_fixture() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/piper_bus.log");
        let f = std::io::BufReader::new(std::fs::File::open(path).unwrap());
        let mut out = Vec::new();
        let (ok, bad) = decode_log(f, path, MitFormat::Legacy, None, &mut out).unwrap();
        // The fixture's script put 378 frames in it, 5 of them bad (see its expectation file).
        assert_eq!((ok, bad), (373, 5));
        let text = String::from_utf8(out).unwrap();
        let lines: Vec<Value> = text
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
        assert_eq!(lines[0]["type"], "firmware_query");
        assert_eq!(lines[374]["error"], "id 0x190 is not a PiPER message");
        let mut right = Vec::new();
        let f = std::io::BufReader::new(std::fs::File::open(path).unwrap());
        assert_eq!(
            decode_log(f, path, MitFormat::Legacy, Some("can_right"), &mut right).unwrap(),
            (1, 0)
        );
    }

    #[test]
    fn interface_names_that_would_break_the_log_are_refused() {
        let msg = r#"{"type":"joint_targets","pair":"j1_j2","first_rad":0.1,"second_rad":0.2"#;
        for (iface, why) in [
            ("", "interface name is empty"),
            ("can 0", "contains ' '"),
            ("c0\n(1) c0 1#", "contains '\\n'"),
        ] {
            let text = format!("{msg},\"iface\":{}}}", serde_json::Value::from(iface));
            let e = encode_line(5, &text, "can0", Duration::ZERO, MitFormat::Legacy)
                .unwrap_err()
                .to_string();
            assert!(
                e.starts_with("line 5: interface name") && e.contains(why),
                "{e}"
            );
            // The default interface (`--iface`) is held to the same grammar.
            let e = encode_line(
                6,
                &format!("{msg}}}"),
                iface,
                Duration::ZERO,
                MitFormat::Legacy,
            )
            .unwrap_err()
            .to_string();
            assert!(e.starts_with("line 6: interface name"), "{e}");
        }
    }

    proptest::proptest! {
        /// encode -> candump line -> decode -> encode gives back the same record, for any
        /// interface name and time the encoder accepts, on every message kind.
        #[test]
        fn encode_decode_round_trip(
            iface in proptest::prelude::any::<String>(),
            secs in 0u64..=u64::MAX / 2,
            micros in 0u32..1_000_000,
            which in 0usize..3,
            a in -3.0f64..3.0,
            b in -3.0f64..3.0,
        ) {
            let msgs = [
                format!(r#"{{"type":"joint_targets","pair":"j1_j2","first_rad":{a},"second_rad":{b}}}"#),
                format!(r#"{{"type":"joint_targets","pair":"j5_j6","first_rad":{a},"second_rad":{b}}}"#),
                r#"{"type":"mode_ctrl","ctrl_mode":"can","move_mode":"move_j","speed_percent":50,"mit_mode":"position_velocity"}"#.to_string(),
            ];
            let mut v: Value = serde_json::from_str(&msgs[which]).unwrap();
            v["iface"] = iface.clone().into();
            v["t"] = format!("{secs}.{micros:06}").into();
            match encode_line(1, &v.to_string(), "can0", Duration::ZERO, MitFormat::Legacy) {
                Ok(rec) => {
                    proptest::prop_assert!(crate::transport::candump::check_iface(&iface).is_ok());
                    let line = rec.to_line();
                    proptest::prop_assert!(!line.contains('\n'));
                    let parsed = parse_line(&line, "p", 1).unwrap();
                    proptest::prop_assert_eq!(&parsed, &rec);
                    let d = decode_record(1, &parsed, MitFormat::Legacy);
                    proptest::prop_assert!(d.get("error").is_none(), "{}", d);
                    let back = encode_line(1, &d.to_string(), "x", Duration::ZERO, MitFormat::Legacy).unwrap();
                    proptest::prop_assert_eq!(back, rec);
                }
                Err(e) => {
                    proptest::prop_assert!(matches!(e, JsonlError::BadIface { .. }), "{}", e);
                    proptest::prop_assert!(crate::transport::candump::check_iface(&iface).is_err());
                }
            }
        }
    }

    #[test]
    fn errors_name_the_line_and_the_field() {
        let e = encode_line(
            3,
            r#"{"type":"joint_targets","pair":"j1_j2","first_rad":0.1}"#,
            "c",
            Duration::ZERO,
            MitFormat::Legacy,
        )
        .unwrap_err()
        .to_string();
        assert!(e.starts_with("line 3: missing field `second_rad`"), "{e}");
        let e = encode_line(4, r#"{"type":"mode_ctrl","ctrl_mode":"can","move_mode":"move_j","speed_percent":150,"mit_mode":"position_velocity"}"#, "c", Duration::ZERO, MitFormat::Legacy)
            .unwrap_err()
            .to_string();
        assert_eq!(e, "line 4: speed_percent = 150 is outside [0, 100]");
        let rec = parse_line("(1.000000) can0 190#0100000000000000", "t", 1).unwrap();
        let v = decode_record(9, &rec, MitFormat::Legacy);
        assert_eq!(v["error"], "id 0x190 is not a PiPER message");
        assert_eq!(v["data"], "0100000000000000");
        assert_eq!(v["line"], 9);
    }
}
