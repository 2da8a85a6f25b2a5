//! `autointervene sim`: renders, expert demonstrations recorded by the intervention loop, and
//! rollouts of a policy package under the monitor, on the MuJoCo rig at small camera sizes.

use super::fixtures::*;
use robot::operator::Outcome;
use robot::rig::Authority;
use runtime::recording::Recording;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

fn png_size(path: &Path) -> (u32, u32) {
    let b = std::fs::read(path).unwrap();
    // PNG signature, then the IHDR chunk: length, "IHDR", width and height big-endian.
    assert_eq!(&b[..8], b"\x89PNG\r\n\x1a\n");
    assert_eq!(&b[12..16], b"IHDR");
    let be = |i: usize| u32::from_be_bytes([b[i], b[i + 1], b[i + 2], b[i + 3]]);
    (be(16), be(20))
}

#[test]
fn render_writes_the_three_cameras_side_by_side_or_one() {
    let work = tempfile::tempdir().unwrap();
    let all = work.path().join("all.png");
    run_ok(
        bin()
            .args([
                "sim", "render", "--task", "transfer", "--seed", "3", "--step", "30", "--width",
                "80", "--height", "60", "--out",
            ])
            .arg(&all),
    );
    assert_eq!(png_size(&all), (240, 60));
    let one = work.path().join("one.png");
    run_ok(
        bin()
            .args([
                "sim",
                "render",
                "--task",
                "plant_sorting",
                "--camera",
                "overhead",
                "--width",
                "80",
                "--height",
                "60",
                "--out",
            ])
            .arg(&one),
    );
    assert_eq!(png_size(&one), (80, 60));
    for bad in [
        vec!["--task", "juggling"],
        vec!["--task", "transfer", "--perturbation", "earthquake"],
        vec!["--task", "transfer", "--camera", "ceiling"],
    ] {
        let out = bin()
            .args(["sim", "render"])
            .args(&bad)
            .arg("--out")
            .arg(work.path().join("bad.png"))
            .output()
            .unwrap();
        assert!(!out.status.success(), "{bad:?}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(bad[bad.len() - 1]), "{bad:?}: {err}");
        assert!(!work.path().join("bad.png").exists());
    }
}

fn demos(out: &Path, calibration: u64) {
    demos_of_seed(out, 5, calibration)
}

fn demos_of_seed(out: &Path, seed: u64, calibration: u64) {
    run_ok(
        bin()
            .args([
                "sim",
                "demos",
                "--task",
                "transfer",
                "--seed",
                &seed.to_string(),
                "--episodes",
                "1",
                "--width",
                "48",
                "--height",
                "36",
                "--calibration",
            ])
            .arg(calibration.to_string())
            .arg("--out")
            .arg(out),
    );
}

fn files(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    v.sort();
    v
}

/// Demonstrations of seed 5 (one training, one calibration episode, 48x36 cameras), made once
/// per test run and shared.
fn shared_demos() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = tempfile::Builder::new()
            .prefix("sim-demos-")
            .tempdir()
            .unwrap()
            .keep();
        demos(&dir, 1);
        dir
    })
}

#[test]
fn demos_are_loop_recordings_of_successful_expert_episodes_and_identical_for_a_seed() {
    let work = tempfile::tempdir().unwrap();
    let a = shared_demos();
    let b = work.path().join("b");
    assert_eq!(files(&a.join("train")), ["demo-000000.mcap"]);
    // Calibration episodes are numbered from 100000.
    assert_eq!(files(&a.join("calibration")), ["demo-100000.mcap"]);
    let rec = Recording::open(&a.join("train/demo-000000.mcap")).unwrap();
    let cal = Recording::open(&a.join("calibration/demo-100000.mcap")).unwrap();
    for r in [&rec, &cal] {
        assert_eq!(r.start.setup.task, "potato_transfer");
        assert_eq!(r.start.start, Authority::Operator);
        assert!(r.start.policy.is_none() && r.start.memory.is_none());
        assert_eq!(r.start.cameras, ["overhead", "left_wrist", "right_wrist"]);
        assert_eq!(r.end.outcome, Outcome::Success);
        assert_eq!(r.end.judged_by, "checker");
        // The channels of an operator-only episode: cameras, frames, steps, commands, world
        // events, operator inputs; no proposals or evaluations.
        for topic in [
            "/camera/overhead",
            "/camera/left_wrist",
            "/camera/right_wrist",
            "/frames",
            "/step",
            "/command",
            "/world",
            "/episode/start",
            "/episode/end",
        ] {
            assert!(
                r.counts.get(topic).copied().unwrap_or(0) > 0,
                "{topic}: {:?}",
                r.counts
            );
        }
        assert_eq!(r.counts.get("/proposal").copied().unwrap_or(0), 0);
        assert_eq!(r.counts.get("/evaluation").copied().unwrap_or(0), 0);
        assert_eq!(r.steps.len() as u64, r.end.steps);
        assert_eq!(r.frame_sets.len(), r.steps.len());
        assert!(r.frame_sets[0]
            .frames
            .iter()
            .all(|f| (f.width, f.height) == (48, 36)));
        // Operator authority throughout: every step executes the leaders' positions.
        for s in &r.steps {
            assert_eq!(s.authority, Authority::Operator);
            assert_eq!(s.action, s.leader);
            assert_eq!(s.state.len(), 28);
        }
        let subtasks: Vec<&str> = r
            .world
            .iter()
            .filter(|e| e.kind == "subtask")
            .map(|e| e.detail["name"].as_str().unwrap())
            .collect();
        assert_eq!(subtasks, ["pick", "handover", "place"]);
        // The right gripper (state 13) opened fully and, holding the potato, stood at its
        // 3.5 cm width; the left (state 6) too, after the handover. (Training episode only:
        // in calibration episode 100000 the left fingers close to 4 mm at the handover and
        // the potato still reaches the bin.)
        let grippers: &[usize] = if std::ptr::eq(r, &rec) {
            &[6, 13]
        } else {
            &[13]
        };
        for &g in grippers {
            let w: Vec<f32> = r.steps.iter().map(|s| s.state[g]).collect();
            assert!(w.iter().any(|&x| x > 0.055), "gripper {g} never open");
            let holding = w.iter().filter(|&&x| (x - 0.035).abs() < 0.003).count();
            assert!(
                holding > 30,
                "gripper {g}: {holding} steps at the potato's width"
            );
        }
    }
    // Another layout for calibration.
    assert_ne!(rec.start.setup.seed, cal.start.setup.seed);
    // The same seed again (training set only): the same recording, step for step, bit for bit.
    demos(&b, 0);
    assert!(!b.join("calibration").exists());
    let again = Recording::open(&b.join("train/demo-000000.mcap")).unwrap();
    assert_eq!(again.steps, rec.steps);
    assert_eq!(again.world, rec.world);
    assert_eq!(again.commands, rec.commands);
    // With seed 1 the first calibration episode fails (the expert runs out of time): it is
    // deleted and only the next, successful one is kept.
    let c = work.path().join("c");
    demos_of_seed(&c, 1, 1);
    assert_eq!(files(&c.join("calibration")), ["demo-100001.mcap"]);
}

