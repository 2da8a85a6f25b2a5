//! `train`: one short run through the binary (package, log, loss curve, the package running
//! under `policy bench`) and the refusals. The training itself is tested in
//! `training/tests/train.rs`.

use super::fixtures::{bin, run_err, run_ok};
use runtime::record::RecordSink;
use runtime::recording::synthetic::SyntheticEpisode;
use runtime::recording::{McapSink, WriterOptions};

#[test]
fn train_writes_a_package_that_the_policy_commands_run() {
    let dir = tempfile::tempdir().unwrap();
    let demos = dir.path().join("demos");
    let mut sink = McapSink::new(&demos, "run", WriterOptions::default()).unwrap();
    for e in 0..2 {
        let mut d = SyntheticEpisode::demonstration();
        d.episode = e;
        d.seed = 3 + e;
        for r in &d.records().0 {
            sink.write(r).unwrap();
        }
    }
    sink.close().unwrap();
    let manifest = dir.path().join("round1.json");
    run_ok(
        bin()
            .args(["adapt", "plan", "--out"])
            .arg(&manifest)
            .arg("--base")
            .arg(&demos),
    );
    let pkg = dir.path().join("act");
    let train = |out: &std::path::Path| {
        let mut c = bin();
        c.args(["train", "--head", "act", "--manifest"])
            .arg(&manifest)
            .arg("--out")
            .arg(out)
            .args(["--steps", "10", "--batch", "4", "--image", "24x32"])
            .args(["--threads", "1", "--augment-shift", "0", "--seed", "1"]);
        c
    };
    run_ok(&mut train(&pkg));
    for f in [
        "policy.toml",
        "act.onnx",
        "act.pt",
        "training/loss.png",
        "training/log.jsonl",
    ] {
        assert!(pkg.join(f).is_file(), "{f}");
    }
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(pkg.join("training/summary.json")).unwrap()).unwrap();
    assert_eq!(summary["report"]["steps"], 10);
    assert_eq!(summary["report"]["examples"], 120);
    run_ok(
        bin()
            .args(["policy", "bench", "--iterations", "3", "--policy"])
            .arg(&pkg),
    );
    // The package exists now: refused without --force.
    let e = run_err(&mut train(&pkg));
    assert!(e.contains("--force"), "{e}");
    let e = run_err(
        bin()
            .args(["train", "--head", "transformer", "--manifest"])
            .arg(&manifest)
            .arg("--out")
            .arg(dir.path().join("x")),
    );
    assert!(e.contains("not act, diffusion or flow_matching"), "{e}");
}
