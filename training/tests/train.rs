//! Training each head on a small recorded data set (see `common`), end to end: the loss falls
//! below a stated bound, the package loads through `Policy::load` (the package validation and
//! its probe) and its proposals on recorded observations follow the recorded chunks; the
//! sampler draws the manifest's mix; a seed reproduces a run; `--init` fine-tunes.
//!
//! Needs the test environment's Python (torch, safetensors, onnx; `AUTOINTERVENE_PYTHON`) and
//! ONNX Runtime (`ORT_DYLIB_PATH`), as `scripts/test.sh` sets them. About a minute of CPU per
//! head at one thread.

mod common;

use common::record_with_pause;
use policy_adapters::{LoadOptions, Observation, Pixels, Policy, PolicyAdapter, RuntimeKind};
use runtime::adapt::{plan, Examples, Item, Manifest, Set, LAMBDA_MIX};
use runtime::recording::synthetic::SyntheticEpisode;
use runtime::recording::Recording;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use training::data::Dataset;
use training::sampler::WeightedSampler;
use training::{train, Backbone, HeadKind, Report, TrainError};

/// One data set for every test (its directory lives as long as the test binary).
fn fixture() -> &'static Path {
    static DIR: OnceLock<tempfile::TempDir> = OnceLock::new();
    DIR.get_or_init(|| {
        let d = tempfile::tempdir().unwrap();
        common::manifest(d.path());
        d
    })
    .path()
}

fn manifest() -> PathBuf {
    fixture().join("round1.json")
}

/// The ACT package of `act_overfits...`, trained once.
fn act_package() -> &'static (PathBuf, Report) {
    static PKG: OnceLock<(PathBuf, Report)> = OnceLock::new();
    PKG.get_or_init(|| {
        let out = fixture().join("act");
        let r = train(
            &common::options(HeadKind::Act, &manifest(), &out, 300),
            &|_| {},
        )
        .unwrap();
        (out, r)
    })
}

/// Mean absolute error of the package's proposals (ONNX Runtime, and libtorch with feature
/// `tch`) on observations decoded from the recordings themselves, against the recorded
/// actions of the chunk (steps inside the episode), and the same for the mean action.
fn proposal_error(package: &Path) -> (f64, f64) {
    let demo = fixture().join("demos/run-000000.mcap");
    let rec = Recording::open(&demo).unwrap();
    let t = rec.steps.len();
    let a = 14;
    let mean: Vec<f64> = (0..a)
        .map(|j| rec.steps.iter().map(|s| s.action[j] as f64).sum::<f64>() / t as f64)
        .collect();
    let mut runtimes = vec![RuntimeKind::Ort];
    if cfg!(feature = "tch") {
        runtimes.push(RuntimeKind::Tch);
    }
    let (mut err, mut base, mut n) = (0.0, 0.0, 0usize);
    for kind in runtimes {
        let opts = LoadOptions {
            runtime: Some(kind),
            ..LoadOptions::default()
        };
        let mut policy = Policy::load(package, &opts).unwrap();
        let cfg = policy.config().clone();
        assert_eq!(cfg.cameras, rec.start.cameras);
        assert_eq!((cfg.horizon, cfg.embedding_dim), (40, 64));
        for set in rec.frames(0..t as u64).unwrap().step_by(7) {
            let set = set.unwrap();
            let f0 = &set.frames[0];
            let mut px = Vec::new();
            for f in set.frames.iter() {
                for ch in 0..3 {
                    px.extend(f.rgb.iter().skip(ch).step_by(3));
                }
            }
            let s = set.step as usize;
            let obs = Observation {
                cameras: set.frames.len(),
                height: f0.height,
                width: f0.width,
                pixels: Pixels::U8(&px),
                state: &rec.steps[s].state,
            };
            policy.reset();
            let p = policy.propose(&obs).unwrap();
            assert_eq!((p.views(), p.embedding_dim()), (2, 64));
            assert!(p.embeddings().iter().all(|v| v.is_finite()));
            for h in 0..40.min(t - s) {
                let got = p.action(h);
                for (j, m) in mean.iter().enumerate() {
                    let want = rec.steps[s + h].action[j];
                    err += (got[j] - want).abs() as f64;
                    base += (m - want as f64).abs();
                    n += 1;
                }
            }
        }
    }
    (err / n as f64, base / n as f64)
}

