//! The loss curve as a PNG: a small raster plot drawn here (axes, grid, a polyline, tick labels
//! in a built-in 3x5 pixel font) and encoded by the `png` crate, so no plotting library or
//! system font is needed. The y axis is logarithmic when the losses span more than a factor of
//! ten.

const W: usize = 720;
const H: usize = 420;
const LEFT: usize = 70;
const RIGHT: usize = 20;
const TOP: usize = 36;
const BOTTOM: usize = 44;
const SCALE: usize = 2;

/// 3x5 glyphs, rows top to bottom, three bits per row (most significant = left).
fn glyph(c: char) -> [u8; 5] {
    match c {
        '0' => [7, 5, 5, 5, 7],
        '1' => [2, 6, 2, 2, 7],
        '2' => [7, 1, 7, 4, 7],
        '3' => [7, 1, 7, 1, 7],
        '4' => [5, 5, 7, 1, 1],
        '5' => [7, 4, 7, 1, 7],
        '6' => [7, 4, 7, 5, 7],
        '7' => [7, 1, 1, 1, 1],
        '8' => [7, 5, 7, 5, 7],
        '9' => [7, 5, 7, 1, 7],
        '.' => [0, 0, 0, 0, 2],
        '-' => [0, 0, 7, 0, 0],
        '+' => [0, 2, 7, 2, 0],
        ':' => [0, 2, 0, 2, 0],
        '_' => [0, 0, 0, 0, 7],
        '(' => [2, 4, 4, 4, 2],
        ')' => [2, 1, 1, 1, 2],
        '=' => [0, 7, 0, 7, 0],
        ',' => [0, 0, 0, 2, 4],
        '/' => [1, 1, 2, 4, 4],
        ' ' => [0; 5],
        'a' => [0, 3, 5, 5, 3],
        'b' => [4, 6, 5, 5, 6],
        'c' => [0, 3, 4, 4, 3],
        'd' => [1, 3, 5, 5, 3],
        'e' => [0, 7, 7, 4, 3],
        'f' => [3, 4, 6, 4, 4],
        'g' => [0, 3, 5, 3, 6],
        'h' => [4, 4, 6, 5, 5],
        'i' => [2, 0, 2, 2, 2],
        'k' => [4, 5, 6, 5, 5],
        'l' => [2, 2, 2, 2, 3],
        'm' => [0, 6, 7, 5, 5],
        'n' => [0, 6, 5, 5, 5],
        'o' => [0, 2, 5, 5, 2],
        'p' => [0, 6, 5, 6, 4],
        'r' => [0, 5, 6, 4, 4],
        's' => [0, 3, 6, 3, 6],
        't' => [2, 7, 2, 2, 3],
        'u' => [0, 5, 5, 5, 3],
        'v' => [0, 5, 5, 5, 2],
        'w' => [0, 5, 5, 7, 7],
        'x' => [0, 5, 2, 2, 5],
        'y' => [0, 5, 5, 3, 6],
        'z' => [0, 7, 1, 4, 7],
        _ => [7, 5, 5, 5, 7],
    }
}

struct Canvas {
    px: Vec<u8>,
}

impl Canvas {
    fn new() -> Canvas {
        Canvas {
            px: vec![255; W * H * 3],
        }
    }

    fn set(&mut self, x: i64, y: i64, rgb: [u8; 3]) {
        if x >= 0 && y >= 0 && (x as usize) < W && (y as usize) < H {
            let p = (y as usize * W + x as usize) * 3;
            self.px[p..p + 3].copy_from_slice(&rgb);
        }
    }

    fn line(&mut self, (x0, y0): (f64, f64), (x1, y1): (f64, f64), rgb: [u8; 3], thick: bool) {
        let n = ((x1 - x0).abs().max((y1 - y0).abs()).ceil() as usize).max(1);
        for i in 0..=n {
            let t = i as f64 / n as f64;
            let (x, y) = (x0 + (x1 - x0) * t, y0 + (y1 - y0) * t);
            let (x, y) = (x.round() as i64, y.round() as i64);
            self.set(x, y, rgb);
            if thick {
                self.set(x, y + 1, rgb);
                self.set(x + 1, y, rgb);
            }
        }
    }

    /// Text with its top-left corner at `(x, y)`.
    fn text(&mut self, x: usize, y: usize, s: &str, rgb: [u8; 3]) {
        for (k, c) in s.chars().enumerate() {
            let g = glyph(c.to_ascii_lowercase());
            for (r, bits) in g.iter().enumerate() {
                for col in 0..3 {
                    if bits >> (2 - col) & 1 == 1 {
                        for dy in 0..SCALE {
                            for dx in 0..SCALE {
                                self.set(
                                    (x + (k * 4 + col) * SCALE + dx) as i64,
                                    (y + r * SCALE + dy) as i64,
                                    rgb,
                                );
                            }
                        }
                    }
                }
            }
        }
    }

    fn text_width(s: &str) -> usize {
        s.chars().count() * 4 * SCALE
    }
}

fn label(v: f64) -> String {
    if v == 0.0 {
        "0".into()
    } else if (1e-2..1e4).contains(&v.abs()) {
        let s = format!("{v:.3}");
        let s = s.trim_end_matches('0').trim_end_matches('.');
        s.to_string()
    } else {
        format!("{v:.0e}")
    }
}

