//! Observation preprocessing and action post-processing, as the package describes them: images
//! resized to the network's input size (bilinear or nearest, with PyTorch's
//! `F.interpolate(..., align_corners=False)` pixel centres), reordered to the network's channel
//! order and normalised per channel; states and actions normalised the way LeRobot's
//! `Normalize` / `Unnormalize` do (`mean_std`, `min_max` to `[-1, 1]`, or `identity`).

use serde::Deserialize;

/// LeRobot's guard against zero spread: `(x - mean) / (std + EPS)`.
pub const EPS: f32 = 1e-8;

/// How a vector is normalised before the network and restored after it.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(tag = "mode", rename_all = "snake_case", deny_unknown_fields)]
pub enum Normalization {
    /// Values pass unchanged.
    Identity,
    /// `(x - mean) / (std + 1e-8)`; restored as `y * std + mean`.
    MeanStd {
        /// Per-dimension mean.
        mean: Vec<f32>,
        /// Per-dimension standard deviation (>= 0).
        std: Vec<f32>,
    },
    /// `(x - min) / (max - min + 1e-8) * 2 - 1`; restored as `(y + 1) / 2 * (max - min) + min`.
    MinMax {
        /// Per-dimension minimum.
        min: Vec<f32>,
        /// Per-dimension maximum (>= min).
        max: Vec<f32>,
    },
}

impl Normalization {
    /// Checks lengths and values; `Err` holds the reason.
    pub fn validate(&self, dim: usize) -> Result<(), String> {
        let check = |name: &str, v: &[f32]| -> Result<(), String> {
            if v.len() != dim {
                return Err(format!("`{name}` has {} values, expected {dim}", v.len()));
            }
            if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                return Err(format!("`{name}`[{i}] is not finite"));
            }
            Ok(())
        };
        match self {
            Normalization::Identity => Ok(()),
            Normalization::MeanStd { mean, std } => {
                check("mean", mean)?;
                check("std", std)?;
                match std.iter().position(|&s| s < 0.0) {
                    Some(i) => Err(format!("`std`[{i}] = {} is negative", std[i])),
                    None => Ok(()),
                }
            }
            Normalization::MinMax { min, max } => {
                check("min", min)?;
                check("max", max)?;
                match min.iter().zip(max).position(|(lo, hi)| hi < lo) {
                    Some(i) => Err(format!(
                        "`max`[{i}] = {} is below `min`[{i}] = {}",
                        max[i], min[i]
                    )),
                    None => Ok(()),
                }
            }
        }
    }

    /// Normalises `x` in place (lengths validated beforehand).
    pub fn normalize(&self, x: &mut [f32]) {
        match self {
            Normalization::Identity => {}
            Normalization::MeanStd { mean, std } => {
                for ((v, m), s) in x.iter_mut().zip(mean).zip(std) {
                    *v = (*v - m) / (s + EPS);
                }
            }
            Normalization::MinMax { min, max } => {
                for ((v, lo), hi) in x.iter_mut().zip(min).zip(max) {
                    *v = (*v - lo) / (hi - lo + EPS) * 2.0 - 1.0;
                }
            }
        }
    }

    /// Restores `y` in place; `y` may hold several rows of `dim` values.
    pub fn unnormalize_rows(&self, y: &mut [f32]) {
        match self {
            Normalization::Identity => {}
            Normalization::MeanStd { mean, std } => {
                for row in y.chunks_mut(mean.len()) {
                    for ((v, m), s) in row.iter_mut().zip(mean).zip(std) {
                        *v = *v * s + m;
                    }
                }
            }
            Normalization::MinMax { min, max } => {
                for row in y.chunks_mut(min.len()) {
                    for ((v, lo), hi) in row.iter_mut().zip(min).zip(max) {
                        *v = (*v + 1.0) / 2.0 * (hi - lo) + lo;
                    }
                }
            }
        }
    }
}

/// Interpolation used to bring camera images to the network's input size.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Resize {
    /// Images must already have the network's size.
    None,
    /// PyTorch `mode="nearest"`.
    Nearest,
    /// PyTorch `mode="bilinear", align_corners=False, antialias=False`.
    Bilinear,
}

/// Channel order the network expects (observations are always RGB).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ChannelOrder {
    /// Red, green, blue.
    Rgb,
    /// Blue, green, red (OpenCV-trained models).
    Bgr,
}

