//! The `policy.toml` of a trained package, in the format of `policy_adapters/README.md`:
//! nothing here is special to packages trained by this crate, so the adapters run them as they
//! run exported LeRobot policies.

use crate::config::{Architecture, HeadKind};
use policy_adapters::preprocess::Normalization;
use toml::{Table, Value};

/// DDPM training timesteps (Diffusion Policy's 100).
pub const DIFFUSION_TRAIN_STEPS: usize = 100;
/// DDIM steps at inference.
pub const DIFFUSION_INFERENCE_STEPS: usize = 10;
/// Euler steps of Flow Matching at inference.
pub const FLOW_STEPS: usize = 10;
/// The velocity network sees `t * FLOW_TIME_SCALE`, the range of the denoiser's timesteps, so
/// both heads share one time embedding.
pub const FLOW_TIME_SCALE: f64 = 100.0;

fn floats(v: &[f32]) -> Value {
    Value::Array(v.iter().map(|x| Value::Float(*x as f64)).collect())
}

fn norm_table(n: &Normalization) -> Table {
    let mut t = Table::new();
    match n {
        Normalization::Identity => {
            t.insert("mode".into(), "identity".into());
        }
        Normalization::MeanStd { mean, std } => {
            t.insert("mode".into(), "mean_std".into());
            t.insert("mean".into(), floats(mean));
            t.insert("std".into(), floats(std));
        }
        Normalization::MinMax { min, max } => {
            t.insert("mode".into(), "min_max".into());
            t.insert("min".into(), floats(min));
            t.insert("max".into(), floats(max));
        }
    }
    t
}

fn network(stem: &str) -> Value {
    let mut t = Table::new();
    t.insert("onnx".into(), format!("{stem}.onnx").into());
    t.insert("torchscript".into(), format!("{stem}.pt").into());
    Value::Table(t)
}

/// The package description; `cond_dim` is the encoder's conditioning width (iterative heads).
pub fn policy_toml(
    name: &str,
    arch: &Architecture,
    state: &Normalization,
    action: &Normalization,
    cond_dim: usize,
) -> String {
    let mut root = Table::new();
    root.insert("format_version".into(), Value::Integer(1));
    root.insert("head".into(), arch.head.name().into());
    root.insert("name".into(), name.into());
    let mut rt = Table::new();
    rt.insert("kind".into(), "ort".into());
    rt.insert("device".into(), "cpu".into());
    rt.insert("threads".into(), Value::Integer(0));
    root.insert("runtime".into(), Value::Table(rt));

    let mut obs = Table::new();
    obs.insert(
        "cameras".into(),
        Value::Array(
            arch.camera_names
                .iter()
                .map(|c| c.as_str().into())
                .collect(),
        ),
    );
    obs.insert("n_obs_steps".into(), Value::Integer(1));
    let mut img = Table::new();
    img.insert("height".into(), Value::Integer(arch.image[0] as i64));
    img.insert("width".into(), Value::Integer(arch.image[1] as i64));
    img.insert("resize".into(), "bilinear".into());
    img.insert("channel_order".into(), "rgb".into());
    let (mean, std) = arch.backbone.normalization();
    img.insert("mean".into(), floats(&mean));
    img.insert("std".into(), floats(&std));
    obs.insert("image".into(), Value::Table(img));
    obs.insert(
        "state_normalization".into(),
        Value::Table(norm_table(state)),
    );
    root.insert("observation".into(), Value::Table(obs));

    let mut act = Table::new();
    act.insert("horizon".into(), Value::Integer(arch.horizon as i64));
    act.insert("dim".into(), Value::Integer(arch.action_dim as i64));
    act.insert("normalization".into(), Value::Table(norm_table(action)));
    root.insert("action".into(), Value::Table(act));
    let mut emb = Table::new();
    emb.insert("dim".into(), Value::Integer(arch.embedding_dim as i64));
    root.insert("embedding".into(), Value::Table(emb));

    let mut nets = Table::new();
    let mut sampler = Table::new();
    match arch.head {
        HeadKind::Act => {
            nets.insert("policy".into(), network("act"));
        }
        HeadKind::Diffusion => {
            nets.insert("encoder".into(), network("encoder"));
            nets.insert("denoiser".into(), network("denoiser"));
            for (k, v) in [
                ("scheduler", Value::from("ddim")),
                ("cond_dim", Value::Integer(cond_dim as i64)),
                (
                    "num_train_timesteps",
                    Value::Integer(DIFFUSION_TRAIN_STEPS as i64),
                ),
                (
                    "num_inference_steps",
                    Value::Integer(DIFFUSION_INFERENCE_STEPS as i64),
                ),
                ("beta_schedule", "squaredcos_cap_v2".into()),
                ("prediction_type", "epsilon".into()),
                ("clip_sample", Value::Boolean(true)),
                ("clip_sample_range", Value::Float(1.0)),
                ("set_alpha_to_one", Value::Boolean(true)),
                ("steps_offset", Value::Integer(0)),
                ("timestep_spacing", "leading".into()),
                ("timestep_dtype", "i64".into()),
                ("seed", Value::Integer(0)),
            ] {
                sampler.insert(k.into(), v);
            }
        }
        HeadKind::FlowMatching => {
            nets.insert("encoder".into(), network("encoder"));
            nets.insert("velocity".into(), network("velocity"));
            for (k, v) in [
                ("integrator", Value::from("euler")),
                ("num_steps", Value::Integer(FLOW_STEPS as i64)),
                ("cond_dim", Value::Integer(cond_dim as i64)),
                ("time_scale", Value::Float(FLOW_TIME_SCALE)),
                ("seed", Value::Integer(0)),
            ] {
                sampler.insert(k.into(), v);
            }
        }
    }
    root.insert("networks".into(), Value::Table(nets));
    if !sampler.is_empty() {
        root.insert("sampler".into(), Value::Table(sampler));
    }
    let mut s = format!(
        "# Trained by `autointervene train --head {}` (training/summary.json has the run).\n",
        arch.head
    );
    s.push_str(&toml::to_string(&root).expect("tables serialise"));
    s
}
