//! Stage II and recording commands: `replay` of a recording, `segments extract`, `adapt plan`,
//! `memory build --policy`, `calibrate --policy`, `export lerobot`.

use std::path::Path;
use std::time::Duration;

use engine::trajectory::{Role, Trajectory};
use robot::rig::Authority;
use runtime::record::*;
use runtime::recording::{RecordingWriter, WriterOptions};

use super::fixtures::*;

/// A recording holding, at exactly the steps and modes of `events` (a trajectory replay),
/// proposals equal to the trajectory's rows: replaying it must give the same events.
fn recording_of(t: &Trajectory, events: &[serde_json::Value], path: &Path) {
    let start = EpisodeStart {
        episode: 0,
        time: Duration::ZERO,
        setup: Default::default(),
        start: Authority::Policy,
        policy: Some(Identity {
            path: "p".into(),
            hash: "0".into(),
        }),
        memory: None,
        thresholds: None,
        config: String::new(),
        cameras: vec!["a".into(), "b".into(), "c".into()],
        action_hz: 30.0,
        rig_hz: 200.0,
        switching: None,
    };
    let mut w = RecordingWriter::create(path, &start, WriterOptions::default()).unwrap();
    let (h, _) = t.proposals.as_ref().unwrap();
    let a = t.action_dim;
    for (id, e) in events.iter().enumerate() {
        let step = e["frame"].as_u64().unwrap();
        let mode = match e["mode"].as_str().unwrap() {
            "policy" => engine::monitor::Mode::Policy,
            _ => engine::monitor::Mode::Operator,
        };
        let time = Duration::from_millis(step * 33);
        w.write(&Record::Proposal(Box::new(ProposalRecord {
            id: id as u64,
            step,
            observed: time,
            ready: time,
            latency: Duration::ZERO,
            background: mode == engine::monitor::Mode::Operator,
            views: t.views,
            dim: t.dim,
            embeddings: t.step_embeddings(step as usize).to_vec(),
            horizon: *h,
            action_dim: a,
            actions: t.proposal(step as usize).unwrap().to_vec(),
        })))
        .unwrap();
        // Recorded scores are deliberately wrong: replay recomputes them.
        w.write(&Record::Evaluation(Box::new(EvaluationRecord {
            proposal: id as u64,
            frame: step,
            time,
            mode,
            visual_support: Some(-1.0),
            action_risk: None,
            action_risk_smoothed: None,
            group: None,
            references: vec![],
            accepted: false,
            reason: "rejected".into(),
            counter: 0,
            authority: mode,
            threshold_support: None,
            threshold_risk: None,
            switched: false,
            applied: true,
            late_steps: 0,
        })))
        .unwrap();
    }
    w.finish(&EpisodeEnd {
        episode: 0,
        time: Duration::from_secs(10),
        steps: t.steps as u64,
        outcome: robot::operator::Outcome::Success,
        judged_by: "operator".into(),
        stats: Default::default(),
    })
    .unwrap();
}

#[test]
fn replay_of_a_recording_scores_its_proposals_as_the_trajectory_replay_does() {
    let work = tempfile::tempdir().unwrap();
    let data = work.path().join("data");
    DataSet {
        seed: 5,
        dim: 32,
        demos: 6,
        calibration: 2,
        steps: 150,
    }
    .make(&data);
    let cfg = write_config(work.path(), "c.toml", "");
    let mem = work.path().join("m.aimem");
    build_memory(&cfg, &mem, "f32", &[data.join("demos")]);
    let th = work.path().join("th.json");
    run_ok(&mut calibrate(
        "cpu",
        &cfg,
        &mem,
        &th,
        &data.join("calibration"),
    ));
    let q = data.join("rollouts/perturbed.safetensors");
    let want = json_lines(&run_ok(&mut replay("cpu", &cfg, &mem, &th, "policy", &q)).stdout);
    let modes: Vec<&str> = want.iter().map(|e| e["mode"].as_str().unwrap()).collect();
    assert!(modes.contains(&"operator") && modes.contains(&"policy"));
    let t = Trajectory::load(&q, Role::Query { chunk_steps: 40 }).unwrap();
    let rec = work.path().join("rollout.mcap");
    recording_of(&t, &want, &rec);
    // The recording's start authority (policy) is the default --start.
    let mut cmd = bin();
    cmd.args(["replay", "--backend", "cpu", "--config"])
        .arg(&cfg)
        .arg("--memory")
        .arg(&mem)
        .arg("--thresholds")
        .arg(&th)
        .arg(&rec);
    let got = json_lines(&run_ok(&mut cmd).stdout);
    assert_eq!(got, want);
    // A trajectory still needs --start; --free is for recordings.
    let mut cmd = bin();
    cmd.args(["replay", "--config"])
        .arg(&cfg)
        .arg("--memory")
        .arg(&mem)
        .arg("--thresholds")
        .arg(&th)
        .arg(&q);
    assert!(run_err(&mut cmd).contains("--start"));
    // A recording that is cut short is named as such.
    let bytes = std::fs::read(&rec).unwrap();
    let cut = work.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() - 100]).unwrap();
    let mut cmd = bin();
    cmd.args(["replay", "--config"])
        .arg(&cfg)
        .arg("--memory")
        .arg(&mem)
        .arg("--thresholds")
        .arg(&th)
        .arg(&cut);
    let e = run_err(&mut cmd);
    assert!(e.contains("cut.mcap") && e.contains("truncated"), "{e}");
}

