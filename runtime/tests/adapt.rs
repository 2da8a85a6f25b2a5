//! The adaptation manifest's weights against hand-computed values.

use runtime::adapt::{plan, Examples, Item, Manifest, Set, LAMBDA_MIX};
use runtime::record::RecordSink;
use runtime::recording::synthetic::SyntheticEpisode;
use runtime::recording::{Kind, McapSink, Recording, WriterOptions};
use runtime::segments::{extract, ExtractOptions, Extraction};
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

/// Two 60-step demonstrations (D(0)) and the 15- and 20-step segments of one rollout.
fn data(dir: &Path) -> (Vec<Item>, Vec<Item>) {
    let mut demos = Vec::new();
    for e in 0..2 {
        let mut d = SyntheticEpisode::demonstration();
        d.episode = e;
        demos.push(Item::read(&record(&dir.join("demos"), &d)).unwrap());
    }
    let mut r = SyntheticEpisode::rollout();
    r.episode = 5;
    let rec = Recording::open(&record(&dir.join("rollouts"), &r)).unwrap();
    let Extraction::Segments(segs) =
        extract(&rec, &dir.join("segments"), &ExtractOptions::default()).unwrap()
    else {
        panic!()
    };
    let segs = segs.iter().map(|s| Item::read(&s.path).unwrap()).collect();
    (demos, segs)
}

#[test]
fn weights_give_lambda_mix_to_the_previous_collection() {
    let dir = tempfile::tempdir().unwrap();
    let (demos, segs) = data(dir.path());
    assert_eq!(demos.iter().map(|d| d.steps).collect::<Vec<_>>(), [60, 60]);
    assert_eq!(segs.iter().map(|d| d.steps).collect::<Vec<_>>(), [15, 20]);
    assert!(segs.iter().all(|s| s.kind == Kind::Segment));
    let m = plan(1, &demos, &segs, LAMBDA_MIX, Examples::EveryStep).unwrap();
    // 120 old examples share 2/3, 35 new ones share 1/3.
    let (w_old, w_new) = (1.0 / 180.0, 1.0 / 105.0);
    for e in &m.trajectories {
        let want = match e.set {
            Set::Previous => w_old,
            Set::New => w_new,
        };
        assert!((e.sample_weight - want).abs() < 1e-17, "{e:?}");
        assert_eq!(e.examples, e.steps);
    }
    assert_eq!((m.previous.examples, m.new.examples), (120, 35));
    assert!(
        (m.previous.weight - 2.0 / 3.0).abs() < 1e-15,
        "{}",
        m.previous.weight
    );
    assert!((m.new.weight - 1.0 / 3.0).abs() < 1e-15, "{}", m.new.weight);
    // Summed over every example of D(k+1), exactly one.
    let total: f64 = m
        .trajectories
        .iter()
        .map(|e| e.sample_weight * e.examples as f64)
        .sum();
    assert!((total - 1.0).abs() < 1e-15);
    // A 2:1 ratio of draws: mass of an old example over a new one is (2/3)/120 / ((1/3)/35).
    assert!((w_old / w_new - (2.0 * 35.0) / 120.0).abs() < 1e-15);

    // Full 10-step windows: 51 per demonstration, 6 and 11 per segment.
    let m = plan(
        1,
        &demos,
        &segs,
        LAMBDA_MIX,
        Examples::FullWindows { horizon: 10 },
    )
    .unwrap();
    let ex: Vec<u64> = m.trajectories.iter().map(|e| e.examples).collect();
    assert_eq!(ex, [51, 51, 6, 11]);
    assert!((m.trajectories[0].sample_weight - (2.0 / 3.0) / 102.0).abs() < 1e-17);
    assert!((m.trajectories[2].sample_weight - (1.0 / 3.0) / 17.0).abs() < 1e-17);

    // The next round starts from D(1) (all four), read back from the file.
    let path = dir.path().join("round1.json");
    std::fs::write(&path, m.to_json()).unwrap();
    let back = Manifest::load(&path).unwrap();
    assert_eq!(back, m);
    let m2 = plan(2, &back.items(), &segs[..1], 0.5, Examples::EveryStep).unwrap();
    assert_eq!(m2.previous.trajectories, 4);
    assert_eq!(m2.previous.examples, 155);
    assert!((m2.trajectories[0].sample_weight - 0.5 / 155.0).abs() < 1e-17);
    assert!((m2.trajectories[4].sample_weight - 0.5 / 15.0).abs() < 1e-17);
}

#[test]
fn bad_plans_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let (demos, segs) = data(dir.path());
    let e = plan(1, &demos, &demos, LAMBDA_MIX, Examples::EveryStep).unwrap_err();
    assert!(e.to_string().contains("segments only"), "{e}");
    let e = plan(1, &demos, &segs, 1.5, Examples::EveryStep).unwrap_err();
    assert!(e.to_string().contains("lambda_mix"), "{e}");
    let e = plan(1, &[], &segs, LAMBDA_MIX, Examples::EveryStep).unwrap_err();
    assert!(e.to_string().contains("no valid training example"), "{e}");
    // No new segments: D(k) keeps all the weight.
    let m = plan(1, &demos, &[], LAMBDA_MIX, Examples::EveryStep).unwrap();
    assert!((m.previous.weight - 1.0).abs() < 1e-15);
}
