//! `calibrate` and `replay` give the same output with `--backend gpu` as with `--backend cpu`
//! (issue 3), on whatever wgpu adapter exists (Mesa's lavapipe in CI), for f32 and f16
//! storage; and `--backend auto` says which backend it took.
//!
//! Without any adapter the GPU half is skipped with a message, unless
//! `AUTOINTERVENE_REQUIRE_GPU=1` (set by `scripts/test-env.sh`).

use crate::fixtures::*;

fn gpu_required() -> bool {
    std::env::var("AUTOINTERVENE_REQUIRE_GPU").is_ok_and(|v| v == "1")
}

#[test]
fn calibrate_and_replay_match_across_backends() {
    let work = tempfile::tempdir().unwrap();
    let data = work.path().join("data");
    DataSet {
        seed: 321,
        dim: 40,
        demos: 6,
        calibration: 2,
        steps: 160,
    }
    .make(&data);
    let cfg = write_config(work.path(), "c.toml", "");
    let cal = data.join("calibration");
    for dtype in ["f32", "f16"] {
        let mem = work.path().join(format!("{dtype}.aimem"));
        build_memory(&cfg, &mem, dtype, &[data.join("demos")]);
        let cpu_out = work.path().join(format!("{dtype}-cpu.json"));
        run_ok(&mut calibrate("cpu", &cfg, &mem, &cpu_out, &cal));
        let gpu_out = work.path().join(format!("{dtype}-gpu.json"));
        let gpu_run = calibrate("gpu", &cfg, &mem, &gpu_out, &cal)
            .output()
            .expect("spawn");
        if !gpu_run.status.success() {
            let err = String::from_utf8_lossy(&gpu_run.stderr);
            assert!(
                !gpu_required() && err.contains("no GPU adapter"),
                "--backend gpu failed: {err}"
            );
            eprintln!("no wgpu adapter: GPU half skipped ({err})");
            return;
        }
        assert_eq!(
            read_json(&cpu_out),
            read_json(&gpu_out),
            "{dtype}: calibrate output differs between backends"
        );
        for rollout in ["perturbed", "nominal"] {
            for start in ["policy", "operator"] {
                let q = data.join(format!("rollouts/{rollout}.safetensors"));
                let events = |backend: &str| {
                    json_lines(
                        &run_ok(&mut replay(backend, &cfg, &mem, &cpu_out, start, &q)).stdout,
                    )
                };
                let (x, y) = (events("cpu"), events("gpu"));
                assert!(!x.is_empty());
                assert_eq!(
                    x, y,
                    "{dtype} {rollout} start={start}: replay differs between backends"
                );
            }
        }
    }
}

#[test]
fn auto_says_which_backend_it_took() {
    let work = tempfile::tempdir().unwrap();
    let data = work.path().join("data");
    DataSet {
        seed: 5,
        dim: 16,
        demos: 3,
        calibration: 1,
        steps: 90,
    }
    .make(&data);
    let cfg = write_config(work.path(), "c.toml", "");
    let mem = work.path().join("m.aimem");
    build_memory(&cfg, &mem, "f32", &[data.join("demos")]);
    let out = work.path().join("th.json");
    let run = run_ok(
        calibrate("auto", &cfg, &mem, &out, &data.join("calibration")).env("RUST_LOG", "info"),
    );
    let log = String::from_utf8_lossy(&run.stderr);
    assert!(
        log.contains("retrieval: gpu backend on") || log.contains("retrieval: cpu backend"),
        "auto should say which backend it took: {log}"
    );
    if log.contains("retrieval: cpu backend") {
        assert!(log.contains("GPU"), "and why not the GPU: {log}");
    }
}
