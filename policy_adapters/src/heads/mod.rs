//! The `Head` seam: one observation in (already preprocessed into network tensors), per-view
//! embeddings and a normalised action chunk out, computed over one or more [`BoundNetwork`]s.
//!
//! A head is one file implementing [`Head`]; [`HEADS`] maps the name `policy.toml` uses to it.
//! The head's [`Head::build`] asks the [`HeadContext`] for the networks it needs, declaring
//! the role, element type and exact shape of every tensor, and parses its own `[sampler]`
//! settings; the context checks them against the package and the model files.

use std::path::Path;

use serde::de::DeserializeOwned;

use crate::error::{PolicyError, Result};
use crate::network::{self, BoundNetwork, DType, RuntimeOptions, TensorBinding};
use crate::package::PackageConfig;

pub mod act;
pub mod diffusion;
pub mod encoder;
pub mod flow_matching;

/// Network inputs for one proposal, already preprocessed and normalised.
#[derive(Clone, Copy, Debug)]
pub struct HeadInput<'a> {
    /// `[1, C, 3, h, w]` images (`[1, n, C, 3, h, w]` with an observation history).
    pub images: &'a [f32],
    /// `[1, S]` selected, normalised state (`[1, n, S]` with an observation history).
    pub state: &'a [f32],
}

/// What a head produces, in buffers the head fills in place and the caller reuses.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct HeadOutput {
    /// `[C, D]` per-view embeddings, row-major.
    pub embeddings: Vec<f32>,
    /// `[H, A]` actions in the network's normalised space, row-major.
    pub actions: Vec<f32>,
}

