//! Conformance of every head on every runtime against an independent reference
//! (scripts/reference.py: onnxruntime's Python API or torch.jit step by step, diffusers'
//! DDPM/DDIM schedulers, numpy integrators), plus every validation error of package loading.

mod fixtures;

use std::path::Path;

use fixtures::*;
use policy_adapters::io::{read_observation, read_observations, write_proposal, PixelBuf};
use policy_adapters::{LoadOptions, Policy, PolicyAdapter, PolicyError, RuntimeKind};

fn runtimes() -> Vec<RuntimeKind> {
    let mut r = vec![RuntimeKind::Ort];
    if cfg!(feature = "tch") {
        r.push(RuntimeKind::Tch);
    }
    r
}

fn opts(runtime: RuntimeKind) -> LoadOptions {
    LoadOptions {
        runtime: Some(runtime),
        threads: Some(1),
        ..LoadOptions::default()
    }
}

/// One conformance case: a package text and the observation it sees.
struct Case {
    name: &'static str,
    toml: String,
    obs_hw: (usize, usize),
    f32_pixels: bool,
}

fn cases() -> Vec<Case> {
    let dp = |scheduler: &str, extra: &str| {
        format!(
            "{}{}\n[sampler]\nscheduler = \"{scheduler}\"\ncond_dim = {K}\nseed = 11\n{extra}",
            common("diffusion", "bilinear", "rgb"),
            iterative_networks("denoiser", "denoiser")
        )
    };
    let fm = |integrator: &str, steps: usize, extra: &str| {
        format!(
            "{}{}\n[sampler]\nintegrator = \"{integrator}\"\nnum_steps = {steps}\ncond_dim = {K}\nseed = 5\n{extra}",
            common("flow_matching", "bilinear", "rgb"),
            iterative_networks("velocity", "velocity")
        )
    };
    vec![
        Case {
            name: "act, u8 images resized bilinear, bgr",
            toml: common("act", "bilinear", "bgr") + &act_networks("act"),
            obs_hw: (12, 15),
            f32_pixels: false,
        },
        Case {
            name: "act, f32 images resized nearest, offset chunk",
            toml: (common("act", "nearest", "rgb") + &act_networks("act"))
                .replace("dim = 4\n", "dim = 4\noffset = 1\nsteps = 4\n"),
            obs_hw: (5, 23),
            f32_pixels: true,
        },
        Case {
            name: "diffusion ddpm squaredcos_cap_v2 epsilon clipped, 100 steps",
            toml: dp("ddpm", ""),
            obs_hw: (IMG_H, IMG_W),
            f32_pixels: false,
        },
        Case {
            name: "diffusion ddpm linear sample-prediction fixed_large unclipped, 20 steps",
            toml: dp(
                "ddpm",
                "beta_schedule = \"linear\"\nprediction_type = \"sample\"\nvariance_type = \"fixed_large\"\nclip_sample = false\nnum_inference_steps = 20\n",
            ),
            obs_hw: (IMG_H, IMG_W),
            f32_pixels: false,
        },
        Case {
            name: "diffusion ddpm sigmoid v-prediction trailing, 7 steps",
            toml: dp(
                "ddpm",
                "beta_schedule = \"sigmoid\"\nprediction_type = \"v_prediction\"\ntimestep_spacing = \"trailing\"\nnum_inference_steps = 7\nclip_sample_range = 1.5\n",
            ),
            obs_hw: (IMG_H, IMG_W),
            f32_pixels: false,
        },
        Case {
            name: "diffusion ddim squaredcos_cap_v2 eta 0, 10 steps",
            toml: dp("ddim", "num_inference_steps = 10\n"),
            obs_hw: (IMG_H, IMG_W),
            f32_pixels: false,
        },
        Case {
            name: "diffusion ddim scaled_linear eta 0.5, alpha_bar_0 final, offset 1, 8 steps",
            toml: dp(
                "ddim",
                "beta_schedule = \"scaled_linear\"\neta = 0.5\nset_alpha_to_one = false\nsteps_offset = 1\nnum_inference_steps = 8\nbeta_end = 0.012\nbeta_start = 0.00085\n",
            ),
            obs_hw: (IMG_H, IMG_W),
            f32_pixels: false,
        },
        Case {
            name: "diffusion ddim linspace, f32 timestep, 5 steps",
            toml: dp("ddim", "timestep_spacing = \"linspace\"\ntimestep_dtype = \"f32\"\nnum_inference_steps = 5\n")
                .replace("denoiser.onnx", "denoiser_ft.onnx")
                .replace("denoiser.pt", "denoiser_ft.pt"),
            obs_hw: (IMG_H, IMG_W),
            f32_pixels: false,
        },
        Case {
            name: "flow matching euler, 10 steps",
            toml: fm("euler", 10, ""),
            obs_hw: (IMG_H, IMG_W),
            f32_pixels: false,
        },
        Case {
            name: "flow matching midpoint, 4 steps",
            toml: fm("midpoint", 4, ""),
            obs_hw: (IMG_H, IMG_W),
            f32_pixels: false,
        },
        Case {
            name: "flow matching heun, 3 steps, time scale 1000",
            toml: fm("heun", 3, "time_scale = 1000.0\n"),
            obs_hw: (IMG_H, IMG_W),
            f32_pixels: false,
        },
    ]
}

