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
