//! Command-line tests: `memory build|append|info`, `calibrate` and `replay` against an
//! independent float64 evaluation of SPEC.md (`tests/reference/spec_reference.py`, numpy) on
//! data generated fresh for the test, and every bad input the commands must refuse.

mod baseline;
mod clean_errors;
mod fixtures;
mod gpu_backend;
mod piper;
mod simulator;
mod special_files;
mod stage2;
mod train;

use std::path::Path;

use fixtures::*;

const PAPER: &str = "";

/// Non-default values everywhere, three uneven groups, a smaller H_r.
const VARIANT: &str = r#"
[monitor]
views = 3
chunk_steps = 24
k = 11
j = 5
b = 25
m = 4
w = 3
l_pol = 3
l_op = 2
u_win = 5
groups = [ { name = "left", dims = [0, 5] }, { name = "wrists", dims = [5, 9] }, { name = "right", dims = [9, 14] } ]

[schedule]
policy_action_hz = 30
policy_eval_hz = 6
operator_eval_hz = 15
warmup_s = 0.5

[calibration]
alpha_s_pol = 0.1
alpha_r_pol = 0.08
alpha_s_op = 0.25
alpha_r_op = 0.35
"#;

fn check_against_reference(data: &Path, work: &Path, config_text: &str, label: &str) {
    let cfg = write_config(work, &format!("{label}.toml"), config_text);
    let mem = work.join(format!("{label}.aimem"));
    if label == "variant" {
        // With the compact int8 tier, which the CPU backend's pruned searches scan first: the
        // events below must still match the reference's.
        run_ok(
            bin()
                .args([
                    "memory",
                    "build",
                    "--dtype",
                    "f32",
                    "--compact-tier",
                    "--config",
                ])
                .arg(&cfg)
                .arg("--out")
                .arg(&mem)
                .arg(data.join("demos")),
        );
    } else {
        build_memory(&cfg, &mem, "f32", &[data.join("demos")]);
    }
    let info = run_ok(bin().args(["memory", "info", "--json"]).arg(&mem));
    let info: serde_json::Value = serde_json::from_slice(&info.stdout).unwrap();
    assert_eq!(info["views"], 3);
    assert_eq!(info["compact"], label == "variant");

    // Thresholds.
    let th = work.join(format!("{label}-th.json"));
    run_ok(&mut calibrate(
        "cpu",
        &cfg,
        &mem,
        &th,
        &data.join("calibration"),
    ));
    let ref_th = work.join(format!("{label}-ref-th.json"));
    run_ok(
        reference()
            .args(["calibrate", "--config"])
            .arg(&cfg)
            .arg("--out")
            .arg(&ref_th)
            .arg("--memory-trajs")
            .arg(data.join("demos"))
            .arg("--cal")
            .arg(data.join("calibration")),
    );
    assert_same_thresholds(&read_json(&th), &read_json(&ref_th), 1e-4, label);

    // Every replayed event, from both starts, with and without switching.
    for rollout in ["perturbed", "nominal"] {
        for start in ["policy", "operator"] {
            for forced in [false, true] {
                let q = data.join(format!("rollouts/{rollout}.safetensors"));
                let mut cmd = replay("cpu", &cfg, &mem, &th, start, &q);
                let mut rcmd = reference();
                rcmd.args(["replay", "--config"])
                    .arg(&cfg)
                    .arg("--thresholds")
                    .arg(&th);
                rcmd.args(["--start", start, "--memory-trajs"])
                    .arg(data.join("demos"))
                    .arg("--query")
                    .arg(&q);
                if forced {
                    cmd.arg("--forced");
                    rcmd.arg("--forced");
                }
                let got = json_lines(&run_ok(&mut cmd).stdout);
                let want = json_lines(&run_ok(&mut rcmd).stdout);
                assert!(!want.is_empty());
                assert_same_events(
                    &got,
                    &want,
                    1e-4,
                    &format!("{label} {rollout} start={start} forced={forced}"),
                );
                if rollout == "perturbed" && start == "policy" && !forced && label == "paper" {
                    // The perturbation is meant to be caught, and control is meant to return.
                    let modes: Vec<&str> = got
                        .iter()
                        .map(|e| e["authority"].as_str().unwrap())
                        .collect();
                    let first_op = modes
                        .iter()
                        .position(|m| *m == "operator")
                        .expect("a cut-in");
                    assert!(
                        modes[first_op..].contains(&"policy"),
                        "a cut-out after the cut-in"
                    );
                }
            }
        }
    }
}

