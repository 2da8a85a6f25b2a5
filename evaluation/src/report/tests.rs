use super::svg::ticks;
use super::timeline::{shrink, AuthorityInterval, Switch};
use super::*;
use runtime::record::RecordSink;
use runtime::recording::synthetic::SyntheticEpisode;
use runtime::recording::{McapSink, WriterOptions};
use std::time::Duration;

/// The synthetic episode written to MCAP by the real writer.
fn recorded(dir: &Path, ep: &SyntheticEpisode) -> PathBuf {
    let (records, _) = ep.records();
    let mut sink = McapSink::new(dir, "run", WriterOptions::default()).unwrap();
    for r in &records {
        sink.write(r).unwrap();
    }
    sink.close().unwrap();
    sink.path_of(ep.episode)
}

/// Start of step `s` in the synthetic episode, by hand: cycle `ceil(200 s / 30)` of 5 ms.
fn step_time(s: u64) -> f64 {
    (s * 200).div_ceil(30) as f64 * 0.005
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() < 1e-9
}

fn row(method: &str, round: &str, s: u64, n: u64) -> SuccessRow {
    SuccessRow {
        method: method.into(),
        round: round.into(),
        head: "act".into(),
        task: "fold".into(),
        condition: Condition::Perturbed,
        success: Rate::new(s, n),
        operator_time_fraction: 0.25,
        operator_time_s: 3.5,
        control_data_s: None,
        by_perturbation: Default::default(),
    }
}

fn report(rollouts: Vec<RolloutRef>) -> Report {
    Report {
        title: "Fold <test> & more".into(),
        command: "autointervene sim demo --quick --seed 3".into(),
        seeds: vec![3, 4],
        notes: vec!["2 cores".into()],
        success: vec![
            row("AutoIntervene", "R0", 9, 25),
            row("AutoIntervene", "R1", 15, 25),
            row("Human", "R0", 12, 25),
        ],
        collections: vec![
            row("AutoIntervene", "R1", 7, 12),
            row("AutoIntervene", "R2", 9, 12),
        ],
        handoff: Some(vec![HandoffRow {
            method: "LazyDAgger".into(),
            cut_in_recall: Some(0.8),
            cut_in_precision: None,
            cut_out_recall: Some(0.5),
            cut_out_precision: None,
            false_trigger_rate: Some(0.1),
        }]),
        rollouts,
    }
}

#[test]
fn intervals_and_switches_follow_the_recorded_authorities() {
    let dir = tempfile::tempdir().unwrap();
    let ep = SyntheticEpisode::rollout();
    let rec = Recording::open(&recorded(dir.path(), &ep)).unwrap();
    let tl = timeline(&rec).unwrap();
    // The synthetic rollout: operator on steps 10..25 and 40..60 of 60; it ends at cycle 400
    // (2.0 s).
    let expect = [
        (Authority::Policy, 0, 10),
        (Authority::Operator, 10, 25),
        (Authority::Policy, 25, 40),
        (Authority::Operator, 40, 60),
    ];
    assert_eq!(tl.intervals.len(), expect.len());
    for (i, (got, (who, a, b))) in tl.intervals.iter().zip(expect).enumerate() {
        let end = if b == 60 { 2.0 } else { step_time(b) };
        assert_eq!(
            (got.authority, got.first_step, got.end_step),
            (who, a, b),
            "interval {i}"
        );
        assert!(
            close(got.start, step_time(a)) && close(got.end, end),
            "{got:?}"
        );
    }
    // Switches: the synthetic episode's switches at even steps are the monitor's, at odd steps
    // the operator's; the start's authority record is not a switch.
    let sw: Vec<(u64, Authority, &str)> = tl
        .switches
        .iter()
        .map(|s| (s.step, s.to, s.cause.as_str()))
        .collect();
    assert_eq!(
        sw,
        vec![
            (10, Authority::Operator, "monitor"),
            (25, Authority::Policy, "operator"),
            (40, Authority::Operator, "monitor"),
        ]
    );
    // Each recorded authority change starts a shading interval of the new authority, at the
    // same time.
    for s in &tl.switches {
        let i = tl
            .intervals
            .iter()
            .find(|i| i.first_step == s.step)
            .unwrap();
        assert_eq!(i.authority, s.to);
        assert!(close(i.start, s.time) && close(s.time, step_time(s.step)));
    }
    assert!(close(
        tl.operator_seconds(),
        (0.835 - 0.335) + (2.0 - 1.335)
    ));
    assert!(close(tl.duration, 2.0));
    // A proposal every 5 steps, each evaluated 41 ms after its step; thresholds 0.4 / 0.2.
    assert_eq!(tl.evaluations.len(), 12);
    for (k, e) in tl.evaluations.iter().enumerate() {
        let s = k as u64 * 5;
        assert_eq!(e.frame, s);
        assert!(close(e.time, step_time(s) + 0.041), "{e:?}");
        assert_eq!(
            (e.threshold_support, e.threshold_risk),
            (Some(0.4), Some(0.2))
        );
        assert_eq!(e.reference, Some(("demo_000".to_string(), s)));
        let mode = if (10..25).contains(&s) || s >= 40 {
            engine::monitor::Mode::Operator
        } else {
            engine::monitor::Mode::Policy
        };
        assert_eq!(e.mode, mode, "step {s}");
    }
    // The world event at step 30.
    assert_eq!(tl.events.len(), 1);
    assert_eq!(tl.events[0].kind, "subtask");
    assert!(close(tl.events[0].time, step_time(30)));
    assert_eq!((tl.task.as_str(), tl.seed, tl.steps), ("fold", Some(7), 60));
}

