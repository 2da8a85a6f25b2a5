//! Fixtures of the command-line tests: the workspace's shared ones (Python, data sets, the SPEC
//! reference, comparisons), the binary under test, and its commands.

use std::path::{Path, PathBuf};
use std::process::Command;

pub use integration_tests::*;

/// The `autointervene` binary under test.
pub fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_autointervene"))
}

/// Writes a TOML config and returns its path.
pub fn write_config(dir: &Path, name: &str, text: &str) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).expect("write config");
    p
}

/// `memory build --dtype DTYPE --config CFG --out OUT INPUTS...`, which must succeed.
pub fn build_memory(cfg: &Path, out: &Path, dtype: &str, inputs: &[PathBuf]) {
    run_ok(
        bin()
            .args(["memory", "build", "--dtype", dtype, "--config"])
            .arg(cfg)
            .arg("--out")
            .arg(out)
            .args(inputs),
    );
}

/// `calibrate --backend BACKEND --config CFG --memory MEM --out OUT CAL`.
pub fn calibrate(backend: &str, cfg: &Path, mem: &Path, out: &Path, cal: &Path) -> Command {
    let mut c = bin();
    c.args(["calibrate", "--backend", backend, "--config"])
        .arg(cfg)
        .arg("--memory")
        .arg(mem)
        .arg("--out")
        .arg(out)
        .arg(cal);
    c
}

/// `replay --backend BACKEND --config CFG --memory MEM --thresholds TH --start START QUERY`.
pub fn replay(
    backend: &str,
    cfg: &Path,
    mem: &Path,
    thresholds: &Path,
    start: &str,
    query: &Path,
) -> Command {
    let mut c = bin();
    c.args(["replay", "--backend", backend, "--config"])
        .arg(cfg)
        .arg("--memory")
        .arg(mem)
        .arg("--thresholds")
        .arg(thresholds)
        .args(["--start", start])
        .arg(query);
    c
}

/// Runs `cmd` to completion within 20 s (a command that blocks or spins fails the test instead
/// of hanging it); returns (success, stdout, stderr).
pub fn run_bounded(cmd: &mut std::process::Command) -> (bool, String, String) {
    let mut child = cmd
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let start = std::time::Instant::now();
    while child.try_wait().unwrap().is_none() {
        if start.elapsed() > std::time::Duration::from_secs(20) {
            child.kill().unwrap();
            panic!("{cmd:?} did not end within 20 s");
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    let out = child.wait_with_output().unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}
