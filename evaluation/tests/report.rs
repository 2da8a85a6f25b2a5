//! The HTML report rendered by a real browser: headless Chromium (Debian `chromium`, installed
//! by scripts/setup-test-env.sh) takes a screenshot of the page and dumps its DOM; the test
//! checks that the page is not blank, that the plots' fills are on screen, and that the parsed
//! DOM holds every plot.
//!
//! Without Chromium the test fails, naming the package; `AUTOINTERVENE_SKIP_CHROMIUM=1` skips
//! it instead (for machines without the package). `AUTOINTERVENE_CHROMIUM` names another
//! binary (default: `chromium` on `PATH`).

use evaluation::report::{ids, write_html, Condition, HandoffRow, Report, RolloutRef, SuccessRow};
use robot::environment::WorldEvent;
use runtime::metrics::Rate;
use runtime::record::{Record, RecordSink};
use runtime::recording::synthetic::SyntheticEpisode;
use runtime::recording::{McapSink, WriterOptions};
use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// The synthetic rollout (operator on steps 10..25 and 40..60) with the simulator's
/// ground-truth events of a perturbation: applied at step 8, visible at 12, recovered at 24.
fn recording(dir: &Path) -> PathBuf {
    let ep = SyntheticEpisode::rollout();
    let (mut records, _) = ep.records();
    for (step, kind) in [
        (8, "perturbation"),
        (12, "failure_visible"),
        (24, "recovered"),
    ] {
        let at = records
            .iter()
            .position(|r| matches!(r, Record::Step(s) if s.step == step))
            .unwrap();
        let Record::Step(s) = &records[at] else {
            unreachable!()
        };
        let event = Record::World(WorldEvent {
            time: s.time,
            kind: kind.into(),
            detail: serde_json::json!({"kind": "box_shift"}),
        });
        records.insert(at + 1, event);
    }
    let mut sink = McapSink::new(dir, "run", WriterOptions::default()).unwrap();
    for r in &records {
        sink.write(r).unwrap();
    }
    sink.close().unwrap();
    sink.path_of(ep.episode)
}

fn row(method: &str, round: &str, s: u64, fraction: f64) -> SuccessRow {
    SuccessRow {
        method: method.into(),
        round: round.into(),
        head: "act".into(),
        task: "fold".into(),
        condition: Condition::Perturbed,
        success: Rate::new(s, 25),
        operator_time_fraction: fraction,
        operator_time_s: fraction * 30.0,
        control_data_s: None,
        by_perturbation: Default::default(),
    }
}

/// The Chromium binary, or `None` when the test is to be skipped.
fn chromium() -> Option<PathBuf> {
    let name = std::env::var_os("AUTOINTERVENE_CHROMIUM").unwrap_or_else(|| "chromium".into());
    let found = if Path::new(&name).components().count() > 1 {
        Some(PathBuf::from(&name)).filter(|p| p.is_file())
    } else {
        std::env::var_os("PATH").and_then(|paths| {
            std::env::split_paths(&paths)
                .map(|d| d.join(&name))
                .find(|p| p.is_file())
        })
    };
    if found.is_none() && std::env::var("AUTOINTERVENE_SKIP_CHROMIUM").as_deref() == Ok("1") {
        eprintln!("skipped: no {name:?} and AUTOINTERVENE_SKIP_CHROMIUM=1");
        return None;
    }
    Some(found.unwrap_or_else(|| {
        panic!(
            "{name:?} not found on PATH: install the Debian package `chromium` \
             (scripts/setup-test-env.sh does), point AUTOINTERVENE_CHROMIUM at a Chromium \
             binary, or set AUTOINTERVENE_SKIP_CHROMIUM=1 to skip this test"
        )
    }))
}

