//! Writes the fuzz corpus, `fuzz/corpus/<target>/`: small valid inputs of every reader, made
//! with the project's own writers (and two project files: `examples/sim.toml`, the PiPER bus
//! fixture). `cargo run -p fuzzing --bin fuzz-corpus` rewrites it; the files are committed.

use engine::memory::BuildOptions;
use engine::synthetic::{trajectories, Spec};
use engine::{Dtype, Memory};
use fuzzing::Target;
use runtime::record::RecordSink;
use std::path::{Path, PathBuf};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let repo = root.parent().expect("the repository");
    let out = root.join("corpus");
    let tmp = tempfile::tempdir()?;
    let mut seeds: Vec<(Target, &str, Vec<u8>)> = Vec::new();

    // Memories (f32 and f16) and trajectories (with proposals) of the synthetic generator.
    let spec = Spec {
        trajectories: 2,
        steps: 16,
        views: 3,
        dim: 8,
        action_dim: 14,
        horizon: 8,
        ..Spec::default()
    };
    let ts = trajectories(&spec);
    for (dtype, name) in [(Dtype::F32, "f32.aimem"), (Dtype::F16, "f16.aimem")] {
        let m = Memory::build(
            &ts,
            BuildOptions {
                chunk_steps: 8,
                dtype,
                shard_entries: Some(10),
                compact: false,
            },
        )?;
        let p = tmp.path().join(name);
        m.save(&p)?;
        seeds.push((Target::Memory, name, std::fs::read(&p)?));
    }
    for (f16, name) in [(false, "f32.safetensors"), (true, "f16.safetensors")] {
        let p = tmp.path().join(name);
        ts[0].save(&p, f16)?;
        seeds.push((Target::Trajectory, name, std::fs::read(&p)?));
    }

    // Configs: the paper's defaults (empty), the simulator's, a variant with every key.
    let sim = std::fs::read(repo.join("examples/sim.toml"))?;
    seeds.push((Target::Config, "empty.toml", Vec::new()));
    seeds.push((Target::Config, "sim.toml", sim.clone()));
    seeds.push((Target::Config, "small.toml", SMALL.as_bytes().to_vec()));
    let mut deploy = sim.clone();
    deploy.extend_from_slice(RUNTIME.as_bytes());
    seeds.push((Target::DeployConfig, "sim-deploy.toml", deploy));
    seeds.push((
        Target::Thresholds,
        "th.json",
        THRESHOLDS.as_bytes().to_vec(),
    ));
    seeds.push((Target::PolicyToml, "act.toml", ACT_TOML.as_bytes().to_vec()));

    // An observation: 3 cameras of 8x6 u8 and a state.
    {
        use safetensors::tensor::TensorView;
        let images: Vec<u8> = (0..3 * 3 * 6 * 8).map(|i| (i * 7 % 251) as u8).collect();
        let state: Vec<u8> = (0..28)
            .flat_map(|i| (i as f32 * 0.01).to_le_bytes())
            .collect();
        let views = [
            (
                "images",
                TensorView::new(safetensors::Dtype::U8, vec![3, 3, 6, 8], &images)?,
            ),
            (
                "state",
                TensorView::new(safetensors::Dtype::F32, vec![28], &state)?,
            ),
        ];
        seeds.push((
            Target::Observation,
            "obs.safetensors",
            safetensors::serialize(views, None)?,
        ));
    }

    // CAN: frames and lines of the PiPER bus fixture (made from piper_sdk; robot/tests).
    let log = std::fs::read_to_string(repo.join("robot/tests/fixtures/piper_bus.log"))?;
    let mut ids = std::collections::BTreeSet::new();
    for (i, line) in log.lines().enumerate() {
        let rec = robot::transport::candump::parse_line(line, "piper_bus.log", i + 1)?;
        let f = rec.frame;
        if ids.insert(f.id()) {
            let mut bytes = f.id().to_le_bytes().to_vec();
            bytes.push(u8::from(f.is_extended()) | (u8::from(f.is_remote()) << 1));
            bytes.extend_from_slice(f.data());
            let name: &'static str = Box::leak(format!("{:03x}.bin", f.id()).into_boxed_str());
            seeds.push((Target::CanFrame, name, bytes));
            let lname: &'static str = Box::leak(format!("{:03x}.log", f.id()).into_boxed_str());
            seeds.push((Target::CandumpLine, lname, line.as_bytes().to_vec()));
        }
    }

    // A recording (2 cameras of 16x12, 12 steps, with proposals and evaluations) and a
    // manifest over it.
    let rec = {
        let mut ep = runtime::recording::synthetic::SyntheticEpisode::rollout();
        ep.steps = 12;
        ep.width = 16;
        ep.height = 12;
        ep.operator = std::iter::once(4..8).collect();
        let (records, _) = ep.records();
        let dir = tmp.path().join("rec");
        let mut sink = runtime::recording::McapSink::new(
            &dir,
            "run",
            runtime::recording::WriterOptions::default(),
        )?;
        for r in records {
            sink.write(&r)?;
        }
        sink.close()?;
        sink.path_of(ep.episode)
    };
    seeds.push((Target::Recording, "rollout.mcap", std::fs::read(&rec)?));
    let item = runtime::adapt::Item::read(&rec)?;
    let m = runtime::adapt::plan(
        1,
        std::slice::from_ref(&item),
        &[],
        runtime::adapt::LAMBDA_MIX,
        runtime::adapt::Examples::EveryStep,
    )?;
    let mut json = m.to_json();
    // Paths in the committed corpus are relative, not this run's temporary directory.
    let shown = rec.display().to_string();
    json = String::from_utf8(json)?
        .replace(&shown, "recordings/rollout.mcap")
        .into_bytes();
    seeds.push((Target::Manifest, "round1.json", json));

    for t in Target::ALL {
        let d = out.join(t.name());
        if d.exists() {
            std::fs::remove_dir_all(&d)?;
        }
        std::fs::create_dir_all(&d)?;
    }
    let mut written: Vec<PathBuf> = Vec::new();
    for (t, name, bytes) in seeds {
        let p = out.join(t.name()).join(name);
        std::fs::write(&p, bytes)?;
        written.push(p);
    }
    for p in &written {
        println!("{}", p.strip_prefix(repo).unwrap_or(p).display());
    }
    Ok(())
}