/// A policy package (`sim_package.py`), its memory over the shared demonstrations and its
/// thresholds on their calibration set, made once in `work`: (package, memory, thresholds).
fn deployment(work: &Path) -> (PathBuf, PathBuf, PathBuf) {
    let pkg = work.join("pkg");
    if !pkg.exists() {
        run_ok(
            python()
                .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("../sim/tests/sim_package.py"))
                .arg(&pkg),
        );
    }
    let demos = shared_demos();
    let engine_cfg = write_config(work, "engine.toml", ROLLOUT_ENGINE);
    let mem = work.join("m.aimem");
    let th = work.join("thresholds.json");
    if !mem.exists() {
        run_ok(
            bin()
                .args(["memory", "build", "--config"])
                .arg(&engine_cfg)
                .arg("--policy")
                .arg(&pkg)
                .arg("--out")
                .arg(&mem)
                .arg(demos.join("train")),
        );
        run_ok(
            bin()
                .args(["calibrate", "--backend", "cpu", "--config"])
                .arg(&engine_cfg)
                .arg("--policy")
                .arg(&pkg)
                .arg("--memory")
                .arg(&mem)
                .arg("--out")
                .arg(&th)
                .arg(demos.join("calibration")),
        );
    }
    (pkg, mem, th)
}

fn rollout(monitor: &str, runtime: &str, out: &Path) -> Recording {
    let work = out.parent().unwrap();
    let (pkg, mem, th) = deployment(work);
    let cfg = write_config(
        work,
        &format!("{monitor}.toml"),
        &format!("{ROLLOUT_ENGINE}[runtime]\n{runtime}"),
    );
    let o = run_ok(
        bin()
            .args([
                "sim",
                "rollout",
                "--task",
                "transfer",
                "--seed",
                "5",
                "--episode",
                "2",
                "--perturbation",
                "box_shift",
                "--width",
                "48",
                "--height",
                "36",
                "--monitor",
                monitor,
                "--policy",
            ])
            .arg(&pkg)
            .arg("--memory")
            .arg(&mem)
            .arg("--thresholds")
            .arg(&th)
            .arg("--config")
            .arg(&cfg)
            .arg("--out")
            .arg(out),
    );
    let summary: serde_json::Value =
        serde_json::from_slice(&o.stdout).expect("a JSON summary on stdout");
    let rec = Recording::open(&out.join("rollout-000002.mcap")).unwrap();
    assert_eq!(summary["steps"], rec.end.steps);
    assert_eq!(summary["cut_ins"], rec.end.stats.cut_ins);
    assert_eq!(summary["monitor"], monitor);
    assert_eq!(rec.start.start, Authority::Policy);
    assert!(rec.start.policy.is_some() && rec.start.memory.is_some());
    assert!(rec.start.thresholds.is_some());
    rec
}

const ROLLOUT_ENGINE: &str = "[monitor]\nviews = 3\nchunk_steps = 8\n";

#[test]
fn a_rollout_runs_a_policy_package_under_the_monitor_and_the_expert_takes_over() {
    let work = tempfile::tempdir().unwrap();
    let rec = rollout(
        "autointervene",
        "time_limit_s = 6.0\n",
        &work.path().join("auto"),
    );
    // The package's wandering chunks leave the demonstrations' support: the monitor cuts in,
    // and under operator authority the steps execute the leaders, which the expert moves.
    assert!(rec.end.stats.cut_ins >= 1, "{:?}", rec.end.stats);
    let first = rec
        .evaluations
        .iter()
        .find(|e| e.switched && e.authority == engine::monitor::Mode::Operator)
        .expect("a cut-in evaluation");
    let cut = rec
        .authority
        .iter()
        .find(|a| a.cause == "monitor" && a.to == Authority::Operator)
        .expect("the cut-in switch");
    assert!(cut.step >= first.frame);
    // The first evaluation under policy authority is after the 1 s warm-up (30 steps).
    assert_eq!(rec.evaluations[0].frame, 30);
    let op: Vec<_> = rec
        .steps
        .iter()
        .filter(|s| s.authority == Authority::Operator)
        .collect();
    assert!(!op.is_empty());
    assert!(op
        .iter()
        .all(|s| s.action == s.leader && s.proposal.is_none()));
    let moved = op.windows(2).any(|w| {
        w[0].leader
            .iter()
            .zip(&w[1].leader)
            .any(|(a, b)| (a - b).abs() > 1e-3)
    });
    assert!(moved, "the expert moved the leaders");
    // Under policy authority the steps execute the package's chunks (or hold for the first
    // chunk after each return to the policy).
    assert!(rec
        .steps
        .iter()
        .any(|s| s.authority == Authority::Policy && s.proposal.is_some()));
    // The recording keeps the documented contract (cut-ins and hand-backs included).
    check_recordings(&work.path().join("auto"), 1);
}

