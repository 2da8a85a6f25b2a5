//! One training run, from a manifest to a validated package directory.
//!
//! 1. the manifest and its recordings become a [`Dataset`] (images at the network's size);
//! 2. statistics from the data (state `mean_std`; actions `mean_std` for ACT, `min_max` for
//!    the iterative heads, whose samples are clipped to `[-1, 1]`); states and actions are
//!    normalised with the adapter's own formula;
//! 3. every batch is drawn here from the manifest's weights ([`WeightedSampler`]);
//! 4. `train_policy.py` (embedded in this crate) trains and exports the networks (TorchScript
//!    and ONNX) from those tensors, reporting progress as JSON lines;
//! 5. `policy.toml`, `training/` (model, weights, log, loss curve, summary) are written and the
//!    package is loaded through [`policy_adapters::Policy::load`] (the package validation and
//!    its probe) and made to propose on training observations;
//! 6. the staging directory is renamed to the output: a package is whole or absent.

use crate::config::{Architecture, HeadKind, TrainOptions};
use crate::data::{mean_std, min_max, normalize_rows, Dataset};
use crate::error::{io, TrainError};
use crate::package;
use crate::sampler::WeightedSampler;
use policy_adapters::{LoadOptions, Observation, Pixels, Policy, PolicyAdapter, RuntimeKind};
use runtime::adapt::{Manifest, Set};
use serde::Serialize;
use std::io::{BufRead, Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Instant;

/// The trainer script, written beside the data at run time.
pub const SCRIPT: &str = include_str!("../scripts/train_policy.py");

/// Inside a package: the directory of the training run's files.
pub const TRAINING_DIR: &str = "training";

/// Inside [`TRAINING_DIR`]: the identity of a frozen encoder (backbone name, the SHA-256 of
/// its exact tensors, input size and normalisation, and `key`, the SHA-256 of all that).
/// Packages with the same key compute the same embeddings of every frame.
pub const ENCODER_FILE: &str = "encoder.json";

/// The frozen-encoder key of a package trained here, `None` when its encoder trains (the
/// small CNN) or the package was not made by `train`. Packages that share a key share
/// re-encoded memory trajectories ([`runtime::recording::encode::encode_cached`]).
pub fn encoder_key(package: &Path) -> Result<Option<String>, TrainError> {
    let path = package.join(TRAINING_DIR).join(ENCODER_FILE);
    if !path.exists() {
        return Ok(None);
    }
    let bytes = fileio::read_input(&path)
        .map_err(|e| TrainError::Data(format!("{}: {e}", path.display())))?;
    let v: serde_json::Value = serde_json::from_slice(&bytes)
        .map_err(|e| TrainError::Data(format!("{}: {e}", path.display())))?;
    match (v["frozen"].as_bool(), v["key"].as_str()) {
        (Some(true), Some(k)) if k.len() >= 16 && k.bytes().all(|b| b.is_ascii_hexdigit()) => {
            Ok(Some(k.to_string()))
        }
        (Some(false), _) => Ok(None),
        _ => Err(TrainError::Data(format!(
            "{}: expected \"frozen\": true and a hexadecimal \"key\"",
            path.display()
        ))),
    }
}

/// What a run reports while it works.
#[derive(Debug, Clone, PartialEq)]
pub enum Event {
    /// Recordings decoded so far.
    Loading {
        /// Done.
        done: usize,
        /// Of.
        total: usize,
    },
    /// The frozen backbone's feature maps: rows done (of them read from the cache).
    Features {
        /// Rows done.
        done: usize,
        /// Of.
        total: usize,
        /// Rows whose maps came from the cache.
        cached: usize,
    },
    /// Something the trainer warns about (a stale cache refused).
    Warning(String),
    /// The networks are built; training starts.
    Started {
        /// Optimiser steps.
        steps: usize,
        /// Trainable values.
        parameters: u64,
    },
    /// Mean loss over the last logging interval.
    Step {
        /// Steps done.
        step: usize,
        /// Mean training loss.
        loss: f64,
        /// Learning rate.
        lr: f64,
        /// Seconds since training started.
        elapsed: f64,
    },
    /// Tracing and exporting the networks.
    Exporting,
    /// Loading the package through the adapter.
    Validating,
}

/// The outcome of a run (also `training/summary.json`).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Report {
    /// The package written.
    pub package: PathBuf,
    /// The head.
    pub head: HeadKind,
    /// Seed.
    pub seed: u64,
    /// Optimiser steps.
    pub steps: usize,
    /// Batch size.
    pub batch: usize,
    /// Peak learning rate.
    pub lr: f64,
    /// Started from this package.
    pub init: Option<PathBuf>,
    /// Trainable values.
    pub parameters: u64,
    /// Trajectories, rows (steps) and valid examples of the training set.
    pub trajectories: usize,
    /// Rows.
    pub rows: usize,
    /// Examples.
    pub examples: usize,
    /// The manifest's weight of `ΔD(k)` (`1 - lambda_mix`, or 0 without new data).
    pub new_weight: f64,
    /// The fraction of sampled training examples that came from `ΔD(k)`.
    pub new_fraction_drawn: f64,
    /// Mean loss of the first and the last logging interval.
    pub first_loss: f64,
    /// See `first_loss`.
    pub final_loss: f64,
    /// Seconds: reading the data, training, exporting, validating, in all.
    pub load_seconds: f64,
    /// See `load_seconds`.
    pub train_seconds: f64,
    /// See `load_seconds`.
    pub export_seconds: f64,
    /// See `load_seconds`.
    pub validate_seconds: f64,
    /// See `load_seconds`.
    pub total_seconds: f64,
    /// Mean absolute error (robot units) of the package's proposals on training
    /// observations against the recorded chunks (steps inside the trajectory).
    pub proposal_mae: f64,
    /// The same error for always proposing the mean action: what `proposal_mae` is small
    /// against.
    pub mean_action_mae: f64,
    /// The runtimes the package was validated on.
    pub runtimes: Vec<String>,
    /// Largest difference between the runtimes' proposals (0 with one runtime).
    pub runtime_max_diff: f64,
}