/// Runs headless Chromium on `page` with `args`, at most 90 s; returns its stdout.
fn headless(bin: &Path, profile: &Path, args: &[String], page: &Path) -> Vec<u8> {
    let mut child = Command::new(bin)
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--hide-scrollbars",
            "--no-first-run",
            // Containers often give /dev/shm only 64 MB.
            "--disable-dev-shm-usage",
            "--force-device-scale-factor=1",
        ])
        .arg(format!("--user-data-dir={}", profile.display()))
        .args(args)
        .arg(format!("file://{}", page.display()))
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap_or_else(|e| panic!("starting {}: {e}", bin.display()));
    let stdout = child.stdout.take().unwrap();
    let reader = std::thread::spawn(move || {
        let mut out = Vec::new();
        std::io::Read::read_to_end(&mut { stdout }, &mut out).unwrap();
        out
    });
    let start = Instant::now();
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        if start.elapsed() > Duration::from_secs(90) {
            child.kill().unwrap();
            child.wait().unwrap();
            panic!("{} {args:?} ran over 90 s", bin.display());
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let mut err = String::new();
    std::io::Read::read_to_string(&mut child.stderr.take().unwrap(), &mut err).unwrap();
    assert!(
        status.success(),
        "{} {args:?}: {status}\n{err}",
        bin.display()
    );
    reader.join().unwrap()
}

fn hex(c: &str) -> [u8; 3] {
    let v = u32::from_str_radix(c.trim_start_matches('#'), 16).unwrap();
    [(v >> 16) as u8, (v >> 8) as u8, v as u8]
}

#[test]
fn the_report_renders_in_headless_chromium() {
    let Some(bin) = chromium() else { return };
    let dir = tempfile::tempdir().unwrap();
    let rec = recording(dir.path());
    let report = Report {
        title: "Report test".into(),
        command: "autointervene sim demo --quick --seed 11".into(),
        seeds: vec![11, 12],
        notes: vec![],
        success: vec![
            row("AutoIntervene", "R0", 9, 0.3),
            row("AutoIntervene", "R1", 15, 0.2),
            row("AutoIntervene", "R2", 19, 0.1),
            row("Additional Full Data", "R1", 13, 0.0),
            row("Human", "R1", 16, 0.25),
        ]
        .into_iter()
        .enumerate()
        // Control data on two rows: the control-data plot.
        .map(|(i, mut r)| {
            r.control_data_s = [Some(40.0), Some(75.0)].get(i).copied().flatten();
            r
        })
        .collect(),
        // The collections of two rounds: their own table and operator-time plot.
        collections: vec![
            row("AutoIntervene", "R1", 8, 0.35),
            row("AutoIntervene", "R2", 10, 0.2),
        ],
        handoff: Some(vec![HandoffRow {
            method: "AutoIntervene".into(),
            cut_in_recall: Some(0.9),
            cut_in_precision: Some(0.75),
            cut_out_recall: None,
            cut_out_precision: None,
            false_trigger_rate: Some(0.1),
        }]),
        rollouts: vec![RolloutRef {
            path: rec,
            label: None,
        }],
    };
    let page = dir.path().join("report.html");
    write_html(&report, &page).unwrap();

    // The DOM as Chromium parsed it: every plot is an <svg> element with its id, with its
    // marks inside; the frames are <img> elements.
    let profile = dir.path().join("profile");
    let dom = String::from_utf8(headless(&bin, &profile, &["--dump-dom".into()], &page)).unwrap();
    for id in [
        ids::success_plot(0),
        ids::operator_plot(0),
        ids::timeline_plot(0),
        ids::references_plot(0),
        ids::control_plot(0),
        ids::collection_operator_plot(0),
    ] {
        assert!(
            dom.contains(&format!("<svg id=\"{id}\"")),
            "no <svg id={id:?}> in the DOM"
        );
    }
    for id in [
        ids::SUCCESS_TABLE,
        ids::COLLECTION_TABLE,
        ids::HANDOFF_TABLE,
    ] {
        assert!(dom.contains(&format!("<table id=\"{id}\"")), "{id}");
    }
    for k in 0..3 {
        assert!(dom.contains(&format!("<figure id=\"{}\"", ids::switch_frames(0, k))));
    }
    assert_eq!(dom.matches("<img src=\"data:image/jpeg;base64,").count(), 6);
    // The three perturbation events and the synthetic episode's own subtask event (step 30).
    assert_eq!(dom.matches("class=\"world-event\"").count(), 4);
    assert_eq!(dom.matches("<g class=\"switch\">").count(), 3);
    // 5 success rows: 5 error bars, 5 operator-time bars and 2 control-data bars; 2
    // collection rows: 2 operator-time bars; 12 evaluations: a point on each panel and 12
    // references.
    assert_eq!(dom.matches("<g class=\"point\">").count(), 5);
    assert_eq!(dom.matches("<g class=\"bar\">").count(), 9);
    assert_eq!(dom.matches("class=\"reference\"").count(), 12);
    assert_eq!(dom.matches("<circle class=\"evaluation\"").count(), 2 * 12);

    // The screenshot: not blank, and the plots' fills on screen.
    let shot = match std::env::var_os("AUTOINTERVENE_REPORT_SHOT") {
        Some(p) => PathBuf::from(p),
        None => dir.path().join("shot.png"),
    };
    let (w, h) = (1100u32, 3000u32);
    headless(
        &bin,
        &profile,
        &[
            format!("--screenshot={}", shot.display()),
            format!("--window-size={w},{h}"),
        ],
        &page,
    );
    let decoder = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(&shot).unwrap()));
    let mut reader = decoder.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size().unwrap()];
    let info = reader.next_frame(&mut buf).unwrap();
    assert_eq!((info.width, info.height), (w, h));
    let channels = info.color_type.samples();
    assert!(channels >= 3 && info.bit_depth == png::BitDepth::Eight);
    let pixels: Vec<[u8; 3]> = buf[..info.buffer_size()]
        .chunks(channels)
        .map(|p| [p[0], p[1], p[2]])
        .collect();
    let non_white = pixels.iter().filter(|p| **p != [255, 255, 255]).count();
    let colours: HashSet<[u8; 3]> = pixels.iter().copied().collect();
    let count = |c: &str| pixels.iter().filter(|p| **p == hex(c)).count();
    eprintln!(
        "screenshot {w}x{h}: {non_white} non-white pixels, {} colours",
        colours.len()
    );
    assert!(
        non_white > pixels.len() / 20,
        "{non_white} non-white pixels"
    );
    assert!(colours.len() > 100, "{} colours", colours.len());
    // Authority shading (large flat rectangles) and the first method's bars.
    for (what, colour, least) in [
        ("operator shading", "#fbd9b4", 20_000),
        ("policy shading", "#dcebf7", 20_000),
        ("AutoIntervene's bars", "#0072b2", 1_000),
        ("Additional Full Data's bars", "#d55e00", 200),
    ] {
        let n = count(colour);
        assert!(
            n >= least,
            "{what} ({colour}): {n} pixels, expected >= {least}"
        );
    }
}