fn record(dir: &Path, ep: &runtime::recording::synthetic::SyntheticEpisode) -> std::path::PathBuf {
    use runtime::record::RecordSink;
    let (records, _) = ep.records();
    let mut sink = runtime::recording::McapSink::new(dir, "run", WriterOptions::default()).unwrap();
    for r in &records {
        sink.write(r).unwrap();
    }
    sink.close().unwrap();
    sink.path_of(ep.episode)
}

fn demo(episode: u64, seed: u64) -> runtime::recording::synthetic::SyntheticEpisode {
    let mut d = runtime::recording::synthetic::SyntheticEpisode::demonstration();
    d.episode = episode;
    d.seed = seed;
    d
}

fn stage2_package(dir: &Path) -> std::path::PathBuf {
    let pkg = dir.join("pkg");
    run_ok(
        python()
            .arg(root().join("runtime/tests/stage2_package.py"))
            .arg("make")
            .arg(&pkg),
    );
    pkg
}

const STAGE2_CONFIG: &str = "[monitor]\nviews = 2\nchunk_steps = 8\n";

#[test]
fn memory_build_and_calibrate_re_encode_recordings_as_onnxruntime_does() {
    let work = tempfile::tempdir().unwrap();
    let w = work.path();
    let pkg = stage2_package(w);
    // Memory inputs: two demonstrations and the segments of a rollout; a held-out demo.
    let demos = w.join("demos");
    record(&demos, &demo(0, 1));
    record(&demos, &demo(1, 2));
    let mut rollout = runtime::recording::synthetic::SyntheticEpisode::rollout();
    rollout.episode = 7;
    rollout.seed = 3;
    let rec = runtime::recording::Recording::open(&record(&w.join("rollouts"), &rollout)).unwrap();
    let segs = w.join("segments");
    runtime::segments::extract(&rec, &segs, &Default::default()).unwrap();
    let cal = w.join("cal");
    let cal_rec = record(&cal, &demo(2, 4));
    let cfg = write_config(w, "c.toml", STAGE2_CONFIG);
    let mem = w.join("m.aimem");
    run_ok(
        bin()
            .args(["memory", "build", "--config"])
            .arg(&cfg)
            .arg("--out")
            .arg(&mem)
            .arg("--policy")
            .arg(&pkg)
            .arg(&demos)
            .arg(&segs),
    );
    let memory = engine::memory::Memory::open(&mem).unwrap();
    let names: Vec<&str> = memory
        .trajectories()
        .iter()
        .map(|t| t.name.as_str())
        .collect();
    assert_eq!(
        names,
        [
            "run-000000",
            "run-000001",
            "run-000007.seg000010-000025",
            "run-000007.seg000040-000060"
        ]
    );
    // Every stored embedding against onnxruntime on Pillow-decoded frames (the decoders differ
    // in the last bit of a few pixels, hence the tolerance), every action against /step.
    let mut inputs: Vec<std::path::PathBuf> =
        runtime::recording::expand_paths(&[&demos, &segs]).unwrap();
    inputs.sort_by(|a, b| a.file_name().cmp(&b.file_name()));
    let mut worst = 0.0f64;
    for (i, path) in inputs.iter().enumerate() {
        let out = run_ok(
            python()
                .arg(root().join("runtime/tests/stage2_package.py"))
                .arg("embed")
                .arg(&pkg)
                .arg(path),
        );
        let want: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        let rec = runtime::recording::Recording::open(path).unwrap();
        for entry in 0..memory.len() as u32 {
            let (t, u) = memory.locate(entry);
            if t != i {
                continue;
            }
            for v in 0..2 {
                let mut got = vec![0.0f64; 8];
                memory.embedding_f64(entry, v, &mut got);
                let w: Vec<f64> = (0..8)
                    .map(|k| want["embeddings"][u as usize][v * 8 + k].as_f64().unwrap())
                    .collect();
                let norm = |x: &[f64]| x.iter().map(|a| a * a).sum::<f64>().sqrt();
                let (ng, nw) = (norm(&got), norm(&w));
                for k in 0..8 {
                    worst = worst.max((got[k] / ng - w[k] / nw).abs());
                }
            }
            let acts = memory.entry_actions(entry);
            assert_eq!(
                &acts[..14],
                &rec.steps[u as usize].action[..],
                "{path:?} step {u}"
            );
        }
    }
    assert!(worst < 5e-3, "largest embedding difference {worst}");

    // calibrate --policy on the held-out recording = calibrate on the trajectory that
    // onnxruntime computes from the same recording.
    let th = w.join("th.json");
    run_ok(
        bin()
            .args(["calibrate", "--backend", "cpu", "--config"])
            .arg(&cfg)
            .arg("--memory")
            .arg(&mem)
            .arg("--out")
            .arg(&th)
            .arg("--policy")
            .arg(&pkg)
            .arg(&cal),
    );
    let traj = w.join("cal.safetensors");
    run_ok(
        python()
            .arg(root().join("runtime/tests/stage2_package.py"))
            .arg("embed")
            .arg(&pkg)
            .arg(&cal_rec)
            .arg(&traj),
    );
    let th_ref = w.join("th-ref.json");
    run_ok(&mut calibrate("cpu", &cfg, &mem, &th_ref, &traj));
    assert_same_thresholds(
        &read_json(&th),
        &read_json(&th_ref),
        1e-2,
        "calibrate --policy",
    );
    // A rollout is refused: its segments are what a memory takes.
    let e = run_err(
        bin()
            .args(["memory", "build", "--config"])
            .arg(&cfg)
            .arg("--out")
            .arg(w.join("x.aimem"))
            .arg("--policy")
            .arg(&pkg)
            .arg(w.join("rollouts")),
    );
    assert!(e.contains("a rollout"), "{e}");
    assert!(!w.join("x.aimem").exists());
}

