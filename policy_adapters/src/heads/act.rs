//! ACT (Zhao et al. 2023, as LeRobot ships it): the whole chunk in one forward pass, with the
//! CVAE latent at its prior mean (zero) as at inference.
//!
//! Network `policy`: inputs `images` `[1, C, 3, h, w]`, `state` `[1, S]` (in that order);
//! outputs `actions` `[1, H, A]` (normalised) and `embeddings` `[1, C, D]` (the backbone's
//! per-camera features, pooled). No `[sampler]` settings.

use serde::Deserialize;

use crate::error::Result;
use crate::network::{BoundNetwork, DType, TensorData};

use super::{Head, HeadContext, HeadInput, HeadOutput};

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ActSettings {}

/// The ACT head.
#[derive(Debug)]
pub struct Act {
    policy: BoundNetwork,
}

impl Head for Act {
    fn build(ctx: &mut HeadContext<'_>) -> Result<Act> {
        let _: ActSettings = ctx.sampler()?;
        let policy = ctx.network(
            "policy",
            &[
                ("images", DType::F32, ctx.images_shape()),
                ("state", DType::F32, ctx.state_shape()),
            ],
            &[
                ("actions", ctx.chunk_shape()),
                ("embeddings", ctx.embeddings_shape()),
            ],
        )?;
        Ok(Act { policy })
    }

    fn propose(&mut self, input: HeadInput<'_>, out: &mut HeadOutput) -> Result<()> {
        self.policy.run(
            &[TensorData::F32(input.images), TensorData::F32(input.state)],
            &mut [&mut out.actions, &mut out.embeddings],
        )
    }

    fn describe(&self) -> String {
        "act".to_string()
    }
}
