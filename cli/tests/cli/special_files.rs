//! Issue 15, class 3: every file a command reads, given a FIFO or a directory where a file is
//! expected, is one clear error that names the path, and the command ends at once (a FIFO used
//! to block `open(2)` forever; a directory gave "No such device" or an odd parse error).

use crate::fixtures::*;
use std::path::{Path, PathBuf};

fn mkfifo(path: &Path) {
    assert!(std::process::Command::new("mkfifo")
        .arg(path)
        .status()
        .unwrap()
        .success());
}

#[test]
fn every_file_input_refuses_fifos_and_directories_without_blocking() {
    let work = tempfile::tempdir().unwrap();
    let w = work.path();
    let data = w.join("data");
    DataSet {
        seed: 11,
        dim: 8,
        demos: 2,
        calibration: 1,
        steps: 100,
    }
    .make(&data);
    let cfg = write_config(w, "c.toml", "");
    let mem = w.join("m.aimem");
    build_memory(&cfg, &mem, "f32", &[data.join("demos")]);
    let th = w.join("th.json");
    run_ok(&mut calibrate(
        "cpu",
        &cfg,
        &mem,
        &th,
        &data.join("calibration"),
    ));
    let query = data.join("rollouts/nominal.safetensors");

    // One FIFO per kind of input (the commands pick inputs by extension in places), and a
    // directory named like a file.
    let fifo = |name: &str| {
        let p = w.join(name);
        mkfifo(&p);
        p
    };
    let (f_toml, f_mem, f_json, f_st, f_mcap) = (
        fifo("f.toml"),
        fifo("f.aimem"),
        fifo("f.json"),
        fifo("f.safetensors"),
        fifo("f.mcap"),
    );
    let dir_json = w.join("d.json");
    std::fs::create_dir(&dir_json).unwrap();
    let out = w.join("out");

    let p = |p: &Path| p.to_path_buf();
    let cases: Vec<(Vec<PathBuf>, PathBuf)> = vec![
        // memory build: its config, a trajectory given as a file.
        (
            vec![
                "memory".into(),
                "build".into(),
                "--config".into(),
                p(&f_toml),
                "--out".into(),
                out.join("a.aimem"),
                data.join("demos"),
            ],
            p(&f_toml),
        ),
        (
            vec![
                "memory".into(),
                "build".into(),
                "--config".into(),
                p(&cfg),
                "--out".into(),
                out.join("b.aimem"),
                p(&f_st),
            ],
            p(&f_st),
        ),
        (vec!["memory".into(), "info".into(), p(&f_mem)], p(&f_mem)),
        // calibrate: the memory, a calibration trajectory.
        (
            vec![
                "calibrate".into(),
                "--backend".into(),
                "cpu".into(),
                "--config".into(),
                p(&cfg),
                "--memory".into(),
                p(&f_mem),
                "--out".into(),
                out.join("t.json"),
                data.join("calibration"),
            ],
            p(&f_mem),
        ),
        (
            vec![
                "calibrate".into(),
                "--backend".into(),
                "cpu".into(),
                "--config".into(),
                p(&cfg),
                "--memory".into(),
                p(&mem),
                "--out".into(),
                out.join("t.json"),
                p(&f_st),
            ],
            p(&f_st),
        ),
        // replay: the thresholds (a FIFO, a directory), the query, a recording.
        (
            vec![
                "replay".into(),
                "--backend".into(),
                "cpu".into(),
                "--config".into(),
                p(&cfg),
                "--memory".into(),
                p(&mem),
                "--thresholds".into(),
                p(&f_json),
                "--start".into(),
                "policy".into(),
                p(&query),
            ],
            p(&f_json),
        ),
        (
            vec![
                "replay".into(),
                "--backend".into(),
                "cpu".into(),
                "--config".into(),
                p(&cfg),
                "--memory".into(),
                p(&mem),
                "--thresholds".into(),
                p(&dir_json),
                "--start".into(),
                "policy".into(),
                p(&query),
            ],
            p(&dir_json),
        ),
        (
            vec![
                "replay".into(),
                "--backend".into(),
                "cpu".into(),
                "--config".into(),
                p(&cfg),
                "--memory".into(),
                p(&mem),
                "--thresholds".into(),
                p(&th),
                "--start".into(),
                "policy".into(),
                p(&f_mcap),
            ],
            p(&f_mcap),
        ),
        // Stage II: a recording, a manifest.
        (
            vec![
                "segments".into(),
                "extract".into(),
                "--out".into(),
                out.join("seg"),
                p(&f_mcap),
            ],
            p(&f_mcap),
        ),
        (
            vec![
                "adapt".into(),
                "plan".into(),
                "--out".into(),
                out.join("m.json"),
                "--base".into(),
                p(&f_mcap),
            ],
            p(&f_mcap),
        ),
        (
            vec![
                "adapt".into(),
                "plan".into(),
                "--out".into(),
                out.join("m.json"),
                "--previous".into(),
                p(&f_json),
            ],
            p(&f_json),
        ),
        (
            vec![
                "train".into(),
                "--head".into(),
                "act".into(),
                "--manifest".into(),
                p(&f_json),
                "--out".into(),
                out.join("pkg"),
            ],
            p(&f_json),
        ),
    ];
    for (args, culprit) in cases {
        let (ok, _, stderr) = run_bounded(bin().args(&args));
        let kind = if culprit.is_dir() {
            "a directory"
        } else {
            "a FIFO"
        };
        assert!(!ok, "{args:?} succeeded");
        assert!(
            stderr.contains(&format!("is {kind}, not a regular file")),
            "{args:?}: {stderr}"
        );
        let name = culprit.file_name().unwrap().to_string_lossy().into_owned();
        assert!(
            stderr.contains(&name),
            "{args:?} does not name {name}: {stderr}"
        );
    }
    // Nothing was written.
    assert!(!out.exists() || std::fs::read_dir(&out).unwrap().next().is_none());
}