fn check_package_files(dir: &Path, networks: &[&str]) {
    for n in networks {
        assert!(dir.join(format!("{n}.onnx")).is_file(), "{n}.onnx");
        assert!(dir.join(format!("{n}.pt")).is_file(), "{n}.pt");
    }
    for f in [
        "log.jsonl",
        "summary.json",
        "model.json",
        "weights.safetensors",
        "python.log",
    ] {
        assert!(dir.join("training").join(f).is_file(), "training/{f}");
    }
    let png = std::fs::read(dir.join("training/loss.png")).unwrap();
    let mut reader = png::Decoder::new(std::io::Cursor::new(png))
        .read_info()
        .unwrap();
    let mut buf = vec![0; reader.output_buffer_size().unwrap()];
    assert!(reader.next_frame(&mut buf).unwrap().width > 100);
    // Nothing of the staging directory is left beside the package.
    let stem = dir.file_name().unwrap().to_string_lossy().into_owned();
    for e in std::fs::read_dir(dir.parent().unwrap()).unwrap() {
        let name = e.unwrap().file_name().to_string_lossy().into_owned();
        assert!(
            !name.starts_with(&format!(".{stem}.partial-")),
            "{name} left behind"
        );
    }
    assert!(!dir.join(".work").exists());
}

/// ACT: L1 on mean_std-normalised actions starts near 0.9; 300 steps bring it below 0.08, and
/// the proposals' error below a fifth of the mean action's.
#[test]
fn act_overfits_and_its_package_proposes() {
    let (pkg, r) = act_package();
    println!("{r:#?}");
    assert!(r.first_loss > 0.5, "{r:?}");
    assert!(r.final_loss < 0.08, "final L1 {}", r.final_loss);
    check_package_files(pkg, &["act"]);
    let log = std::fs::read_to_string(pkg.join("training/log.jsonl")).unwrap();
    let logs = log.lines().filter(|l| l.contains("\"log\"")).count();
    assert_eq!(logs, 30, "one line per 10 steps");
    let (err, base) = proposal_error(pkg);
    println!("act proposal MAE {err:.4} (mean action {base:.4})");
    assert!(err < 0.2 * base, "proposal MAE {err} vs {base}");
    if cfg!(feature = "tch") {
        assert_eq!(r.runtimes, ["ort", "tch"]);
        assert!(r.runtime_max_diff < 1e-4, "{}", r.runtime_max_diff);
    }
}

/// Diffusion Policy: the weighted epsilon MSE starts near 0.8; 400 steps bring it below 0.2,
/// and the DDIM proposals' error below 0.65 of the mean action's (0.53 measured on an AMD EPYC
/// VM; the denoiser cross-attends to the encoder's 40 tokens, which 300 steps fit to 0.57).
#[test]
fn diffusion_overfits_and_its_package_proposes() {
    let out = fixture().join("diffusion");
    let r = train(
        &common::options(HeadKind::Diffusion, &manifest(), &out, 400),
        &|_| {},
    )
    .unwrap();
    println!("{r:#?}");
    assert!(
        r.final_loss < 0.2 && r.final_loss < 0.4 * r.first_loss,
        "{r:?}"
    );
    check_package_files(&out, &["encoder", "denoiser"]);
    let text = std::fs::read_to_string(out.join("policy.toml")).unwrap();
    assert!(text.contains("scheduler = \"ddim\"") && text.contains("squaredcos_cap_v2"));
    assert!(text.contains("prediction_type = \"epsilon\""));
    let (err, base) = proposal_error(&out);
    println!("diffusion proposal MAE {err:.4} (mean action {base:.4})");
    assert!(err < 0.65 * base, "proposal MAE {err} vs {base}");
    if cfg!(feature = "tch") {
        assert!(r.runtime_max_diff < 1e-3, "{}", r.runtime_max_diff);
    }
}

/// Flow Matching: the rectified-flow MSE starts near 1.6; 400 steps bring it below 0.2, and
/// the Euler proposals' error below 0.65 of the mean action's (0.58 measured on an AMD EPYC VM,
/// 0.59 at 300 steps).
#[test]
fn flow_matching_overfits_and_its_package_proposes() {
    let out = fixture().join("flow_matching");
    let o = common::options(HeadKind::FlowMatching, &manifest(), &out, 400);
    let r = train(&o, &|_| {}).unwrap();
    println!("{r:#?}");
    assert!(
        r.final_loss < 0.2 && r.final_loss < 0.2 * r.first_loss,
        "{r:?}"
    );
    check_package_files(&out, &["encoder", "velocity"]);
    let (err, base) = proposal_error(&out);
    println!("flow matching proposal MAE {err:.4} (mean action {base:.4})");
    assert!(err < 0.65 * base, "proposal MAE {err} vs {base}");
    if cfg!(feature = "tch") {
        assert!(r.runtime_max_diff < 1e-3, "{}", r.runtime_max_diff);
    }
}

