//! The engine, through its library API, against the numpy float64 evaluation of SPEC.md
//! (`tests/reference/spec_reference.py`) over randomly drawn configurations: every parameter of
//! sections 3-8 varies, so windows, updates, exhaustion, smoothing, persistence and the
//! schedule are all exercised away from the paper's values.

use std::sync::Arc;

use engine::calibration::calibrate;
use engine::memory::{BuildOptions, Dtype, Memory};
use engine::monitor::{Mode, Monitor};
use engine::replay::{replay, Event};
use engine::retrieval::{CpuBackend, CpuOptions};
use engine::trajectory::{expand_paths, Role, Trajectory};
use engine::Config;

use crate::fixtures::*;

fn random_config(rng: &mut Lcg) -> String {
    let k = rng.range(1, 12);
    let m = rng.range(1, k);
    let chunk = rng.range(1, 40);
    let split = rng.range(1, 13);
    let groups = match rng.range(0, 2) {
        0 => "[ { name = \"all\", dims = [0, 14] } ]".to_string(),
        1 => format!("[ {{ name = \"a\", dims = [0, {split}] }}, {{ name = \"b\", dims = [{split}, 14] }} ]"),
        _ => "[ { name = \"l\", dims = [0, 7] }, { name = \"r\", dims = [7, 14] }, { name = \"grip\", dims = [6, 8] } ]".to_string(),
    };
    let action_hz = [30u64, 20, 50][rng.range(0, 2) as usize];
    format!(
        "[monitor]\nviews = 3\nchunk_steps = {chunk}\nk = {k}\nj = {j}\nb = {b}\nm = {m}\nw = {w}\nl_pol = {lp}\nl_op = {lo}\nu_win = {u}\ngroups = {groups}\n\
         [schedule]\npolicy_action_hz = {action_hz}\npolicy_eval_hz = {pe}\noperator_eval_hz = {oe}\nwarmup_s = {ws}\n\
         [calibration]\nalpha_s_pol = {a1}\nalpha_r_pol = {a2}\nalpha_s_op = {a3}\nalpha_r_op = {a4}\n",
        j = rng.range(1, 8),
        b = rng.range(1, 30),
        w = rng.range(1, 6),
        lp = rng.range(1, 3),
        lo = rng.range(1, 3),
        u = rng.range(1, 10),
        pe = rng.range(2, 10),
        oe = [action_hz, action_hz / 2][rng.range(0, 1) as usize],
        ws = rng.range(0, 10) as f64 / 10.0,
        a1 = rng.range(1, 40) as f64 / 100.0,
        a2 = rng.range(1, 40) as f64 / 100.0,
        a3 = rng.range(1, 40) as f64 / 100.0,
        a4 = rng.range(1, 40) as f64 / 100.0,
    )
}

