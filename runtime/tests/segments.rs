//! Segment extraction against hand-computed boundaries and contents.

use robot::operator::Outcome;
use runtime::record::RecordSink;
use runtime::recording::synthetic::SyntheticEpisode;
use runtime::recording::{Kind, McapSink, Recording, WriterOptions};
use runtime::segments::{extract, intervals, ExtractOptions, Extraction, Interval};
use std::path::{Path, PathBuf};

fn record(dir: &Path, ep: &SyntheticEpisode) -> PathBuf {
    let (records, _) = ep.records();
    let mut sink = McapSink::new(dir, "run", WriterOptions::default()).unwrap();
    for r in &records {
        sink.write(r).unwrap();
    }
    sink.close().unwrap();
    sink.path_of(ep.episode)
}

fn iv(first: u64, end: u64, cut_in: &str, cut_out: &str) -> Interval {
    Interval {
        first_step: first,
        end_step: end,
        cut_in: cut_in.into(),
        cut_out: cut_out.into(),
    }
}

#[test]
fn segments_start_at_the_cut_in_and_end_at_the_cut_out_or_the_episode_end() {
    let dir = tempfile::tempdir().unwrap();
    // Operator on 10..25 and 40..60 of 60 steps; the synthetic episode's switches at even
    // steps are the monitor's, at odd steps the operator's.
    let ep = SyntheticEpisode::rollout();
    let path = record(dir.path(), &ep);
    let rec = Recording::open(&path).unwrap();
    assert_eq!(
        intervals(&rec).unwrap(),
        [
            iv(10, 25, "monitor", "operator"),
            iv(40, 60, "monitor", "episode_end")
        ]
    );
    let out = dir.path().join("segments");
    let Extraction::Segments(segs) = extract(&rec, &out, &ExtractOptions::default()).unwrap()
    else {
        panic!("a successful rollout gives segments")
    };
    assert_eq!(segs.len(), 2);
    assert_eq!(
        segs[0].path.file_name().unwrap(),
        "run-000000.seg000010-000025.mcap"
    );
    let seg = Recording::open(&segs[0].path).unwrap();
    assert_eq!(seg.kind(), Kind::Segment);
    let info = seg.segment.as_ref().unwrap();
    assert_eq!((info.first_step, info.end_step), (10, 25));
    assert_eq!(info.recording, "run-000000.mcap");
    assert_eq!(serde_json::to_value(info.source).unwrap(), "intervention");
    let steps: Vec<u64> = seg.steps.iter().map(|s| s.step).collect();
    assert_eq!(steps, (10..25).collect::<Vec<_>>());
    assert_eq!(seg.end.steps, 15);
    assert_eq!(seg.end.outcome, Outcome::Success);
    // Proposals every 5 steps: 10, 15, 20.
    let props: Vec<u64> = seg.proposals.iter().map(|p| p.step).collect();
    assert_eq!(props, [10, 15, 20]);
    assert_eq!(seg.evaluations.len(), 3);
    // Rig cycles: step s starts at cycle ceil(200 s / 30); steps 10..25 span cycles
    // ceil(2000/30) = 67 to ceil(5000/30) = 167: 100 commands.
    assert_eq!(seg.commands.len(), 100);
    assert_eq!(seg.end.stats.cycles, 100);
    assert_eq!(seg.world.len(), 0);
    assert_eq!(seg.faults.len(), 0);
    // The images are the rollout's, byte for byte (so decoded identically).
    let a: Vec<_> = rec.frames(10..25).unwrap().map(|f| f.unwrap()).collect();
    let b: Vec<_> = seg
        .frames(0..u64::MAX)
        .unwrap()
        .map(|f| f.unwrap())
        .collect();
    assert_eq!(a, b);
    // The last segment runs to the episode's end: cycles 267 (= ceil(8000/30)) to 399.
    let last = Recording::open(&segs[1].path).unwrap();
    assert_eq!(last.commands.len(), 133);
    assert_eq!(last.steps.len(), 20);
    assert_eq!(last.end.time, rec.end.time);
}

#[test]
fn an_episode_started_by_the_operator_and_short_intervals() {
    let dir = tempfile::tempdir().unwrap();
    let mut ep = SyntheticEpisode::rollout();
    ep.operator = vec![0..5, 30..31];
    let rec = Recording::open(&record(dir.path(), &ep)).unwrap();
    assert_eq!(
        intervals(&rec).unwrap(),
        [
            iv(0, 5, "episode_start", "operator"),
            iv(30, 31, "monitor", "operator")
        ]
    );
    // The synthetic episode records an authority record for the start: its cause is
    // `episode_start` either way. A one-step interval is dropped at min_steps = 2.
    let Extraction::Segments(segs) = extract(
        &rec,
        &dir.path().join("s"),
        &ExtractOptions { min_steps: 2 },
    )
    .unwrap() else {
        panic!()
    };
    assert_eq!(segs.len(), 1);
    assert_eq!(segs[0].info.cut_in, "episode_start");
}

#[test]
fn failed_episodes_and_demonstrations_give_no_segments() {
    let dir = tempfile::tempdir().unwrap();
    let mut ep = SyntheticEpisode::rollout();
    ep.outcome = Outcome::Failure;
    let rec = Recording::open(&record(dir.path(), &ep)).unwrap();
    let out = dir.path().join("s");
    assert!(matches!(
        extract(&rec, &out, &ExtractOptions::default()).unwrap(),
        Extraction::Skipped(r) if r.contains("Failure")
    ));
    let mut demo = SyntheticEpisode::demonstration();
    demo.episode = 1;
    let rec = Recording::open(&record(dir.path(), &demo)).unwrap();
    assert!(matches!(
        extract(&rec, &out, &ExtractOptions::default()).unwrap(),
        Extraction::Skipped(r) if r.contains("demonstration")
    ));
    assert!(!out.exists() || std::fs::read_dir(&out).unwrap().count() == 0);
}
