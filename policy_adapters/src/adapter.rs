//! The adapter a deployed policy presents to the intervention loop: an observation in, per-view
//! embeddings and an action chunk out, every control cycle; `reset` on every return of control.

use crate::error::{PolicyError, Result};
use crate::heads::{self, Head, HeadInput, HeadOutput};
use crate::io::ObservationBuf;
use crate::network::{Device, RuntimeKind, RuntimeOptions};
pub use crate::observation::{Observation, Proposal};
use crate::package::PackageConfig;
use crate::preprocess::{ImagePreprocessor, Normalization, Pixels, Resize};
use crate::STATE_DIM;

/// What a deployed policy offers the intervention loop.
///
/// `propose` runs every control cycle (under policy control, and in the background under
/// operator control); `reset` runs on every return of control to the policy. Implementations
/// own their buffers, so the steady state does not allocate.
pub trait PolicyAdapter: Send {
    /// Proposes embeddings and a chunk for one observation.
    fn propose(&mut self, observation: &Observation<'_>) -> Result<&Proposal>;

    /// The `[C, D]` embeddings `propose` would give for this observation, without the action
    /// chunk where the head can skip it (re-encoding recordings for a memory). The observation
    /// joins the history as with `propose`; the noise stream is not advanced. The default
    /// runs `propose`.
    fn embed(&mut self, observation: &Observation<'_>) -> Result<&[f32]> {
        self.propose(observation).map(|p| p.embeddings())
    }

    /// Proposes on each of `observations` in order (a package with `n_obs_steps > 1` sees
    /// them as its history) and returns the last proposal; an error comes with the index of the
    /// observation it was raised on (an empty sequence is index 0).
    fn propose_sequence(
        &mut self,
        observations: &[ObservationBuf],
    ) -> std::result::Result<&Proposal, (usize, Box<PolicyError>)> {
        let Some((last, history)) = observations.split_last() else {
            let reason = "an empty sequence of observations".to_string();
            return Err((0, Box::new(PolicyError::Observation { reason })));
        };
        for (k, obs) in history.iter().enumerate() {
            self.propose(&obs.view()).map_err(|e| (k, Box::new(e)))?;
        }
        self.propose(&last.view())
            .map_err(|e| (history.len(), Box::new(e)))
    }

    /// Forgets state carried between proposals (see [`Head::reset`]).
    fn reset(&mut self);

    /// Restarts the noise stream from `seed` (`None`: the seed the adapter was loaded with).
    fn reseed(&mut self, seed: Option<u64>);

    /// Restarts the noise stream for episode `episode` (see [`Head::reseed_episode`]): the
    /// runtime calls it at every episode start, so an episode's proposals are the same whatever
    /// ran before it. The default restarts from the loaded seed.
    fn reseed_episode(&mut self, episode: u64) {
        let _ = episode;
        self.reseed(None)
    }
}

/// Overrides for loading a package (command-line flags, tests).
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct LoadOptions {
    /// Runtime instead of the package's `runtime.kind`.
    pub runtime: Option<RuntimeKind>,
    /// Device instead of `runtime.device`.
    pub device: Option<Device>,
    /// Threads instead of `runtime.threads`.
    pub threads: Option<usize>,
    /// Noise seed instead of `sampler.seed`.
    pub seed: Option<u64>,
    /// Let the runtime's intra-op workers spin between parallel sections
    /// ([`RuntimeOptions::spin`]); off by default.
    pub spin: bool,
}

/// A loaded policy package: preprocessing, a head over its networks, postprocessing.
///
/// ```no_run
/// use policy_adapters::{LoadOptions, Observation, Pixels, Policy, PolicyAdapter};
/// # fn main() -> Result<(), policy_adapters::PolicyError> {
/// let mut policy = Policy::load("packages/act".as_ref(), &LoadOptions::default())?;
/// let pixels = vec![0u8; 3 * 3 * 480 * 640];
/// let state = [0.0f32; 28];
/// let obs = Observation { cameras: 3, height: 480, width: 640, pixels: Pixels::U8(&pixels), state: &state };
/// let proposal = policy.propose(&obs)?;
/// println!("first action {:?}", proposal.action(0));
/// # Ok(()) }
/// ```
pub struct Policy {
    config: PackageConfig,
    runtime: RuntimeOptions,
    head: Box<dyn Head>,
    images: ImagePreprocessor,
    /// The network inputs: `n_obs_steps` preprocessed frames, oldest first.
    image_buf: Vec<f32>,
    /// `n_obs_steps` selected, normalised states, oldest first.
    state_buf: Vec<f32>,
    /// Whether the history holds an observation (false after load and `reset`: the next
    /// observation then fills every slot, as LeRobot's observation queues do).
    history_filled: bool,
    raw: HeadOutput,
    proposal: Proposal,
    seed: Option<u64>,
}

impl std::fmt::Debug for Policy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Policy")
            .field("package", &self.config.dir)
            .field("head", &self.head.describe())
            .field("runtime", &self.runtime)
            .finish()
    }
}