#[test]
fn calibrate_and_replay_agree_with_a_float64_evaluation_of_the_spec() {
    let work = tempfile::tempdir().unwrap();
    let data = work.path().join("data");
    // Not the bundled data: another seed, another width, other lengths.
    DataSet {
        seed: 9137,
        dim: 96,
        demos: 9,
        calibration: 3,
        steps: 180,
    }
    .make(&data);
    check_against_reference(&data, work.path(), PAPER, "paper");
    check_against_reference(&data, work.path(), VARIANT, "variant");
}

#[test]
fn f16_storage_stays_close_to_f32() {
    let work = tempfile::tempdir().unwrap();
    let data = work.path().join("data");
    DataSet {
        seed: 11,
        dim: 48,
        demos: 6,
        calibration: 2,
        steps: 150,
    }
    .make(&data);
    let cfg = write_config(work.path(), "c.toml", PAPER);
    let mut th = Vec::new();
    for dtype in ["f32", "f16"] {
        let mem = work.path().join(format!("{dtype}.aimem"));
        build_memory(&cfg, &mem, dtype, &[data.join("demos")]);
        let out = work.path().join(format!("{dtype}.json"));
        run_ok(&mut calibrate(
            "cpu",
            &cfg,
            &mem,
            &out,
            &data.join("calibration"),
        ));
        th.push(read_json(&out));
    }
    for mode in ["policy", "operator"] {
        let (a, b) = (
            th[0][mode]["visual_support"].as_f64().unwrap(),
            th[1][mode]["visual_support"].as_f64().unwrap(),
        );
        // f16 rounding of unit vectors moves each similarity by < 1e-3.
        assert!(
            (a - b).abs() < 1e-3,
            "{mode} visual support f32 {a} vs f16 {b}"
        );
    }
}

#[test]
fn append_extends_a_memory_to_the_bytes_of_a_full_build() {
    let work = tempfile::tempdir().unwrap();
    let data = work.path().join("data");
    DataSet {
        seed: 5,
        dim: 16,
        demos: 5,
        calibration: 1,
        steps: 80,
    }
    .make(&data);
    let cfg = write_config(work.path(), "c.toml", PAPER);
    let demos: Vec<_> = {
        let mut v: Vec<_> = std::fs::read_dir(data.join("demos"))
            .unwrap()
            .map(|e| e.unwrap().path())
            .collect();
        v.sort();
        v
    };
    let full = work.path().join("full.aimem");
    build_memory(&cfg, &full, "f32", &demos);
    let part = work.path().join("part.aimem");
    build_memory(&cfg, &part, "f32", &demos[..2]);
    run_ok(
        bin()
            .args(["memory", "append", "--memory"])
            .arg(&part)
            .args(&demos[2..]),
    );
    assert_eq!(std::fs::read(&part).unwrap(), std::fs::read(&full).unwrap());
    let info = String::from_utf8(run_ok(bin().args(["memory", "info"]).arg(&full)).stdout).unwrap();
    for key in [
        "entries",
        "trajectories",
        "views (C)",
        "dim (D)",
        "chunk (H_r)",
        "actions (A)",
        "dtype",
        "bytes",
    ] {
        assert!(info.contains(key), "memory info lacks {key}: {info}");
    }
}