/// The Python that has LeRobot 0.4.4: the test venv's, with the overlay that
/// scripts/setup-test-env.sh installs (`AUTOINTERVENE_LEROBOT04`) first on its path.
fn lerobot04() -> std::process::Command {
    let overlay = std::env::var_os("AUTOINTERVENE_LEROBOT04")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| root().join(".lerobot04"));
    assert!(
        overlay.join("lerobot").is_dir(),
        "{} has no lerobot 0.4.4: run scripts/setup-test-env.sh (it installs the overlay) and \
         source scripts/test-env.sh",
        overlay.display()
    );
    let mut c = python();
    c.env("PYTHONPATH", &overlay);
    c
}

#[test]
fn segments_adapt_plan_and_the_lerobot_export_load_and_train_in_lerobot() {
    let work = tempfile::tempdir().unwrap();
    let w = work.path();
    let demos = w.join("demos");
    record(&demos, &demo(0, 1));
    record(&demos, &demo(1, 2));
    let mut rollout = runtime::recording::synthetic::SyntheticEpisode::rollout();
    rollout.episode = 7;
    rollout.seed = 3;
    let rollouts = w.join("rollouts");
    record(&rollouts, &rollout);
    let mut failed = rollout.clone();
    failed.episode = 8;
    failed.outcome = robot::operator::Outcome::Failure;
    record(&rollouts, &failed);
    // segments extract: the failed rollout gives none; one JSON line per segment.
    let segs = w.join("segments");
    let out = run_ok(
        bin()
            .args(["segments", "extract", "--out"])
            .arg(&segs)
            .arg(&rollouts),
    );
    let lines = json_lines(&out.stdout);
    let bounds: Vec<(u64, u64)> = lines
        .iter()
        .map(|l| {
            (
                l["info"]["first_step"].as_u64().unwrap(),
                l["info"]["end_step"].as_u64().unwrap(),
            )
        })
        .collect();
    assert_eq!(bounds, [(10, 25), (40, 60)]);
    // adapt plan: D(0) = the demonstrations, the two segments new.
    let manifest = w.join("round1.json");
    run_ok(
        bin()
            .args(["adapt", "plan", "--out"])
            .arg(&manifest)
            .arg("--base")
            .arg(&demos)
            .arg("--segments")
            .arg(&segs),
    );
    let m = read_json(&manifest);
    assert_eq!(m["round"], 1);
    assert_eq!(m["previous"]["examples"], 120);
    assert_eq!(m["new"]["examples"], 35);
    // export lerobot --manifest.
    let ds = w.join("dataset");
    run_ok(
        bin()
            .args(["export", "lerobot", "--out"])
            .arg(&ds)
            .arg("--manifest")
            .arg(&manifest),
    );
    for f in [
        "meta/info.json",
        "meta/stats.json",
        "meta/tasks.parquet",
        "meta/episodes/chunk-000/file-000.parquet",
        "data/chunk-000/file-000.parquet",
    ] {
        assert!(ds.join(f).is_file(), "{f}");
    }
    // What LeRobot must read back, from the recordings themselves.
    let (mut intervention, mut weight, mut state, mut action) = (vec![], vec![], vec![], vec![]);
    let mut means: serde_json::Map<String, serde_json::Value> = serde_json::Map::new();
    let mut previous = vec![];
    for (e, t) in m["trajectories"].as_array().unwrap().iter().enumerate() {
        let rec =
            runtime::recording::Recording::open(Path::new(t["path"].as_str().unwrap())).unwrap();
        let seg = rec.kind() == runtime::recording::Kind::Segment;
        if t["set"] == "previous" {
            previous.push(e);
        }
        for s in &rec.steps {
            intervention.push(seg as i64);
            weight.push(t["sample_weight"].as_f64().unwrap());
            state.push(s.state.clone());
            action.push(s.action.clone());
        }
        for f in rec.frames(0..u64::MAX).unwrap() {
            let f = f.unwrap();
            for (c, name) in rec.start.cameras.iter().enumerate() {
                let px = &f.frames[c].rgb;
                let mean: Vec<f64> = (0..3)
                    .map(|k| {
                        px.iter().skip(k).step_by(3).map(|&x| x as f64).sum::<f64>()
                            / (px.len() / 3) as f64
                            / 255.0
                    })
                    .collect();
                means
                    .entry(name.clone())
                    .or_insert_with(|| serde_json::json!([]))
                    .as_array_mut()
                    .unwrap()
                    .push(serde_json::json!(mean));
            }
        }
    }
    let expect = serde_json::json!({
        "frames": intervention.len(),
        "episodes": 4,
        "fps": 30,
        "cameras": ["top", "wrist_left"],
        "tasks": ["fold"],
        "intervention": intervention,
        "sample_weight": weight,
        "state": state,
        "action": action,
        "image_means": means,
        "previous_episodes": previous,
    });
    let expect_path = w.join("expect.json");
    std::fs::write(&expect_path, expect.to_string()).unwrap();
    let out = run_ok(
        lerobot04()
            .arg(root().join("runtime/tests/lerobot_check.py"))
            .arg(&ds)
            .arg(&expect_path),
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("{e}: {}", String::from_utf8_lossy(&out.stdout)));
    assert_eq!(v["lerobot"], "0.4.4");
    assert_eq!(v["errors"], serde_json::json!([]), "{v}");
    // Same JPEGs, two decoders (zune-jpeg here, Pillow there).
    assert!(v["worst_image_mean_error"].as_f64().unwrap() < 2e-3, "{v}");
    let pads: Vec<bool> = (0..10).map(|i| i > 0).collect();
    assert_eq!(v["last_frame_pad"], serde_json::json!(pads));
    assert!(
        (v["previous_weight"].as_f64().unwrap() - 2.0 / 3.0).abs() < 1e-12,
        "{v}"
    );
    assert!(
        (v["previous_draws"].as_f64().unwrap() - 2.0 / 3.0).abs() < 0.01,
        "{v}"
    );
    assert_eq!(v["loss_finite"], true);
    assert!(v["parameters_changed"].as_u64().unwrap() > 0);
    assert_eq!(
        v["policy_inputs"],
        serde_json::json!([
            "observation.images.top",
            "observation.images.wrist_left",
            "observation.state"
        ])
    );
    // Recordings as arguments (no weights); an existing dataset is never written over.
    let ds2 = w.join("dataset2");
    run_ok(
        bin()
            .args(["export", "lerobot", "--out"])
            .arg(&ds2)
            .arg(&demos)
            .arg(&segs),
    );
    let info = read_json(&ds2.join("meta/info.json"));
    assert_eq!(info["total_episodes"], 4);
    assert!(info["features"].get("sample_weight").is_none());
    assert_eq!(info["features"]["intervention"]["dtype"], "int64");
    let e = run_err(
        bin()
            .args(["export", "lerobot", "--out"])
            .arg(&ds2)
            .arg(&demos),
    );
    assert!(e.contains("never written over"), "{e}");
}
