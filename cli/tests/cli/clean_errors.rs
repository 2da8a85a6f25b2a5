//! Issue 15, class 6: a clean error is all the user sees.

use crate::fixtures::*;

/// When ONNX Runtime cannot be loaded, the command ends with one clear error naming what to
/// set, and no panic message or backtrace before it (the loader's panic is caught).
#[test]
fn an_unloadable_onnx_runtime_is_one_clear_error_without_a_panic_message() {
    let work = tempfile::tempdir().unwrap();
    let pkg = work.path().join("pkg");
    std::fs::create_dir(&pkg).unwrap();
    // A valid package (the fuzz corpus's ACT policy.toml) whose model files are never read:
    // the runtime is loaded first.
    let toml = std::fs::read_to_string(root().join("fuzz/corpus/policy_toml/act.toml")).unwrap();
    std::fs::write(pkg.join("policy.toml"), toml).unwrap();
    for f in ["act.onnx", "act.pt"] {
        std::fs::write(pkg.join(f), b"not a model").unwrap();
    }
    let not_a_library = work.path().join("libonnxruntime.so");
    std::fs::write(&not_a_library, b"not a shared library").unwrap();
    let out = bin()
        .args([
            "policy",
            "bench",
            "--runtime",
            "ort",
            "--iterations",
            "1",
            "--policy",
        ])
        .arg(&pkg)
        .env("ORT_DYLIB_PATH", &not_a_library)
        .env("RUST_BACKTRACE", "1")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{stderr}");
    assert!(
        !stderr.contains("panicked") && !stderr.contains("backtrace"),
        "panic noise before the error: {stderr}"
    );
    assert!(
        stderr.contains("ORT_DYLIB_PATH") && stderr.contains("libonnxruntime"),
        "{stderr}"
    );
    let lines: Vec<&str> = stderr.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(lines.len(), 1, "one line: {stderr}");
}

/// A runtime or device the packages do not know is refused by name before anything is read
/// (the package folder need not exist).
#[test]
fn an_unknown_runtime_or_device_is_refused_by_name() {
    for (flag, value, says) in [
        ("--runtime", "onnx", "`onnx` is not `ort` or `tch`"),
        ("--device", "gpu", "`gpu` is not `cpu`, `cuda` or `cuda:N`"),
    ] {
        let out = bin()
            .args([
                "policy",
                "bench",
                "--policy",
                "no-such-package",
                flag,
                value,
            ])
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && stderr.contains(says), "{stderr}");
    }
}

/// An observation the package cannot take (two cameras for a three-camera policy) is refused
/// with an error that names the observation's file, and no proposal is written.
#[test]
fn an_observation_error_names_its_file() {
    let work = tempfile::tempdir().unwrap();
    let pkg = work.path().join("pkg");
    run_ok(
        python()
            .arg(root().join("sim/tests/sim_package.py"))
            .arg(&pkg),
    );
    let obs = work.path().join("two-cameras.safetensors");
    run_ok(
        python()
            .arg("-c")
            .arg(
                "import numpy as np, sys; from safetensors.numpy import save_file; \
         save_file({'images': np.zeros((2, 3, 48, 64), np.uint8), \
                    'state': np.zeros(28, np.float32)}, sys.argv[1])",
            )
            .arg(&obs),
    );
    let out = work.path().join("proposal.safetensors");
    let e = run_err(
        bin()
            .args(["policy", "propose", "--policy"])
            .arg(&pkg)
            .arg("--observation")
            .arg(&obs)
            .arg("--out")
            .arg(&out),
    );
    assert!(e.contains("two-cameras.safetensors"), "{e}");
    assert!(!out.exists());
}