#[test]
fn a_recording_that_starts_under_the_operator_has_one_interval_per_run() {
    let dir = tempfile::tempdir().unwrap();
    let mut ep = SyntheticEpisode::rollout();
    ep.operator = std::iter::once(0..30).collect();
    ep.steps = 30;
    let rec = Recording::open(&recorded(dir.path(), &ep)).unwrap();
    let tl = timeline(&rec).unwrap();
    assert_eq!(
        tl.intervals,
        vec![AuthorityInterval {
            authority: Authority::Operator,
            first_step: 0,
            end_step: 30,
            start: 0.0,
            end: 1.0,
        }]
    );
    assert_eq!(tl.switches, Vec::<Switch>::new());
}

#[test]
fn frames_at_a_switch_are_the_recorded_images_of_that_step() {
    let dir = tempfile::tempdir().unwrap();
    let ep = SyntheticEpisode::rollout();
    let rec = Recording::open(&recorded(dir.path(), &ep)).unwrap();
    let f = frames_at(&rec, 10).unwrap().unwrap();
    assert_eq!(f.step, 10);
    assert_eq!(f.images.len(), 2);
    for (c, im) in f.images.iter().enumerate() {
        assert_eq!(im.camera, ep.cameras[c]);
        // 32x24 fits a thumbnail as it is.
        assert_eq!((im.width, im.height), (32, 24));
        let (w, h, rgb) = runtime::recording::decode_jpeg(&im.jpeg).unwrap();
        assert_eq!((w, h), (32, 24));
        let want = ep.frame(c, 10, Duration::ZERO).rgb;
        let err = rgb
            .iter()
            .zip(&want)
            .map(|(a, b)| (f64::from(*a) - f64::from(*b)).abs())
            .sum::<f64>()
            / want.len() as f64;
        assert!(
            err < 6.0,
            "camera {c}: mean error {err} after two JPEG passes"
        );
    }
    assert!(frames_at(&rec, 1000).unwrap().is_none());
    // The one-pass reading (stored images decoded here) gives the thumbnails of the reader's
    // own decoding, step by step.
    let many = frames_at_steps(&rec, &[40, 10, 1000, 25]).unwrap();
    let one: Vec<_> = [40, 10, 1000, 25]
        .iter()
        .map(|s| frames_at(&rec, *s).unwrap())
        .collect();
    assert_eq!(many, one);
    assert!(many[2].is_none() && many[0].as_ref().unwrap().step == 40);
    assert_eq!(frames_at_steps(&rec, &[]).unwrap(), vec![]);
    // Large frames are shrunk to thumbnails.
    let big = tempfile::tempdir().unwrap();
    let mut ep = SyntheticEpisode::rollout();
    ep.width = 400;
    ep.height = 300;
    let rec = Recording::open(&recorded(big.path(), &ep)).unwrap();
    // 400 px wide -> factor ceil(400 / 160) = 3 -> 133 x 100.
    let f = frames_at(&rec, 10).unwrap().unwrap();
    for im in &f.images {
        assert_eq!((im.width, im.height), (133, 100));
        let (w, h, _) = runtime::recording::decode_jpeg(&im.jpeg).unwrap();
        assert_eq!((w, h), (133, 100));
        assert!(im.jpeg.len() < 20_000, "{} bytes", im.jpeg.len());
    }
}