/// A demonstration with a 12-step pause loses the pause's 11 idle steps (its first step, where
/// the command stopped, stays), and nothing else: the other recordings move at every step. The
/// shortened trajectory keeps the manifest's total weight, so the collections' mix is
/// unchanged (hand-computed: 2/3 over the 60 + 49 demonstration examples left, 1/3 over the
/// 35 segment examples); with tolerance 0 every step stays.
#[test]
fn idle_steps_are_left_out_and_the_mix_kept() {
    let dir = tempfile::tempdir().unwrap();
    let mut items = Vec::new();
    for e in 0..2u64 {
        let mut d = SyntheticEpisode::demonstration();
        d.episode = e;
        d.seed = 7 + e;
        let pause = if e == 1 { 20..32 } else { 0..0 };
        let path = record_with_pause(&dir.path().join("demos"), &d, 0.05 * e as f32, pause);
        items.push(Item::read(&path).unwrap());
    }
    let m = plan(1, &items, &[], LAMBDA_MIX, Examples::EveryStep).unwrap();
    let path = dir.path().join("m.json");
    std::fs::write(&path, m.to_json()).unwrap();
    let m = Manifest::load(&path).unwrap();

    let ds = Dataset::load(&m, &path, 24, 32, 1e-3, &|_, _| {}).unwrap();
    assert_eq!(ds.rows(), 60 + 49);
    let dropped: Vec<usize> = ds.trajectories.iter().map(|t| t.idle_dropped).collect();
    assert_eq!(dropped, [0, 11]);
    let paused = &ds.trajectories[1];
    assert_eq!((paused.rows.len(), paused.examples), (49, 49));
    // The step after the pause follows the pause's first step directly.
    let a = |row: usize| ds.actions[row * 14];
    let first = paused.rows.start;
    assert_eq!(a(first + 20), common::action(20, 60, 0.05)[0]);
    assert_eq!(a(first + 21), common::action(32, 60, 0.05)[0]);
    // Each trajectory keeps its manifest weight: 1/2 of D(k) each (no new data here).
    for t in &ds.trajectories {
        let total = t.sample_weight * t.examples as f64;
        assert!((total - 0.5).abs() < 1e-12, "{}: {total}", t.path.display());
    }
    let all = Dataset::load(&m, &path, 24, 32, 0.0, &|_, _| {}).unwrap();
    assert_eq!(all.rows(), 120);
    assert!(all.trajectories.iter().all(|t| t.idle_dropped == 0));
}

/// The examples carry the manifest's weights (hand-computed: 120 demonstration steps share
/// 2/3, 35 segment steps share 1/3), and the sampler's empirical mix matches them within four
/// binomial standard deviations, per collection and per trajectory.
#[test]
fn the_sampler_draws_the_manifest_mix() {
    let m = Manifest::load(&manifest()).unwrap();
    let ds = Dataset::load(&m, &manifest(), 24, 32, 1e-3, &|_, _| {}).unwrap();
    assert_eq!(ds.rows(), 155);
    assert_eq!(ds.example_rows.len(), 155);
    for (w, s) in ds.example_weights.iter().zip(&ds.example_sets) {
        let want = match s {
            Set::Previous => 2.0 / 3.0 / 120.0,
            Set::New => 1.0 / 3.0 / 35.0,
        };
        assert!((w - want).abs() < 1e-15, "{w} vs {want}");
    }
    let n = 200_000;
    let mut s = WeightedSampler::new(&ds.example_weights, 5).unwrap();
    let draws = s.draw_n(n);
    let sd = |p: f64| (p * (1.0 - p) / n as f64).sqrt();
    let new = draws
        .iter()
        .filter(|&&i| ds.example_sets[i] == Set::New)
        .count() as f64
        / n as f64;
    assert!(
        (new - 1.0 / 3.0).abs() < 4.0 * sd(1.0 / 3.0),
        "new fraction {new}"
    );
    for t in &ds.trajectories {
        let p = t.examples as f64 * t.sample_weight;
        let got = draws
            .iter()
            .filter(|&&i| t.rows.contains(&ds.example_rows[i]))
            .count() as f64
            / n as f64;
        assert!(
            (got - p).abs() < 4.0 * sd(p),
            "{}: {got} vs {p}",
            t.path.display()
        );
    }
    // Uniform within a collection: the first and second halves of D(0) are drawn alike.
    let old: Vec<usize> = draws
        .iter()
        .copied()
        .filter(|&i| ds.example_sets[i] == Set::Previous)
        .collect();
    let first_half = old.iter().filter(|&&i| i < 60).count() as f64 / old.len() as f64;
    assert!(
        (first_half - 0.5).abs() < 4.0 * (0.25 / old.len() as f64).sqrt(),
        "{first_half}"
    );
}

