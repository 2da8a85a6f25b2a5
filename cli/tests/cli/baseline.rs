//! `baseline fit`: both kinds through the binary on synthetic demonstrations (the files open
//! as the monitors the engine fits; the same seed writes the same bytes) and the refusals. The
//! baselines themselves are tested in `engine/src/baselines/tests.rs`.

use super::fixtures::{bin, run_err, run_ok, write_config};
use engine::baselines::{open, Baseline, BaselineKind, OpenOptions};
use engine::synthetic::{self, Spec};

#[test]
fn baseline_fit_writes_files_that_open_as_monitors() {
    let dir = tempfile::tempdir().unwrap();
    let demos = dir.path().join("demos");
    std::fs::create_dir(&demos).unwrap();
    let spec = Spec {
        trajectories: 3,
        steps: 40,
        horizon: 8,
        ..Spec::default()
    };
    for t in synthetic::trajectories(&spec) {
        t.save(&demos.join(format!("{}.safetensors", t.name)), false)
            .unwrap();
    }
    let cfg = write_config(dir.path(), "engine.toml", "");
    let fit = |kind: &str, out: &std::path::Path, seed: &str| {
        let mut c = bin();
        c.args(["baseline", "fit", "--kind", kind, "--config"])
            .arg(&cfg)
            .arg("--out")
            .arg(out)
            .args([
                "--steps", "20", "--batch", "16", "--hidden", "16", "--seed", seed,
            ])
            .arg(&demos);
        c
    };
    for (kind, k) in [
        ("lazydagger", BaselineKind::LazyDagger),
        ("rnd", BaselineKind::Rnd),
    ] {
        let a = dir.path().join(format!("{kind}-a.safetensors"));
        let b = dir.path().join(format!("{kind}-b.safetensors"));
        run_ok(&mut fit(kind, &a, "3"));
        run_ok(&mut fit(kind, &b, "3"));
        assert_eq!(
            std::fs::read(&a).unwrap(),
            std::fs::read(&b).unwrap(),
            "{kind}"
        );
        let loaded = Baseline::load(&a).unwrap();
        assert_eq!(loaded.kind(), k);
        match &loaded {
            Baseline::LazyDagger(f) => {
                assert_eq!((f.views, f.dim, f.action_dim, f.samples), (3, 32, 14, 120));
                assert_eq!(f.settings.hidden, vec![16]);
                assert!(f.settings.standardize && f.input.is_some());
            }
            Baseline::Rnd(f) => {
                assert_eq!((f.views, f.dim, f.samples), (3, 32, 120));
                assert_eq!(f.settings.steps, 20);
            }
        }
        let m = open(k, &a, &OpenOptions::default()).unwrap();
        assert_eq!(m.authority(), engine::Mode::Policy);
    }

    // Refusals, each naming the problem.
    let out = dir.path().join("x.safetensors");
    let e = run_err(&mut fit("thrifty", &out, "0"));
    assert!(e.contains("unknown baseline `thrifty`"), "{e}");
    let two = write_config(dir.path(), "two.toml", "[monitor]\nviews = 2\n");
    let e = run_err(
        bin()
            .args(["baseline", "fit", "--kind", "rnd", "--config"])
            .arg(&two)
            .arg("--out")
            .arg(&out)
            .arg(&demos),
    );
    assert!(
        e.contains("C = 3 views") && e.contains("monitor.views = 2"),
        "{e}"
    );
    // --standardize true stores the input statistics (RND's default is false, LazyDAgger's
    // true).
    let st = dir.path().join("rnd-st.safetensors");
    run_ok(fit("rnd", &st, "3").args(["--standardize", "true"]));
    match Baseline::load(&st).unwrap() {
        Baseline::Rnd(f) => assert!(f.settings.standardize && f.input.is_some()),
        other => panic!("{other:?}"),
    }
    let st = dir.path().join("ld-raw.safetensors");
    run_ok(fit("lazydagger", &st, "3").args(["--standardize", "false"]));
    match Baseline::load(&st).unwrap() {
        Baseline::LazyDagger(f) => assert!(!f.settings.standardize && f.input.is_none()),
        other => panic!("{other:?}"),
    }
    let e = run_err(fit("rnd", &out, "0").args(["--dwell", "0"]));
    assert!(e.contains("dwell (W_rec) = 0"), "{e}");
    assert!(!out.exists());
}

#[test]
fn baseline_fit_re_encodes_recordings_with_a_policy() {
    use runtime::record::RecordSink;
    use runtime::recording::synthetic::SyntheticEpisode;
    use runtime::recording::{McapSink, Recording, WriterOptions};
    let dir = tempfile::tempdir().unwrap();
    let w = dir.path();
    let pkg = w.join("pkg");
    run_ok(
        super::fixtures::python()
            .arg(
                std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
                    .join("../runtime/tests/stage2_package.py"),
            )
            .arg("make")
            .arg(&pkg),
    );
    let demos = w.join("demos");
    let mut sink = McapSink::new(&demos, "run", WriterOptions::default()).unwrap();
    for e in 0..2 {
        let mut d = SyntheticEpisode::demonstration();
        d.episode = e;
        d.seed = 5 + e;
        for r in &d.records().0 {
            sink.write(r).unwrap();
        }
    }
    sink.close().unwrap();
    // The independent expectation: the recorded /step actions, read back from the files.
    let mut steps = 0;
    let mut low = vec![f64::INFINITY; 14];
    let mut high = vec![f64::NEG_INFINITY; 14];
    for p in runtime::recording::expand_paths(&[&demos]).unwrap() {
        let rec = Recording::open(&p).unwrap();
        steps += rec.steps.len();
        for s in &rec.steps {
            for k in 0..14 {
                low[k] = low[k].min(s.action[k] as f64);
                high[k] = high[k].max(s.action[k] as f64);
            }
        }
    }
    let cfg = write_config(w, "c.toml", "[monitor]\nviews = 2\nchunk_steps = 8\n");
    for kind in ["lazydagger", "rnd"] {
        let out = w.join(format!("{kind}.safetensors"));
        run_ok(
            bin()
                .args(["baseline", "fit", "--kind", kind, "--config"])
                .arg(&cfg)
                .arg("--out")
                .arg(&out)
                .args(["--steps", "10", "--hidden", "8", "--policy"])
                .arg(&pkg)
                .arg(&demos),
        );
        match Baseline::load(&out).unwrap() {
            Baseline::LazyDagger(f) => {
                assert_eq!((f.views, f.samples, f.action_dim), (2, steps, 14));
                assert_eq!((f.low.clone(), f.high.clone()), (low.clone(), high.clone()));
            }
            Baseline::Rnd(f) => assert_eq!((f.views, f.samples), (2, steps)),
        }
    }
}