impl Policy {
    /// Loads and validates a package directory (or its `policy.toml`): parses the description,
    /// opens every network, checks tensor names, types and shapes, and runs one probe proposal
    /// on a neutral observation to check output shapes and finiteness.
    pub fn load(path: &std::path::Path, options: &LoadOptions) -> Result<Policy> {
        let config = PackageConfig::read(path)?;
        let runtime = RuntimeOptions {
            kind: options.runtime.unwrap_or(config.runtime),
            device: options.device.unwrap_or(config.device),
            threads: options.threads.unwrap_or(config.threads),
            spin: options.spin,
        };
        let head = heads::build(&config, &runtime)?;
        let img = &config.image;
        let images = ImagePreprocessor::new(
            img.resize,
            img.channel_order,
            img.mean,
            img.std,
            img.height,
            img.width,
        );
        let views = config.cameras.len();
        let mut policy = Policy {
            proposal: Proposal {
                views,
                embedding_dim: config.embedding_dim,
                horizon: config.proposed_steps,
                action_dim: config.action_dim,
                embeddings: Vec::with_capacity(views * config.embedding_dim),
                actions: Vec::with_capacity(config.proposed_steps * config.action_dim),
            },
            image_buf: vec![0.0; config.obs_steps * views * 3 * img.height * img.width],
            state_buf: vec![0.0; config.obs_steps * config.state_indices.len()],
            history_filled: false,
            raw: HeadOutput::default(),
            images,
            head,
            runtime,
            config,
            seed: options.seed,
        };
        // Probe: normalised zeros, i.e. mean images and the mean state.
        policy.head.propose(
            HeadInput {
                images: &policy.image_buf,
                state: &policy.state_buf,
            },
            &mut policy.raw,
        )?;
        policy.head.reseed(policy.seed);
        Ok(policy)
    }

    /// The validated package description.
    pub fn config(&self) -> &PackageConfig {
        &self.config
    }

    /// The runtime settings in force.
    pub fn runtime(&self) -> &RuntimeOptions {
        &self.runtime
    }

    /// A deterministic observation for benchmarks: pseudo-random u8 images at the network's
    /// input size, and the state at the centre of the package's normalisation (in
    /// distribution for the state input).
    pub fn synthetic_observation(&self) -> ObservationBuf {
        let cfg = &self.config;
        let mut state = vec![0.0; STATE_DIM];
        for (k, &i) in cfg.state_indices.iter().enumerate() {
            state[i] = match &cfg.state_normalization {
                Normalization::Identity => 0.0,
                Normalization::MeanStd { mean, .. } => mean[k],
                Normalization::MinMax { min, max } => 0.5 * (min[k] + max[k]),
            };
        }
        ObservationBuf::synthetic(cfg.cameras.len(), cfg.image.height, cfg.image.width, state)
    }

    /// The head, described in one line (`diffusion ddim 10 steps`).
    pub fn describe(&self) -> String {
        self.head.describe()
    }

    /// Preprocesses `obs` into the newest slot of the history, shifting the older ones out
    /// (with `n_obs_steps = 1` the history is just this observation).
    fn push_observation(&mut self, obs: &Observation<'_>) {
        let n = self.config.obs_steps;
        let frame = self.image_buf.len() / n;
        let dims = self.state_buf.len() / n;
        if self.history_filled {
            self.image_buf.copy_within(frame.., 0);
            self.state_buf.copy_within(dims.., 0);
        }
        let newest = (n - 1) * frame;
        self.images.run(
            obs.pixels,
            obs.cameras,
            obs.height,
            obs.width,
            &mut self.image_buf[newest..],
        );
        let state = &mut self.state_buf[(n - 1) * dims..];
        for (dst, &i) in state.iter_mut().zip(&self.config.state_indices) {
            *dst = obs.state[i];
        }
        self.config.state_normalization.normalize(state);
        if !self.history_filled {
            for k in 0..n - 1 {
                self.image_buf.copy_within(newest.., k * frame);
                self.state_buf.copy_within((n - 1) * dims.., k * dims);
            }
            self.history_filled = true;
        }
    }

