//! Observation and proposal files (safetensors), as `autointervene policy propose` reads and
//! writes them: OBS holds `images` `[C, 3, H, W]` (u8 on 0..=255, or f32 on `[0, 1]`) and
//! `state` `[28]` f32, or a sequence of T observations, `images` `[T, C, 3, H, W]` and `state`
//! `[T, 28]`; OUT holds `embeddings` `[C, D]` and `actions` `[H, A]`, both f32.

use std::path::Path;

use safetensors::tensor::{Dtype, SafeTensors, TensorView};

use crate::error::{PolicyError, Result};
use crate::observation::{Observation, Proposal};
use crate::preprocess::Pixels;
use crate::STATE_DIM;

/// Owned image pixels.
#[derive(Clone, Debug, PartialEq)]
pub enum PixelBuf {
    /// 0..=255.
    U8(Vec<u8>),
    /// `[0, 1]`.
    F32(Vec<f32>),
}

/// An observation read from a file (or made up for a benchmark), owning its data.
#[derive(Clone, Debug, PartialEq)]
pub struct ObservationBuf {
    /// Number of cameras.
    pub cameras: usize,
    /// Image height.
    pub height: usize,
    /// Image width.
    pub width: usize,
    /// `[C, 3, H, W]` pixels.
    pub pixels: PixelBuf,
    /// 28-dim state.
    pub state: Vec<f32>,
}

impl ObservationBuf {
    /// Borrows it as an [`Observation`].
    pub fn view(&self) -> Observation<'_> {
        Observation {
            cameras: self.cameras,
            height: self.height,
            width: self.width,
            pixels: match &self.pixels {
                PixelBuf::U8(p) => Pixels::U8(p),
                PixelBuf::F32(p) => Pixels::F32(p),
            },
            state: &self.state,
        }
    }

    /// A deterministic pseudo-random observation of the given size (for benchmarks): u8 pixels
    /// from a linear congruential sequence, state from `state`.
    pub fn synthetic(
        cameras: usize,
        height: usize,
        width: usize,
        state: Vec<f32>,
    ) -> ObservationBuf {
        let mut x: u32 = 0x9E37_79B9;
        let pixels = (0..cameras * 3 * height * width)
            .map(|_| {
                x = x.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                (x >> 24) as u8
            })
            .collect();
        ObservationBuf {
            cameras,
            height,
            width,
            pixels: PixelBuf::U8(pixels),
            state,
        }
    }
}

fn f32s(view: &TensorView<'_>) -> Vec<f32> {
    view.data()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect()
}

/// Reads an observation file holding one observation.
pub fn read_observation(path: &Path) -> Result<ObservationBuf> {
    let mut all = read_observations(path)?;
    if all.len() != 1 {
        return Err(PolicyError::TensorFile {
            path: path.to_path_buf(),
            reason: format!(
                "holds a sequence of {} observations where one is expected",
                all.len()
            ),
        });
    }
    Ok(all.remove(0))
}

