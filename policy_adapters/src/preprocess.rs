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
    plane: Vec<f32>,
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
            plane: Vec::new(),
        }
    }

    /// Writes the network input for `cameras` images of `in_h x in_w` into `out`
    /// (`cameras * 3 * out_h * out_w` values). The caller has checked the sizes.
    pub fn run(
        &mut self,
        pixels: Pixels<'_>,
        cameras: usize,
        in_h: usize,
        in_w: usize,
        out: &mut Vec<f32>,
    ) {
        if self.in_hw != (in_h, in_w) {
            self.rows = taps(self.resize, in_h, self.out_h);
            self.cols = taps(self.resize, in_w, self.out_w);
            self.in_hw = (in_h, in_w);
        }
        let plane_in = in_h * in_w;
        let plane_out = self.out_h * self.out_w;
        out.clear();
        out.resize(cameras * 3 * plane_out, 0.0);
        self.plane.resize(plane_in, 0.0);
        for cam in 0..cameras {
            for c_out in 0..3 {
                let c_in = match self.order {
                    ChannelOrder::Rgb => c_out,
                    ChannelOrder::Bgr => 2 - c_out,
                };
                let start = (cam * 3 + c_in) * plane_in;
                match pixels {
                    Pixels::U8(p) => {
                        for (dst, &src) in self.plane.iter_mut().zip(&p[start..start + plane_in]) {
                            *dst = f32::from(src) / 255.0;
                        }
                    }
                    Pixels::F32(p) => self.plane.copy_from_slice(&p[start..start + plane_in]),
                }
                let (m, s) = (self.mean[c_out], self.std[c_out] + EPS);
                let dst = &mut out[(cam * 3 + c_out) * plane_out..][..plane_out];
                for (y, ry) in self.rows.iter().enumerate() {
                    let r0 = &self.plane[ry.i0 * in_w..][..in_w];
                    let r1 = &self.plane[ry.i1 * in_w..][..in_w];
                    for (x, cx) in self.cols.iter().enumerate() {
                        let top = r0[cx.i0] + (r0[cx.i1] - r0[cx.i0]) * cx.w1;
                        let bottom = r1[cx.i0] + (r1[cx.i1] - r1[cx.i0]) * cx.w1;
                        let v = top + (bottom - top) * ry.w1;
                        dst[y * self.out_w + x] = (v - m) / s;
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
        let mut out = Vec::new();
        p.run(Pixels::U8(&px), 1, 2, 3, &mut out);
        for (o, i) in out.iter().zip(&px) {
            assert!((o - f32::from(*i) / 255.0).abs() < 1e-6);
        }
    }

    #[test]
    fn bgr_swaps_planes_and_minmax_round_trips() {
        let mut p =
            ImagePreprocessor::new(Resize::None, ChannelOrder::Bgr, [0.0; 3], [1.0; 3], 1, 1);
        let mut out = Vec::new();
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
