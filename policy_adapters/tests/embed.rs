//! The encode-only path (`PolicyAdapter::embed`, used to re-encode recordings for a memory):
//! for every head it gives exactly the embeddings `propose` gives for the same observation
//! sequence, history included, and it leaves the noise stream where it was.

mod fixtures;

use fixtures::*;
use policy_adapters::io::read_observation;
use policy_adapters::{LoadOptions, Policy, PolicyAdapter};

fn packages() -> Vec<(&'static str, String)> {
    let dp = format!(
        "{}{}\n[sampler]\nscheduler = \"ddim\"\ncond_dim = {K}\nnum_inference_steps = 4\nseed = 3\n",
        common("diffusion", "bilinear", "rgb"),
        iterative_networks("denoiser", "denoiser")
    );
    let dp_history = format!(
        "{}{}\n[sampler]\nscheduler = \"ddim\"\ncond_dim = {K}\nnum_inference_steps = 4\nseed = 3\n",
        common("diffusion", "bilinear", "rgb")
            .replace("[observation]\n", "[observation]\nn_obs_steps = 2\n"),
        iterative_networks("denoiser", "denoiser")
            .replace("encoder.onnx", "encoder_h2.onnx")
            .replace("encoder.pt", "encoder_h2.pt"),
    );
    let fm = format!(
        "{}{}\n[sampler]\nintegrator = \"heun\"\nnum_steps = 3\ncond_dim = {K}\nseed = 5\n",
        common("flow_matching", "bilinear", "rgb"),
        iterative_networks("velocity", "velocity")
    );
    vec![
        (
            "act",
            common("act", "bilinear", "rgb") + &act_networks("act"),
        ),
        ("diffusion", dp),
        ("diffusion, 2 observations", dp_history),
        ("flow matching", fm),
    ]
}

#[test]
fn embed_gives_the_embeddings_of_propose_without_touching_the_noise() {
    let work = tempfile::tempdir().unwrap();
    let observations: Vec<_> = (0..3)
        .map(|i| {
            let p = work.path().join(format!("obs{i}.safetensors"));
            write_observation(&p, 12, 15, false, 40 + i);
            read_observation(&p).unwrap()
        })
        .collect();
    for (name, toml) in packages() {
        let dir = package(&toml);
        let load = || {
            Policy::load(
                dir.path(),
                &LoadOptions {
                    threads: Some(1),
                    ..LoadOptions::default()
                },
            )
            .unwrap()
        };
        let (mut proposer, mut embedder) = (load(), load());
        for (k, obs) in observations.iter().enumerate() {
            let want = proposer.propose(&obs.view()).unwrap().embeddings().to_vec();
            let got = embedder.embed(&obs.view()).unwrap().to_vec();
            assert_eq!(got, want, "{name}: observation {k}");
        }
        // Embedding does not draw noise: after a reset and reseed, a proposal made after an
        // embed of another observation is the first proposal again (one-observation packages;
        // with a history the embedded observation stays in it, as it should).
        if name.contains("2 observations") {
            continue;
        }
        let mut p = load();
        p.reseed(None);
        let first = p
            .propose(&observations[0].view())
            .unwrap()
            .actions()
            .to_vec();
        p.reset();
        p.reseed(None);
        p.embed(&observations[1].view()).unwrap();
        let again = p
            .propose(&observations[0].view())
            .unwrap()
            .actions()
            .to_vec();
        assert_eq!(again, first, "{name}: embed advanced the noise stream");
    }
}