/// An action head: how a policy turns network outputs into a chunk.
///
/// Implementations must be `Send` (the control loop owns the adapter on its thread), must not
/// allocate per proposal in the steady state (keep buffers in `self`), and must draw all
/// randomness from a seeded stream so that `reseed` makes runs reproducible.
pub trait Head: Send {
    /// Builds the head from a package: opens its networks through `ctx` and parses
    /// `ctx.sampler()`.
    fn build(ctx: &mut HeadContext<'_>) -> Result<Self>
    where
        Self: Sized;

    /// One proposal: fills `out.embeddings` (`C * D` values) and `out.actions` (`H * A`).
    fn propose(&mut self, input: HeadInput<'_>, out: &mut HeadOutput) -> Result<()>;

    /// The embeddings alone (re-encoding recordings for a memory): fills `out.embeddings`
    /// with what [`propose`](Self::propose) would, and may leave `out.actions` as they were.
    /// It must not advance the noise stream. The default runs `propose` (right for a head
    /// whose one network gives both, as ACT's does); heads with a separate observation encoder
    /// run only that.
    fn embed(&mut self, input: HeadInput<'_>, out: &mut HeadOutput) -> Result<()> {
        self.propose(input, out)
    }

    /// Restarts the head's noise stream from `seed`, or from the package's `sampler.seed` when
    /// `None` (a no-op for deterministic heads).
    fn reseed(&mut self, _seed: Option<u64>) {}

    /// Restarts the noise stream for episode `episode`: the stream of
    /// [`crate::noise::episode_seed`]`(seed or sampler.seed, episode)`, so an episode's noise
    /// does not depend on the episodes run before it by the same adapter (resumed or parallel
    /// evaluations). The default is [`reseed`](Self::reseed) (deterministic heads).
    fn reseed_episode(&mut self, seed: Option<u64>, _episode: u64) {
        self.reseed(seed)
    }

    /// Forgets any state carried from one proposal to the next. The heads shipped here carry
    /// none (action queues and temporal ensembling belong to the runtime); a stateful head (a
    /// recurrent encoder, inpainting from the previous chunk) clears it here.
    fn reset(&mut self) {}

    /// A one-line description for reports, e.g. `diffusion ddim 10 steps`.
    fn describe(&self) -> String;
}

type Builder = fn(&mut HeadContext<'_>) -> Result<Box<dyn Head>>;

fn boxed<H: Head + 'static>(ctx: &mut HeadContext<'_>) -> Result<Box<dyn Head>> {
    Ok(Box::new(H::build(ctx)?))
}

/// The heads this build knows, by the name `policy.toml` gives in `head = "..."`.
pub const HEADS: &[(&str, Builder)] = &[
    ("act", boxed::<act::Act>),
    ("diffusion", boxed::<diffusion::Diffusion>),
    ("flow_matching", boxed::<flow_matching::FlowMatching>),
];

/// Builds the head the package names, then checks that every network it defines was used.
pub fn build(config: &PackageConfig, runtime: &RuntimeOptions) -> Result<Box<dyn Head>> {
    let Some((_, builder)) = HEADS.iter().find(|(name, _)| *name == config.head) else {
        return Err(PolicyError::UnknownHead {
            path: config.file.clone(),
            head: config.head.clone(),
            known: HEADS.iter().map(|(n, _)| *n).collect::<Vec<_>>().join(", "),
        });
    };
    let mut ctx = HeadContext {
        config,
        runtime,
        used: Vec::new(),
    };
    let head = builder(&mut ctx)?;
    if let Some(extra) = config.networks.keys().find(|k| !ctx.used.contains(k)) {
        return Err(PolicyError::NetworkSet {
            path: config.file.clone(),
            head: config.head.clone(),
            problem: "does not use",
            network: extra.clone(),
            context: format!("the head uses: {}", ctx.used.join(", ")),
        });
    }
    Ok(head)
}

/// What a head sees of the package while it builds.
pub struct HeadContext<'a> {
    config: &'a PackageConfig,
    runtime: &'a RuntimeOptions,
    used: Vec<String>,
}

/// One tensor a head asks for: role, element type, exact shape.
pub type TensorRequest = (&'static str, DType, Vec<usize>);

impl HeadContext<'_> {
    /// The validated package.
    pub fn config(&self) -> &PackageConfig {
        self.config
    }

    /// Number of cameras `C`.
    pub fn cameras(&self) -> usize {
        self.config.cameras.len()
    }

    /// Shape of the images input: `[1, C, 3, h, w]`, or `[1, n, C, 3, h, w]` for a package
    /// with `n_obs_steps = n > 1` (oldest observation first).
    pub fn images_shape(&self) -> Vec<usize> {
        let mut shape = vec![1];
        if self.config.obs_steps > 1 {
            shape.push(self.config.obs_steps);
        }
        shape.extend([
            self.cameras(),
            3,
            self.config.image.height,
            self.config.image.width,
        ]);
        shape
    }

    /// Shape of the state input: `[1, S]`, or `[1, n, S]` with `n_obs_steps = n > 1`.
    pub fn state_shape(&self) -> Vec<usize> {
        let mut shape = vec![1];
        if self.config.obs_steps > 1 {
            shape.push(self.config.obs_steps);
        }
        shape.push(self.config.state_indices.len());
        shape
    }

    /// Shape of an action chunk tensor, `[1, H, A]`.
    pub fn chunk_shape(&self) -> Vec<usize> {
        vec![1, self.config.horizon, self.config.action_dim]
    }

    /// Shape of the embeddings output, `[1, C, D]`.
    pub fn embeddings_shape(&self) -> Vec<usize> {
        vec![1, self.cameras(), self.config.embedding_dim]
    }

    /// Parses the head's `[sampler]` table into its settings type (which should deny unknown
    /// fields so that typos are caught).
    pub fn sampler<T: DeserializeOwned>(&self) -> Result<T> {
        self.config
            .sampler
            .clone()
            .try_into()
            .map_err(|e: toml::de::Error| self.config.invalid("sampler", e.to_string()))
    }

    /// An error about a `[sampler]` field.
    pub fn invalid_sampler(&self, field: &str, reason: impl Into<String>) -> PolicyError {
        self.config.invalid(&format!("sampler.{field}"), reason)
    }

    /// Opens network `name` of the package and binds the tensors the head exchanges with it.
    /// `inputs` are in the order the head passes them (TorchScript's positional order);
    /// outputs are all f32.
    pub fn network(
        &mut self,
        name: &str,
        inputs: &[TensorRequest],
        outputs: &[(&'static str, Vec<usize>)],
    ) -> Result<BoundNetwork> {
        let cfg = self.config;
        let Some(net) = cfg.networks.get(name) else {
            return Err(PolicyError::NetworkSet {
                path: cfg.file.clone(),
                head: cfg.head.clone(),
                problem: "needs",
                network: name.to_string(),
                context: format!(
                    "the package defines: {}",
                    cfg.networks.keys().cloned().collect::<Vec<_>>().join(", ")
                ),
            });
        };
        self.used.push(name.to_string());
        let check_roles = |dir: &str,
                           map: &std::collections::BTreeMap<String, String>,
                           roles: &[&str]| {
            match map.keys().find(|k| !roles.contains(&k.as_str())) {
                Some(k) => Err(cfg.invalid(
                    &format!("networks.{name}.{dir}.{k}"),
                    format!(
                        "is not a role of this network (its {dir}: {})",
                        roles.join(", ")
                    ),
                )),
                None => Ok(()),
            }
        };
        let in_roles: Vec<&str> = inputs.iter().map(|r| r.0).collect();
        let out_roles: Vec<&str> = outputs.iter().map(|r| r.0).collect();
        check_roles("inputs", &net.inputs, &in_roles)?;
        check_roles("outputs", &net.outputs, &out_roles)?;
        let kind = self.runtime.kind;
        let path: &Path = net.file(kind).ok_or_else(|| {
            cfg.invalid(
                &format!("networks.{name}"),
                format!(
                    "has no `{}` file for runtime `{kind}`",
                    match kind {
                        network::RuntimeKind::Ort => "onnx",
                        network::RuntimeKind::Tch => "torchscript",
                    }
                ),
            )
        })?;
        if !path.is_file() {
            return Err(PolicyError::MissingModelFile {
                network: name.to_string(),
                runtime: kind.name(),
                path: path.to_path_buf(),
            });
        }
        let bind = |map: &std::collections::BTreeMap<String, String>,
                    role: &'static str,
                    dtype,
                    shape: &Vec<usize>| TensorBinding {
            role,
            name: map.get(role).cloned().unwrap_or_else(|| role.to_string()),
            dtype,
            shape: shape.clone(),
        };
        let in_b = inputs
            .iter()
            .map(|(r, d, s)| bind(&net.inputs, r, *d, s))
            .collect();
        let out_b = outputs
            .iter()
            .map(|(r, s)| bind(&net.outputs, r, DType::F32, s))
            .collect();
        let opened = network::open(name, path, self.runtime)?;
        BoundNetwork::new(name, opened, in_b, out_b)
    }
}