#[test]
fn shrink_averages_blocks_by_hand() {
    // 4x2 -> factor 2 -> 2x1; each output pixel the rounded mean of a 2x2 block.
    let mut rgb = Vec::new();
    for v in [0u8, 10, 20, 30, 1, 11, 21, 33] {
        rgb.extend([v, 255 - v, 7]);
    }
    let (w, h, out) = shrink(&rgb, 4, 2, 2);
    assert_eq!((w, h), (2, 1));
    // Red (0 + 10 + 1 + 11) / 4 = 5.5 -> 6, green (255 + 245 + 254 + 244) / 4 = 249.5 -> 250;
    // red (20 + 30 + 21 + 33) / 4 = 26, green (235 + 225 + 234 + 222) / 4 = 229 (halves round up).
    assert_eq!(out, vec![6, 250, 7, 26, 229, 7]);
    let (w, h, same) = shrink(&rgb, 4, 2, 160);
    assert_eq!((w, h, same), (4, 2, rgb));
}

#[test]
fn base64_matches_rfc_4648_test_vectors() {
    for (plain, enc) in [
        ("", ""),
        ("f", "Zg=="),
        ("fo", "Zm8="),
        ("foo", "Zm9v"),
        ("foob", "Zm9vYg=="),
        ("fooba", "Zm9vYmE="),
        ("foobar", "Zm9vYmFy"),
    ] {
        assert_eq!(base64(plain.as_bytes()), enc);
    }
    assert_eq!(base64(&[0xff, 0xfe, 0xfd]), "//79");
}

#[test]
fn ticks_are_round_numbers() {
    let t = ticks(0.0, 1.0, 5);
    assert_eq!(t.len(), 6);
    for (k, v) in t.iter().enumerate() {
        assert!(close(*v, k as f64 * 0.2));
    }
    // Range 0.29 / 5 = 0.058 -> a step of 0.1.
    let t = ticks(-0.03, 0.26, 5);
    assert_eq!(t.len(), 3);
    assert!(close(t[0], 0.0) && close(t[1], 0.1) && close(t[2], 0.2));
    assert_eq!(
        ticks(0.0, 7.3, 8),
        (0..=7).map(f64::from).collect::<Vec<_>>()
    );
}

#[test]
fn bad_rows_are_refused_by_name() {
    let mut r = report(vec![]);
    r.success[1].operator_time_fraction = f64::NAN;
    let e = render_html(&r).unwrap_err().to_string();
    assert!(
        e.contains("success row 1 (AutoIntervene R1)") && e.contains("operator_time_fraction"),
        "{e}"
    );
    let mut r = report(vec![]);
    r.success[0].success.successes = 30;
    assert!(render_html(&r)
        .unwrap_err()
        .to_string()
        .contains("30 successes of 25"));
    let mut r = report(vec![]);
    r.handoff.as_mut().unwrap()[0].cut_out_recall = Some(1.5);
    let e = render_html(&r).unwrap_err().to_string();
    assert!(
        e.contains("handoff row 0 (LazyDAgger)") && e.contains("cut_out_recall 1.5"),
        "{e}"
    );
    let mut r = report(vec![]);
    r.success[0].operator_time_s = -1.0;
    assert!(render_html(&r).is_err());
}

