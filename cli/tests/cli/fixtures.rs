//! Shared fixtures of the command-line tests: the binary, Python, generated data sets.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// The `autointervene` binary under test.
pub fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_autointervene"))
}

/// The workspace root.
pub fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("workspace root")
        .to_path_buf()
}

/// The Python of the test environment (`AUTOINTERVENE_PYTHON`, set by `scripts/test-env.sh`),
/// checked to have the modules the references need.
pub fn python() -> Command {
    let exe = std::env::var("AUTOINTERVENE_PYTHON").unwrap_or_else(|_| "python3".into());
    let ok = Command::new(&exe)
        .args(["-c", "import numpy, safetensors"])
        .status()
        .map(|s| s.success())
        .unwrap_or(false);
    assert!(
        ok,
        "{exe} cannot import numpy and safetensors; run the README's test command (scripts/test.sh), \
         which installs them into .venv and sets AUTOINTERVENE_PYTHON"
    );
    Command::new(exe)
}

/// Runs a command and returns its output, panicking with stderr when it fails.
pub fn run_ok(cmd: &mut Command) -> Output {
    let out = cmd.output().expect("spawn");
    assert!(
        out.status.success(),
        "{cmd:?} failed: {}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// Runs a command that must fail; returns its stderr.
pub fn run_err(cmd: &mut Command) -> String {
    let out = cmd.output().expect("spawn");
    assert!(!out.status.success(), "{cmd:?} should have failed");
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// Generates a data set with `scripts/make_example_data.py` into `dir` (demos/, calibration/,
/// rollouts/).
pub fn make_data(dir: &Path, extra: &[&str]) {
    let script = root().join("scripts/make_example_data.py");
    run_ok(python().arg(script).arg("--out").arg(dir).args(extra));
}

/// Writes a TOML config and returns its path.
pub fn write_config(dir: &Path, name: &str, text: &str) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).expect("write config");
    p
}

/// Parses JSON lines.
pub fn json_lines(bytes: &[u8]) -> Vec<serde_json::Value> {
    String::from_utf8_lossy(bytes)
        .lines()
        .map(|l| serde_json::from_str(l).expect("a JSON line"))
        .collect()
}

/// Relative difference with a floor for values near zero.
pub fn rel(a: f64, b: f64) -> f64 {
    (a - b).abs() / b.abs().max(1e-9)
}

/// Asserts two replays agree: every discrete field exactly, every number within `tol` relative.
pub fn assert_same_events(
    got: &[serde_json::Value],
    want: &[serde_json::Value],
    tol: f64,
    what: &str,
) {
    assert_eq!(got.len(), want.len(), "{what}: event counts differ");
    for (g, w) in got.iter().zip(want) {
        let frame = &w["frame"];
        let keys: Vec<&String> = w.as_object().expect("object").keys().collect();
        let gkeys: Vec<&String> = g.as_object().expect("object").keys().collect();
        assert_eq!(
            gkeys.len(),
            keys.len(),
            "{what} frame {frame}: keys {gkeys:?} vs {keys:?}"
        );
        for k in keys {
            let (a, b) = (&g[k], &w[k]);
            match (a.as_f64(), b.as_f64()) {
                (Some(x), Some(y)) if k != "frame" && k != "counter" && k != "group" => {
                    assert!(
                        rel(x, y) <= tol,
                        "{what} frame {frame}: {k} = {x} vs reference {y}"
                    );
                }
                _ => assert_eq!(a, b, "{what} frame {frame}: {k}"),
            }
        }
    }
}