/// The losses a package's training logged, in order.
fn logged_losses(package: &Path) -> Vec<f64> {
    std::fs::read_to_string(package.join("training/log.jsonl"))
        .unwrap()
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|v| v["event"] == "log")
        .map(|v| v["loss"].as_f64().unwrap())
        .collect()
}

/// A seed reproduces the run bit for bit (weights, losses); another seed does not.
#[test]
fn a_seed_reproduces_the_run() {
    let run = |seed: u64, name: &str| {
        let out = fixture().join(name);
        let mut o = common::options(HeadKind::Diffusion, &manifest(), &out, 20);
        o.seed = seed;
        o.augment_shift = 2;
        let r = train(&o, &|_| {}).unwrap();
        let w = std::fs::read(out.join("training/weights.safetensors")).unwrap();
        let log = logged_losses(&out);
        let onnx = std::fs::read(out.join("denoiser.onnx")).unwrap();
        (r, w, log, onnx)
    };
    let a = run(3, "seed3a");
    let b = run(3, "seed3b");
    let c = run(4, "seed4");
    assert_eq!(a.2, b.2, "losses");
    assert!(a.1 == b.1, "weights differ for one seed");
    assert!(a.3 == b.3, "exported networks differ for one seed");
    assert_eq!(a.0.proposal_mae, b.0.proposal_mae);
    assert_ne!(a.2, c.2);
    assert!(a.1 != c.1, "another seed gave the same weights");
}

/// `state_noise` reaches the network: two ACT runs of one seed (the same batches and initial
/// weights; without image shifts nothing else draws from the training's generator) differ in
/// every logged loss from the first batch on, and the summary records it.
#[test]
fn state_noise_perturbs_the_state_the_network_sees() {
    let run = |name: &str, state_noise: f64| {
        let out = fixture().join(name);
        let mut o = common::options(HeadKind::Act, &manifest(), &out, 20);
        o.log_every = 1;
        o.augment_shift = 0;
        o.state_noise = state_noise;
        train(&o, &|_| {}).unwrap();
        let log = logged_losses(&out);
        let summary: serde_json::Value =
            serde_json::from_slice(&std::fs::read(out.join("training/summary.json")).unwrap())
                .unwrap();
        (log, summary["state_noise"].as_f64())
    };
    let (plain, s0) = run("state_plain", 0.0);
    let (noisy, s1) = run("state_noisy", 1.0);
    assert_eq!((s0, s1), (Some(0.0), Some(1.0)));
    assert_eq!(plain.len(), 20);
    assert_ne!(
        plain[0], noisy[0],
        "the first batch's state was not perturbed"
    );
    assert!(plain.iter().zip(&noisy).all(|(a, b)| a != b));
}

/// `--init` starts from the previous package's weights: its first losses are those of a
/// trained network (a from-scratch run starts above 0.5).
#[test]
fn fine_tuning_starts_from_the_previous_package() {
    let (pkg, scratch) = act_package();
    let out = fixture().join("act_finetuned");
    let mut o = common::options(HeadKind::Act, &manifest(), &out, 20);
    o.init = Some(pkg.clone());
    o.lr = Some(1e-5);
    let r = train(&o, &|_| {}).unwrap();
    assert!(r.first_loss < 0.1, "fine-tuning starts at {}", r.first_loss);
    assert!(
        r.first_loss < 2.0 * scratch.final_loss + 0.02,
        "{} vs {}",
        r.first_loss,
        scratch.final_loss
    );
    assert!(Policy::load(&out, &LoadOptions::default()).is_ok());

    // A package of another head cannot seed this one.
    let mut o = common::options(HeadKind::Diffusion, &manifest(), &fixture().join("bad"), 20);
    o.init = Some(pkg.clone());
    let e = train(&o, &|_| {}).unwrap_err().to_string();
    assert!(e.contains("act package") && e.contains("diffusion"), "{e}");
}