/// `deploy --rig bench` (the loop on simulated PiPER firmware arms, a dry run without hardware)
/// records what the documentation says: the recording passes `check_recordings.py` (issue 32).
#[test]
fn a_bench_deployment_keeps_the_recording_contract() {
    let work = tempfile::tempdir().unwrap();
    let (pkg, mem, th) = deployment(work.path());
    let cfg = write_config(
        work.path(),
        "bench.toml",
        &format!("{ROLLOUT_ENGINE}[runtime]\ntime_limit_s = 4.0\n"),
    );
    let out = work.path().join("bench");
    let o = run_ok(
        bin()
            .args(["deploy", "--rig", "bench", "--episodes", "1", "--config"])
            .arg(&cfg)
            .arg("--policy")
            .arg(&pkg)
            .arg("--memory")
            .arg(&mem)
            .arg("--thresholds")
            .arg(&th)
            .arg("--out")
            .arg(&out),
    );
    let log = String::from_utf8_lossy(&o.stderr);
    assert!(log.contains("episode 0:"), "{log}");
    // Logs to a pipe carry no colour codes, and the firmware lines are debug chatter.
    assert!(!log.contains('\x1b') && !log.contains("firmware="), "{log}");
    check_recordings(&out, 1);
}

/// `[runtime] capture = "on_demand"` renders the cameras only at the steps that request a
/// proposal (or an evaluation), and the rollout is the one of capturing every step: the same
/// executed actions, states, proposals and decisions, and the frames it keeps are those steps'
/// frames of the every-step recording. Recordings without every step's frames are refused by
/// what needs them, with an error that says why.
#[test]
fn capturing_on_demand_renders_only_the_used_frames_and_changes_nothing_else() {
    let work = tempfile::tempdir().unwrap();
    let every = rollout(
        "autointervene",
        "time_limit_s = 6.0\n",
        &work.path().join("every"),
    );
    let lazy = rollout(
        "autointervene",
        "time_limit_s = 6.0\ncapture = \"on_demand\"\n",
        &work.path().join("lazy"),
    );
    assert!(every.end.stats.cut_ins >= 1, "{:?}", every.end.stats);
    assert_eq!(every.end.outcome, lazy.end.outcome);
    assert_eq!(every.end.steps, lazy.end.steps);
    assert_eq!(every.end.stats.cut_ins, lazy.end.stats.cut_ins);
    assert_eq!(
        every.end.stats.operator_steps,
        lazy.end.stats.operator_steps
    );
    assert_eq!(every.steps.len(), lazy.steps.len());
    for (a, b) in every.steps.iter().zip(&lazy.steps) {
        assert_eq!(
            (
                a.step,
                a.time,
                a.authority,
                &a.state,
                &a.action,
                &a.leader,
                a.proposal
            ),
            (
                b.step,
                b.time,
                b.authority,
                &b.state,
                &b.action,
                &b.leader,
                b.proposal
            ),
            "step {}",
            a.step
        );
    }
    assert_eq!(every.proposals.len(), lazy.proposals.len());
    for (a, b) in every.proposals.iter().zip(&lazy.proposals) {
        assert_eq!(
            (a.step, a.background, &a.embeddings, &a.actions),
            (b.step, b.background, &b.embeddings, &b.actions)
        );
    }
    assert_eq!(every.evaluations.len(), lazy.evaluations.len());
    for (a, b) in every.evaluations.iter().zip(&lazy.evaluations) {
        assert_eq!(
            (
                a.frame,
                a.visual_support,
                a.action_risk,
                a.switched,
                a.authority
            ),
            (
                b.frame,
                b.visual_support,
                b.action_risk,
                b.switched,
                b.authority
            )
        );
    }
    // Every step has its frames in the first; the second has frames exactly at the proposals'
    // steps, the images of those steps.
    assert_eq!(every.frame_sets.len(), every.steps.len());
    let mut asked: Vec<u64> = lazy.proposals.iter().map(|p| p.step).collect();
    asked.dedup();
    let kept: Vec<u64> = lazy.frame_sets.iter().map(|f| f.step).collect();
    assert_eq!(kept, asked);
    // Under the policy a proposal is asked for at every 5 Hz evaluation (every 6 steps) and
    // after 6 actions; under the operator the background evaluations run at 30 Hz, every step.
    let policy_steps: Vec<u64> = lazy
        .steps
        .iter()
        .filter(|s| s.authority == Authority::Policy)
        .map(|s| s.step)
        .collect();
    let policy_captures = kept.iter().filter(|s| policy_steps.contains(s)).count();
    assert!(
        policy_captures * 5 < policy_steps.len() && kept.len() < lazy.steps.len(),
        "{policy_captures} captures in {} steps under the policy, {} in {}",
        policy_steps.len(),
        kept.len(),
        lazy.steps.len()
    );
    let images = |rec: &Recording, steps: &[u64]| -> Vec<Vec<Vec<u8>>> {
        rec.frames(0..u64::MAX)
            .unwrap()
            .map(|f| f.unwrap())
            .filter(|f| steps.contains(&f.step))
            .map(|f| f.frames.iter().map(|x| x.rgb.clone()).collect())
            .collect()
    };
    assert_eq!(images(&every, &kept), images(&lazy, &kept));
    // Each step names the capture in force: the frames of the last proposal's step.
    for s in &lazy.steps {
        let seq = s.frame_seq[0];
        let at = lazy
            .frame_sets
            .iter()
            .rev()
            .find(|f| f.step <= s.step)
            .map_or(0, |f| f.frames[0].seq);
        assert_eq!(seq, at, "step {}", s.step);
    }
    // What needs every step's frames refuses the recording (a LeRobot export takes rollouts;
    // memory building, training and segments go through the same check), and writes nothing.
    let ds = work.path().join("dataset");
    let o = bin()
        .args(["export", "lerobot", "--out"])
        .arg(&ds)
        .arg(work.path().join("lazy"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(
        err.contains("rollout-000002.mcap")
            && err.contains("needs the camera frames of every step")
            && err.contains("capture = \"on_demand\""),
        "{err}"
    );
    assert!(!ds.exists());
    assert!(every.require_frames_every_step("a test").is_ok());
    let e = lazy
        .require_frames_every_step("a test")
        .unwrap_err()
        .to_string();
    let first_gap = (0..).find(|s| !kept.contains(s)).unwrap();
    assert!(
        e.contains(&format!(
            "{} frame sets for {} steps",
            kept.len(),
            lazy.steps.len()
        )) && e.contains(&format!("the first step without its own: {first_gap}")),
        "{e}"
    );
}

/// `[runtime] capture = "operator_steps"` (what `sim demo`'s collections use) keeps the frames
/// of every step under operator authority, from which `segments extract` cuts the segments,
/// and otherwise only those the proposals asked for; the rollout is the one of capturing every
/// step, and the frames kept are those steps' frames of the every-step recording.
#[test]
fn capturing_the_operator_steps_keeps_every_frame_a_segment_needs() {
    let work = tempfile::tempdir().unwrap();
    let every = rollout(
        "autointervene",
        "time_limit_s = 6.0\n",
        &work.path().join("every"),
    );
    let op = rollout(
        "autointervene",
        "time_limit_s = 6.0\ncapture = \"operator_steps\"\n",
        &work.path().join("op"),
    );
    assert!(every.end.stats.cut_ins >= 1, "{:?}", every.end.stats);
    assert_eq!(every.steps.len(), op.steps.len());
    for (a, b) in every.steps.iter().zip(&op.steps) {
        assert_eq!(
            (a.step, a.authority, &a.state, &a.action, a.proposal),
            (b.step, b.authority, &b.state, &b.action, b.proposal),
            "step {}",
            a.step
        );
    }
    // Frames: exactly the operator's steps and the proposals' steps.
    let mut want: Vec<u64> = op
        .steps
        .iter()
        .filter(|s| s.authority == Authority::Operator)
        .map(|s| s.step)
        .chain(op.proposals.iter().map(|p| p.step))
        .collect();
    want.sort_unstable();
    want.dedup();
    let kept: Vec<u64> = op.frame_sets.iter().map(|f| f.step).collect();
    assert_eq!(kept, want);
    assert!(kept.len() < op.steps.len());
    let images = |rec: &Recording| -> Vec<(u64, Vec<Vec<u8>>)> {
        rec.frames(0..u64::MAX)
            .unwrap()
            .map(|f| f.unwrap())
            .filter(|f| kept.contains(&f.step))
            .map(|f| (f.step, f.frames.iter().map(|x| x.rgb.clone()).collect()))
            .collect()
    };
    assert_eq!(images(&every), images(&op));
    // Every operator interval has its frames; the whole recording does not.
    let intervals = runtime::segments::intervals(&op).unwrap();
    assert!(!intervals.is_empty());
    for iv in &intervals {
        op.require_frames_of(iv.first_step..iv.end_step, "a test")
            .unwrap();
    }
    let e = op
        .require_frames_every_step("a test")
        .unwrap_err()
        .to_string();
    assert!(e.contains("capture = \"operator_steps\""), "{e}");
    // A policy step inside a range is named.
    let gap = (0..op.steps.len() as u64)
        .find(|s| !kept.contains(s))
        .unwrap();
    let e = op
        .require_frames_of(gap..gap + 1, "a test")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains(&format!("in {gap}..{}", gap + 1))
            && e.contains(&format!("the first step without its own: {gap}")),
        "{e}"
    );
}

/// `sim demos --jobs 2` keeps the demonstrations one worker keeps, byte for byte.
#[test]
fn parallel_demonstrations_are_the_sequential_ones() {
    let work = tempfile::tempdir().unwrap();
    let run = |jobs: &str, out: &Path| {
        let o = bin()
            .args([
                "sim",
                "demos",
                "--task",
                "potato_transfer",
                "--width",
                "64",
                "--height",
                "48",
                "--episodes",
                "3",
                "--calibration",
                "1",
                "--jobs",
                jobs,
                "--out",
            ])
            .arg(out)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    };
    let (one, two) = (work.path().join("one"), work.path().join("two"));
    run("1", &one);
    run("2", &two);
    for set in ["train", "calibration"] {
        let list = |d: &Path| -> Vec<String> {
            let mut v: Vec<String> = std::fs::read_dir(d.join(set))
                .unwrap()
                .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
                .collect();
            v.sort();
            v
        };
        let names = list(&one);
        assert_eq!(names.len(), if set == "train" { 3 } else { 1 });
        assert_eq!(names, list(&two));
        for n in &names {
            assert!(
                std::fs::read(one.join(set).join(n)).unwrap()
                    == std::fs::read(two.join(set).join(n)).unwrap(),
                "{set}/{n} differs"
            );
        }
    }
}

/// `sim eval --jobs 2` runs two workers (each its own simulator, policy and monitor), and
/// every episode comes out as in a run of one episode at a time: the same outcome, steps,
/// switches and executed actions (the recordings compared step by step).
#[test]
fn parallel_evaluation_gives_every_episode_its_sequential_result() {
    let work = tempfile::tempdir().unwrap();
    let (pkg, mem, th) = deployment(work.path());
    let cfg = write_config(
        work.path(),
        "eval.toml",
        &format!("{ROLLOUT_ENGINE}[runtime]\ntime_limit_s = 3.0\n"),
    );
    let eval = |jobs: &str, out: &Path| {
        run_ok(
            bin()
                .args([
                    "sim",
                    "eval",
                    "--task",
                    "transfer",
                    "--seed",
                    "5",
                    "--episodes",
                    "4",
                    "--perturbation",
                    "random",
                    "--width",
                    "48",
                    "--height",
                    "36",
                    "--monitor",
                    "autointervene",
                    "--jobs",
                    jobs,
                    "--policy",
                ])
                .arg(&pkg)
                .arg("--memory")
                .arg(&mem)
                .arg("--thresholds")
                .arg(&th)
                .arg("--config")
                .arg(&cfg)
                .arg("--out")
                .arg(out),
        );
        let text = std::fs::read_to_string(out.join("episodes.jsonl")).unwrap();
        let mut rows: Vec<serde_json::Value> = text
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
        rows.sort_by_key(|r| r["episode"].as_u64());
        rows
    };
    let (one, two) = (work.path().join("one"), work.path().join("two"));
    let a = eval("1", &one);
    let b = eval("2", &two);
    assert_eq!(a.len(), 4);
    assert_eq!(b.len(), 4);
    // The library's evaluation, run in this process (no command line), writes what the
    // command wrote: the same results and summary but for the wall-clock times and the
    // recordings' folder.
    let three = work.path().join("three");
    let ev = evaluation::rollouts::Evaluation {
        scene: {
            let mut c = sim::SimConfig::new(sim::TaskKind::Transfer);
            c.seed = 5;
            c.perturbation = sim::PerturbationPlan::Random;
            c.width = 48;
            c.height = 36;
            c
        },
        identity: evaluation::EvalIdentity {
            task: "potato_transfer".into(),
            plan: "random".into(),
            monitor: "autointervene".into(),
            policy: pkg.display().to_string(),
            seed: 5,
            first_episode: evaluation::EVAL_EPISODES,
        },
        out: three.clone(),
        episodes: 4,
        until: None,
        jobs: 2,
    };
    let spec = evaluation::open::WorkerSpec {
        policy: pkg.clone(),
        memory: mem.clone(),
        thresholds: th.clone(),
        config: cfg.clone(),
        monitor: evaluation::open::MonitorKind::Autointervene,
        ablation: "full".into(),
        baseline: None,
        dwell: None,
        reaction_s: 0.8,
        handback_s: 1.5,
        backend: "cpu".parse().unwrap(),
        retrieval_threads: 0,
    };
    let mut seen = 0;
    let summary = evaluation::rollouts::evaluate(
        &ev,
        &|threads| evaluation::open::open_worker(&spec, threads),
        &mut |_, done, _| seen = done,
    )
    .unwrap();
    assert_eq!(seen, 4);
    let comparable = |dir: &Path, file: &str| -> Vec<serde_json::Value> {
        let text = std::fs::read_to_string(dir.join(file)).unwrap();
        let mut rows: Vec<serde_json::Value> = if file.ends_with(".jsonl") {
            text.lines()
                .map(|l| serde_json::from_str(l).unwrap())
                .collect()
        } else {
            vec![serde_json::from_str(&text).unwrap()]
        };
        rows.sort_by_key(|r| r["episode"].as_u64());
        for r in &mut rows {
            let r = r.as_object_mut().unwrap();
            r.remove("wall_s");
            if let Some(path) = r.get_mut("recording") {
                let name = Path::new(path.as_str().unwrap()).file_name().unwrap();
                *path = name.to_string_lossy().into_owned().into();
            }
        }
        rows
    };
    assert_eq!(
        comparable(&three, "episodes.jsonl"),
        comparable(&two, "episodes.jsonl")
    );
    assert_eq!(
        comparable(&three, "summary.json"),
        comparable(&two, "summary.json")
    );
    assert_eq!(summary.success.episodes, 4);
    let mut switched = 0;
    for (x, y) in a.iter().zip(&b) {
        for field in [
            "episode",
            "perturbation",
            "outcome",
            "steps",
            "operator_steps",
            "cut_ins",
            "cut_outs",
            "faults",
        ] {
            assert_eq!(x[field], y[field], "{field} of episode {}", x["episode"]);
        }
        switched += x["cut_ins"].as_u64().unwrap();
        let name = format!("rollout-{:06}.mcap", x["episode"].as_u64().unwrap());
        let (ra, rb) = (
            Recording::open(&one.join(&name)).unwrap(),
            Recording::open(&two.join(&name)).unwrap(),
        );
        assert_eq!(ra.steps.len(), rb.steps.len());
        for (sa, sb) in ra.steps.iter().zip(&rb.steps) {
            assert_eq!(sa.action, sb.action, "{name} step {}", sa.step);
            assert_eq!(sa.authority, sb.authority);
        }
    }
    assert!(switched > 0, "the episodes exercise the monitor's switches");
}

#[test]
fn the_human_baseline_leaves_switching_to_the_observer() {
    let work = tempfile::tempdir().unwrap();
    let rec = rollout("human", "time_limit_s = 4.0\n", &work.path().join("human"));
    // Switching is off: the monitor scores but never switches; no failure becomes visible in
    // 4 s (the box shift waits for the handover), so the observer never takes over.
    assert!(!rec.evaluations.is_empty());
    assert!(rec.evaluations.iter().all(|e| !e.switched));
    assert_eq!(rec.end.stats.cut_ins, 0);
    assert!(rec.authority.iter().all(|a| a.cause != "monitor"));
    assert!(rec.operator.is_empty(), "{:?}", rec.operator);
    assert_eq!(rec.end.outcome, Outcome::Timeout);
    assert!(rec
        .steps
        .iter()
        .skip(1)
        .all(|s| s.authority == Authority::Policy));
}

/// Runs `scripts/analysis/check_recordings.py` (PyPI `mcap` only: time order of causes and
/// effects, one `/authority` per change and the start, the documented causes, SPEC 5-6's
/// counters and schedule) over every recording under `dir`; at least `min_files` of them.
fn check_recordings(dir: &Path, min_files: usize) {
    let python = std::env::var_os("AUTOINTERVENE_PYTHON").unwrap_or_else(|| "python3".into());
    let script =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../scripts/analysis/check_recordings.py");
    let o = std::process::Command::new(python)
        .arg(&script)
        .arg("--min-files")
        .arg(min_files.to_string())
        .arg(dir)
        .output()
        .expect("running check_recordings.py");
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "check_recordings.py found problems:\n{text}{}",
        String::from_utf8_lossy(&o.stderr)
    );
}

