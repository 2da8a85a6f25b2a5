//! Shared test helpers: the Python interpreter with piper_sdk, JSON comparison with tolerance.

use serde_json::Value;
use std::path::PathBuf;
use std::process::Command;
use std::sync::OnceLock;

/// The interpreter named by AUTOINTERVENE_PYTHON (set by scripts/test-env.sh), else `python3`.
pub fn python() -> String {
    std::env::var("AUTOINTERVENE_PYTHON").unwrap_or_else(|_| "python3".to_string())
}

/// Path of a file under robot/.
pub fn crate_path(rel: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(rel)
}

/// Run robot/scripts/piper_sdk_vectors.py once and parse its JSON. Panics with the command that
/// installs the missing modules when piper_sdk or python-can is absent.
pub fn sdk_vectors() -> &'static Value {
    static V: OnceLock<Value> = OnceLock::new();
    V.get_or_init(|| {
        let py = python();
        let script = crate_path("scripts/piper_sdk_vectors.py");
        let out = Command::new(&py)
            .arg(&script)
            .args(["--per-api", "40"])
            .output()
            .unwrap_or_else(|e| {
                panic!(
                    "cannot run {py} {}: {e}. Install the test environment with scripts/test.sh \
                     (or scripts/setup-test-env.sh and `source scripts/test-env.sh`)",
                    script.display()
                )
            });
        if !out.status.success() {
            let err = String::from_utf8_lossy(&out.stderr);
            panic!(
                "{py} {} failed ({}): {err}\nThe conformance tests need the PyPI packages \
                 piper-sdk==0.6.2 and python-can (scripts/requirements-test.txt); run the README \
                 test command scripts/test.sh, which installs them into .venv and sets \
                 AUTOINTERVENE_PYTHON",
                script.display(),
                out.status
            );
        }
        serde_json::from_slice(&out.stdout).expect("piper_sdk_vectors.py prints JSON")
    })
}

/// Compare two JSON values, numbers within a relative tolerance.
pub fn assert_json_close(a: &Value, b: &Value, rel: f64, ctx: &str) {
    match (a, b) {
        (Value::Number(x), Value::Number(y)) => {
            let (x, y) = (x.as_f64().unwrap(), y.as_f64().unwrap());
            let tol = rel * x.abs().max(y.abs()).max(1e-9);
            assert!((x - y).abs() <= tol, "{ctx}: {x} != {y}");
        }
        (Value::Object(x), Value::Object(y)) => {
            assert_eq!(
                x.keys().collect::<Vec<_>>(),
                y.keys().collect::<Vec<_>>(),
                "{ctx}: keys differ: {a} vs {b}"
            );
            for (k, v) in x {
                assert_json_close(v, &y[k], rel, &format!("{ctx}.{k}"));
            }
        }
        (Value::Array(x), Value::Array(y)) => {
            assert_eq!(x.len(), y.len(), "{ctx}: lengths differ");
            for (i, (p, q)) in x.iter().zip(y).enumerate() {
                assert_json_close(p, q, rel, &format!("{ctx}[{i}]"));
            }
        }
        _ => assert_eq!(a, b, "{ctx}"),
    }
}

/// Parse lowercase or uppercase hex into bytes.
pub fn hex(s: &str) -> Vec<u8> {
    (0..s.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap())
        .collect()
}