/// `size` shapes the networks of a run from scratch: the package's `training/model.json`
/// records it, and the parameter count is the hand count of ACT at those sizes.
#[test]
fn network_sizes_shape_a_run_from_scratch() {
    let out = fixture().join("act_small");
    let mut o = common::options(HeadKind::Act, &manifest(), &out, 10);
    o.size = training::NetworkSize {
        width: 8,
        d_model: 32,
        ff: 64,
        layers: 1,
    };
    let r = train(&o, &|_| {}).unwrap();
    let arch: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("training/model.json")).unwrap()).unwrap();
    for (k, v) in [
        ("width", 8),
        ("d_model", 32),
        ("ff", 64),
        ("enc_layers", 1),
        ("dec_layers", 1),
    ] {
        assert_eq!(arch[k], v, "{k}");
    }
    // Backbone 3->8 (5x5), 8->16, 16->16, 16->64 (3x3), each with GroupNorm; the 1x1
    // projection 64->32; the state token 28->32; 2 camera embeddings and 40 queries of 32; an
    // encoder block (self-attention: 4 linear 32->32; 2 LayerNorms; feed-forward 32->64->32);
    // a decoder block (the same and a cross-attention with its LayerNorm); the final
    // LayerNorm and the head 32->14.
    let conv = |i: u64, o: u64, k: u64| i * o * k * k + o + 2 * o;
    let backbone = conv(3, 8, 5) + conv(8, 16, 3) + conv(16, 16, 3) + conv(16, 64, 3);
    let lin = |i: u64, o: u64| i * o + o;
    let attn = 4 * lin(32, 32);
    let enc = attn + 2 * 64 + lin(32, 64) + lin(64, 32);
    let dec = enc + attn + 64;
    let want =
        backbone + lin(64, 32) + lin(28, 32) + 2 * 32 + 40 * 32 + enc + dec + 64 + lin(32, 14);
    assert_eq!(r.parameters, want);
    assert!(Policy::load(&out, &LoadOptions::default()).is_ok());
    // Sizes the networks cannot take are refused before any training.
    let mut o = common::options(
        HeadKind::Act,
        &manifest(),
        &fixture().join("act_bad_size"),
        10,
    );
    o.size.width = 12;
    let e = train(&o, &|_| {}).unwrap_err().to_string();
    assert!(e.contains("backbone width 12"), "{e}");
    o.size.width = 16;
    o.size.layers = 0;
    let e = train(&o, &|_| {}).unwrap_err().to_string();
    assert!(e.contains("blocks 0/0"), "{e}");
}

#[test]
fn bad_inputs_are_refused_with_the_culprit_named() {
    // An existing output without --force.
    let existing = fixture().join("existing");
    std::fs::create_dir_all(&existing).unwrap();
    let o = common::options(HeadKind::Act, &manifest(), &existing, 10);
    let e = train(&o, &|_| {}).unwrap_err().to_string();
    assert!(e.contains("--force"), "{e}");
    // A manifest naming a recording that is gone.
    let mut m = Manifest::load(&manifest()).unwrap();
    m.trajectories[1].path = PathBuf::from("nowhere/run-000001.mcap");
    let bad = fixture().join("bad_manifest.json");
    std::fs::write(&bad, m.to_json()).unwrap();
    let o = common::options(HeadKind::Act, &bad, &fixture().join("never"), 10);
    let e = train(&o, &|_| {}).unwrap_err();
    assert!(matches!(e, TrainError::Data(_)), "{e:?}");
    assert!(e.to_string().contains("nowhere/run-000001.mcap"), "{e}");
    // A state noise that is no standard deviation, named before anything runs.
    for bad in [-0.1, f64::NAN, f64::INFINITY] {
        let mut o = common::options(HeadKind::Act, &manifest(), &fixture().join("noisy"), 10);
        o.state_noise = bad;
        let e = train(&o, &|_| {}).unwrap_err().to_string();
        assert!(e.contains("state noise"), "{e}");
        assert!(!fixture().join("noisy").exists());
    }
    // A Python that does not exist.
    let mut o = common::options(HeadKind::Act, &manifest(), &fixture().join("nopython"), 10);
    o.python = PathBuf::from("/nonexistent/python3");
    let e = train(&o, &|_| {}).unwrap_err().to_string();
    assert!(e.contains("/nonexistent/python3"), "{e}");
    assert!(!fixture().join("nopython").exists());
}