#[test]
fn a_missing_or_foreign_recording_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("nope.mcap");
    let e = render_html(&report(vec![RolloutRef {
        path: path.clone(),
        label: None,
    }]))
    .unwrap_err()
    .to_string();
    assert!(e.contains("nope.mcap"), "{e}");
    let junk = dir.path().join("junk.mcap");
    std::fs::write(&junk, b"not mcap").unwrap();
    let e = render_html(&report(vec![RolloutRef {
        path: junk,
        label: None,
    }]))
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("junk.mcap") && e.contains("not an MCAP file"),
        "{e}"
    );
}

#[test]
fn the_page_is_self_contained_and_holds_every_part() {
    let dir = tempfile::tempdir().unwrap();
    let ep = SyntheticEpisode::rollout();
    let path = recorded(dir.path(), &ep);
    let page = render_html(&report(vec![RolloutRef { path, label: None }])).unwrap();
    for id in [
        ids::SUCCESS_TABLE.to_string(),
        ids::HANDOFF_TABLE.to_string(),
        ids::success_plot(0),
        ids::operator_plot(0),
        ids::COLLECTION_TABLE.to_string(),
        ids::collection_operator_plot(0),
        ids::timeline_plot(0),
        ids::references_plot(0),
        ids::switch_frames(0, 0),
        ids::switch_frames(0, 2),
    ] {
        assert!(page.contains(&format!("id=\"{id}\"")), "{id}");
    }
    assert!(!page.contains(&format!("id=\"{}\"", ids::switch_frames(0, 3))));
    // Nothing is loaded from elsewhere.
    assert!(!page.contains("http"), "a URL in the page");
    assert!(!page.contains("<script"));
    assert!(!page.contains("<link"));
    // Text is escaped; empty denominators are N/A; the Wilson interval of 9/25.
    assert!(page.contains("<title>Fold &lt;test&gt; &amp; more</title>"));
    assert_eq!(page.matches(">N/A<").count(), 2);
    assert!(
        page.contains("[0.20, 0.55]"),
        "9/25: Wilson [0.2025, 0.5548]"
    );
    // The synthetic episode's identities; it records no thresholds in its start.
    assert!(page.contains("policy packages/act (00112233aabbccdd)"));
    assert!(page.contains("memory memory.aim (ffeeddccbbaa9988)"));
    assert!(page.contains("thresholds: not recorded"));
    // Two frames (2 cameras) at each of the 3 switches.
    assert_eq!(page.matches("src=\"data:image/jpeg;base64,").count(), 6);
    // Shading: 2 panels x 4 intervals + the reference strip's 4.
    assert_eq!(page.matches("class=\"authority-operator\"").count(), 6);
    assert_eq!(page.matches("class=\"authority-policy\"").count(), 6);
}

#[test]
fn write_html_replaces_the_file_whole_and_leaves_it_on_error() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("report.html");
    write_html(&report(vec![]), &out).unwrap();
    let first = std::fs::read_to_string(&out).unwrap();
    assert!(first.starts_with("<!DOCTYPE html>") && first.ends_with("</html>\n"));
    let mut bad = report(vec![]);
    bad.success[0].success.rate = 2.0;
    assert!(write_html(&bad, &out).is_err());
    assert_eq!(std::fs::read_to_string(&out).unwrap(), first);
    let names: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(names, vec![std::ffi::OsString::from("report.html")]);
    // A directory in the way is an error naming it.
    let e = write_html(&report(vec![]), dir.path())
        .unwrap_err()
        .to_string();
    assert!(e.contains(&dir.path().display().to_string()), "{e}");
}