/// Per-axis source taps for one output coordinate: two indices and the weight of the second.
#[derive(Clone, Copy, Debug)]
struct Tap {
    i0: usize,
    i1: usize,
    w1: f32,
}

/// Precomputed source taps for one axis.
fn taps(resize: Resize, input: usize, output: usize) -> Vec<Tap> {
    // PyTorch computes the scale in the element type (f32 here) as in / out.
    let scale = input as f32 / output as f32;
    (0..output)
        .map(|o| match resize {
            Resize::None => Tap {
                i0: o,
                i1: o,
                w1: 0.0,
            },
            Resize::Nearest => {
                let i = ((o as f32 * scale).floor() as usize).min(input - 1);
                Tap {
                    i0: i,
                    i1: i,
                    w1: 0.0,
                }
            }
            Resize::Bilinear => {
                let src = ((o as f32 + 0.5) * scale - 0.5).max(0.0);
                let i0 = (src.floor() as usize).min(input - 1);
                let i1 = (i0 + 1).min(input - 1);
                Tap {
                    i0,
                    i1,
                    w1: src - i0 as f32,
                }
            }
        })
        .collect()
}

/// Turns `[C, 3, H, W]` camera images into the network's `[C, 3, h, w]` input, reusing its
/// buffers: the tap tables are rebuilt only when the input size changes.
///
/// The resampling is separable: each input row that an output row needs is first resampled
/// horizontally (once, although up to two output rows use it), then output rows blend two of
/// those rows. The arithmetic is the one-pass formula's, in the same order
/// (`top = r0[i0] + (r0[i1] - r0[i0]) * wx`, the same for `bottom`, `v = top + (bottom - top) * wy`),
/// so results are bit-identical to it for finite pixels; only the gathers are shared and the
/// blend runs over contiguous rows.
#[derive(Clone, Debug)]
pub struct ImagePreprocessor {
    resize: Resize,
    order: ChannelOrder,
    mean: [f32; 3],
    std: [f32; 3],
    out_h: usize,
    out_w: usize,
    in_hw: (usize, usize),
    rows: Vec<Tap>,
    cols: Vec<Tap>,
    /// Whether input row `r` is a tap of some output row.
    needed: Vec<bool>,
    /// Whether output column `x` is input column `x` (no horizontal resampling).
    cols_identity: bool,
    /// The needed input rows of one plane, resampled to `out_w` (`in_h x out_w`).
    resampled: Vec<f32>,
    /// `u8 / 255` for every byte value (the same f32 a division gives).
    scale_u8: [f32; 256],
}