/// A PNG of `points` (`(step, loss)`, in step order) titled `title`.
pub fn loss_curve(points: &[(f64, f64)], title: &str) -> Vec<u8> {
    let mut cv = Canvas::new();
    let pts: Vec<(f64, f64)> = points
        .iter()
        .copied()
        .filter(|(x, y)| x.is_finite() && y.is_finite())
        .collect();
    let (x0, x1) = pts.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |a, p| {
        (a.0.min(p.0), a.1.max(p.0))
    });
    let (lo, hi) = pts.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |a, p| {
        (a.0.min(p.1), a.1.max(p.1))
    });
    let log = lo > 0.0 && hi / lo > 10.0;
    let (x0, x1) = if pts.is_empty() {
        (0.0, 1.0)
    } else if x1 > x0 {
        (x0, x1)
    } else {
        (x0 - 1.0, x0 + 1.0)
    };
    let f = |v: f64| if log { v.log10() } else { v };
    let (y0, y1) = if pts.is_empty() {
        (0.0, 1.0)
    } else if log {
        (f(lo).floor(), f(hi).ceil())
    } else {
        let pad = ((hi - lo) * 0.05).max(1e-12);
        ((lo - pad).min(0.0f64.max(lo - pad)), hi + pad)
    };
    let (pw, ph) = ((W - LEFT - RIGHT) as f64, (H - TOP - BOTTOM) as f64);
    let sx = |x: f64| LEFT as f64 + (x - x0) / (x1 - x0) * pw;
    let sy = |y: f64| TOP as f64 + (1.0 - (f(y) - y0) / (y1 - y0).max(1e-12)) * ph;
    let grid = [225, 225, 225];
    let ink = [40, 40, 40];
    // Horizontal grid and y labels.
    let yticks: Vec<f64> = if log {
        (y0 as i64..=y1 as i64)
            .map(|e| 10f64.powi(e as i32))
            .collect()
    } else {
        (0..=5).map(|i| y0 + (y1 - y0) * i as f64 / 5.0).collect()
    };
    for v in &yticks {
        let y = sy(*v);
        cv.line((LEFT as f64, y), (LEFT as f64 + pw, y), grid, false);
        let s = label(*v);
        let tx = LEFT.saturating_sub(Canvas::text_width(&s) + 6);
        cv.text(tx, (y as usize).saturating_sub(5), &s, ink);
    }
    // Vertical grid and x labels.
    for i in 0..=5 {
        let v = x0 + (x1 - x0) * i as f64 / 5.0;
        let x = sx(v);
        cv.line((x, TOP as f64), (x, TOP as f64 + ph), grid, false);
        let s = format!("{}", v.round() as i64);
        let tx = (x as usize).saturating_sub(Canvas::text_width(&s) / 2);
        cv.text(tx, H - BOTTOM + 8, &s, ink);
    }
    // Axes.
    let (l, b) = (LEFT as f64, TOP as f64 + ph);
    cv.line((l, TOP as f64), (l, b), ink, false);
    cv.line((l, b), (l + pw, b), ink, false);
    cv.text(LEFT, 10, title, ink);
    cv.text(W - RIGHT - Canvas::text_width("step"), H - 16, "step", ink);
    // The curve.
    for w in pts.windows(2) {
        cv.line(
            (sx(w[0].0), sy(w[0].1)),
            (sx(w[1].0), sy(w[1].1)),
            [31, 100, 200],
            true,
        );
    }
    if let [p] = pts.as_slice() {
        cv.line(
            (sx(p.0) - 2.0, sy(p.1)),
            (sx(p.0) + 2.0, sy(p.1)),
            [31, 100, 200],
            true,
        );
    }
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, W as u32, H as u32);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut w = enc.write_header().expect("PNG header into memory");
        w.write_image_data(&cv.px).expect("PNG data into memory");
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Decodes with the `png` crate's decoder and checks the picture: a white background,
    /// the curve's blue where the first point's pixel must be.
    #[test]
    fn the_curve_is_drawn_where_the_axes_put_it() {
        let pts: Vec<(f64, f64)> = (0..50)
            .map(|i| (i as f64 * 10.0, 1.0 / (1.0 + i as f64)))
            .collect();
        let bytes = loss_curve(&pts, "act loss");
        let dec = png::Decoder::new(std::io::Cursor::new(bytes));
        let mut r = dec.read_info().unwrap();
        let mut buf = vec![0; r.output_buffer_size().unwrap()];
        let info = r.next_frame(&mut buf).unwrap();
        assert_eq!((info.width, info.height), (W as u32, H as u32));
        let at = |x: usize, y: usize| &buf[(y * W + x) * 3..][..3];
        assert_eq!(at(W - 2, H - 2), [255, 255, 255]);
        // First point (step 0, loss 1): the log axis spans 1e-2..1e0, so loss 1 is the top.
        assert_eq!(at(LEFT + 1, TOP), [31, 100, 200]);
        // The last point (loss 0.02) sits at log10 position (log10(0.02) + 2) / 2 from the bottom.
        let y = TOP as f64 + (1.0 - (0.02f64.log10() + 2.0) / 2.0) * (H - TOP - BOTTOM) as f64;
        assert_eq!(at(W - RIGHT, y.round() as usize), [31, 100, 200]);
    }
}