    fn check(&self, obs: &Observation<'_>) -> Result<()> {
        let bad = |reason: String| Err(PolicyError::Observation { reason });
        let c = self.config.cameras.len();
        if obs.cameras != c {
            return bad(format!(
                "{} camera images given, the package expects {c} ({})",
                obs.cameras,
                self.config.cameras.join(", ")
            ));
        }
        if obs.height == 0 || obs.width == 0 {
            return bad(format!("images are {}x{}", obs.height, obs.width));
        }
        let img = &self.config.image;
        if img.resize == Resize::None && (obs.height, obs.width) != (img.height, img.width) {
            return bad(format!(
                "images are {}x{} but the package has `resize = \"none\"` and the network takes {}x{}",
                obs.height, obs.width, img.height, img.width
            ));
        }
        let want = c * 3 * obs.height * obs.width;
        let (found, nonfinite) = match obs.pixels {
            Pixels::U8(p) => (p.len(), None),
            Pixels::F32(p) => (p.len(), p.iter().position(|v| !v.is_finite())),
        };
        if found != want {
            return bad(format!(
                "{found} pixel values for [{c}, 3, {}, {}] images ({want} expected)",
                obs.height, obs.width
            ));
        }
        if let Some(i) = nonfinite {
            return bad(format!("image value at flat index {i} is not finite"));
        }
        if obs.state.len() != STATE_DIM {
            return bad(format!(
                "state has {} values, expected {STATE_DIM}",
                obs.state.len()
            ));
        }
        if let Some(i) = obs.state.iter().position(|v| !v.is_finite()) {
            return bad(format!("state[{i}] = {} is not finite", obs.state[i]));
        }
        Ok(())
    }
}

impl PolicyAdapter for Policy {
    fn propose(&mut self, obs: &Observation<'_>) -> Result<&Proposal> {
        self.check(obs)?;
        self.push_observation(obs);
        self.head.propose(
            HeadInput {
                images: &self.image_buf,
                state: &self.state_buf,
            },
            &mut self.raw,
        )?;
        let a = self.config.action_dim;
        let p = &mut self.proposal;
        p.embeddings.clear();
        p.embeddings.extend_from_slice(&self.raw.embeddings);
        p.actions.clear();
        p.actions.extend_from_slice(
            &self.raw.actions[self.config.action_offset * a..][..self.config.proposed_steps * a],
        );
        self.config
            .action_normalization
            .unnormalize_rows(&mut p.actions);
        if let Some(i) = p.actions.iter().position(|v| !v.is_finite()) {
            return Err(PolicyError::NonFiniteOutput {
                network: "(action unnormalisation)".to_string(),
                tensor: "actions".to_string(),
                index: i,
                value: p.actions[i],
            });
        }
        Ok(&self.proposal)
    }

    fn embed(&mut self, obs: &Observation<'_>) -> Result<&[f32]> {
        self.check(obs)?;
        self.push_observation(obs);
        self.head.embed(
            HeadInput {
                images: &self.image_buf,
                state: &self.state_buf,
            },
            &mut self.raw,
        )?;
        let p = &mut self.proposal;
        p.embeddings.clear();
        p.embeddings.extend_from_slice(&self.raw.embeddings);
        Ok(&self.proposal.embeddings)
    }

    fn reset(&mut self) {
        self.history_filled = false;
        self.head.reset();
    }

    fn reseed(&mut self, seed: Option<u64>) {
        self.head.reseed(seed.or(self.seed));
    }

    fn reseed_episode(&mut self, episode: u64) {
        self.head.reseed_episode(self.seed, episode);
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn adapters_can_move_to_the_control_thread() {
        fn send<T: Send>() {}
        send::<super::Policy>();
        send::<Box<dyn super::PolicyAdapter>>();
    }
}