/// Reads an observation file: one observation (`images` `[C, 3, H, W]`, `state` `[28]`), or a
/// sequence in time order (`images` `[T, C, 3, H, W]`, `state` `[T, 28]`).
pub fn read_observations(path: &Path) -> Result<Vec<ObservationBuf>> {
    let bytes = fileio::read_input(path).map_err(|source| PolicyError::Io {
        action: "read",
        path: path.to_path_buf(),
        source,
    })?;
    let bad = |reason: String| PolicyError::TensorFile {
        path: path.to_path_buf(),
        reason,
    };
    let st = SafeTensors::deserialize(&bytes).map_err(|e| {
        bad(format!(
            "not a safetensors file: {}",
            fileio::shorten(&e.to_string())
        ))
    })?;
    let names = || st.names().join(", ");
    let images = st
        .tensor("images")
        .map_err(|_| bad(format!("no tensor `images` (found: {})", names())))?;
    let state = st
        .tensor("state")
        .map_err(|_| bad(format!("no tensor `state` (found: {})", names())))?;
    let shape = images.shape();
    let (steps, image) = match shape.len() {
        4 => (None, shape),
        5 => (Some(shape[0]), &shape[1..]),
        _ => (None, &[][..]),
    };
    if image.len() != 4 || image[1] != 3 || steps == Some(0) {
        return Err(bad(format!(
            "`images` has shape {shape:?}, expected [C, 3, H, W] or [T, C, 3, H, W] with T >= 1"
        )));
    }
    let (cameras, height, width) = (image[0], image[2], image[3]);
    let per_image = cameras * 3 * height * width;
    if state.dtype() != Dtype::F32 {
        return Err(bad(format!("`state` is {:?}, expected F32", state.dtype())));
    }
    let state_ok = match steps {
        // A single state may carry unit axes ([1, 28]).
        None => {
            let n: usize = state.shape().iter().product();
            n == STATE_DIM && state.shape().iter().filter(|&&d| d != 1).count() == 1
        }
        Some(t) => state.shape() == [t, STATE_DIM],
    };
    if !state_ok {
        let expected = match steps {
            None => format!("[{STATE_DIM}]"),
            Some(t) => format!("[{t}, {STATE_DIM}] (one state per image set)"),
        };
        return Err(bad(format!(
            "`state` has shape {:?}, expected {expected}",
            state.shape()
        )));
    }
    let all = match images.dtype() {
        Dtype::U8 => PixelBuf::U8(images.data().to_vec()),
        Dtype::F32 => PixelBuf::F32(f32s(&images)),
        other => return Err(bad(format!("`images` is {other:?}, expected U8 or F32"))),
    };
    let states = f32s(&state);
    let frames = steps.unwrap_or(1);
    if frames == 1 {
        return Ok(vec![ObservationBuf {
            cameras,
            height,
            width,
            pixels: all,
            state: states,
        }]);
    }
    let range = |k: usize| k * per_image..(k + 1) * per_image;
    Ok((0..frames)
        .map(|k| ObservationBuf {
            cameras,
            height,
            width,
            pixels: match &all {
                PixelBuf::U8(p) => PixelBuf::U8(p[range(k)].to_vec()),
                PixelBuf::F32(p) => PixelBuf::F32(p[range(k)].to_vec()),
            },
            state: states[k * STATE_DIM..(k + 1) * STATE_DIM].to_vec(),
        })
        .collect())
}

fn le_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// Writes `tensors` (name, shape, f32 data) to `path` atomically: to a temporary file in the
/// same directory, then renamed over `path`.
pub fn write_f32_tensors(path: &Path, tensors: &[(&str, Vec<usize>, &[f32])]) -> Result<()> {
    let bytes: Vec<(String, Vec<usize>, Vec<u8>)> = tensors
        .iter()
        .map(|(n, s, d)| (n.to_string(), s.clone(), le_bytes(d)))
        .collect();
    let views = bytes
        .iter()
        .map(|(n, s, b)| TensorView::new(Dtype::F32, s.clone(), b).map(|v| (n.as_str(), v)))
        .collect::<std::result::Result<Vec<_>, _>>()
        .map_err(|e| PolicyError::TensorFile {
            path: path.to_path_buf(),
            reason: e.to_string(),
        })?;
    let data = safetensors::serialize(views, None).map_err(|e| PolicyError::TensorFile {
        path: path.to_path_buf(),
        reason: e.to_string(),
    })?;
    write_atomic(path, &data)
}

/// Writes `data` whole or not at all ([`fileio::write_atomic`]: a temporary sibling renamed
/// over `path`; only a regular file is replaced, with the usual mode; the temporary is removed
/// on failure and on SIGINT/SIGTERM).
pub fn write_atomic(path: &Path, data: &[u8]) -> Result<()> {
    fileio::write_atomic(path, data).map_err(|source| PolicyError::Io {
        action: "write",
        path: path.to_path_buf(),
        source,
    })
}

/// Writes a proposal as `embeddings` `[C, D]` and `actions` `[H, A]`.
pub fn write_proposal(path: &Path, proposal: &Proposal) -> Result<()> {
    write_f32_tensors(
        path,
        &[
            (
                "embeddings",
                vec![proposal.views(), proposal.embedding_dim()],
                proposal.embeddings(),
            ),
            (
                "actions",
                vec![proposal.horizon(), proposal.action_dim()],
                proposal.actions(),
            ),
        ],
    )
}
