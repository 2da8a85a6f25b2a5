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