/// The outcomes recorded in a `sim eval` folder's rollouts, read back from the MCAP files.
fn recorded_successes(dir: &Path) -> (u64, u64) {
    let mut n = (0, 0);
    for f in files(dir).iter().filter(|f| f.ends_with(".mcap")) {
        let rec = Recording::open(&dir.join(f)).unwrap();
        n.0 += u64::from(rec.end.outcome == Outcome::Success);
        n.1 += 1;
    }
    n
}

#[test]
fn the_quick_demo_runs_every_stage_and_resumes_from_its_folder() {
    let work = tempfile::tempdir().unwrap();
    let out = work.path().join("demo");
    let run = || run_ok(bin().args(["sim", "demo", "--quick", "--out"]).arg(&out));
    let first = run();
    // Off a terminal the log is plain text, and it names every stage in order with the count
    // (issue 31).
    let log = String::from_utf8_lossy(&first.stderr);
    assert!(!log.contains('\x1b'), "escape codes in a piped log");
    assert!(!log.contains("firmware="), "firmware chatter at info level");
    let started: Vec<usize> = log
        .lines()
        .filter_map(|l| l.split("stage ").nth(1))
        .filter(|l| l.contains("] (run time "))
        .filter_map(|l| l.split(' ').next()?.parse().ok())
        .collect();
    assert!(started.len() >= 10, "stages named: {started:?}\n{log}");
    assert_eq!(started, (1..=started.len()).collect::<Vec<_>>(), "{log}");
    // Each stage that ran left its completion record, in order, with its output (issue 30).
    let records: Vec<serde_json::Value> = std::fs::read_to_string(out.join("stages.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(records.len(), started.len(), "{records:?}");
    let kinds: Vec<&str> = records
        .iter()
        .map(|r| r["kind"].as_str().unwrap())
        .collect();
    assert_eq!(
        &kinds[..7],
        [
            "demos",
            "plan",
            "train",
            "memory",
            "calibrate",
            "eval",
            "collect"
        ]
    );
    for r in &records {
        let output = out.join(r["output"].as_str().unwrap());
        assert!(output.exists(), "{r}");
        assert!(r["seconds"].as_f64().unwrap() >= 0.0);
    }
    let results: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("results.json")).unwrap()).unwrap();
    let rows = results["rows"].as_array().unwrap();
    let names: Vec<(String, String)> = rows
        .iter()
        .map(|r| {
            (
                r["method"].as_str().unwrap().to_string(),
                r["round"].as_str().unwrap().to_string(),
            )
        })
        .collect();
    let want = [
        ("Initial", "R0"),
        ("AutoIntervene", "R1"),
        ("Human", "R1"),
        ("Additional Full Data", "-"),
    ];
    assert_eq!(
        names,
        want.map(|(a, b)| (a.to_string(), b.to_string())).to_vec()
    );
    let task = out.join("potato_transfer");
    // Each row's rate is what its evaluation's recordings say, 2 rollouts each.
    for (row, dir) in
        rows.iter()
            .zip(["r0", "autointervene-r1", "human-r1", "additional-full-data"])
    {
        let (ok, n) = recorded_successes(&task.join(dir).join("eval"));
        assert_eq!(n, 2, "{dir}");
        assert_eq!(row["success"]["episodes"], n, "{dir}");
        assert_eq!(row["success"]["successes"], ok, "{dir}");
        assert!(task.join(dir).join("policy/policy.toml").is_file());
        assert!(task.join(dir).join("memory.aimem").is_file());
        // Every training, from scratch or fine-tuning, ran at the demo's learning rate.
        let summary: serde_json::Value = serde_json::from_slice(
            &std::fs::read(task.join(dir).join("policy/training/summary.json")).unwrap(),
        )
        .unwrap();
        assert_eq!(summary["report"]["lr"], 1e-3, "{dir}");
    }
    // Each collection (two workers on a 2-core machine) kept what a run of one episode at a
    // time keeps: consecutive episodes up to the first success with operator time (quick:
    // one wanted), at most 3, and no recording of an episode past it.
    let mut collected = Vec::new();
    for monitor in ["autointervene", "human"] {
        let dir = task.join("r0").join(format!("collect-{monitor}"));
        let text = std::fs::read_to_string(dir.join("episodes.jsonl")).unwrap();
        let mut rows: Vec<serde_json::Value> = text
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
        let wins = rows.iter().filter(|r| r["outcome"] == "success").count();
        collected.push((monitor, wins, rows.len()));
        rows.sort_by_key(|r| r["episode"].as_u64());
        let first = rows[0]["episode"].as_u64().unwrap();
        let kept = |r: &serde_json::Value| {
            r["outcome"] == "success" && r["operator_steps"].as_u64().unwrap() > 0
        };
        for (i, r) in rows.iter().enumerate() {
            assert_eq!(
                r["episode"].as_u64().unwrap(),
                first + i as u64,
                "{monitor}"
            );
            assert!(i + 1 == rows.len() || !kept(r), "{monitor}: {rows:?}");
        }
        assert!(
            kept(rows.last().unwrap()) || rows.len() == 3,
            "{monitor}: {rows:?}"
        );
        let mcaps = files(&dir)
            .into_iter()
            .filter(|f| f.ends_with(".mcap"))
            .count();
        assert_eq!(mcaps, rows.len(), "{monitor}");
    }
    // Initial's control data is the demonstrations' recorded time (3 demos of 30 Hz steps).
    let mut demo_steps = 0;
    // (Beside them: the pretrained backbone's `.features` and `.embeddings` caches.)
    for f in files(&task.join("demos/train"))
        .into_iter()
        .filter(|f| f.ends_with(".mcap"))
    {
        demo_steps += Recording::open(&task.join("demos/train").join(f))
            .unwrap()
            .steps
            .len();
    }
    let initial_s = rows[0]["control_data_s"].as_f64().unwrap();
    assert!((initial_s - demo_steps as f64 / 30.0).abs() < 1e-9);
    assert!(std::fs::read_to_string(out.join("results.md"))
        .unwrap()
        .contains("| potato_transfer | Initial | R0 |"));
    let html = std::fs::read_to_string(out.join("report.html")).unwrap();
    assert!(html.contains("<svg") && html.contains("Additional Full Data"));
    // The report names its run's files relative to its folder (issue 31).
    let abs = std::path::absolute(&out).unwrap().display().to_string();
    assert!(!html.contains(&abs), "the report names {abs}");
    assert!(html.contains("potato_transfer/r0/"));
    // The collections' operator time, per round (issue 31): one row per collection, its
    // success counted as the collection's own episode list counts it.
    let table = &html[html
        .find("id=\"collection-table\"")
        .expect("no collection table")..];
    let table = &table[..table.find("</table>").unwrap()];
    assert_eq!(
        table.matches("<tr><td>").count(),
        collected.len(),
        "{table}"
    );
    for (monitor, wins, n) in collected {
        let label = if monitor == "human" {
            "Human"
        } else {
            "AutoIntervene"
        };
        let row = &table[table
            .find(&format!("<tr><td>{label}</td><td>R1</td>"))
            .unwrap()..];
        let row = &row[..row.find("</tr>").unwrap()];
        assert!(row.contains(&format!(">{wins}/{n}<")), "{monitor}: {row}");
    }
    assert!(html.contains("id=\"collection-operator-plot-0\""));
    // Every recording of the run (demonstrations, rollouts, collections, segments) keeps the
    // documented contract, read by the PyPI `mcap` package alone (issue 32).
    check_recordings(&task, 15);

    // A second run finds every stage done and writes the same table.
    let before = std::fs::read(out.join("results.json")).unwrap();
    let o = run();
    let log = String::from_utf8_lossy(&o.stderr);
    assert!(
        !log.contains("training "),
        "nothing is trained again: {log}"
    );
    let after: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("results.json")).unwrap()).unwrap();
    let before: serde_json::Value = serde_json::from_slice(&before).unwrap();
    assert_eq!(after["rows"], before["rows"]);
    let again = std::fs::read_to_string(out.join("stages.jsonl")).unwrap();
    assert_eq!(
        again.lines().count(),
        records.len(),
        "a resumed run ran a stage again"
    );
    // Other settings in the same folder are refused.
    let o = bin()
        .args(["sim", "demo", "--quick", "--episodes", "3", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("other settings"));
    // A learning rate that is not a positive number is refused before anything runs.
    let fresh = work.path().join("bad-lr");
    let o = bin()
        .args(["sim", "demo", "--quick", "--lr", "0", "--out"])
        .arg(&fresh)
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--lr 0: must be a positive number"));
    assert!(!fresh.join("plan.json").exists());
}

