//! The observation encoder shared by the iterative heads (Diffusion Policy, Flow Matching): one
//! pass over images and state giving the per-view embeddings the monitor reads and the global
//! conditioning vector the denoiser or velocity network takes.
//!
//! Network `encoder`: inputs `images` `[1, C, 3, h, w]`, `state` `[1, S]` (in that order;
//! `[1, n, C, 3, h, w]` and `[1, n, S]` with an observation history of `n_obs_steps = n`);
//! outputs `embeddings` `[1, C, D]` (of the newest observation), `cond` `[1, cond_dim]`.

use crate::error::Result;
use crate::network::{BoundNetwork, DType};

use super::{HeadContext, HeadInput};

/// The bound `encoder` network and its conditioning output buffer.
#[derive(Debug)]
pub struct Encoder {
    network: BoundNetwork,
    /// The conditioning vector of the latest pass.
    pub cond: Vec<f32>,
}

impl Encoder {
    /// Opens network `encoder` with a conditioning vector of `cond_dim` values.
    pub fn build(ctx: &mut HeadContext<'_>, cond_dim: usize) -> Result<Encoder> {
        let network = ctx.network(
            "encoder",
            &[
                ("images", DType::F32, ctx.images_shape()),
                ("state", DType::F32, ctx.state_shape()),
            ],
            &[
                ("embeddings", ctx.embeddings_shape()),
                ("cond", vec![1, cond_dim]),
            ],
        )?;
        Ok(Encoder {
            network,
            cond: Vec::with_capacity(cond_dim),
        })
    }

    /// Encodes one observation: embeddings into `embeddings`, conditioning into `self.cond`.
    pub fn run(&mut self, input: HeadInput<'_>, embeddings: &mut Vec<f32>) -> Result<()> {
        use crate::network::TensorData::F32;
        self.network.run(
            &[F32(input.images), F32(input.state)],
            &mut [embeddings, &mut self.cond],
        )
    }
}
