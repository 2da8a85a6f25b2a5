//! `calibrate` and `replay` give the same output with `--backend gpu` as with `--backend cpu`
//! (issue 3), on whatever wgpu adapter exists (Mesa's lavapipe in CI), for f32 and f16
//! storage; and `--backend auto` says which backend it took.
//!
//! Without any adapter the GPU half is skipped with a message, unless
//! `AUTOINTERVENE_REQUIRE_GPU=1` (set by `scripts/test-env.sh`).

#[path = "cli/fixtures.rs"]
#[allow(dead_code)]
mod fixtures;

use fixtures::*;

fn gpu_required() -> bool {
    std::env::var("AUTOINTERVENE_REQUIRE_GPU").is_ok_and(|v| v == "1")
}

#[test]
fn calibrate_and_replay_match_across_backends() {
    let work = tempfile::tempdir().unwrap();
    let data = work.path().join("data");
    make_data(
        &data,
        &[
            "--seed",
            "321",
            "--dim",
            "40",
            "--demos",
            "6",
            "--calibration",
            "2",
            "--steps",
            "160",
        ],
    );
    let cfg = write_config(work.path(), "c.toml", "");
    for dtype in ["f32", "f16"] {
        let mem = work.path().join(format!("{dtype}.aimem"));
        run_ok(
            bin()
                .args(["memory", "build", "--dtype", dtype, "--config"])
                .arg(&cfg)
                .arg("--out")
                .arg(&mem)
                .arg(data.join("demos")),
        );
        let calibrate = |backend: &str| {
            let out = work.path().join(format!("{dtype}-{backend}.json"));
            let run = bin()
                .args(["calibrate", "--backend", backend, "--config"])
                .arg(&cfg)
                .arg("--memory")
                .arg(&mem)
                .arg("--out")
                .arg(&out)
                .arg(data.join("calibration"))
                .output()
                .expect("spawn");
            (run, out)
        };
        let (cpu_run, cpu_out) = calibrate("cpu");
        assert!(
            cpu_run.status.success(),
            "{}",
            String::from_utf8_lossy(&cpu_run.stderr)
        );
        let (gpu_run, gpu_out) = calibrate("gpu");
        if !gpu_run.status.success() {
            let err = String::from_utf8_lossy(&gpu_run.stderr);
            assert!(
                !gpu_required() && err.contains("no GPU adapter"),
                "--backend gpu failed: {err}"
            );
            eprintln!("no wgpu adapter: GPU half skipped ({err})");
            return;
        }
        let a: serde_json::Value =
            serde_json::from_slice(&std::fs::read(&cpu_out).unwrap()).unwrap();
        let b: serde_json::Value =
            serde_json::from_slice(&std::fs::read(&gpu_out).unwrap()).unwrap();
        assert_eq!(a, b, "{dtype}: calibrate output differs between backends");
        for rollout in ["perturbed", "nominal"] {
            for start in ["policy", "operator"] {
                let q = data.join(format!("rollouts/{rollout}.safetensors"));
                let replay = |backend: &str| {
                    let mut cmd = bin();
                    cmd.args(["replay", "--backend", backend, "--config"])
                        .arg(&cfg)
                        .arg("--memory")
                        .arg(&mem);
                    cmd.arg("--thresholds")
                        .arg(&cpu_out)
                        .args(["--start", start])
                        .arg(&q);
                    json_lines(&run_ok(&mut cmd).stdout)
                };
                let (x, y) = (replay("cpu"), replay("gpu"));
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
    make_data(
        &data,
        &[
            "--seed",
            "5",
            "--dim",
            "16",
            "--demos",
            "3",
            "--calibration",
            "1",
            "--steps",
            "90",
        ],
    );
    let cfg = write_config(work.path(), "c.toml", "");
    let mem = work.path().join("m.aimem");
    run_ok(
        bin()
            .args(["memory", "build", "--config"])
            .arg(&cfg)
            .arg("--out")
            .arg(&mem)
            .arg(data.join("demos")),
    );
    let out = work.path().join("th.json");
    let run = run_ok(
        bin()
            .env("RUST_LOG", "info")
            .args(["calibrate", "--backend", "auto", "--config"])
            .arg(&cfg)
            .arg("--memory")
            .arg(&mem)
            .arg("--out")
            .arg(&out)
            .arg(data.join("calibration")),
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