#[test]
fn a_report_reads_back_from_json() {
    let dir = tempfile::tempdir().unwrap();
    let r = report(vec![RolloutRef {
        path: "a.mcap".into(),
        label: Some("one".into()),
    }]);
    let file = dir.path().join("r.json");
    std::fs::write(&file, serde_json::to_vec(&r).unwrap()).unwrap();
    assert_eq!(Report::from_json_file(&file).unwrap(), r);
    // Optional parts may be left out; a misspelt field is an error naming the file.
    std::fs::write(&file, r#"{"title": "t", "command": "c", "seeds": []}"#).unwrap();
    let min = Report::from_json_file(&file).unwrap();
    assert!(min.success.is_empty() && min.handoff.is_none() && min.rollouts.is_empty());
    std::fs::write(
        &file,
        r#"{"title": "t", "command": "c", "seeds": [], "sucess": []}"#,
    )
    .unwrap();
    let e = Report::from_json_file(&file).unwrap_err().to_string();
    assert!(e.contains("r.json") && e.contains("sucess"), "{e}");
}

#[test]
fn a_success_row_counts_outcomes_and_operator_time_from_recordings() {
    let dir = tempfile::tempdir().unwrap();
    // Episode 0: success, operator on 10..25 and 40..60: (0.835 - 0.335) + (2.0 - 1.335) =
    // 1.165 s of 2.0 s. Episode 1: failure, the policy throughout.
    let a = recorded(dir.path(), &SyntheticEpisode::rollout());
    let mut ep = SyntheticEpisode::rollout();
    ep.episode = 1;
    ep.operator.clear();
    ep.outcome = robot::operator::Outcome::Failure;
    recorded(dir.path(), &ep);
    // The directory means both files.
    let row = SuccessRow::from_recordings(
        "AutoIntervene",
        "R0",
        "act",
        Condition::Nominal,
        &[dir.path()],
    )
    .unwrap();
    assert_eq!(row.success, Rate::new(1, 2));
    assert_eq!(row.task, "fold");
    assert!(close(row.operator_time_s, 1.165 / 2.0), "{row:?}");
    assert!(
        close(row.operator_time_fraction, (1.165 / 2.0) / 2.0),
        "{row:?}"
    );
    // One file alone.
    let one = SuccessRow::from_recordings("m", "R1", "act", Condition::Nominal, &[&a]).unwrap();
    assert_eq!(one.success, Rate::new(1, 1));
    assert!(close(one.operator_time_s, 1.165) && close(one.operator_time_fraction, 0.5825));
    // Two tasks are refused, naming both files.
    let other = tempfile::tempdir().unwrap();
    let mut ep = SyntheticEpisode::rollout();
    ep.task = "pack".into();
    let b = recorded(other.path(), &ep);
    let e = SuccessRow::from_recordings("m", "R0", "act", Condition::Nominal, &[&a, &b])
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("\"pack\"") && e.contains("\"fold\"") && e.contains("run-000000"),
        "{e}"
    );
    let none: [&Path; 0] = [];
    assert!(SuccessRow::from_recordings("m", "R0", "act", Condition::Nominal, &none).is_err());
}

#[test]
fn control_data_and_the_perturbation_split_are_shown_where_given() {
    let mut a = row("AutoIntervene", "R1", 12, 25);
    a.condition = Condition::Mixed;
    a.control_data_s = Some(120.0);
    a.by_perturbation = [
        ("box_shift".to_string(), Rate::new(4, 10)),
        ("none".to_string(), Rate::new(8, 15)),
    ]
    .into_iter()
    .collect();
    let mut b = row("Human", "R1", 10, 25);
    b.condition = Condition::Mixed;
    let mut r = report(vec![]);
    r.success = vec![a, b];
    r.collections.clear();
    r.handoff = None;
    let page = render_html(&r).unwrap();
    assert!(page.contains("<th>control data s</th>") && page.contains("<th>by perturbation</th>"));
    // 4/10: centre (0.4 + z²/20) / (1 + z²/10) = 0.4277, half-width 0.2596.
    assert!(
        page.contains("box_shift: 0.40 [0.17, 0.69] (4/10)"),
        "{page}"
    );
    assert!(page.contains("none: 0.53 ["));
    assert!(page.contains(">120.0<") && page.contains(">N/A<"));
    assert!(page.contains(&format!("id=\"{}\"", ids::control_plot(0))));
    assert!(page.contains("fold · act · mixed"));
    // Two operator-time bars, one control-data bar (Human has none).
    assert_eq!(page.matches("<g class=\"bar\">").count(), 3);
    // Without control data anywhere there is no such column or plot.
    let plain = render_html(&report(vec![])).unwrap();
    assert!(!plain.contains("control data s") && !plain.contains("control-plot"));
    // Bad values are named.
    let mut bad = r.clone();
    bad.success[0].control_data_s = Some(f64::NAN);
    assert!(render_html(&bad)
        .unwrap_err()
        .to_string()
        .contains("control_data_s NaN"));
    let mut bad = r.clone();
    bad.success[0].by_perturbation.insert(
        "lowered".into(),
        Rate {
            successes: 5,
            ..Rate::new(1, 2)
        },
    );
    let e = render_html(&bad).unwrap_err().to_string();
    assert!(
        e.contains("perturbation \"lowered\"") && e.contains("5 successes of 2"),
        "{e}"
    );
}