/// Removes a staging directory unless it was renamed into place.
struct Staging {
    dir: PathBuf,
    keep: bool,
}

impl Drop for Staging {
    fn drop(&mut self) {
        if !self.keep {
            let _ = std::fs::remove_dir_all(&self.dir);
        }
    }
}

fn bytes_f32(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn bytes_i64(v: impl Iterator<Item = usize>) -> Vec<u8> {
    v.flat_map(|x| (x as i64).to_le_bytes()).collect()
}

fn view<'a>(
    d: safetensors::tensor::Dtype,
    shape: Vec<usize>,
    b: &'a [u8],
) -> Result<safetensors::tensor::TensorView<'a>, TrainError> {
    safetensors::tensor::TensorView::new(d, shape, b).map_err(|e| TrainError::Data(e.to_string()))
}

fn write_file(path: &Path, bytes: &[u8]) -> Result<(), TrainError> {
    std::fs::write(path, bytes).map_err(io(path))
}

/// The architecture `--init` names (its `training/model.json`).
pub fn read_architecture(package: &Path) -> Result<Architecture, TrainError> {
    let path = package.join(TRAINING_DIR).join("model.json");
    let bytes = fileio::read_input(&path).map_err(|e| {
        TrainError::Options(format!(
            "{}: {e} (--init needs a package trained by `autointervene train`)",
            path.display()
        ))
    })?;
    serde_json::from_slice(&bytes)
        .map_err(|e| TrainError::Options(format!("{}: {e}", path.display())))
}

