//! `piper decode | encode | status` through the binary: a recorded bus decoded, re-encoded to
//! the same frames, a bad input refused without output, and a status read of a simulated arm.

use crate::fixtures::*;

fn fixture_log() -> std::path::PathBuf {
    root().join("robot/tests/fixtures/piper_bus.log")
}

/// The `ID#DATA` part of a candump line.
fn frame_of(line: &str) -> &str {
    line.split_whitespace().nth(2).expect("a candump line")
}

#[test]
fn decode_then_encode_gives_back_the_recorded_frames() {
    let work = tempfile::tempdir().unwrap();
    let decoded = run_ok(bin().args(["piper", "decode"]).arg(fixture_log()));
    let lines = json_lines(&decoded.stdout);
    // The fixture holds 378 frames, 5 of which do not decode (its expectation file says so).
    assert_eq!(lines.len(), 378);
    let good: Vec<&serde_json::Value> = lines.iter().filter(|l| l.get("error").is_none()).collect();
    assert_eq!(good.len(), 373);
    let jsonl = work.path().join("good.jsonl");
    std::fs::write(
        &jsonl,
        good.iter()
            .map(|v| v.to_string() + "\n")
            .collect::<String>(),
    )
    .unwrap();
    let out = work.path().join("re.log");
    run_ok(
        bin()
            .args(["piper", "encode"])
            .arg(&jsonl)
            .arg("--output")
            .arg(&out),
    );
    let original = std::fs::read_to_string(fixture_log()).unwrap();
    let reencoded = std::fs::read_to_string(&out).unwrap();
    let decodable: Vec<&str> = original
        .lines()
        .zip(&lines)
        .filter(|(_, l)| l.get("error").is_none())
        .map(|(line, _)| frame_of(line))
        .collect();
    let frames: Vec<&str> = reencoded.lines().map(frame_of).collect();
    assert_eq!(
        frames, decodable,
        "re-encoded frames differ from the recording"
    );

    // One line that does not encode (a joint target out of the i32 millidegree range): an
    // error naming the line, and no output file.
    let bad = work.path().join("bad.jsonl");
    let mut text = std::fs::read_to_string(&jsonl).unwrap();
    text.push_str(r#"{"type":"joint_targets","pair":"j1_j2","first_rad":1e9,"second_rad":0.0}"#);
    text.push('\n');
    std::fs::write(&bad, text).unwrap();
    let out2 = work.path().join("never.log");
    let e = run_err(
        bin()
            .args(["piper", "encode"])
            .arg(&bad)
            .arg("--output")
            .arg(&out2),
    );
    assert!(e.contains("374"), "the error names the line: {e}");
    assert!(
        !out2.exists(),
        "nothing is written unless every line encodes"
    );
}

#[test]
fn status_of_a_simulated_arm_reports_its_firmware_and_fresh_feedback() {
    let out = run_ok(bin().args([
        "piper",
        "status",
        "--sim",
        "--sim-firmware",
        "S-V1.8-8",
        "--duration",
        "0.5",
    ]));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let status = &v["status"];
    assert_eq!(status["firmware"], "S-V1.8-8", "{v:#}");
    assert!(status["frames_in"].as_u64().unwrap() > 100, "{v:#}");
    assert_eq!(status["frames_undecodable"], 0, "{v:#}");
    assert_eq!(status["arms"][0]["stale"], false, "{v:#}");
}

#[test]
fn special_files_and_bad_interface_names_are_one_clear_error() {
    let work = tempfile::tempdir().unwrap();
    let fifo = work.path().join("fifo");
    assert!(std::process::Command::new("mkfifo")
        .arg(&fifo)
        .status()
        .unwrap()
        .success());
    // A directory used to print its read error forever; a FIFO used to block on open.
    for (input, kind) in [
        (work.path().to_path_buf(), "a directory"),
        (fifo.clone(), "a FIFO"),
    ] {
        let (ok, stdout, stderr) = run_bounded(bin().args(["piper", "decode"]).arg(&input));
        assert!(!ok && stdout.is_empty(), "{stdout}");
        assert!(
            stderr.contains(&format!("is {kind}, not a regular file")),
            "{stderr}"
        );
        assert_eq!(stderr.lines().count(), 1, "one line: {stderr}");
        let (ok, _, stderr) = run_bounded(bin().args(["piper", "encode"]).arg(&input));
        assert!(!ok && stderr.contains(&format!("is {kind}")), "{stderr}");
    }
    let jsonl = work.path().join("m.jsonl");
    std::fs::write(
        &jsonl,
        "{\"type\":\"joint_targets\",\"pair\":\"j1_j2\",\"first_rad\":0.1,\"second_rad\":0.2}\n",
    )
    .unwrap();
    let (ok, stdout, stderr) = run_bounded(
        bin()
            .args(["piper", "encode", "--iface", "can 0"])
            .arg(&jsonl),
    );
    assert!(!ok && stdout.is_empty(), "{stdout}");
    assert!(
        stderr.contains("--iface: interface name \"can 0\" contains ' '"),
        "{stderr}"
    );
    // The output is never renamed over a FIFO or a directory.
    for out in [fifo.clone(), work.path().to_path_buf()] {
        let (ok, _, stderr) = run_bounded(
            bin()
                .args(["piper", "encode", "--output"])
                .arg(&out)
                .arg(&jsonl),
        );
        assert!(
            !ok && stderr.contains("not a regular file; refusing to replace it"),
            "{stderr}"
        );
    }
    let meta = std::fs::symlink_metadata(&fifo).unwrap();
    assert!(!meta.is_file(), "the FIFO is still a FIFO");
    // Nothing but the inputs is left in the directory.
    let mut names: Vec<_> = std::fs::read_dir(work.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    names.sort();
    assert_eq!(names, ["fifo", "m.jsonl"]);
}
