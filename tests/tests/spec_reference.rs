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
    DataSet {
        seed: 424242,
        dim: 24,
        demos: 6,
        calibration: 2,
        steps: 110,
    }
    .make(&data);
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
                    compact: false,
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
            reference()
                .args(["calibrate", "--config"])
                .arg(&cfg_path)
                .arg("--out")
                .arg(&ref_th_path)
                .arg("--memory-trajs")
                .arg(data.join("demos"))
                .arg("--cal")
                .arg(data.join("calibration")),
        );
        assert_same_thresholds(
            &serde_json::to_value(th).unwrap(),
            &read_json(&ref_th_path),
            1e-4,
            &format!("case {case}\n{text}\n"),
        );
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
                    reference()
                        .args(["replay", "--config"])
                        .arg(&cfg_path)
                        .arg("--thresholds")
                        .arg(&th_path)
                        .args(["--start", start.as_str(), "--memory-trajs"])
                        .arg(data.join("demos"))
                        .arg("--query")
                        .arg(q),
                );
                assert_same_events(
                    &got,
                    &json_lines(&out.stdout),
                    1e-4,
                    &format!("case {case} {} {start}\n{text}\n", q.display()),
                );
            }
        }
    }
}