/// Where the frozen backbone's maps of `recording` at `h x w` are cached for `arch`'s tokens:
/// a `.features` folder beside the recording. The file carries the SHA-256 of the network
/// inputs it was computed from, so a stale one is refused (`train_policy.py`).
pub fn feature_cache_path(recording: &Path, arch: &Architecture, h: usize, w: usize) -> PathBuf {
    feature_cache_path_at(recording, arch, arch.token_stride.unwrap_or(32), h, w)
}

/// [`feature_cache_path`] of the map at `stride` (ACT's keypoints read the stride-16 map
/// beside the stride-32 tokens: a package of token stride 16 shares that file).
pub fn feature_cache_path_at(
    recording: &Path,
    arch: &Architecture,
    stride: usize,
    h: usize,
    w: usize,
) -> PathBuf {
    let dir = recording.parent().unwrap_or(Path::new("."));
    let name = recording
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    dir.join(".features").join(format!(
        "{name}.{}-s{stride}.{h}x{w}.safetensors",
        arch.backbone.name(),
    ))
}

/// Trains one package as `opts` says, reporting progress to `on_event`.
pub fn train(
    opts: &TrainOptions,
    on_event: &(dyn Fn(&Event) + Sync),
) -> Result<Report, TrainError> {
    let t_start = Instant::now();
    if opts.steps == 0 || opts.batch == 0 || opts.log_every == 0 {
        return Err(TrainError::Options(
            "steps, batch and log interval must be positive".into(),
        ));
    }
    if !(opts.feature_dropout.is_finite() && (0.0..1.0).contains(&opts.feature_dropout)) {
        return Err(TrainError::Options(format!(
            "feature dropout {}: must be in [0, 1)",
            opts.feature_dropout
        )));
    }
    if !(opts.state_noise.is_finite() && opts.state_noise >= 0.0) {
        return Err(TrainError::Options(format!(
            "state noise {}: must be a finite standard deviation >= 0 (0 = off)",
            opts.state_noise
        )));
    }
    if !(opts.idle_tolerance.is_finite() && opts.idle_tolerance >= 0.0) {
        return Err(TrainError::Options(format!(
            "idle tolerance {}: must be a finite value >= 0 (0 keeps every step)",
            opts.idle_tolerance
        )));
    }
    if opts.out.exists() && !opts.force {
        return Err(TrainError::Options(format!(
            "{} exists (pass --force to replace it)",
            opts.out.display()
        )));
    }
    let init_arch = opts.init.as_deref().map(read_architecture).transpose()?;
    if let Some(a) = &init_arch {
        if a.head != opts.head {
            return Err(TrainError::Options(format!(
                "--init {} is a {} package; cannot fine-tune it as {}",
                opts.init.as_deref().unwrap_or(Path::new("")).display(),
                a.head,
                opts.head
            )));
        }
    }
    let (h, w) = match &init_arch {
        Some(a) => (a.image[0], a.image[1]),
        None => opts.image,
    };

    let manifest = Manifest::load(&opts.manifest)?;
    let ds = Dataset::load(
        &manifest,
        &opts.manifest,
        h,
        w,
        opts.idle_tolerance,
        &|done, total| on_event(&Event::Loading { done, total }),
    )?;
    let arch = match init_arch {
        Some(a) => {
            if a.camera_names != ds.cameras {
                return Err(TrainError::Options(format!(
                    "--init was trained on cameras {:?}, the recordings have {:?}",
                    a.camera_names, ds.cameras
                )));
            }
            a
        }
        None => Architecture::new(opts, &ds.cameras),
    };
    arch.validate()
        .map_err(|e| TrainError::Options(format!("network sizes: {e}")))?;
    let load_seconds = t_start.elapsed().as_secs_f64();

    // Statistics and normalised tensors.
    let state_norm = mean_std(&ds.states, policy_adapters::STATE_DIM);
    let action_norm = match opts.head {
        HeadKind::Act => mean_std(&ds.actions, crate::ACTION_DIM),
        HeadKind::Diffusion | HeadKind::FlowMatching => min_max(&ds.actions, crate::ACTION_DIM),
    };
    let states_n = normalize_rows(&state_norm, &ds.states, policy_adapters::STATE_DIM);
    let actions_n = normalize_rows(&action_norm, &ds.actions, crate::ACTION_DIM);

    // Batches from the manifest's weights.
    let mut sampler = WeightedSampler::new(&ds.example_weights, opts.seed)
        .map_err(|e| TrainError::Data(format!("{}: {e}", opts.manifest.display())))?;
    let picks = sampler.draw_n(opts.steps * opts.batch);
    let new_drawn = picks
        .iter()
        .filter(|&&i| ds.example_sets[i] == Set::New)
        .count();
    let new_weight: f64 = ds
        .example_weights
        .iter()
        .zip(&ds.example_sets)
        .filter(|(_, s)| **s == Set::New)
        .fold(0.0, |acc, (w, _)| acc + w)
        / ds.example_weights.iter().fold(0.0, |acc, w| acc + w);

    // Staging directory beside the output.
    let parent = opts
        .out
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    std::fs::create_dir_all(parent).map_err(io(parent))?;
    let name = opts
        .out
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "policy".into());
    let mut staging = Staging {
        dir: parent.join(format!(".{name}.partial-{}", std::process::id())),
        keep: false,
    };
    let _ = std::fs::remove_dir_all(&staging.dir);
    let tdir = staging.dir.join(TRAINING_DIR);
    std::fs::create_dir_all(&tdir).map_err(io(&tdir))?;
    let work = staging.dir.join(".work");
    std::fs::create_dir_all(&work).map_err(io(&work))?;

    let data_path = work.join("data.safetensors");
    {
        use safetensors::tensor::Dtype;
        let (rows, c) = (ds.rows(), ds.cameras.len());
        let state_b = bytes_f32(&states_n);
        let action_b = bytes_f32(&actions_n);
        let end_b = bytes_i64(ds.row_end.iter().copied());
        let batch_b = bytes_i64(picks.iter().map(|&i| ds.example_rows[i]));
        let tensors = vec![
            (
                "images",
                view(Dtype::U8, vec![rows, c, 3, h, w], &ds.images)?,
            ),
            (
                "state",
                view(Dtype::F32, vec![rows, policy_adapters::STATE_DIM], &state_b)?,
            ),
            (
                "actions",
                view(Dtype::F32, vec![rows, crate::ACTION_DIM], &action_b)?,
            ),
            ("row_end", view(Dtype::I64, vec![rows], &end_b)?),
            (
                "batches",
                view(Dtype::I64, vec![opts.steps, opts.batch], &batch_b)?,
            ),
        ];
        safetensors::serialize_to_file(tensors, None, &data_path)
            .map_err(|e| TrainError::Data(format!("{}: {e}", data_path.display())))?;
    }

    let lr = opts.lr.unwrap_or(opts.head.default_lr());
    let threads = if opts.threads > 0 {
        opts.threads
    } else {
        std::thread::available_parallelism().map_or(1, |n| n.get())
    };
    let weights_path = tdir.join("weights.safetensors");
    let (image_mean, image_std) = arch.backbone.normalization();
    // A frozen backbone's maps, once per recording, in a cache file beside it.
    let feature_cache: Vec<serde_json::Value> = if arch.backbone.frozen() {
        ds.trajectories
            .iter()
            .map(|t| {
                serde_json::json!({
                    "rows": [t.rows.start, t.rows.end],
                    "recording": t.path,
                    "cache": feature_cache_path(&t.path, &arch, h, w),
                    "keypoint_cache": (arch.act_keypoints > 0)
                        .then(|| feature_cache_path_at(&t.path, &arch, 16, h, w)),
                })
            })
            .collect()
    } else {
        Vec::new()
    };
    let mut cfg = serde_json::to_value(&arch).expect("architecture serialises");
    let extra = serde_json::json!({
        "seed": opts.seed,
        "threads": threads,
        "lr": lr,
        "weight_decay": if opts.head == HeadKind::Act { 1e-4 } else { 1e-6 },
        "warmup": (opts.steps / 10).clamp(1, 500),
        "log_every": opts.log_every,
        "augment_shift": opts.augment_shift,
        "feature_dropout": opts.feature_dropout,
        "state_noise": opts.state_noise,
        "image_mean": image_mean,
        "image_std": image_std,
        "feature_cache": feature_cache,
        "data": data_path,
        "out": staging.dir,
        "weights": weights_path,
        "init": opts.init.as_ref().map(|p| p.join(TRAINING_DIR).join("weights.safetensors")),
        "alphas_cumprod": policy_adapters::schedule::alphas_cumprod(
            policy_adapters::schedule::BetaSchedule::SquaredcosCapV2,
            package::DIFFUSION_TRAIN_STEPS, 1e-4, 0.02),
        "time_scale": package::FLOW_TIME_SCALE,
    });
    for (k, v) in extra.as_object().expect("object") {
        cfg[k] = v.clone();
    }
    let cfg_path = work.join("config.json");
    write_file(&cfg_path, &serde_json::to_vec_pretty(&cfg).expect("json"))?;
    let script_path = work.join("train_policy.py");
    write_file(&script_path, SCRIPT.as_bytes())?;

    // The trainer.
    let python = opts.python.display().to_string();
    let fail = |reason: String| TrainError::Python {
        python: python.clone(),
        reason,
    };
    let mut cmd = Command::new(&opts.python);
    // libgomp's threads spin while they wait; on a shared machine (several trainers, a
    // build) that costs ~10x. Passive waiting costs little when the cores are free.
    if std::env::var_os("OMP_WAIT_POLICY").is_none() {
        cmd.env(
            "OMP_WAIT_POLICY",
            if opts.spin_wait { "ACTIVE" } else { "PASSIVE" },
        );
    }
    let mut child = cmd
        .arg("-u")
        .arg(&script_path)
        .arg(&cfg_path)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(|e| {
            fail(format!(
                "cannot start it: {e} (set --python or AUTOINTERVENE_PYTHON)"
            ))
        })?;
    let mut stderr = child.stderr.take().expect("piped");
    let err_thread = std::thread::spawn(move || {
        let mut s = Vec::new();
        let _ = stderr.read_to_end(&mut s);
        s
    });
    let log_path = tdir.join("log.jsonl");
    let mut log = std::fs::File::create(&log_path).map_err(io(&log_path))?;
    let mut curve = Vec::new();
    let mut parameters = 0u64;
    let mut done = None;
    let mut error = None;
    let stdout = std::io::BufReader::new(child.stdout.take().expect("piped"));
    for line in stdout.lines() {
        let line = line.map_err(|e| fail(e.to_string()))?;
        let Ok(ev) = serde_json::from_str::<serde_json::Value>(&line) else {
            continue;
        };
        writeln!(log, "{line}").map_err(io(&log_path))?;
        match ev["event"].as_str() {
            Some("start") => {
                parameters = ev["parameters"].as_u64().unwrap_or(0);
                on_event(&Event::Started {
                    steps: opts.steps,
                    parameters,
                });
            }
            Some("log") => {
                let step = ev["step"].as_u64().unwrap_or(0) as usize;
                let loss = ev["loss"].as_f64().unwrap_or(f64::NAN);
                curve.push((step as f64, loss));
                on_event(&Event::Step {
                    step,
                    loss,
                    lr: ev["lr"].as_f64().unwrap_or(0.0),
                    elapsed: ev["elapsed"].as_f64().unwrap_or(0.0),
                });
                if step == opts.steps {
                    on_event(&Event::Exporting);
                }
            }
            Some("features") => on_event(&Event::Features {
                done: ev["done"].as_u64().unwrap_or(0) as usize,
                total: ev["total"].as_u64().unwrap_or(0) as usize,
                cached: ev["cached"].as_u64().unwrap_or(0) as usize,
            }),
            Some("warning") => on_event(&Event::Warning(
                ev["message"].as_str().unwrap_or_default().to_string(),
            )),
            Some("done") => done = Some(ev),
            Some("error") => error = ev["message"].as_str().map(str::to_string),
            _ => {}
        }
    }
    let status = child.wait().map_err(|e| fail(e.to_string()))?;
    let err_bytes = err_thread.join().unwrap_or_default();
    write_file(&tdir.join("python.log"), &err_bytes)?;
    let Some(done) = done.filter(|_| status.success()) else {
        let text = String::from_utf8_lossy(&err_bytes);
        let tail: Vec<&str> = text.lines().rev().take(15).collect();
        let tail: Vec<&str> = tail.into_iter().rev().collect();
        return Err(fail(format!(
            "{}{}\n{}",
            status,
            error.map(|e| format!(": {e}")).unwrap_or_default(),
            tail.join("\n")
        )));
    };
    let train_seconds = done["train_seconds"].as_f64().unwrap_or(0.0);
    let export_seconds = done["export_seconds"].as_f64().unwrap_or(0.0);
    let cond_dim = done["cond_dim"].as_u64().unwrap_or(0) as usize;
    if done["encoder"].is_object() {
        write_file(
            &tdir.join(ENCODER_FILE),
            &serde_json::to_vec_pretty(&done["encoder"]).expect("json"),
        )?;
    }
    std::fs::remove_dir_all(&work).map_err(io(&work))?;

    // The package description and the run's files.
    let toml_text = package::policy_toml(&name, &arch, &state_norm, &action_norm, cond_dim);
    write_file(
        &staging.dir.join(policy_adapters::package::PACKAGE_FILE),
        toml_text.as_bytes(),
    )?;
    write_file(
        &tdir.join("model.json"),
        &serde_json::to_vec_pretty(&arch).expect("json"),
    )?;
    let title = format!("{} loss ({} steps)", opts.head, opts.steps);
    write_file(
        &tdir.join("loss.png"),
        &crate::plot::loss_curve(&curve, &title),
    )?;

    // Validation through the adapter.
    on_event(&Event::Validating);
    let t_val = Instant::now();
    let (proposal_mae, mean_action_mae, runtimes, runtime_max_diff) =
        validate(&staging.dir, &ds, &arch)?;
    let validate_seconds = t_val.elapsed().as_secs_f64();

    let report = Report {
        package: opts.out.clone(),
        head: opts.head,
        seed: opts.seed,
        steps: opts.steps,
        batch: opts.batch,
        lr,
        init: opts.init.clone(),
        parameters,
        trajectories: ds.trajectories.len(),
        rows: ds.rows(),
        examples: ds.example_rows.len(),
        new_weight,
        new_fraction_drawn: new_drawn as f64 / picks.len() as f64,
        first_loss: curve.first().map_or(f64::NAN, |p| p.1),
        final_loss: curve.last().map_or(f64::NAN, |p| p.1),
        load_seconds,
        train_seconds,
        export_seconds,
        validate_seconds,
        total_seconds: t_start.elapsed().as_secs_f64(),
        proposal_mae,
        mean_action_mae,
        runtimes,
        runtime_max_diff,
    };
    let summary = serde_json::json!({
        "report": report,
        "manifest": opts.manifest,
        "round": manifest.round,
        "lambda_mix": manifest.lambda_mix,
        "threads": threads,
        "augment_shift": opts.augment_shift,
        "feature_dropout": opts.feature_dropout,
        "state_noise": opts.state_noise,
        "idle_tolerance": opts.idle_tolerance,
        "idle_dropped": ds.trajectories.iter().map(|t| t.idle_dropped).sum::<usize>(),
        "architecture": arch,
        "trajectories": ds.trajectories.iter().map(|t| serde_json::json!({
            "path": t.path, "set": t.set, "kind": t.kind, "task": t.task,
            "steps": t.rows.len(), "idle_dropped": t.idle_dropped, "examples": t.examples,
            "sample_weight": t.sample_weight,
        })).collect::<Vec<_>>(),
    });
    write_file(
        &tdir.join("summary.json"),
        &serde_json::to_vec_pretty(&summary).expect("json"),
    )?;

    // Into place.
    if opts.out.exists() {
        let old = parent.join(format!(".{name}.old-{}", std::process::id()));
        std::fs::rename(&opts.out, &old).map_err(io(&opts.out))?;
        std::fs::rename(&staging.dir, &opts.out).map_err(io(&opts.out))?;
        let _ = std::fs::remove_dir_all(&old);
    } else {
        std::fs::rename(&staging.dir, &opts.out).map_err(io(&opts.out))?;
    }
    staging.keep = true;
    Ok(report)
}