#[test]
fn bad_inputs_are_errors_that_name_the_problem_and_write_nothing() {
    let work = tempfile::tempdir().unwrap();
    let w = work.path();
    let data = w.join("data");
    DataSet {
        seed: 3,
        dim: 16,
        demos: 3,
        calibration: 1,
        steps: 80,
    }
    .make(&data);
    let cfg = write_config(w, "c.toml", PAPER);
    let out = w.join("m.aimem");

    // A config with an unknown key.
    let bad_cfg = write_config(w, "bad.toml", "[monitor]\nkay = 3\n");
    let e = run_err(
        bin()
            .args(["memory", "build", "--config"])
            .arg(&bad_cfg)
            .arg("--out")
            .arg(&out)
            .arg(data.join("demos")),
    );
    assert!(e.contains("bad.toml") && e.contains("kay"), "{e}");
    // C disagreeing with the config.
    let two_views = write_config(w, "two.toml", "[monitor]\nviews = 2\n");
    let e = run_err(
        bin()
            .args(["memory", "build", "--config"])
            .arg(&two_views)
            .arg("--out")
            .arg(&out)
            .arg(data.join("demos")),
    );
    assert!(e.contains("monitor.views = 2"), "{e}");
    // A trajectory missing its actions (a calibration file is fine, a file without actions is not).
    let broken = w.join("broken");
    std::fs::create_dir(&broken).unwrap();
    run_ok(
        python()
            .args([
                "-c",
                "import numpy as np, sys; from safetensors.numpy import save_file; \
         save_file({'embeddings': np.ones((50, 3, 16), np.float32)}, sys.argv[1])",
            ])
            .arg(broken.join("no_actions.safetensors")),
    );
    let e = run_err(
        bin()
            .args(["memory", "build", "--config"])
            .arg(&cfg)
            .arg("--out")
            .arg(&out)
            .arg(data.join("demos"))
            .arg(&broken),
    );
    assert!(
        e.contains("no_actions.safetensors") && e.contains("missing tensor `actions`"),
        "{e}"
    );
    assert!(!out.exists(), "a failed build must write nothing");
    let leftovers: Vec<_> = std::fs::read_dir(w)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .filter(|n| n.to_string_lossy().contains(".tmp"))
        .collect();
    assert!(leftovers.is_empty(), "temporary files left: {leftovers:?}");

    // A good memory, then a corrupted copy.
    build_memory(&cfg, &out, "f32", &[data.join("demos")]);
    let mut bytes = std::fs::read(&out).unwrap();
    let n = bytes.len();
    bytes[n / 2] ^= 0x40;
    let bad_mem = w.join("bad.aimem");
    std::fs::write(&bad_mem, &bytes).unwrap();
    let th = w.join("th.json");
    let e = run_err(&mut calibrate(
        "cpu",
        &cfg,
        &bad_mem,
        &th,
        &data.join("calibration"),
    ));
    assert!(e.contains("bad.aimem") && e.contains("checksum"), "{e}");
    std::fs::write(&bad_mem, &bytes[..n - 10]).unwrap();
    let e = run_err(bin().args(["memory", "info"]).arg(&bad_mem));
    assert!(e.contains("truncated"), "{e}");
    assert!(!th.exists());

    // Calibration trajectories need proposals; demos have none.
    let e = run_err(&mut calibrate("cpu", &cfg, &out, &th, &data.join("demos")));
    assert!(e.contains("missing tensor `proposals`"), "{e}");
    assert!(!th.exists());

    // A NaN in a replayed proposal names the file and where.
    let nan = w.join("nan.safetensors");
    run_ok(
        python()
            .args([
                "-c",
                "import numpy as np, sys; from safetensors.numpy import load_file, save_file; \
         t = load_file(sys.argv[1]); t['proposals'][7, 3, 2] = np.nan; save_file(t, sys.argv[2])",
            ])
            .arg(data.join("rollouts/nominal.safetensors"))
            .arg(&nan),
    );
    run_ok(&mut calibrate(
        "cpu",
        &cfg,
        &out,
        &th,
        &data.join("calibration"),
    ));
    let e = run_err(&mut replay("cpu", &cfg, &out, &th, "policy", &nan));
    assert!(
        e.contains("nan.safetensors") && e.contains("[7, 3, 2]"),
        "{e}"
    );
    // A thresholds file that is not one.
    let bad_th = w.join("bad-th.json");
    std::fs::write(&bad_th, r#"{"policy": {"visual_support": 0.5}}"#).unwrap();
    let nominal = data.join("rollouts/nominal.safetensors");
    let e = run_err(&mut replay("cpu", &cfg, &out, &bad_th, "policy", &nominal));
    assert!(e.contains("bad-th.json"), "{e}");
    // A task the memory does not have.
    let e =
        run_err(replay("cpu", &cfg, &out, &th, "policy", &nominal).args(["--task", "juggling"]));
    assert!(e.contains("juggling") && e.contains("towel_folding"), "{e}");
}

#[test]
fn help_explains_every_option() {
    for sub in [
        &["memory", "build"][..],
        &["memory", "append"],
        &["memory", "info"],
        &["calibrate"],
        &["replay"],
        &["bench"],
    ] {
        let out = run_ok(bin().args(sub).arg("--help"));
        let text = String::from_utf8(out.stdout).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        for (i, line) in lines.iter().enumerate() {
            let t = line.trim_start();
            if !t.starts_with("--") || line.len() - t.len() < 2 {
                continue;
            }
            let opt = t.split_whitespace().next().unwrap();
            if opt == "--help" || opt == "--version" {
                continue;
            }
            // The description follows on the same line after a gap, or on the next line,
            // indented deeper than the option.
            let same_line = t.contains("  ");
            let indent = line.len() - t.len();
            let next_line = lines.get(i + 1).is_some_and(|n| {
                let nt = n.trim_start();
                !nt.is_empty() && n.len() - nt.len() > indent
            });
            assert!(
                same_line || next_line,
                "{sub:?}: option {opt} has no description\n{text}"
            );
        }
    }
}