#[test]
fn the_json_example_of_the_module_docs_reads() {
    let src = include_str!("mod.rs");
    let start = src.find("//! ```json\n").unwrap() + "//! ```json\n".len();
    let end = start + src[start..].find("//! ```\n").unwrap();
    let json: String = src[start..end]
        .lines()
        .map(|l| l.trim_start_matches("//!"))
        .collect::<Vec<_>>()
        .join("\n");
    let r: Report = serde_json::from_str(&json).unwrap();
    r.check().unwrap();
    // Its rate is what Rate::new makes of 9/25 (to the 4 digits written).
    let got = r.success[0].success;
    let want = Rate::new(9, 25);
    assert!((got.low - want.low).abs() < 1e-4 && (got.high - want.high).abs() < 1e-4);
    assert_eq!(r.handoff.unwrap()[0].cut_in_precision, None);
    assert_eq!(r.rollouts[0].label, None);
}

/// The synthetic rollout with its records changed by `edit`, written by the real writer.
fn recorded_with(dir: &Path, edit: impl FnOnce(&mut Vec<runtime::record::Record>)) -> PathBuf {
    let ep = SyntheticEpisode::rollout();
    let (mut records, _) = ep.records();
    edit(&mut records);
    let mut sink = McapSink::new(dir, "run", WriterOptions::default()).unwrap();
    for r in &records {
        sink.write(r).unwrap();
    }
    sink.close().unwrap();
    sink.path_of(ep.episode)
}

#[test]
fn evaluations_without_scores_break_the_lines() {
    use runtime::record::Record;
    let dir = tempfile::tempdir().unwrap();
    // The evaluation of step 20 found no candidates (`empty`): no s, no r_bar.
    let path = recorded_with(dir.path(), |records| {
        for r in records.iter_mut() {
            if let Record::Evaluation(e) = r {
                if e.frame == 20 {
                    e.visual_support = None;
                    e.action_risk_smoothed = None;
                    e.reason = "empty".into();
                }
            }
        }
    });
    let rec = Recording::open(&path).unwrap();
    let tl = timeline(&rec).unwrap();
    assert_eq!(tl.evaluations[4].frame, 20);
    assert_eq!(tl.evaluations[4].visual_support, None);
    let page = render_html(&report(vec![RolloutRef { path, label: None }])).unwrap();
    // Steps 0..15 and 25..55: two runs of each line; 11 points on each panel.
    assert_eq!(page.matches("class=\"visual-support\"").count(), 2);
    assert_eq!(page.matches("class=\"risk-smoothed\"").count(), 2);
    assert_eq!(page.matches("<circle class=\"evaluation\"").count(), 2 * 11);
}

#[test]
fn steps_out_of_order_are_refused_by_name() {
    use runtime::record::Record;
    let dir = tempfile::tempdir().unwrap();
    let path = recorded_with(dir.path(), |records| {
        for r in records.iter_mut() {
            if let Record::Step(s) = r {
                if s.step == 5 {
                    s.step = 3;
                }
            }
        }
    });
    let rec = Recording::open(&path).unwrap();
    let e = timeline(&rec).unwrap_err().to_string();
    assert!(
        e.contains("run-000000.mcap") && e.contains("/step 3") && e.contains("follows step 4"),
        "{e}"
    );
}

