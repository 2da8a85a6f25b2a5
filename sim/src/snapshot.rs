//! Renders of the scene as PNG images (`autointervene sim render`, the pictures in `docs/`).

use robot::camera::Frame;

/// Why an image could not be made.
#[derive(Debug, thiserror::Error)]
pub enum SnapshotError {
    /// No frames, or frames of different heights, or a frame that fails its own check.
    #[error("snapshot: {0}")]
    Frames(String),
    /// The PNG encoder failed.
    #[error("PNG encoder: {0}")]
    Png(#[from] png::EncodingError),
    /// The scene could not be built, laid out or captured.
    #[error("{0}")]
    Scene(String),
}

/// A picture of one episode's scene (`autointervene sim render`).
#[derive(Debug, Clone)]
pub struct Render {
    /// The PNG file's bytes.
    pub png: Vec<u8>,
    /// Its size, pixels.
    pub width: usize,
    /// Its size, pixels.
    pub height: usize,
    /// What it shows: one camera's name, or the three side by side.
    pub shows: &'static str,
    /// The step the expert had reached (short of the one asked for if the episode ended).
    pub step: u64,
    /// The episode's layout, as its setup describes it.
    pub detail: serde_json::Value,
}

/// Episode `episode` of `cfg` at 30 Hz step `step` (the scripted expert, in Demo mode, runs
/// the episode up to it; 0: the start), seen by `camera` (a name of
/// [`crate::camera::CAMERA_NAMES`]) or by all three side by side.
pub fn render_episode(
    cfg: &crate::SimConfig,
    episode: u64,
    step: u64,
    camera: Option<&str>,
) -> Result<Render, SnapshotError> {
    use robot::environment::Environment as _;
    let names = crate::camera::CAMERA_NAMES;
    let pick = match camera {
        None => None,
        Some(c) => Some(names.iter().position(|n| *n == c).ok_or_else(|| {
            SnapshotError::Scene(format!(
                "unknown camera {c:?} (one of {})",
                names.join(", ")
            ))
        })?),
    };
    let scene =
        |what: &str, e: &dyn std::fmt::Display| SnapshotError::Scene(format!("{what}: {e}"));
    let (mut env, mut rig) =
        crate::build(cfg).map_err(|e| scene("building the simulated rig", &e))?;
    let setup = env
        .reset(episode)
        .map_err(|e| scene("laying out the episode", &e))?;
    let mut reached = 0;
    if step > 0 {
        let mut expert = env.expert(crate::ExpertMode::Demo);
        let limit = std::time::Duration::from_secs_f64(step as f64 / 30.0);
        let r = crate::run::run_episode(&mut env, &mut rig, &mut expert, limit, false);
        reached = r.trace.len() as u64;
        if r.duration + std::time::Duration::from_millis(40) < limit {
            tracing::warn!(
                "the episode ended ({:?}) at step {reached}, before step {step}",
                r.outcome
            );
        }
    }
    let mut frames = vec![Frame::default(); names.len()];
    let now = env.clock().now();
    env.cameras()
        .capture(now, &mut frames)
        .map_err(|e| scene("capturing the cameras", &e))?;
    let (width, height, rgb) = match pick {
        Some(k) => (frames[k].width, frames[k].height, frames[k].rgb.clone()),
        None => side_by_side(&frames)?,
    };
    Ok(Render {
        png: png(width, height, &rgb)?,
        width,
        height,
        shows: pick.map_or("overhead | left_wrist | right_wrist", |k| names[k]),
        step: reached,
        detail: setup.detail,
    })
}

/// The frames side by side (left to right, in camera order), top-aligned, as one RGB image:
/// `(width, height, rgb)`.
pub fn side_by_side(frames: &[Frame]) -> Result<(usize, usize, Vec<u8>), SnapshotError> {
    let first = frames
        .first()
        .ok_or_else(|| SnapshotError::Frames("no frames".into()))?;
    let h = first.height;
    for (k, f) in frames.iter().enumerate() {
        f.check()
            .map_err(|e| SnapshotError::Frames(format!("frame {k}: {e}")))?;
        if f.height != h {
            return Err(SnapshotError::Frames(format!(
                "frame {k} is {} rows high, frame 0 {h}",
                f.height
            )));
        }
    }
    let w: usize = frames.iter().map(|f| f.width).sum();
    let mut rgb = Vec::with_capacity(w * h * 3);
    for y in 0..h {
        for f in frames {
            let row = y * f.width * 3;
            rgb.extend_from_slice(&f.rgb[row..row + f.width * 3]);
        }
    }
    Ok((w, h, rgb))
}

/// An 8-bit RGB PNG of `width x height` pixels (row 0 at the top).
pub fn png(width: usize, height: usize, rgb: &[u8]) -> Result<Vec<u8>, SnapshotError> {
    if width == 0 || height == 0 || rgb.len() != width * height * 3 {
        return Err(SnapshotError::Frames(format!(
            "{} bytes for a {width}x{height} RGB image",
            rgb.len()
        )));
    }
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, width as u32, height as u32);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        enc.set_compression(png::Compression::High);
        let mut w = enc.write_header()?;
        w.write_image_data(rgb)?;
        w.finish()?;
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(w: usize, h: usize, v: u8) -> Frame {
        let mut f = Frame::black(w, h);
        for (i, b) in f.rgb.iter_mut().enumerate() {
            *b = v.wrapping_add(i as u8);
        }
        f
    }

    #[test]
    fn frames_go_side_by_side_row_by_row_and_decode_back() {
        let (a, b) = (frame(3, 2, 0), frame(2, 2, 100));
        let (w, h, rgb) = side_by_side(&[a.clone(), b.clone()]).unwrap();
        assert_eq!((w, h), (5, 2));
        // Row 1: a's row 1 then b's row 1.
        let row1 = &rgb[5 * 3..];
        assert_eq!(&row1[..9], &a.rgb[9..18]);
        assert_eq!(&row1[9..], &b.rgb[6..12]);
        let bytes = png(w, h, &rgb).unwrap();
        let dec = png::Decoder::new(std::io::Cursor::new(bytes));
        let mut r = dec.read_info().unwrap();
        let mut buf = vec![0; r.output_buffer_size().unwrap()];
        let info = r.next_frame(&mut buf).unwrap();
        assert_eq!((info.width, info.height), (5, 2));
        assert_eq!(info.color_type, png::ColorType::Rgb);
        assert_eq!(&buf[..info.buffer_size()], &rgb[..]);
    }

    #[test]
    fn mismatched_frames_are_refused() {
        assert!(side_by_side(&[]).is_err());
        let e = side_by_side(&[frame(2, 2, 0), frame(2, 3, 0)]).unwrap_err();
        assert!(e.to_string().contains("3 rows"), "{e}");
        assert!(png(2, 2, &[0; 5]).is_err());
    }
}