/// The runtimes this build validates on.
fn runtimes() -> Vec<RuntimeKind> {
    let mut v = vec![RuntimeKind::Ort];
    if cfg!(feature = "tch") {
        v.push(RuntimeKind::Tch);
    }
    v
}

/// Loads the package on every runtime, proposes on up to 16 training observations spread over
/// the data, and measures the proposals against the recorded chunks.
fn validate(
    dir: &Path,
    ds: &Dataset,
    arch: &Architecture,
) -> Result<(f64, f64, Vec<String>, f64), TrainError> {
    let picks: Vec<usize> = {
        let n = ds.example_rows.len();
        let k = n.min(16);
        (0..k).map(|i| ds.example_rows[i * n / k]).collect()
    };
    let a = crate::ACTION_DIM;
    let mut mean = vec![0f64; a];
    for r in ds.actions.chunks_exact(a) {
        for (m, v) in mean.iter_mut().zip(r) {
            *m += *v as f64;
        }
    }
    mean.iter_mut().for_each(|m| *m /= ds.rows() as f64);
    let mut all: Vec<Vec<f32>> = Vec::new();
    let mut names = Vec::new();
    let (mut err, mut base, mut n) = (0f64, 0f64, 0usize);
    for (k, kind) in runtimes().into_iter().enumerate() {
        let mut policy = Policy::load(
            dir,
            &LoadOptions {
                runtime: Some(kind),
                seed: Some(0),
                ..LoadOptions::default()
            },
        )?;
        names.push(kind.name().to_string());
        let mut out = Vec::new();
        for &row in &picks {
            let len = ds.image_len();
            let obs = Observation {
                cameras: ds.cameras.len(),
                height: ds.height,
                width: ds.width,
                pixels: Pixels::U8(&ds.images[row * len..][..len]),
                state: &ds.states[row * policy_adapters::STATE_DIM..][..policy_adapters::STATE_DIM],
            };
            policy.reset();
            let p = policy.propose(&obs)?;
            out.extend_from_slice(p.actions());
            if k == 0 {
                let end = ds.row_end[row];
                for hstep in 0..arch.horizon.min(end - row) {
                    let rec = &ds.actions[(row + hstep) * a..][..a];
                    for j in 0..a {
                        err += (p.action(hstep)[j] - rec[j]).abs() as f64;
                        base += (mean[j] - rec[j] as f64).abs();
                        n += 1;
                    }
                }
            }
        }
        all.push(out);
    }
    let diff = all
        .iter()
        .skip(1)
        .flat_map(|o| o.iter().zip(&all[0]).map(|(x, y)| (x - y).abs() as f64))
        .fold(0.0, f64::max);
    Ok((err / n.max(1) as f64, base / n.max(1) as f64, names, diff))
}