/// Pixels of a batch of camera images, `[C, 3, H, W]` row-major, RGB.
#[derive(Clone, Copy, Debug)]
pub enum Pixels<'a> {
    /// 0..=255, divided by 255.
    U8(&'a [u8]),
    /// Already on the `[0, 1]` scale.
    F32(&'a [f32]),
}

impl ImagePreprocessor {
    /// A preprocessor producing `out_h x out_w` images.
    pub fn new(
        resize: Resize,
        order: ChannelOrder,
        mean: [f32; 3],
        std: [f32; 3],
        out_h: usize,
        out_w: usize,
    ) -> ImagePreprocessor {
        ImagePreprocessor {
            resize,
            order,
            mean,
            std,
            out_h,
            out_w,
            in_hw: (0, 0),
            rows: Vec::new(),
            cols: Vec::new(),
            needed: Vec::new(),
            cols_identity: false,
            resampled: Vec::new(),
            scale_u8: std::array::from_fn(|v| v as f32 / 255.0),
        }
    }

    /// Values [`ImagePreprocessor::run`] writes for `cameras` images.
    pub fn output_len(&self, cameras: usize) -> usize {
        cameras * 3 * self.out_h * self.out_w
    }

    /// Writes the network input for `cameras` images of `in_h x in_w` into `out`
    /// ([`ImagePreprocessor::output_len`] values). The caller has checked the sizes.
    pub fn run(
        &mut self,
        pixels: Pixels<'_>,
        cameras: usize,
        in_h: usize,
        in_w: usize,
        out: &mut [f32],
    ) {
        assert_eq!(out.len(), self.output_len(cameras), "output buffer size");
        if self.in_hw != (in_h, in_w) {
            self.rows = taps(self.resize, in_h, self.out_h);
            self.cols = taps(self.resize, in_w, self.out_w);
            self.cols_identity = in_w == self.out_w
                && self
                    .cols
                    .iter()
                    .enumerate()
                    .all(|(x, t)| t.i0 == x && t.i1 == x && t.w1 == 0.0);
            self.needed = vec![false; in_h];
            for t in &self.rows {
                self.needed[t.i0] = true;
                self.needed[t.i1] = true;
            }
            self.in_hw = (in_h, in_w);
        }
        let (out_h, out_w) = (self.out_h, self.out_w);
        let plane_in = in_h * in_w;
        let plane_out = out_h * out_w;
        self.resampled.resize(in_h * out_w, 0.0);
        for cam in 0..cameras {
            for c_out in 0..3 {
                let c_in = match self.order {
                    ChannelOrder::Rgb => c_out,
                    ChannelOrder::Bgr => 2 - c_out,
                };
                let start = (cam * 3 + c_in) * plane_in;
                // Horizontal pass over the needed input rows.
                for (r, h) in self.resampled.chunks_exact_mut(out_w).enumerate() {
                    if !self.needed[r] {
                        continue;
                    }
                    let row = start + r * in_w..start + (r + 1) * in_w;
                    let cols = (!self.cols_identity).then_some(&self.cols[..]);
                    match pixels {
                        Pixels::U8(p) => resample_row(h, cols, &p[row], &self.scale_u8),
                        Pixels::F32(p) => resample_row(h, cols, &p[row], &()),
                    }
                }
                // Vertical blend and normalisation.
                let (m, s) = (self.mean[c_out], self.std[c_out] + EPS);
                let dst = &mut out[(cam * 3 + c_out) * plane_out..][..plane_out];
                for (d, ry) in dst.chunks_exact_mut(out_w).zip(&self.rows) {
                    let top = &self.resampled[ry.i0 * out_w..][..out_w];
                    let bottom = &self.resampled[ry.i1 * out_w..][..out_w];
                    for ((d, &t), &b) in d.iter_mut().zip(top).zip(bottom) {
                        *d = (t + (b - t) * ry.w1 - m) / s;
                    }
                }
            }
        }
    }
}

/// An input element on the `[0, 1]` scale.
trait Sample: Copy {
    type Scale;
    fn value(self, scale: &Self::Scale) -> f32;
}

impl Sample for u8 {
    type Scale = [f32; 256];
    #[inline(always)]
    fn value(self, scale: &[f32; 256]) -> f32 {
        scale[usize::from(self)]
    }
}

impl Sample for f32 {
    type Scale = ();
    #[inline(always)]
    fn value(self, _: &()) -> f32 {
        self
    }
}

/// One input row resampled to the output width; `None`: the columns are the input's (for
/// finite values `a + (a - a) * 0` is `a`, so this is the same result without the taps).
fn resample_row<T: Sample>(out: &mut [f32], cols: Option<&[Tap]>, row: &[T], scale: &T::Scale) {
    match cols {
        Some(cols) => {
            for (o, cx) in out.iter_mut().zip(cols) {
                let (a, b) = (row[cx.i0].value(scale), row[cx.i1].value(scale));
                *o = a + (b - a) * cx.w1;
            }
        }
        None => {
            for (o, &v) in out.iter_mut().zip(row) {
                *o = v.value(scale);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The one-pass formula (PyTorch's `align_corners=False` bilinear: source coordinate
    /// `(o + 0.5) * in / out - 0.5`, clamped at 0; nearest: `floor(o * in / out)`), per output
    /// pixel, straight from the definition.
    fn naive(
        px: &[u8],
        cams: usize,
        (ih, iw): (usize, usize),
        (oh, ow): (usize, usize),
        (resize, bgr): (Resize, bool),
        (mean, std): ([f32; 3], [f32; 3]),
    ) -> Vec<f32> {
        let src = |o: usize, i: usize, n: usize| -> (usize, usize, f32) {
            let scale = i as f32 / n as f32;
            match resize {
                Resize::None => (o, o, 0.0),
                Resize::Nearest => {
                    let k = ((o as f32 * scale).floor() as usize).min(i - 1);
                    (k, k, 0.0)
                }
                Resize::Bilinear => {
                    let x = ((o as f32 + 0.5) * scale - 0.5).max(0.0);
                    let k = (x.floor() as usize).min(i - 1);
                    (k, (k + 1).min(i - 1), x - k as f32)
                }
            }
        };
        let mut out = Vec::new();
        for cam in 0..cams {
            for c in 0..3 {
                let ci = if bgr { 2 - c } else { c };
                let at =
                    |y: usize, x: usize| f32::from(px[((cam * 3 + ci) * ih + y) * iw + x]) / 255.0;
                for y in 0..oh {
                    let (y0, y1, wy) = src(y, ih, oh);
                    for x in 0..ow {
                        let (x0, x1, wx) = src(x, iw, ow);
                        let top = at(y0, x0) + (at(y0, x1) - at(y0, x0)) * wx;
                        let bottom = at(y1, x0) + (at(y1, x1) - at(y1, x0)) * wx;
                        let v = top + (bottom - top) * wy;
                        out.push((v - mean[c]) / (std[c] + EPS));
                    }
                }
            }
        }
        out
    }

    #[test]
    fn two_pass_resampling_equals_the_one_pass_formula_bit_for_bit() {
        let (cams, ih, iw) = (2, 37, 53);
        let px: Vec<u8> = (0..cams * 3 * ih * iw)
            .map(|i: usize| (i.wrapping_mul(2_654_435_761) >> 11) as u8)
            .collect();
        let (mean, std) = ([0.485, 0.456, 0.406], [0.229, 0.224, 0.225]);
        for (resize, oh, ow) in [
            (Resize::Bilinear, 20, 31),
            (Resize::Bilinear, 64, 80),
            (Resize::Nearest, 20, 31),
            (Resize::None, ih, iw),
        ] {
            for bgr in [false, true] {
                let order = if bgr {
                    ChannelOrder::Bgr
                } else {
                    ChannelOrder::Rgb
                };
                let mut p = ImagePreprocessor::new(resize, order, mean, std, oh, ow);
                let mut out = vec![0.0; p.output_len(cams)];
                // Twice: the second run reuses the tap tables and buffers.
                for _ in 0..2 {
                    p.run(Pixels::U8(&px), cams, ih, iw, &mut out);
                    let want = naive(&px, cams, (ih, iw), (oh, ow), (resize, bgr), (mean, std));
                    assert_eq!(out.len(), want.len());
                    for (i, (a, b)) in out.iter().zip(&want).enumerate() {
                        assert_eq!(
                            a.to_bits(),
                            b.to_bits(),
                            "{resize:?} {oh}x{ow} bgr={bgr} [{i}]: {a} vs {b}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn identity_resize_keeps_pixels() {
        let mut p = ImagePreprocessor::new(
            Resize::Bilinear,
            ChannelOrder::Rgb,
            [0.0; 3],
            [1.0; 3],
            2,
            3,
        );
        let px: Vec<u8> = (0..18).map(|i| i as u8 * 10).collect();
        let mut out = vec![0.0; p.output_len(1)];
        p.run(Pixels::U8(&px), 1, 2, 3, &mut out);
        for (o, i) in out.iter().zip(&px) {
            assert!((o - f32::from(*i) / 255.0).abs() < 1e-6);
        }
    }

    #[test]
    fn bgr_swaps_planes_and_minmax_round_trips() {
        let mut p =
            ImagePreprocessor::new(Resize::None, ChannelOrder::Bgr, [0.0; 3], [1.0; 3], 1, 1);
        let mut out = vec![0.0; p.output_len(1)];
        p.run(Pixels::F32(&[0.1, 0.2, 0.3]), 1, 1, 1, &mut out);
        assert_eq!(out, vec![0.3, 0.2, 0.1]);
        let n = Normalization::MinMax {
            min: vec![-2.0, 0.0],
            max: vec![2.0, 10.0],
        };
        let mut x = vec![1.0, 5.0];
        n.normalize(&mut x);
        assert!((x[0] - 0.5).abs() < 1e-6 && x[1].abs() < 1e-6);
        n.unnormalize_rows(&mut x);
        assert!((x[0] - 1.0).abs() < 1e-5 && (x[1] - 5.0).abs() < 1e-5);
    }
}