/// The rule of the module docs, checked on this test binary itself: without Chromium the
/// rendering test fails with a message naming the package, and `AUTOINTERVENE_SKIP_CHROMIUM=1`
/// turns that into a skip.
#[test]
fn without_chromium_the_rendering_test_fails_by_name_unless_skipped() {
    let run = |skip: Option<&str>| {
        let mut cmd = Command::new(std::env::current_exe().unwrap());
        cmd.args([
            "the_report_renders_in_headless_chromium",
            "--exact",
            "--nocapture",
        ])
        .env("AUTOINTERVENE_CHROMIUM", "/nonexistent/chromium")
        .env_remove("AUTOINTERVENE_SKIP_CHROMIUM");
        if let Some(v) = skip {
            cmd.env("AUTOINTERVENE_SKIP_CHROMIUM", v);
        }
        let out = cmd.output().unwrap();
        let text = String::from_utf8_lossy(&out.stdout).to_string()
            + &String::from_utf8_lossy(&out.stderr);
        (out.status.success(), text)
    };
    let (ok, text) = run(None);
    assert!(!ok, "{text}");
    assert!(
        text.contains("install the Debian package `chromium`")
            && text.contains("AUTOINTERVENE_SKIP_CHROMIUM=1"),
        "{text}"
    );
    let (ok, text) = run(Some("0"));
    assert!(!ok, "only 1 skips: {text}");
    let (ok, text) = run(Some("1"));
    assert!(ok && text.contains("skipped"), "{text}");
}