#[test]
fn the_chosen_rollout_has_a_whole_monitor_cycle() {
    // The synthetic episode's switches at even steps are the monitor's, at odd steps the
    // operator's.
    let episode = |dir: &Path, index: u64, operator: Vec<std::ops::Range<u64>>| {
        let mut ep = SyntheticEpisode::rollout();
        ep.episode = index;
        ep.operator = operator;
        recorded(dir, &ep)
    };
    let dir = tempfile::tempdir().unwrap();
    let none = episode(dir.path(), 0, vec![]);
    // Cut-ins by the operator (11, 31) and by the monitor (40), cut-outs by the operator only.
    let manual = episode(dir.path(), 1, vec![11..25, 31..35, 40..60]);
    let cycle = episode(dir.path(), 2, std::iter::once(10..20).collect());
    assert_eq!(
        choose_rollout(&[&none, &manual, &cycle]).unwrap(),
        Some(cycle.clone())
    );
    assert_eq!(choose_rollout(&[dir.path()]).unwrap(), Some(cycle));
    // Without a whole cycle: the most switches.
    assert_eq!(
        choose_rollout(&[&none, &manual]).unwrap(),
        Some(manual.clone())
    );
    assert_eq!(choose_rollout(&[&none]).unwrap(), Some(none));
    let empty: [&Path; 0] = [];
    assert_eq!(choose_rollout(&empty).unwrap(), None);
}

/// A report names the files of its run relative to its own folder (issue 31): the rollout it
/// draws and the command's `--out` read the same on every machine; a path elsewhere stays.
#[test]
fn paths_under_the_reports_folder_are_written_relative_to_it() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let rollouts = run.join("r0").join("collect");
    std::fs::create_dir_all(&rollouts).unwrap();
    let ep = SyntheticEpisode::rollout();
    let path = recorded(&rollouts, &ep);
    let mut r = report(vec![RolloutRef { path, label: None }]);
    r.command = format!(
        "autointervene sim demo --out {} --config /etc/elsewhere.toml",
        run.display()
    );
    write_html(&r, &run.join("report.html")).unwrap();
    let page = std::fs::read_to_string(run.join("report.html")).unwrap();
    let abs = run.display().to_string();
    assert!(!page.contains(&abs), "the run folder {abs} is still named");
    let file = format!("r0/collect/run-{:06}.mcap", ep.episode);
    assert!(page.contains(&file), "{file} not in the page");
    assert!(page.contains("--out . --config /etc/elsewhere.toml"));
}

#[test]
fn operator_time_is_plotted_for_the_collections_and_not_for_unassisted_rows() {
    let mut r = report(vec![]);
    for row in &mut r.success {
        row.operator_time_fraction = 0.0;
        row.operator_time_s = 0.0;
    }
    r.collections[0].operator_time_s = 12.25;
    r.collections[0].operator_time_fraction = 0.4;
    let page = render_html(&r).unwrap();
    // The unassisted rows' operator plot would be empty bars: not drawn.
    assert!(!page.contains(&format!("id=\"{}\"", ids::operator_plot(0))));
    assert!(page.contains(&format!("id=\"{}\"", ids::success_plot(0))));
    // The collections' table and plot, with the seconds as given.
    let table = &page[page.find(ids::COLLECTION_TABLE).unwrap()..];
    let table = &table[..table.find("</table>").unwrap()];
    assert_eq!(table.matches("<tr><td>").count(), 2, "{table}");
    assert!(
        table.contains(
            "<td class=\"num\">7/12</td><td class=\"num\">40.0 %</td><td class=\"num\">12.25</td>"
        ),
        "{table}"
    );
    let plot = &page[page.find(&ids::collection_operator_plot(0)).unwrap()..];
    let plot = &plot[..plot.find("</svg>").unwrap()];
    assert!(plot.contains("12.2s") && plot.contains("R2"), "{plot}");
    // A page without collections has no such section.
    r.collections.clear();
    let page = render_html(&r).unwrap();
    assert!(!page.contains(ids::COLLECTION_TABLE) && !page.contains("Collections</h2>"));
}

#[test]
fn a_collection_row_out_of_range_is_refused_by_name() {
    let mut r = report(vec![]);
    r.collections[1].operator_time_fraction = 1.5;
    let e = r.check().unwrap_err().to_string();
    assert!(
        e.contains("collection row 1 (AutoIntervene R2)") && e.contains("operator_time_fraction"),
        "{e}"
    );
}