#[test]
fn random_configurations_agree_with_the_float64_reference() {
    let work = tempfile::tempdir().unwrap();
    let data = work.path().join("data");
    make_data(
        &data,
        &[
            "--seed",
            "424242",
            "--dim",
            "24",
            "--demos",
            "6",
            "--calibration",
            "2",
            "--steps",
            "110",
        ],
    );
    let reference = root().join("tests/reference/spec_reference.py");
    let demos = expand_paths(&[data.join("demos")]).unwrap();
    let cal_paths = expand_paths(&[data.join("calibration")]).unwrap();
    let rollouts = expand_paths(&[data.join("rollouts")]).unwrap();
    let mut rng = Lcg(20261213);
    // Four cases in CI; `AUTOINTERVENE_REFERENCE_CASES=N` runs more.
    let cases: u64 = std::env::var("AUTOINTERVENE_REFERENCE_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(4);
    for case in 0..cases {
        let text = random_config(&mut rng);
        let cfg_path = work.path().join(format!("c{case}.toml"));
        std::fs::write(&cfg_path, &text).unwrap();
        let config = Config::parse(&text, "random config").unwrap();
        let h = config.monitor.chunk_steps;
        let loaded: Vec<Trajectory> = demos
            .iter()
            .map(|p| Trajectory::load(p, Role::Memory).unwrap())
            .collect();
        let memory = Arc::new(
            Memory::build(
                &loaded,
                BuildOptions {
                    chunk_steps: h,
                    dtype: Dtype::F32,
                    shard_entries: Some(97),
                },
            )
            .unwrap(),
        );
        let monitor = |memory: &Arc<Memory>, th, start| {
            let backend = CpuBackend::new(memory.clone(), CpuOptions::default()).unwrap();
            Monitor::new(Box::new(backend), &config.monitor, th, start).unwrap()
        };
        // Calibration.
        let role = Role::Query { chunk_steps: h };
        let cal: Vec<Trajectory> = cal_paths
            .iter()
            .map(|p| Trajectory::load(p, role).unwrap())
            .collect();
        let mut mon = monitor(&memory, None, Mode::Policy);
        let th = calibrate(&mut mon, &config, &cal, &mut |_, _| {}).unwrap();
        let th_path = work.path().join(format!("th{case}.json"));
        let ref_th_path = work.path().join(format!("ref-th{case}.json"));
        std::fs::write(&th_path, serde_json::to_vec(&th).unwrap()).unwrap();
        run_ok(
            python()
                .arg(&reference)
                .args(["calibrate", "--config"])
                .arg(&cfg_path)
                .arg("--out")
                .arg(&ref_th_path)
                .arg("--memory-trajs")
                .arg(data.join("demos"))
                .arg("--cal")
                .arg(data.join("calibration")),
        );
        let want: serde_json::Value =
            serde_json::from_slice(&std::fs::read(&ref_th_path).unwrap()).unwrap();
        for (mode, got) in [("policy", th.policy), ("operator", th.operator)] {
            assert_eq!(
                got.samples as u64,
                want[mode]["samples"].as_u64().unwrap(),
                "case {case} {mode}\n{text}"
            );
            for (k, v) in [
                ("visual_support", got.visual_support),
                ("action_risk", got.action_risk),
            ] {
                let w = want[mode][k].as_f64().unwrap();
                assert!(
                    (v - w).abs() <= 1e-4 * w.abs().max(1e-9),
                    "case {case} {mode} {k}: {v} vs {w}\n{text}"
                );
            }
        }
        // Replays with these thresholds.
        for q in &rollouts {
            let t = Trajectory::load(q, role).unwrap();
            for start in [Mode::Policy, Mode::Operator] {
                let mut mon = monitor(&memory, Some(th), start);
                let mut query = mon.new_query();
                let mut got = Vec::new();
                replay(
                    &mut mon,
                    &memory,
                    &t,
                    &config.schedule,
                    start,
                    &mut query,
                    &mut |e| got.push(serde_json::to_value(Event::new(e, &memory)).unwrap()),
                )
                .unwrap();
                let out = run_ok(
                    python()
                        .arg(&reference)
                        .args(["replay", "--config"])
                        .arg(&cfg_path)
                        .arg("--thresholds")
                        .arg(&th_path)
                        .args(["--start", start.as_str(), "--memory-trajs"])
                        .arg(data.join("demos"))
                        .arg("--query")
                        .arg(q),
                );
                let want: Vec<serde_json::Value> = String::from_utf8(out)
                    .unwrap()
                    .lines()
                    .map(|l| serde_json::from_str(l).unwrap())
                    .collect();
                assert_eq!(
                    got.len(),
                    want.len(),
                    "case {case} {} {start}: event count\n{text}",
                    q.display()
                );
                for (g, w) in got.iter().zip(&want) {
                    for (key, wv) in w.as_object().unwrap() {
                        let gv = &g[key];
                        match (gv.as_f64(), wv.as_f64()) {
                            (Some(a), Some(b))
                                if !["frame", "counter", "group"].contains(&key.as_str()) =>
                            {
                                assert!(
                                    (a - b).abs() <= 1e-4 * b.abs().max(1e-9),
                                    "case {case} frame {}: {key} {a} vs {b}\n{text}",
                                    w["frame"]
                                )
                            }
                            _ => assert_eq!(
                                gv,
                                wv,
                                "case {case} {} {start} frame {}: {key}\n{text}",
                                q.display(),
                                w["frame"]
                            ),
                        }
                    }
                }
            }
        }
    }
}