#[test]
fn the_handoff_benchmark_runs_every_monitor_on_the_same_episodes() {
    let work = tempfile::tempdir().unwrap();
    let w = work.path();
    let (pkg, mem, th) = deployment(w);
    let engine_cfg = w.join("engine.toml");
    let demos = shared_demos();
    let mut fitted = Vec::new();
    for kind in ["lazydagger", "rnd"] {
        let f = w.join(format!("{kind}.safetensors"));
        run_ok(
            bin()
                .args([
                    "baseline", "fit", "--kind", kind, "--steps", "50", "--config",
                ])
                .arg(&engine_cfg)
                .arg("--policy")
                .arg(&pkg)
                .arg("--out")
                .arg(&f)
                .arg(demos.join("train")),
        );
        fitted.push(f);
    }
    let cfg = write_config(
        w,
        "deploy.toml",
        &format!("{ROLLOUT_ENGINE}[runtime]\ntime_limit_s = 5.0\n"),
    );
    let out = w.join("handoff");
    run_ok(
        bin()
            .args([
                "sim",
                "handoff",
                "--task",
                "transfer",
                "--perturbation",
                "box_shift",
                "--rollouts",
                "1",
                "--seed",
                "5",
                "--width",
                "48",
                "--height",
                "36",
                "--policy",
            ])
            .arg(&pkg)
            .arg("--memory")
            .arg(&mem)
            .arg("--thresholds")
            .arg(&th)
            .arg("--config")
            .arg(&cfg)
            .arg("--lazydagger")
            .arg(&fitted[0])
            .arg("--rnd")
            .arg(&fitted[1])
            .arg("--out")
            .arg(&out),
    );
    let table: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("handoff.json")).unwrap()).unwrap();
    let rows = table["rows"].as_array().unwrap();
    let methods: Vec<&str> = rows.iter().map(|r| r["method"].as_str().unwrap()).collect();
    assert_eq!(
        methods,
        [
            "AutoIntervene",
            "w/o visual support",
            "w/o action risk",
            "LazyDAgger",
            "RND-DAgger (W_rec = 5)",
            "RND-DAgger (W_rec = 30)",
            "Human"
        ]
    );
    let dirs = [
        "autointervene",
        "no-visual-support",
        "no-action-risk",
        "lazydagger",
        "rnd-w5",
        "rnd-w30",
        "human",
    ];
    let mut layouts = Vec::new();
    for (row, dir) in rows.iter().zip(dirs) {
        for cond in ["perturbed", "nominal"] {
            let d = out.join(format!("{dir}-{cond}"));
            let names = files(&d)
                .into_iter()
                .filter(|f| f.ends_with(".mcap"))
                .collect::<Vec<_>>();
            assert_eq!(names, ["rollout-400000.mcap"], "{dir}-{cond}");
            let rec = Recording::open(&d.join(&names[0])).unwrap();
            // The protocol's limits reached every rollout's config.
            assert!(rec.end.steps <= 5 * 30 + 1, "{}", rec.end.steps);
            let cfg = runtime::config::DeployConfig::parse(&rec.start.config, "recorded").unwrap();
            assert_eq!(cfg.runtime.capture, runtime::config::Capture::OnDemand);
            assert!(rec.frame_sets.len() <= rec.steps.len(), "{dir}-{cond}");
            layouts.push((cond, rec.start.setup.seed));
            // The row's task success under this condition is what the recording says.
            let c = &row["success"][usize::from(cond == "nominal")];
            assert_eq!(c["condition"], cond, "{dir}");
            assert_eq!(c["success"]["episodes"], 1, "{dir}-{cond}");
            assert_eq!(
                c["success"]["successes"],
                u64::from(rec.end.outcome == Outcome::Success),
                "{dir}-{cond}"
            );
            let op = rec
                .steps
                .iter()
                .filter(|s| s.authority == Authority::Operator)
                .count() as f64;
            assert!(
                (c["operator_s"].as_f64().unwrap() - op / 30.0).abs() < 1e-9,
                "{dir}-{cond}"
            );
            if cond == "nominal" {
                // The false-trigger rate of one nominal rollout: 1 if the monitor or the
                // operator (the Human observer) took control, else 0 (a fault's hold and the
                // episode's end are no cut-ins).
                let triggered = rec.authority.iter().any(|a| {
                    a.to == Authority::Operator && (a.cause == "monitor" || a.cause == "operator")
                });
                assert_eq!(
                    row["metrics"]["false_trigger_rate"].as_f64(),
                    Some(if triggered { 1.0 } else { 0.0 }),
                    "{dir}"
                );
            }
        }
        assert_eq!(row["metrics"]["perturbed"], 1);
        assert_eq!(row["metrics"]["nominal"], 1);
    }
    // The same layouts for every method.
    for cond in ["perturbed", "nominal"] {
        let seeds: Vec<_> = layouts
            .iter()
            .filter(|l| l.0 == cond)
            .map(|l| l.1)
            .collect();
        assert!(seeds.windows(2).all(|w| w[0] == w[1]), "{cond}: {seeds:?}");
    }
    let md = std::fs::read_to_string(out.join("handoff.md")).unwrap();
    assert!(md.contains("| RND-DAgger (W_rec = 30) |"));
    assert!(md.contains("| Human | nominal |"), "{md}");
    let html = std::fs::read_to_string(out.join("report.html")).unwrap();
    assert!(html.contains("<svg") && html.contains("<table"));
    // The success table has each method's row under both conditions.
    assert!(!html.contains("No success rows"));
    assert_eq!(
        html.matches("<tr><td>LazyDAgger</td><td>R0</td>").count(),
        2
    );
}
