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