/// The pretrained backbone exactly as `train_policy.py` defines it, with the ImageNet weights
/// of the wheel and the normalisation the packages declare, classifies scikit-image's bundled
/// photos as ImageNet labels them (the independent expectation: `chelsea` is a cat, classes
/// 281-285; `coffee` a cup of espresso, 967).
#[test]
fn the_pretrained_backbone_classifies_photos_as_imagenet_labels_them() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("train_policy.py"), training::run::SCRIPT).unwrap();
    let (mean, std) = Backbone::EfficientnetLite0.normalization();
    let code = format!(
        r#"
import sys, torch, torch.nn.functional as F, skimage.data
sys.path.insert(0, sys.argv[1])
import train_policy as tp
torch.set_num_threads(1)
m = tp.load_lite0().eval()
mean = torch.tensor({mean:?}).reshape(3, 1, 1)
std = torch.tensor({std:?}).reshape(3, 1, 1)
for name in ["chelsea", "coffee"]:
    x = torch.tensor(getattr(skimage.data, name)()).permute(2, 0, 1)[None].float() / 255
    x = F.interpolate(x, size=(224, 224), mode="bilinear", antialias=True, align_corners=False)
    with torch.no_grad():
        p = m((x - mean) / std).softmax(-1)[0]
    print(name, int(p.argmax()), float(p.max()))
"#
    );
    let python = common::options(HeadKind::Act, &manifest(), dir.path(), 1).python;
    let out = std::process::Command::new(&python)
        .arg("-c")
        .arg(&code)
        .arg(dir.path())
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let top: Vec<(String, u32, f64)> = text
        .lines()
        .map(|l| {
            let v: Vec<&str> = l.split_whitespace().collect();
            (
                v[0].to_string(),
                v[1].parse().unwrap(),
                v[2].parse().unwrap(),
            )
        })
        .collect();
    println!("{top:?}");
    assert_eq!(top.len(), 2);
    assert!((281..=285).contains(&top[0].1), "chelsea: {:?}", top[0]);
    assert!(top[0].2 > 0.5, "chelsea: {:?}", top[0]);
    assert_eq!(top[1].1, 967, "coffee: {:?}", top[1]);
    assert!(top[1].2 > 0.5, "coffee: {:?}", top[1]);
}