const SMALL: &str = r#"[monitor]
views = 2
chunk_steps = 6
k = 3
j = 2
b = 5
m = 2
w = 2
l_pol = 1
l_op = 3
u_win = 2
groups = [ { name = "a", dims = [0, 3] }, { name = "b", dims = [3, 5] } ]

[schedule]
policy_action_hz = 30
policy_eval_hz = 6
operator_eval_hz = 15
warmup_s = 0.5

[calibration]
alpha_s_pol = 0.1
alpha_r_pol = 0.08
alpha_s_op = 0.25
alpha_r_op = 0.35
"#;

const RUNTIME: &str = "
[runtime]
actions_per_chunk = 20
time_limit_s = 60
";

const THRESHOLDS: &str = r#"{
  "policy": { "visual_support": 0.8125, "action_risk": 0.21, "samples": 120 },
  "operator": { "visual_support": 0.875, "action_risk": 0.125, "samples": 640 }
}
"#;

const ACT_TOML: &str = r#"format_version = 1
head = "act"
name = "act_potato_transfer"

[runtime]
kind = "ort"
device = "cpu"
threads = 0

[observation]
cameras = ["overhead", "left_wrist", "right_wrist"]
n_obs_steps = 1

[observation.image]
height = 48
width = 64
resize = "bilinear"
channel_order = "rgb"
mean = [0.5, 0.5, 0.5]
std = [0.5, 0.5, 0.5]

[observation.state_normalization]
mode = "mean_std"
mean = [0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
std = [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]

[action]
horizon = 40
dim = 14

[action.normalization]
mode = "mean_std"
mean = [0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6]
std = [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]

[embedding]
dim = 64

[networks.policy]
onnx = "act.onnx"
torchscript = "act.pt"
"#;
