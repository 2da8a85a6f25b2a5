//! The visual-action query `Q_t = (E_t, A_t)` (SPEC.md section 3).
//!
//! `E_t`: the `C` view embeddings of the current observation, each L2-normalised.
//! `A_t`: the first `H_r` steps of the proposed chunk.

/// Why a query was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum QueryError {
    /// The embeddings have the wrong number of values.
    #[error("query embeddings hold {found} values, expected C x D = {expected}")]
    EmbeddingShape {
        /// Values given.
        found: usize,
        /// `C * D`.
        expected: usize,
    },
    /// The chunk is too short or not a whole number of actions.
    #[error("proposed chunk holds {found} values, expected at least H_r x A = {needed} (a multiple of A = {action_dim})")]
    ChunkShape {
        /// Values given.
        found: usize,
        /// `H_r * A`.
        needed: usize,
        /// `A`.
        action_dim: usize,
    },
    /// A NaN or infinite value (a model output gone wrong).
    #[error("query {what} holds a non-finite value at index {index}")]
    NonFinite {
        /// `embeddings` or `chunk`.
        what: &'static str,
        /// Flat index of the value.
        index: usize,
    },
    /// A view embedding with no direction.
    #[error("query embedding of view {view} has zero length")]
    ZeroView {
        /// The view.
        view: usize,
    },
}

/// A validated, normalised query. Its buffers are reused by [`Query::set`].
#[derive(Debug, Clone, Default)]
pub struct Query {
    views: usize,
    dim: usize,
    chunk_steps: usize,
    action_dim: usize,
    e32: Vec<f32>,
    e64: Vec<f64>,
    actions: Vec<f64>,
}

impl Query {
    /// An empty query of the given sizes (`C`, `D`, `H_r`, `A`), to be filled by [`Query::set`].
    pub fn with_shape(views: usize, dim: usize, chunk_steps: usize, action_dim: usize) -> Self {
        Self {
            views,
            dim,
            chunk_steps,
            action_dim,
            e32: vec![0.0; views * dim],
            e64: vec![0.0; views * dim],
            actions: vec![0.0; chunk_steps * action_dim],
        }
    }

    /// A query from raw embeddings `[C][D]` (any length > 0 per view) and a proposed chunk
    /// `[H][A]` with `H >= H_r` (only the first `H_r` steps are kept).
    pub fn new(
        embeddings: &[f32],
        chunk: &[f32],
        views: usize,
        dim: usize,
        chunk_steps: usize,
        action_dim: usize,
    ) -> Result<Self, QueryError> {
        let mut q = Self::with_shape(views, dim, chunk_steps, action_dim);
        q.set(embeddings, chunk)?;
        Ok(q)
    }

    /// Refills this query in place (no allocation).
    pub fn set(&mut self, embeddings: &[f32], chunk: &[f32]) -> Result<(), QueryError> {
        let (c, d, h, a) = (self.views, self.dim, self.chunk_steps, self.action_dim);
        if embeddings.len() != c * d {
            return Err(QueryError::EmbeddingShape {
                found: embeddings.len(),
                expected: c * d,
            });
        }
        if chunk.len() < h * a || a == 0 || !chunk.len().is_multiple_of(a) {
            return Err(QueryError::ChunkShape {
                found: chunk.len(),
                needed: h * a,
                action_dim: a,
            });
        }
        if let Some(i) = embeddings.iter().position(|x| !x.is_finite()) {
            return Err(QueryError::NonFinite {
                what: "embeddings",
                index: i,
            });
        }
        // The whole chunk, not just the compared prefix: a model that emits NaN anywhere is
        // broken, and the rest of its chunk may be executed.
        if let Some(i) = chunk.iter().position(|x| !x.is_finite()) {
            return Err(QueryError::NonFinite {
                what: "chunk",
                index: i,
            });
        }
        for v in 0..c {
            let x = &embeddings[v * d..(v + 1) * d];
            let norm = x
                .iter()
                .map(|y| (*y as f64) * (*y as f64))
                .sum::<f64>()
                .sqrt();
            if norm == 0.0 {
                return Err(QueryError::ZeroView { view: v });
            }
            for (k, xk) in x.iter().enumerate() {
                let y = *xk as f64 / norm;
                self.e64[v * d + k] = y;
                self.e32[v * d + k] = y as f32;
            }
        }
        for (o, x) in self.actions.iter_mut().zip(&chunk[..h * a]) {
            *o = *x as f64;
        }
        Ok(())
    }

    /// `E_t` in f32, `[C][D]`, for the backends' scan.
    pub fn embeddings_f32(&self) -> &[f32] {
        &self.e32
    }
    /// `E_t` in f64, `[C][D]`, for exact rescoring.
    pub fn embeddings_f64(&self) -> &[f64] {
        &self.e64
    }
    /// `A_t`: the first `H_r` steps, `[H_r][A]`, in f64.
    pub fn actions(&self) -> &[f64] {
        &self.actions
    }
    /// `(C, D, H_r, A)`.
    pub fn shape(&self) -> (usize, usize, usize, usize) {
        (self.views, self.dim, self.chunk_steps, self.action_dim)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normalises_views_and_keeps_the_prefix() {
        let q = Query::new(
            &[3.0, 4.0, 0.0, -2.0],
            &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0],
            2,
            2,
            2,
            1,
        )
        .unwrap();
        assert_eq!(q.embeddings_f64(), &[0.6, 0.8, 0.0, -1.0]);
        assert_eq!(q.actions(), &[1.0, 2.0]);
    }

    #[test]
    fn refuses_bad_queries() {
        let e = Query::new(&[1.0; 3], &[0.0; 4], 2, 2, 2, 2).unwrap_err();
        assert!(matches!(
            e,
            QueryError::EmbeddingShape {
                found: 3,
                expected: 4
            }
        ));
        let e = Query::new(&[1.0; 4], &[0.0; 3], 2, 2, 2, 2).unwrap_err();
        assert!(matches!(e, QueryError::ChunkShape { .. }));
        let e = Query::new(&[1.0, f32::NAN, 1.0, 1.0], &[0.0; 4], 2, 2, 2, 2).unwrap_err();
        assert_eq!(
            e,
            QueryError::NonFinite {
                what: "embeddings",
                index: 1
            }
        );
        let e = Query::new(&[1.0; 4], &[0.0, 0.0, f32::INFINITY, 0.0], 2, 2, 2, 2).unwrap_err();
        assert_eq!(
            e,
            QueryError::NonFinite {
                what: "chunk",
                index: 2
            }
        );
        // Also beyond the first H_r steps: the rest of the chunk may be executed.
        let e =
            Query::new(&[1.0; 4], &[0.0, 0.0, 0.0, 0.0, f32::NAN, 0.0], 2, 2, 2, 2).unwrap_err();
        assert_eq!(
            e,
            QueryError::NonFinite {
                what: "chunk",
                index: 4
            }
        );
        let e = Query::new(&[1.0, 1.0, 0.0, 0.0], &[0.0; 4], 2, 2, 2, 2).unwrap_err();
        assert_eq!(e, QueryError::ZeroView { view: 1 });
    }
}
