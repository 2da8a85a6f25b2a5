//! Fixtures shared by the workspace's integration tests (this crate's `tests/` and the command
//! line tests of `cli`): the test environment's Python, generated data sets, the float64 SPEC
//! reference, and comparisons of thresholds and replayed events against it.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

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

/// The independent float64 evaluation of SPEC.md (`tests/reference/spec_reference.py`).
pub fn reference() -> Command {
    let mut c = python();
    c.arg(root().join("tests/reference/spec_reference.py"));
    c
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

/// The shape of a data set made by `scripts/make_example_data.py`.
#[derive(Debug, Clone, Copy)]
pub struct DataSet {
    /// Generator seed.
    pub seed: u64,
    /// Embedding width `D`.
    pub dim: usize,
    /// Demonstrations in `demos/`.
    pub demos: usize,
    /// Held-out demonstrations (with proposals) in `calibration/`.
    pub calibration: usize,
    /// Steps per demonstration.
    pub steps: usize,
}

impl DataSet {
    /// Generates the set into `dir` (`demos/`, `calibration/`, `rollouts/`).
    pub fn make(&self, dir: &Path) {
        run_ok(
            python()
                .arg(root().join("scripts/make_example_data.py"))
                .arg("--out")
                .arg(dir)
                .args(["--seed", &self.seed.to_string()])
                .args(["--dim", &self.dim.to_string()])
                .args(["--demos", &self.demos.to_string()])
                .args(["--calibration", &self.calibration.to_string()])
                .args(["--steps", &self.steps.to_string()]),
        );
    }
}

/// Reads a JSON file.
pub fn read_json(path: &Path) -> serde_json::Value {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_slice(&bytes).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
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

/// Asserts two thresholds files agree: sample counts exactly, thresholds within `tol` relative.
pub fn assert_same_thresholds(
    got: &serde_json::Value,
    want: &serde_json::Value,
    tol: f64,
    what: &str,
) {
    for mode in ["policy", "operator"] {
        assert_eq!(
            got[mode]["samples"], want[mode]["samples"],
            "{what} {mode}: samples"
        );
        for k in ["visual_support", "action_risk"] {
            let (a, b) = (
                got[mode][k].as_f64().expect("a number"),
                want[mode][k].as_f64().expect("a number"),
            );
            assert!(rel(a, b) <= tol, "{what} {mode} {k}: {a} vs reference {b}");
        }
    }
}

/// Asserts two replays agree: the same events with the same keys, every discrete field exactly,
/// every number within `tol` relative.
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