/// `--backbone efficientnet-lite0`: the backbone is frozen (only the transformer's values are
/// counted and trained), its maps are computed once per recording into the cache beside it
/// and read back by the next run, a damaged cache file is refused with its path named and the
/// maps computed again, the package declares ImageNet's normalisation and 1280-dim embeddings,
/// every package fine-tuned from it keeps the same frozen-encoder key, and the memory's cached
/// re-encoding equals the package's own encoding of the recording.
#[test]
fn a_frozen_pretrained_backbone_trains_the_head_on_cached_maps() {
    use std::sync::Mutex;
    let run = |out: &Path, init: Option<&Path>| {
        let mut o = common::options(HeadKind::Act, &manifest(), out, 30);
        o.backbone = Backbone::EfficientnetLite0;
        o.image = (32, 48);
        o.size.d_model = 32;
        o.size.ff = 64;
        o.size.layers = 1;
        o.init = init.map(Path::to_path_buf);
        let events = Mutex::new(Vec::new());
        let r = train(&o, &|e| events.lock().unwrap().push(e.clone())).unwrap();
        (r, events.into_inner().unwrap())
    };
    let features = |ev: &[training::Event]| {
        ev.iter()
            .rev()
            .find_map(|e| match e {
                training::Event::Features {
                    done,
                    total,
                    cached,
                } => Some((*done, *total, *cached)),
                _ => None,
            })
            .expect("a features event")
    };
    let first = fixture().join("act_lite0");
    let (r, ev) = run(&first, None);
    let (done, total, cached) = features(&ev);
    assert_eq!((done, total, cached), (r.rows, r.rows, 0), "{ev:?}");
    // The transformer alone: EfficientNet-Lite0 without its classifier has 3.4 M values.
    assert!(r.parameters < 200_000, "{} trainable values", r.parameters);
    let arch: serde_json::Value =
        serde_json::from_slice(&std::fs::read(first.join("training/model.json")).unwrap()).unwrap();
    assert_eq!(arch["backbone"], "efficientnet_lite0");
    assert_eq!(arch["embedding_dim"], 1280);
    let toml = std::fs::read_to_string(first.join("policy.toml")).unwrap();
    assert!(toml.contains("0.485") && toml.contains("0.229"), "{toml}");
    let cache_dir = fixture().join("demos/.features");
    let caches: Vec<PathBuf> = std::fs::read_dir(&cache_dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    assert_eq!(
        caches.len(),
        2,
        "one cache file per demonstration: {caches:?}"
    );

    // Fine-tuned from it: every map from the cache, and the same encoder.
    let second = fixture().join("act_lite0_ft");
    let (r2, ev) = run(&second, Some(&first));
    assert_eq!(features(&ev), (r2.rows, r2.rows, r2.rows), "{ev:?}");
    let key = training::run::encoder_key(&first)
        .unwrap()
        .expect("a frozen encoder");
    assert_eq!(
        training::run::encoder_key(&second).unwrap().as_deref(),
        Some(&*key)
    );

    // A damaged cache file is refused, named, and computed again.
    std::fs::write(&caches[0], b"not a safetensors file").unwrap();
    let third = fixture().join("act_lite0_damaged");
    let (r3, ev) = run(&third, Some(&first));
    let (_, total, cached) = features(&ev);
    assert!(cached < total, "{ev:?}");
    let name = caches[0].display().to_string();
    assert!(
        ev.iter()
            .any(|e| matches!(e, training::Event::Warning(m) if m.contains(&name))),
        "{ev:?}"
    );
    assert_eq!(r3.rows, r2.rows);

    // The memory's cached encoding is the package's own, and is read back.
    let demo = fixture().join("demos/run-000000.mcap");
    let rec = Recording::open(&demo).unwrap();
    let mut policy = Policy::load(&first, &LoadOptions::default()).unwrap();
    let cams = policy.config().cameras.clone();
    use runtime::recording::encode::{cache_path, encode, encode_cached, Keep};
    let direct = encode(&rec, &mut policy, &cams, Keep::Memory).unwrap();
    assert_eq!(direct.dim, 1280);
    assert!(
        direct.embeddings.iter().all(|v| (0.0..=6.0).contains(v)),
        "pooled ReLU6"
    );
    let path = cache_path(&rec, &key).unwrap();
    let _ = std::fs::remove_file(&path);
    let a = encode_cached(&rec, &mut policy, &cams, &key).unwrap();
    assert!(path.is_file());
    let b = encode_cached(&rec, &mut policy, &cams, &key).unwrap();
    for t in [&a, &b] {
        assert_eq!(t.embeddings, direct.embeddings);
        assert_eq!(t.actions, direct.actions);
        assert_eq!(t.name, direct.name);
    }
    // A small CNN package has no frozen encoder.
    assert_eq!(training::run::encoder_key(&act_package().0).unwrap(), None);
}

/// `--keypoints K` (ACT over the pretrained backbone): K spatial-softmax keypoints per view
/// over stage 5's stride-16 map, one more token per view. Its trainable values are the
/// package's without keypoints plus exactly the keypoint layers' (by hand below); the stride-16
/// maps are cached in their own file per recording beside the stride-32 ones (the tokens'),
/// with the map's shape and stride in it, and read back by the next run; the package loads and
/// proposes; the other heads refuse the option. `act_keypoints_per_view` gives each camera
/// its own keypoint layers (counted by hand too) and reads the same cache.
#[test]
fn act_keypoints_read_the_stride_16_map_cached_beside_the_tokens() {
    use std::sync::Mutex;
    let dir = tempfile::tempdir().unwrap();
    let manifest = common::manifest(dir.path());
    let run = |out: &Path, keypoints: usize, per_view: bool| {
        let mut o = common::options(HeadKind::Act, &manifest, out, 20);
        o.backbone = Backbone::EfficientnetLite0;
        o.image = (32, 48);
        o.size.d_model = 32;
        o.size.ff = 64;
        o.size.layers = 1;
        o.act_keypoints = keypoints;
        o.act_keypoints_per_view = per_view;
        let events = Mutex::new(Vec::new());
        let r = train(&o, &|e| events.lock().unwrap().push(e.clone())).unwrap();
        (r, events.into_inner().unwrap())
    };
    let cached = |ev: &[training::Event]| {
        ev.iter()
            .rev()
            .find_map(|e| match e {
                training::Event::Features { total, cached, .. } => Some((*total, *cached)),
                _ => None,
            })
            .expect("a features event")
    };
    let (plain, _) = run(&dir.path().join("plain"), 0, false);
    let (with, ev) = run(&dir.path().join("kp"), 4, false);
    // The stride-32 maps came from the plain run's cache, the stride-16 ones did not exist.
    assert_eq!(cached(&ev), (with.rows, 0), "{ev:?}");
    // SpatialSoftmax's 1x1 convolution 112 -> 4 (448 + 4) and the token's linear 8 -> 32
    // (256 + 32).
    assert_eq!(with.parameters, plain.parameters + 448 + 4 + 256 + 32);
    let arch: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("kp/training/model.json")).unwrap())
            .unwrap();
    assert_eq!(arch["act_keypoints"], 4);
    // One stride-16 cache per demonstration beside its stride-32 one: stage 5's 112 channels
    // at ceil(32/16) x ceil(48/16) cells, for each of the recording's rows and cameras.
    let features = dir.path().join("demos/.features");
    let mut names: Vec<String> = std::fs::read_dir(&features)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert_eq!(
        names,
        [
            "run-000000.mcap.efficientnet-lite0-s16.32x48.safetensors",
            "run-000000.mcap.efficientnet-lite0-s32.32x48.safetensors",
            "run-000001.mcap.efficientnet-lite0-s16.32x48.safetensors",
            "run-000001.mcap.efficientnet-lite0-s32.32x48.safetensors",
        ]
    );
    let bytes = std::fs::read(features.join(&names[0])).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let meta = meta.metadata().as_ref().unwrap();
    assert_eq!(meta["outputs"], "tokens@stride16,pooled");
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let shape = st.tensor("tokens").unwrap().shape().to_vec();
    // (The synthetic recordings have two cameras.)
    let c = arch["cameras"].as_u64().unwrap() as usize;
    assert_eq!(c, 2);
    assert_eq!(shape[1..], [c, 112, 2, 3]);
    assert_eq!(st.tensor("pooled").unwrap().shape()[1..], [c, 1280]);
    // A second run, each camera with its own keypoint layers, reads every map back.
    let (again, ev) = run(&dir.path().join("kp2"), 4, true);
    assert_eq!(cached(&ev), (again.rows, again.rows), "{ev:?}");
    assert_eq!(
        again.parameters,
        plain.parameters + c as u64 * (448 + 4 + 256 + 32)
    );
    let arch2: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("kp2/training/model.json")).unwrap())
            .unwrap();
    assert_eq!(arch2["act_keypoints_per_view"], true);
    assert!(arch.get("act_keypoints_per_view").is_none(), "{arch}");
    // The package loads (its probe runs the exported network, ONNX against TorchScript when
    // it was written), and its embeddings are the frozen backbone's: the plain package's, to
    // the value, with the same encoder key.
    use runtime::recording::encode::{encode, Keep};
    let rec = Recording::open(&dir.path().join("demos/run-000000.mcap")).unwrap();
    let embed = |pkg: &str| {
        let mut policy = Policy::load(&dir.path().join(pkg), &LoadOptions::default()).unwrap();
        let cams = policy.config().cameras.clone();
        encode(&rec, &mut policy, &cams, Keep::Memory).unwrap()
    };
    let (a, b) = (embed("plain"), embed("kp"));
    assert_eq!((a.dim, b.dim), (1280, 1280));
    assert_eq!(a.embeddings, b.embeddings);
    assert_eq!(a.embeddings, embed("kp2").embeddings);
    assert_eq!(
        training::run::encoder_key(&dir.path().join("plain")).unwrap(),
        training::run::encoder_key(&dir.path().join("kp")).unwrap()
    );
    // Keypoints are ACT's over the pretrained backbone only.
    let mut o = common::options(HeadKind::Diffusion, &manifest, &dir.path().join("dp"), 2);
    o.backbone = Backbone::EfficientnetLite0;
    o.act_keypoints = 4;
    let e = train(&o, &|_| {}).unwrap_err().to_string();
    assert!(e.contains("ACT keypoints"), "{e}");
    // Keypoints per view need keypoints.
    let mut o = common::options(HeadKind::Act, &manifest, &dir.path().join("pv"), 2);
    o.backbone = Backbone::EfficientnetLite0;
    o.act_keypoints_per_view = true;
    let e = train(&o, &|_| {}).unwrap_err().to_string();
    assert!(e.contains("keypoints per view"), "{e}");
}
