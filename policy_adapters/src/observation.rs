//! The data that crosses the adapter seam: an [`Observation`] in, a [`Proposal`] out. Both
//! the adapter ([`crate::adapter`]) and the recorded-observation buffers ([`crate::io`]) look
//! down at them.

use crate::preprocess::Pixels;

/// One observation: `C` camera images and the 28-dim state (14 joint-and-gripper positions,
/// then 14 measured torques).
#[derive(Clone, Copy, Debug)]
pub struct Observation<'a> {
    /// Number of cameras `C`, in the package's camera order.
    pub cameras: usize,
    /// Image height in pixels.
    pub height: usize,
    /// Image width in pixels.
    pub width: usize,
    /// `[C, 3, H, W]` RGB pixels, row-major.
    pub pixels: Pixels<'a>,
    /// The 28-dim state.
    pub state: &'a [f32],
}

/// A proposal: the per-view embeddings the monitor compares against memory, and the action
/// chunk the policy would execute. Owned by the adapter and overwritten by the next call.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Proposal {
    pub(crate) views: usize,
    pub(crate) embedding_dim: usize,
    pub(crate) horizon: usize,
    pub(crate) action_dim: usize,
    pub(crate) embeddings: Vec<f32>,
    pub(crate) actions: Vec<f32>,
}

impl Proposal {
    /// A zero proposal of the given shape, for adapters outside this crate (scripted policies
    /// in tests and benchmarks); fill it through [`Proposal::embeddings_mut`] and
    /// [`Proposal::actions_mut`].
    pub fn zeros(views: usize, embedding_dim: usize, horizon: usize, action_dim: usize) -> Self {
        Proposal {
            views,
            embedding_dim,
            horizon,
            action_dim,
            embeddings: vec![0.0; views * embedding_dim],
            actions: vec![0.0; horizon * action_dim],
        }
    }

    /// `[C, D]` embeddings to fill.
    pub fn embeddings_mut(&mut self) -> &mut [f32] {
        &mut self.embeddings
    }

    /// `[H, A]` actions to fill.
    pub fn actions_mut(&mut self) -> &mut [f32] {
        &mut self.actions
    }

    /// `[C, D]` embeddings, row-major.
    pub fn embeddings(&self) -> &[f32] {
        &self.embeddings
    }

    /// The embedding of view `v` (`D` values).
    pub fn embedding(&self, v: usize) -> &[f32] {
        &self.embeddings[v * self.embedding_dim..][..self.embedding_dim]
    }

    /// `[H, A]` actions in robot units, row-major.
    pub fn actions(&self) -> &[f32] {
        &self.actions
    }

    /// Action `h` of the chunk (`A` values).
    pub fn action(&self, h: usize) -> &[f32] {
        &self.actions[h * self.action_dim..][..self.action_dim]
    }

    /// Number of views `C`.
    pub fn views(&self) -> usize {
        self.views
    }

    /// Embedding dimension `D`.
    pub fn embedding_dim(&self) -> usize {
        self.embedding_dim
    }

    /// Chunk length `H` (the proposed steps).
    pub fn horizon(&self) -> usize {
        self.horizon
    }

    /// Action dimension `A`.
    pub fn action_dim(&self) -> usize {
        self.action_dim
    }
}