#[test]
fn every_head_on_every_runtime_matches_the_independent_reference() {
    let work = tempfile::tempdir().unwrap();
    let mut jobs = Vec::new();
    let mut checks = Vec::new();
    for (ci, case) in cases().iter().enumerate() {
        let pkg = package(&case.toml);
        let pkg_path = work.path().join(format!("pkg{ci}"));
        std::fs::rename(pkg.path(), &pkg_path).unwrap_or_else(|_| {
            std::fs::create_dir_all(&pkg_path).unwrap();
            std::fs::copy(pkg.path().join("policy.toml"), pkg_path.join("policy.toml")).unwrap();
        });
        let obs_path = work.path().join(format!("obs{ci}.safetensors"));
        write_observation(
            &obs_path,
            case.obs_hw.0,
            case.obs_hw.1,
            case.f32_pixels,
            100 + ci as u64,
        );
        let seed = if case.toml.contains("seed = 11") {
            11
        } else {
            5
        };
        let noise_path = work.path().join(format!("noise{ci}.safetensors"));
        write_noise(&noise_path, seed, 101);
        let obs = read_observation(&obs_path).unwrap();
        for rt in runtimes() {
            let mut policy = Policy::load(&pkg_path, &opts(rt))
                .unwrap_or_else(|e| panic!("{}: {rt}: load failed: {e}", case.name));
            let proposal = policy.propose(&obs.view()).unwrap();
            let ours = work.path().join(format!("ours{ci}_{rt}.safetensors"));
            write_proposal(&ours, proposal).unwrap();
            let theirs = work.path().join(format!("ref{ci}_{rt}.safetensors"));
            jobs.push(serde_json::json!({
                "package": pkg_path, "runtime": rt.name(), "observation": obs_path,
                "noise": noise_path, "out": theirs,
            }));
            checks.push((case.name, rt, ours, theirs));
        }
    }
    let jobs_path = work.path().join("jobs.json");
    std::fs::write(&jobs_path, serde_json::to_string(&jobs).unwrap()).unwrap();
    run_script("reference.py", &["--jobs", jobs_path.to_str().unwrap()]);
    let mut failures = Vec::new();
    for (name, rt, ours, theirs) in &checks {
        for (tensor, atol, rtol) in [("embeddings", 1e-5, 1e-5), ("actions", 2e-4, 2e-4)] {
            let (s1, a) = read_f32(ours, tensor);
            let (s2, b) = read_f32(theirs, tensor);
            assert_eq!(s1, s2, "{name} {rt} {tensor} shape");
            let w = worst(&a, &b, atol, rtol);
            let spread = b.iter().fold(0.0f32, |m, v| m.max(v.abs()));
            eprintln!("{name} [{rt}] {tensor}: {w:.3} of tolerance, max |ref| {spread:.3}");
            if w > 1.0 {
                failures.push(format!(
                    "{name} [{rt}] {tensor}: off by {w:.2}x tolerance\n ours {a:?}\n ref  {b:?}"
                ));
            }
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

/// `n_obs_steps = 2`: each proposal sees the previous observation and this one (the first after
/// loading or `reset` sees this one twice), checked against the reference given the same
/// sequence, on every runtime.
#[test]
fn observation_history_feeds_the_last_n_observations() {
    let work = tempfile::tempdir().unwrap();
    let toml = format!(
        "{}{}\n[sampler]\nscheduler = \"ddim\"\ncond_dim = {K}\nnum_inference_steps = 6\nseed = 11\n",
        common("diffusion", "bilinear", "rgb").replace("[observation]\n", "[observation]\nn_obs_steps = 2\n"),
        iterative_networks("denoiser", "denoiser")
            .replace("encoder.onnx", "encoder_h2.onnx")
            .replace("encoder.pt", "encoder_h2.pt"),
    );
    let pkg = package(&toml);
    let obs_paths: Vec<_> = (0..3)
        .map(|i| {
            let p = work.path().join(format!("obs{i}.safetensors"));
            write_observation(&p, 12, 15, false, 700 + i);
            p
        })
        .collect();
    let noise_path = work.path().join("noise.safetensors");
    write_noise(&noise_path, 11, 8);
    let mut jobs = Vec::new();
    let mut checks = Vec::new();
    for rt in runtimes() {
        let mut policy = Policy::load(pkg.path(), &opts(rt)).unwrap();
        // Three proposals in a row, then a reset and the first observation again.
        let sequence: Vec<(usize, &[std::path::PathBuf])> = vec![
            (0, &obs_paths[..0]),
            (1, &obs_paths[..1]),
            (2, &obs_paths[..2]),
            (0, &obs_paths[..0]),
        ];
        for (k, (i, previous)) in sequence.into_iter().enumerate() {
            if k == 3 {
                policy.reset();
            }
            let obs = read_observation(&obs_paths[i]).unwrap();
            policy.reseed(Some(11));
            let ours = work.path().join(format!("ours{k}_{rt}.safetensors"));
            write_proposal(&ours, policy.propose(&obs.view()).unwrap()).unwrap();
            let theirs = work.path().join(format!("ref{k}_{rt}.safetensors"));
            jobs.push(serde_json::json!({
                "package": pkg.path(), "runtime": rt.name(), "observation": obs_paths[i],
                "previous": previous, "noise": noise_path, "out": theirs,
            }));
            checks.push((k, rt, ours, theirs));
        }
    }
    let jobs_path = work.path().join("jobs.json");
    std::fs::write(&jobs_path, serde_json::to_string(&jobs).unwrap()).unwrap();
    run_script("reference.py", &["--jobs", jobs_path.to_str().unwrap()]);
    for (k, rt, ours, theirs) in &checks {
        for (tensor, atol, rtol) in [("embeddings", 1e-5, 1e-5), ("actions", 2e-4, 2e-4)] {
            let (_, a) = read_f32(ours, tensor);
            let (_, b) = read_f32(theirs, tensor);
            let w = worst(&a, &b, atol, rtol);
            assert!(
                w <= 1.0,
                "proposal {k} [{rt}] {tensor}: off by {w:.2}x tolerance\n ours {a:?}\n ref  {b:?}"
            );
        }
    }
    // The history matters: the second proposal differs from the first although both reseed.
    let (_, first) = read_f32(&checks[0].2, "actions");
    let (_, second) = read_f32(&checks[1].2, "actions");
    assert!(
        worst(&first, &second, 1e-4, 0.0) > 1.0,
        "history had no effect"
    );
    // And `reset` forgets it: the first observation after the reset gives exactly the first
    // proposal (without the reset it would be seen after the third observation).
    let (_, after_reset) = read_f32(&checks[3].2, "actions");
    assert_eq!(first, after_reset, "reset kept the history");
}

fn load_err(toml: &str, rt: RuntimeKind) -> PolicyError {
    let dir = package(toml);
    match Policy::load(dir.path(), &opts(rt)) {
        Ok(_) => panic!("loaded a broken package:\n{toml}"),
        Err(e) => e,
    }
}

fn act_toml() -> String {
    common("act", "bilinear", "rgb") + &act_networks("act")
}

fn dp_toml(extra: &str) -> String {
    format!(
        "{}{}\n[sampler]\nscheduler = \"ddim\"\ncond_dim = {K}\nnum_inference_steps = 4\n{extra}",
        common("diffusion", "bilinear", "rgb"),
        iterative_networks("denoiser", "denoiser")
    )
}

#[test]
fn package_description_errors_name_the_field() {
    let rt = RuntimeKind::Ort;
    let missing = tempfile::tempdir().unwrap();
    let e = Policy::load(missing.path(), &opts(rt)).unwrap_err();
    assert!(
        matches!(&e, PolicyError::Io { path, .. } if path.ends_with("policy.toml")),
        "{e}"
    );

    let e = load_err("format_version = 1\nhead = [", rt);
    assert!(matches!(e, PolicyError::PackageSyntax { .. }), "{e}");

    let e = load_err(
        &act_toml().replace("[embedding]", "[embedding]\ndimm = 3"),
        rt,
    );
    assert!(
        matches!(&e, PolicyError::PackageSyntax { message, .. } if message.contains("dimm")),
        "{e}"
    );

    let cases: Vec<(String, &str)> = vec![
        (
            act_toml().replace("format_version = 1", "format_version = 2"),
            "format_version",
        ),
        (
            act_toml().replace("std = [0.229, 0.224, 0.225]", "std = [0.229, 0.0, 0.225]"),
            "observation.image.std",
        ),
        (
            act_toml().replace("[observation]\n", "[observation]\nn_obs_steps = 0\n"),
            "observation.n_obs_steps",
        ),
        (
            act_toml().replace("mean = [0.485, 0.456, 0.406]", "mean = [0.485, 0.456]"),
            "observation.image.mean",
        ),
        (
            act_toml().replace("state_indices = [0,", "state_indices = [28,"),
            "observation.state_indices",
        ),
        (
            act_toml().replace("state_indices = [0,", "state_indices = [2,"),
            "observation.state_indices",
        ),
        (
            act_toml().replace("cameras = [\"top\", \"wrist\"]", "cameras = []"),
            "observation.cameras",
        ),
        (
            act_toml().replace(
                "mode = \"mean_std\"\nmean = [-0.5",
                "mode = \"mean_std\"\nmean = [-0.5, 1.0",
            ),
            "observation.state_normalization",
        ),
        (
            act_toml().replace("min = [-1.0", "min = [9.0"),
            "action.normalization",
        ),
        (
            act_toml().replace("dim = 4\n", "dim = 4\noffset = 6\n"),
            "action.offset",
        ),
        (act_toml().replace("horizon = 6", "horizon = 0"), "action"),
        (
            act_toml().replace(
                "[networks.policy]",
                "[runtime]\ndevice = \"tpu\"\n\n[networks.policy]",
            ),
            "runtime.device",
        ),
        (act_toml() + "\n[sampler]\nsteps = 3\n", "sampler"),
        (
            act_toml().replace(
                "outputs = { actions = \"action\" }",
                "outputs = { action = \"action\" }",
            ),
            "networks.policy.outputs.action",
        ),
        (
            dp_toml("num_inference_steps = 400\n").replace("num_inference_steps = 4\n", ""),
            "sampler.num_inference_steps",
        ),
        (
            dp_toml("").replace("scheduler = \"ddim\"", "scheduler = \"ddpm\"") + "eta = 0.3\n",
            "sampler.eta",
        ),
        (
            dp_toml("").replace("scheduler = \"ddim\"", "scheduler = \"dpm\""),
            "sampler",
        ),
        (
            dp_toml("steps_offset = 80\n")
                .replace("num_inference_steps = 4", "num_inference_steps = 2"),
            "sampler.steps_offset",
        ),
    ];
    for (toml, field) in cases {
        let e = load_err(&toml, rt);
        match &e {
            PolicyError::InvalidField { field: f, .. } => assert_eq!(f, field, "{e}"),
            other => panic!("expected an error on `{field}`, got: {other}"),
        }
    }

    let e = load_err(&act_toml().replace("head = \"act\"", "head = \"bet\""), rt);
    assert!(
        matches!(&e, PolicyError::UnknownHead { head, known, .. } if head == "bet" && known.contains("flow_matching")),
        "{e}"
    );
}

#[test]
fn network_errors_name_the_network_and_tensor() {
    for rt in runtimes() {
        // A network the head needs is missing; one it does not use is present.
        let e = load_err(
            &act_toml().replace("[networks.policy]", "[networks.poliy]"),
            rt,
        );
        assert!(
            matches!(&e, PolicyError::NetworkSet { problem: "needs", network, .. } if network == "policy"),
            "{e}"
        );
        let e = load_err(
            &(act_toml() + &format!("\n[networks.extra]\nonnx = \"{}\"\n", model("encoder.onnx"))),
            rt,
        );
        assert!(
            matches!(&e, PolicyError::NetworkSet { problem: "does not use", network, .. } if network == "extra"),
            "{e}"
        );

        // A model file that does not exist, or is not a model.
        let e = load_err(
            &act_toml()
                .replace("act.onnx", "nope.onnx")
                .replace("act.pt", "nope.pt"),
            rt,
        );
        assert!(
            matches!(&e, PolicyError::MissingModelFile { network, .. } if network == "policy"),
            "{e}"
        );
        let e = load_err(
            &act_toml()
                .replace("act.onnx", "garbage.onnx")
                .replace("act.pt", "garbage.pt"),
            rt,
        );
        assert!(
            matches!(&e, PolicyError::Runtime { network, .. } if network == "policy"),
            "{e}"
        );

        // The package's horizon disagrees with the model's output shape.
        let e = load_err(&act_toml().replace("horizon = 6", "horizon = 5"), rt);
        assert!(
            matches!(&e, PolicyError::TensorShape { network, tensor, .. } if network == "policy" && tensor == "action"),
            "{rt}: {e}"
        );

        // NaN out of the network.
        let e = load_err(
            &(common("act", "bilinear", "rgb") + &act_networks("act_nan")),
            rt,
        );
        assert!(
            matches!(&e, PolicyError::NonFiniteOutput { network, tensor, .. } if network == "policy" && tensor == "action"),
            "{rt}: {e}"
        );
    }

    // ONNX declares names, types and shapes, so these are caught before any run.
    let rt = RuntimeKind::Ort;
    let e = load_err(
        &act_toml().replace("state = \"observation.state\"", "state = \"obs.state\""),
        rt,
    );
    assert!(
        matches!(&e, PolicyError::TensorName { tensor, available, direction: "input", .. } if tensor == "obs.state" && available.contains("observation.state")),
        "{e}"
    );
    let e = load_err(
        &act_toml().replace(
            "outputs = { actions = \"action\" }",
            "outputs = { actions = \"actions\" }",
        ),
        rt,
    );
    assert!(
        matches!(&e, PolicyError::TensorName { tensor, direction: "output", .. } if tensor == "actions"),
        "{e}"
    );
    let e = load_err(&act_toml().replace("width = 10", "width = 11"), rt);
    assert!(
        matches!(&e, PolicyError::TensorShape { tensor, direction: "input", .. } if tensor == "observation.images"),
        "{e}"
    );
    let e = load_err(&dp_toml("timestep_dtype = \"f32\"\n"), rt);
    assert!(
        matches!(&e, PolicyError::TensorType { tensor, expected, found, .. } if tensor == "timestep" && expected == "f32" && found.contains("64")),
        "{e}"
    );
}

#[test]
fn observation_errors_are_reported_not_panicked() {
    let dir = package(&act_toml());
    let mut policy = Policy::load(dir.path(), &opts(RuntimeKind::Ort)).unwrap();
    let px = vec![0u8; C * 3 * 9 * 9];
    let state = [0.0f32; 28];
    let good = policy_adapters::Observation {
        cameras: C,
        height: 9,
        width: 9,
        pixels: policy_adapters::Pixels::U8(&px),
        state: &state,
    };
    policy.propose(&good).unwrap();
    let short = [0.0f32; 14];
    let mut nan_state = state;
    nan_state[3] = f32::NAN;
    let nan_px = vec![f32::NAN; C * 3 * 9 * 9];
    for (obs, what) in [
        (
            policy_adapters::Observation { cameras: 3, ..good },
            "camera",
        ),
        (
            policy_adapters::Observation {
                state: &short,
                ..good
            },
            "state has 14",
        ),
        (
            policy_adapters::Observation {
                state: &nan_state,
                ..good
            },
            "state[3]",
        ),
        (
            policy_adapters::Observation { height: 8, ..good },
            "pixel values",
        ),
        (
            policy_adapters::Observation {
                pixels: policy_adapters::Pixels::F32(&nan_px),
                ..good
            },
            "not finite",
        ),
    ] {
        match policy.propose(&obs) {
            Err(PolicyError::Observation { reason }) => assert!(reason.contains(what), "{reason}"),
            other => panic!("expected an observation error about {what}, got {other:?}"),
        }
    }
}

#[test]
fn sampling_is_seeded_and_reseeding_replays() {
    for toml in [
        dp_toml(""),
        format!(
            "{}{}\n[sampler]\nintegrator = \"euler\"\nnum_steps = 3\ncond_dim = {K}\n",
            common("flow_matching", "bilinear", "rgb"),
            iterative_networks("velocity", "velocity")
        ),
    ] {
        let dir = package(&toml.replace("scheduler = \"ddim\"", "scheduler = \"ddim\"\neta = 1.0"));
        for rt in runtimes() {
            let mut p = Policy::load(dir.path(), &opts(rt)).unwrap();
            let obs_path = dir.path().join("obs.safetensors");
            write_observation(&obs_path, IMG_H, IMG_W, false, 3);
            let obs = read_observation(&obs_path).unwrap();
            let first = p.propose(&obs.view()).unwrap().clone();
            let second = p.propose(&obs.view()).unwrap().clone();
            assert_ne!(
                first.actions(),
                second.actions(),
                "the noise stream must advance"
            );
            assert_eq!(first.embeddings(), second.embeddings());
            p.reset();
            p.reseed(None);
            assert_eq!(p.propose(&obs.view()).unwrap().actions(), first.actions());
            p.reseed(Some(99));
            assert_ne!(p.propose(&obs.view()).unwrap().actions(), first.actions());
            // Per episode: the stream of episode 7 is the same whatever ran before it, and
            // differs from episode 8's and from the plain stream.
            p.reseed_episode(7);
            let ep7 = p.propose(&obs.view()).unwrap().clone();
            p.propose(&obs.view()).unwrap();
            p.reseed_episode(8);
            let ep8 = p.propose(&obs.view()).unwrap().clone();
            let mut fresh = Policy::load(dir.path(), &opts(rt)).unwrap();
            fresh.reseed_episode(7);
            assert_eq!(fresh.propose(&obs.view()).unwrap().actions(), ep7.actions());
            assert_ne!(ep7.actions(), ep8.actions());
            assert_ne!(ep7.actions(), first.actions());
        }
    }
}

#[test]
fn proposal_files_round_trip() {
    let dir = package(&act_toml());
    let mut p = Policy::load(dir.path(), &opts(RuntimeKind::Ort)).unwrap();
    let obs_path = dir.path().join("obs.safetensors");
    write_observation(&obs_path, 16, 20, false, 1);
    let obs = read_observation(&obs_path).unwrap();
    let out = dir.path().join("out.safetensors");
    let prop = p.propose(&obs.view()).unwrap().clone();
    write_proposal(&out, &prop).unwrap();
    assert_eq!(
        read_f32(&out, "actions"),
        (vec![H, A], prop.actions().to_vec())
    );
    assert_eq!(
        read_f32(&out, "embeddings"),
        (vec![C, D], prop.embeddings().to_vec())
    );
    assert!(std::fs::read_dir(dir.path()).unwrap().all(|e| !e
        .unwrap()
        .file_name()
        .to_string_lossy()
        .ends_with(".tmp")));
    std::fs::write(dir.path().join("bad.safetensors"), b"nope").unwrap();
    assert!(matches!(
        read_observation(&dir.path().join("bad.safetensors")),
        Err(PolicyError::TensorFile { .. })
    ));
    assert!(matches!(
        read_observation(Path::new("/nonexistent/obs.safetensors")),
        Err(PolicyError::Io { .. })
    ));

    // A sequence file: [T, C, 3, H, W] images and [T, 28] states, read back in order.
    let frames: Vec<_> = (0..3)
        .map(|i| {
            let p = dir.path().join(format!("f{i}.safetensors"));
            write_observation(&p, 16, 20, false, 40 + i);
            read_observation(&p).unwrap()
        })
        .collect();
    let write_sequence = |name: &str, states: usize| {
        let px: Vec<u8> = frames
            .iter()
            .flat_map(|f| match &f.pixels {
                PixelBuf::U8(p) => p.clone(),
                PixelBuf::F32(_) => unreachable!(),
            })
            .collect();
        let st: Vec<u8> = frames[..states]
            .iter()
            .flat_map(|f| f.state.iter().flat_map(|x| x.to_le_bytes()))
            .collect();
        let views = vec![
            (
                "images",
                safetensors::tensor::TensorView::new(
                    safetensors::Dtype::U8,
                    vec![3, C, 3, 16, 20],
                    &px,
                )
                .unwrap(),
            ),
            (
                "state",
                safetensors::tensor::TensorView::new(
                    safetensors::Dtype::F32,
                    vec![states, 28],
                    &st,
                )
                .unwrap(),
            ),
        ];
        let path = dir.path().join(name);
        std::fs::write(&path, safetensors::serialize(views, None).unwrap()).unwrap();
        path
    };
    let seq = write_sequence("seq.safetensors", 3);
    assert_eq!(read_observations(&seq).unwrap(), frames);
    let e = read_observation(&seq).unwrap_err().to_string();
    assert!(
        e.contains("seq.safetensors") && e.contains("sequence of 3"),
        "{e}"
    );
    let e = read_observations(&write_sequence("short.safetensors", 2))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("short.safetensors") && e.contains("[2, 28]"),
        "{e}"
    );
}

/// The worked export script on a randomly initialised LeRobot ACT (no download: pretrained
/// backbone off): the package must load on every runtime and propose what LeRobot's own
/// `predict_action_chunk` (with its own normalisation) predicts for the same observation.
#[test]
fn exported_lerobot_act_package_proposes_what_lerobot_predicts() {
    require_modules(&["torch", "onnx", "lerobot", "safetensors"]);
    let work = tempfile::tempdir().unwrap();
    let pkg = work.path().join("act");
    let check = work.path().join("check.safetensors");
    run_script(
        "export_lerobot_act.py",
        &[
            "--random-init",
            "--cameras",
            "top,left_wrist,right_wrist",
            "--image-size",
            "96x128",
            "--out",
            pkg.to_str().unwrap(),
            "--check",
            check.to_str().unwrap(),
        ],
    );
    let obs = read_observation(&check).unwrap();
    let (ashape, expected_actions) = read_f32(&check, "expected_actions");
    let (eshape, expected_emb) = read_f32(&check, "expected_embeddings");
    assert_eq!(ashape, vec![100, 14]);
    assert_eq!(eshape, vec![3, 512]);
    for rt in runtimes() {
        let mut policy = Policy::load(&pkg, &opts(rt)).unwrap_or_else(|e| panic!("{rt}: {e}"));
        let p = policy.propose(&obs.view()).unwrap();
        assert_eq!(
            (p.horizon(), p.action_dim(), p.views(), p.embedding_dim()),
            (100, 14, 3, 512)
        );
        let wa = worst(p.actions(), &expected_actions, 1e-3, 1e-3);
        let we = worst(p.embeddings(), &expected_emb, 1e-4, 1e-3);
        eprintln!("lerobot act [{rt}]: actions {wa:.3}, embeddings {we:.3} of tolerance");
        assert!(
            wa <= 1.0 && we <= 1.0,
            "{rt}: actions {wa}, embeddings {we} x tolerance"
        );
    }
}

/// The Diffusion Policy export script on a randomly initialised LeRobot policy with an
/// observation history of 2 (pretrained backbone off, a narrow UNet to keep CI fast): the
/// package must load on every runtime and, fed the same observation sequence and the same
/// Gaussian draws, propose what LeRobot's own `generate_actions` generates.
#[test]
fn exported_lerobot_diffusion_package_proposes_what_lerobot_generates() {
    require_modules(&["torch", "onnx", "lerobot", "safetensors", "diffusers"]);
    let work = tempfile::tempdir().unwrap();
    let pkg = work.path().join("dp");
    let check = work.path().join("check.safetensors");
    let noise = work.path().join("noise.safetensors");
    let (horizon, action_dim, seed) = (16, 14, 3);
    write_noise_shaped(&noise, seed, 1, horizon, action_dim);
    run_script(
        "export_lerobot_diffusion.py",
        &[
            "--random-init",
            "--cameras",
            "top,wrist",
            "--image-size",
            "96x96",
            "--crop",
            "84x84",
            "--down-dims",
            "32,64",
            "--n-obs-steps",
            "2",
            "--scheduler",
            "ddim",
            "--inference-steps",
            "10",
            "--seed",
            &seed.to_string(),
            "--out",
            pkg.to_str().unwrap(),
            "--check",
            check.to_str().unwrap(),
            "--noise",
            noise.to_str().unwrap(),
        ],
    );
    let sequence = read_observations(&check).unwrap();
    assert_eq!(sequence.len(), 3);
    let (ashape, expected_actions) = read_f32(&check, "expected_actions");
    let (eshape, expected_emb) = read_f32(&check, "expected_embeddings");
    assert_eq!(ashape, vec![8, action_dim]);
    assert_eq!(eshape[0], 2);
    for rt in runtimes() {
        let mut policy = Policy::load(&pkg, &opts(rt)).unwrap_or_else(|e| panic!("{rt}: {e}"));
        let (last, before) = sequence.split_last().unwrap();
        for obs in before {
            policy.propose(&obs.view()).unwrap();
        }
        policy.reseed(None);
        let p = policy.propose(&last.view()).unwrap();
        assert_eq!((p.horizon(), p.action_dim(), p.views()), (8, action_dim, 2));
        let wa = worst(p.actions(), &expected_actions, 1e-3, 1e-3);
        let we = worst(p.embeddings(), &expected_emb, 1e-4, 1e-3);
        eprintln!("lerobot diffusion [{rt}]: actions {wa:.3}, embeddings {we:.3} of tolerance");
        assert!(
            wa <= 1.0 && we <= 1.0,
            "{rt}: actions {wa}, embeddings {we} x tolerance\n ours {:?}\n lerobot {expected_actions:?}",
            p.actions()
        );
        // Without the history (the last observation alone fills both slots) LeRobot's policy
        // proposes something else: the comparison above did test the history.
        policy.reset();
        policy.reseed(None);
        let alone = policy.propose(&last.view()).unwrap();
        assert!(worst(alone.actions(), &expected_actions, 1e-3, 1e-3) > 1.0);
    }
}

/// Feeds `sequence` to the package on every runtime (the noise stream restarted before the
/// last observation) and checks the last proposal against LeRobot's chunk and embeddings.
fn assert_proposes_like_lerobot(
    what: &str,
    pkg: &Path,
    sequence: &[policy_adapters::io::ObservationBuf],
    expected_actions: &[f32],
    expected_emb: &[f32],
) {
    for rt in runtimes() {
        let mut policy = Policy::load(pkg, &opts(rt)).unwrap_or_else(|e| panic!("{rt}: {e}"));
        let (last, before) = sequence.split_last().unwrap();
        for obs in before {
            policy.propose(&obs.view()).unwrap();
        }
        policy.reseed(None);
        let p = policy.propose(&last.view()).unwrap();
        let wa = worst(p.actions(), expected_actions, 1e-3, 1e-3);
        let we = worst(p.embeddings(), expected_emb, 1e-4, 1e-3);
        eprintln!("{what} [{rt}]: actions {wa:.3}, embeddings {we:.3} of tolerance");
        assert!(
            wa <= 1.0 && we <= 1.0,
            "{what} [{rt}]: actions {wa}, embeddings {we} x tolerance"
        );
    }
}

/// LeRobot 0.4.x checkpoints keep their normalisation statistics in the processor pipeline
/// files beside the checkpoint (`policy_preprocessor.json` and its normaliser state), not in
/// the policy: a randomly initialised LeRobot 0.4.4 ACT saved as `lerobot-train` saves it
/// (random dataset statistics, so normalisation matters), exported by the same script, must
/// propose what LeRobot 0.4.4's own inference (preprocessor, `predict_action_chunk`,
/// postprocessor) predicts, on every runtime.
#[test]
fn exported_lerobot04_act_checkpoint_proposes_what_lerobot_predicts() {
    require_modules(&["torch", "onnx", "safetensors"]);
    let overlay = lerobot04();
    let work = tempfile::tempdir().unwrap();
    let (ckpt, pkg, check) = (
        work.path().join("ckpt"),
        work.path().join("act"),
        work.path().join("check.safetensors"),
    );
    run_script_with(
        "make_lerobot04_checkpoint.py",
        &["--policy", "act", "--out", ckpt.to_str().unwrap()],
        Some(&overlay),
    );
    assert!(ckpt.join("policy_preprocessor.json").is_file());
    run_script_with(
        "export_lerobot_act.py",
        &[
            "--pretrained",
            ckpt.to_str().unwrap(),
            "--out",
            pkg.to_str().unwrap(),
            "--check",
            check.to_str().unwrap(),
        ],
        Some(&overlay),
    );
    let obs = read_observation(&check).unwrap();
    let (ashape, expected_actions) = read_f32(&check, "expected_actions");
    let (_, expected_emb) = read_f32(&check, "expected_embeddings");
    assert_eq!(ashape, vec![20, 14]);
    assert_proposes_like_lerobot(
        "lerobot 0.4 act",
        &pkg,
        &[obs],
        &expected_actions,
        &expected_emb,
    );
    // The statistics came from the processor files: without them the export refuses, naming
    // where LeRobot 0.4 keeps them.
    std::fs::remove_file(ckpt.join("policy_preprocessor.json")).unwrap();
    let out = std::process::Command::new(python())
        .env("PYTHONPATH", &overlay)
        .arg(crate_dir().join("scripts").join("export_lerobot_act.py"))
        .args(["--pretrained", ckpt.to_str().unwrap(), "--out"])
        .arg(work.path().join("act2"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("policy_preprocessor.json"),
        "{err}"
    );
}

/// The same for a LeRobot 0.4.4 Diffusion Policy (observation history 2, DDIM 10 steps, a
/// narrow UNet): fed the same observation sequence and Gaussian draws, the package proposes
/// what LeRobot 0.4.4 generates with its own processors.
#[test]
fn exported_lerobot04_diffusion_checkpoint_proposes_what_lerobot_generates() {
    require_modules(&["torch", "onnx", "safetensors", "diffusers"]);
    let overlay = lerobot04();
    let work = tempfile::tempdir().unwrap();
    let (ckpt, pkg, check, noise) = (
        work.path().join("ckpt"),
        work.path().join("dp"),
        work.path().join("check.safetensors"),
        work.path().join("noise.safetensors"),
    );
    run_script_with(
        "make_lerobot04_checkpoint.py",
        &[
            "--policy",
            "diffusion",
            "--cameras",
            "top,wrist",
            "--image-size",
            "96x96",
            "--out",
            ckpt.to_str().unwrap(),
        ],
        Some(&overlay),
    );
    let (horizon, action_dim, seed) = (16, 14, 0);
    write_noise_shaped(&noise, seed, 1, horizon, action_dim);
    run_script_with(
        "export_lerobot_diffusion.py",
        &[
            "--pretrained",
            ckpt.to_str().unwrap(),
            "--out",
            pkg.to_str().unwrap(),
            "--check",
            check.to_str().unwrap(),
            "--noise",
            noise.to_str().unwrap(),
        ],
        Some(&overlay),
    );
    let sequence = read_observations(&check).unwrap();
    let (ashape, expected_actions) = read_f32(&check, "expected_actions");
    let (_, expected_emb) = read_f32(&check, "expected_embeddings");
    assert_eq!(ashape, vec![8, action_dim]);
    assert_proposes_like_lerobot(
        "lerobot 0.4 diffusion",
        &pkg,
        &sequence,
        &expected_actions,
        &expected_emb,
    );
}
