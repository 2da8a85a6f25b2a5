//! Shared fixtures: Python with the reference's modules, generated data sets, random configs.

use std::path::{Path, PathBuf};
use std::process::Command;

/// The workspace root.
pub fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("workspace root")
        .to_path_buf()
}

/// The Python of the test environment (`AUTOINTERVENE_PYTHON`), checked to have numpy and
/// safetensors.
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

/// Runs a command, panicking with its stderr on failure; returns stdout.
pub fn run_ok(cmd: &mut Command) -> Vec<u8> {
    let out = cmd.output().expect("spawn");
    assert!(
        out.status.success(),
        "{cmd:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    out.stdout
}

/// Generates a data set with `scripts/make_example_data.py`.
pub fn make_data(dir: &Path, extra: &[&str]) {
    run_ok(
        python()
            .arg(root().join("scripts/make_example_data.py"))
            .arg("--out")
            .arg(dir)
            .args(extra),
    );
}

/// A small deterministic generator for test parameters.
pub struct Lcg(pub u64);

impl Lcg {
    /// Uniform in `lo..=hi`.
    pub fn range(&mut self, lo: u64, hi: u64) -> u64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        lo + (self.0 >> 33) % (hi - lo + 1)
    }
}
