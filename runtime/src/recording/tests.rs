use super::synthetic::SyntheticEpisode;
use super::*;
use crate::record::{Record, RecordSink};
use robot::operator::Outcome;

fn write_episode(
    dir: &std::path::Path,
    ep: &SyntheticEpisode,
) -> (Vec<Record>, std::path::PathBuf) {
    let (records, _) = ep.records();
    let mut sink = McapSink::new(dir, "run", WriterOptions::default()).unwrap();
    for r in &records {
        sink.write(r).unwrap();
    }
    sink.close().unwrap();
    let path = sink.path_of(ep.episode);
    assert_eq!(sink.finished().len(), 1);
    (records, path)
}

fn mean_abs_error(a: &[u8], b: &[u8]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (*x as f64 - *y as f64).abs())
        .sum::<f64>()
        / a.len() as f64
}

#[test]
fn a_recording_reads_back_record_for_record() {
    let dir = tempfile::tempdir().unwrap();
    let ep = SyntheticEpisode::rollout();
    let (records, path) = write_episode(dir.path(), &ep);
    let rec = Recording::open(&path).unwrap();
    assert_eq!(rec.kind(), Kind::Rollout);
    let back = rec.records().unwrap();
    assert_eq!(back.len(), records.len());
    for (i, (a, b)) in records.iter().zip(&back).enumerate() {
        match (a, b) {
            (Record::Frames(a), Record::Frames(b)) => {
                assert_eq!(a.step, b.step);
                for (fa, fb) in a.frames.iter().zip(b.frames.iter()) {
                    assert_eq!(
                        (fa.time, fa.seq, fa.width, fa.height),
                        (fb.time, fb.seq, fb.width, fb.height)
                    );
                    let e = mean_abs_error(&fa.rgb, &fb.rgb);
                    assert!(e < 4.0, "record {i}: JPEG error {e}");
                }
            }
            _ => assert_eq!(a, b, "record {i}"),
        }
    }
    // Counts agree with what was written.
    let n = |f: fn(&Record) -> bool| records.iter().filter(|r| f(r)).count() as u64;
    assert_eq!(
        rec.counts[topics::STEP],
        n(|r| matches!(r, Record::Step(_)))
    );
    assert_eq!(
        rec.counts[topics::COMMAND],
        n(|r| matches!(r, Record::Command(_)))
    );
    assert_eq!(rec.counts["/camera/top"], ep.steps);
    assert_eq!(rec.counts[topics::SEGMENT], 0);
    assert_eq!(rec.end.outcome, Outcome::Success);
    // Frames of a step range only.
    let some: Vec<_> = rec
        .frames(10..13)
        .unwrap()
        .map(|f| f.unwrap().step)
        .collect();
    assert_eq!(some, [10, 11, 12]);
}

#[test]
fn an_episode_cut_short_is_finished_as_aborted_and_nothing_half_written_remains() {
    let dir = tempfile::tempdir().unwrap();
    let ep = SyntheticEpisode::rollout();
    let (records, _) = ep.records();
    let mut sink = McapSink::new(dir.path(), "run", WriterOptions::default()).unwrap();
    for r in &records[..records.len() / 2] {
        sink.write(r).unwrap();
    }
    let steps = records[..records.len() / 2]
        .iter()
        .filter(|r| matches!(r, Record::Step(_)))
        .count() as u64;
    // Only the temporary file exists while the episode is open.
    let names = |d: &std::path::Path| -> Vec<String> {
        std::fs::read_dir(d)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect()
    };
    let open = names(dir.path());
    assert_eq!(open.len(), 1);
    assert!(open[0].ends_with(fileio::TMP_SUFFIX), "{open:?}");
    drop(sink);
    assert_eq!(names(dir.path()), ["run-000000.mcap"]);
    let rec = Recording::open(&dir.path().join("run-000000.mcap")).unwrap();
    assert_eq!(rec.end.outcome, Outcome::Aborted);
    assert_eq!(rec.end.judged_by, "recorder");
    assert_eq!(rec.end.steps, steps);
    assert_eq!(rec.steps.len() as u64, steps);
}

#[test]
fn a_writer_dropped_unfinished_leaves_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let (records, _) = SyntheticEpisode::rollout().records();
    let Record::EpisodeStart(start) = &records[0] else {
        panic!()
    };
    let path = dir.path().join("x.mcap");
    let mut w = RecordingWriter::create(&path, start, WriterOptions::default()).unwrap();
    w.write(&records[1]).unwrap();
    drop(w);
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
}

#[test]
fn bad_files_are_refused_with_the_reason() {
    let dir = tempfile::tempdir().unwrap();
    let (_, path) = write_episode(dir.path(), &SyntheticEpisode::demonstration());
    let bytes = std::fs::read(&path).unwrap();
    let err = |name: &str, data: &[u8]| {
        let p = dir.path().join(name);
        std::fs::write(&p, data).unwrap();
        Recording::open(&p).unwrap_err().to_string()
    };
    let e = err("cut.mcap", &bytes[..bytes.len() * 2 / 3]);
    assert!(e.contains("cut.mcap") && e.contains("truncated"), "{e}");
    let e = err("empty.mcap", b"");
    assert!(e.contains("not an MCAP file"), "{e}");
    let e = err("text.mcap", b"hello, this is not a recording at all");
    assert!(e.contains("not an MCAP file"), "{e}");
    // A whole MCAP file of somebody else.
    let mut foreign = Vec::new();
    {
        let mut w = mcap::WriteOptions::new()
            .profile("ros2")
            .create(std::io::Cursor::new(&mut foreign))
            .unwrap();
        let s = w.add_schema("x", "jsonschema", b"{}").unwrap();
        let c = w
            .add_channel(s, "/chatter", "json", &Default::default())
            .unwrap();
        w.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id: c,
                sequence: 0,
                log_time: 0,
                publish_time: 0,
            },
            b"{}",
        )
        .unwrap();
        w.finish().unwrap();
    }
    let e = err("ros.mcap", &foreign);
    assert!(
        e.contains("not an AutoIntervene recording") && e.contains("ros2"),
        "{e}"
    );
    // A damaged message: flip bytes inside the data section (zstd chunk -> CRC error).
    let mut damaged = bytes.clone();
    for b in &mut damaged[200..260] {
        *b ^= 0x5a;
    }
    let e = err("damaged.mcap", &damaged);
    assert!(e.contains("damaged.mcap"), "{e}");
}

#[test]
fn an_existing_recording_is_never_replaced() {
    let dir = tempfile::tempdir().unwrap();
    let ep = SyntheticEpisode::demonstration();
    write_episode(dir.path(), &ep);
    let (records, _) = ep.records();
    let mut sink = McapSink::new(dir.path(), "run", WriterOptions::default()).unwrap();
    let e = sink.write(&records[0]).unwrap_err().to_string();
    assert!(e.contains("never replaced"), "{e}");
}
