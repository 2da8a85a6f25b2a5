//! Camera frames in a recording: JPEG (encoded by `jpeg-encoder`, decoded by `zune-jpeg`,
//! both pure Rust) inside a protobuf `foxglove.CompressedImage` message.
//!
//! The message is encoded here by hand (it has four fields); its schema is Foxglove's own
//! `FileDescriptorSet` (`foxglove_compressed_image.fds`, written by
//! `scripts/make_foxglove_descriptor.py` from PyPI `foxglove-schemas-protobuf`).
//!
//! ```text
//! message CompressedImage {
//!   google.protobuf.Timestamp timestamp = 1;  // { int64 seconds = 1; int32 nanos = 2; }
//!   string frame_id = 4;                      // the camera name
//!   bytes data = 2;                           // the JPEG file
//!   string format = 3;                        // "jpeg"
//! }
//! ```

use std::time::Duration;

/// Foxglove's `FileDescriptorSet` of `foxglove/CompressedImage.proto` and its import
/// `google/protobuf/timestamp.proto`.
pub const COMPRESSED_IMAGE_DESCRIPTOR: &[u8] = include_bytes!("foxglove_compressed_image.fds");

/// A decoded `foxglove.CompressedImage`.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct CompressedImage {
    /// `timestamp`.
    pub time: Duration,
    /// `frame_id`.
    pub frame_id: String,
    /// `data`.
    pub data: Vec<u8>,
    /// `format`.
    pub format: String,
}

fn put_varint(out: &mut Vec<u8>, mut v: u64) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

fn put_len_field(out: &mut Vec<u8>, field: u32, bytes: &[u8]) {
    put_varint(out, u64::from(field << 3 | 2));
    put_varint(out, bytes.len() as u64);
    out.extend_from_slice(bytes);
}

/// Encodes a `foxglove.CompressedImage` into `out` (cleared first). Fields go in field-number
/// order, as protobuf serialisers write them.
pub fn encode_compressed_image(
    out: &mut Vec<u8>,
    time: Duration,
    frame_id: &str,
    data: &[u8],
    format: &str,
) {
    out.clear();
    let mut ts = Vec::with_capacity(16);
    let (secs, nanos) = (time.as_secs(), time.subsec_nanos());
    if secs != 0 {
        put_varint(&mut ts, 1 << 3);
        put_varint(&mut ts, secs);
    }
    if nanos != 0 {
        put_varint(&mut ts, 2 << 3);
        put_varint(&mut ts, u64::from(nanos));
    }
    put_len_field(out, 1, &ts);
    if !data.is_empty() {
        put_len_field(out, 2, data);
    }
    if !format.is_empty() {
        put_len_field(out, 3, format.as_bytes());
    }
    if !frame_id.is_empty() {
        put_len_field(out, 4, frame_id.as_bytes());
    }
}

struct Cursor<'a> {
    buf: &'a [u8],
    at: usize,
}

impl<'a> Cursor<'a> {
    fn varint(&mut self) -> Result<u64, String> {
        let mut v = 0u64;
        for shift in (0..64).step_by(7) {
            let b = *self
                .buf
                .get(self.at)
                .ok_or("protobuf message ends inside a varint")?;
            self.at += 1;
            v |= u64::from(b & 0x7f) << shift;
            if b & 0x80 == 0 {
                return Ok(v);
            }
        }
        Err("protobuf varint longer than 10 bytes".into())
    }
    fn bytes(&mut self) -> Result<&'a [u8], String> {
        let n = self.varint()? as usize;
        let end = self
            .at
            .checked_add(n)
            .filter(|&e| e <= self.buf.len())
            .ok_or_else(|| format!("protobuf field of {n} bytes runs past the message"))?;
        let s = &self.buf[self.at..end];
        self.at = end;
        Ok(s)
    }
    fn skip(&mut self, wire: u64) -> Result<(), String> {
        match wire {
            0 => self.varint().map(|_| ()),
            1 => self.advance(8),
            2 => self.bytes().map(|_| ()),
            5 => self.advance(4),
            w => Err(format!("unsupported protobuf wire type {w}")),
        }
    }
    fn advance(&mut self, n: usize) -> Result<(), String> {
        if self.at + n > self.buf.len() {
            return Err("protobuf message ends inside a fixed-size field".into());
        }
        self.at += n;
        Ok(())
    }
}

fn decode_timestamp(buf: &[u8]) -> Result<Duration, String> {
    let mut c = Cursor { buf, at: 0 };
    let (mut secs, mut nanos) = (0i64, 0i64);
    while c.at < buf.len() {
        let key = c.varint()?;
        match (key >> 3, key & 7) {
            (1, 0) => secs = c.varint()? as i64,
            (2, 0) => nanos = c.varint()? as i32 as i64,
            (_, w) => c.skip(w)?,
        }
    }
    if secs < 0 || !(0..1_000_000_000).contains(&nanos) {
        return Err(format!("timestamp {secs} s {nanos} ns is not a rig time"));
    }
    Ok(Duration::new(secs as u64, nanos as u32))
}

/// Decodes a `foxglove.CompressedImage` (unknown fields are skipped, as protobuf requires).
pub fn decode_compressed_image(buf: &[u8]) -> Result<CompressedImage, String> {
    let mut c = Cursor { buf, at: 0 };
    let mut out = CompressedImage::default();
    while c.at < buf.len() {
        let key = c.varint()?;
        let utf8 = |b: &[u8], what: &str| {
            String::from_utf8(b.to_vec()).map_err(|_| format!("`{what}` is not UTF-8"))
        };
        match (key >> 3, key & 7) {
            (1, 2) => out.time = decode_timestamp(c.bytes()?)?,
            (2, 2) => out.data = c.bytes()?.to_vec(),
            (3, 2) => out.format = utf8(c.bytes()?, "format")?,
            (4, 2) => out.frame_id = utf8(c.bytes()?, "frame_id")?,
            (_, w) => c.skip(w)?,
        }
    }
    Ok(out)
}

/// Encodes `height x width` RGB bytes as a baseline JPEG at `quality` (1-100) into `out`
/// (cleared first).
pub fn encode_jpeg(
    out: &mut Vec<u8>,
    rgb: &[u8],
    width: usize,
    height: usize,
    quality: u8,
) -> Result<(), String> {
    out.clear();
    let (w, h) = match (u16::try_from(width), u16::try_from(height)) {
        (Ok(w), Ok(h)) if w > 0 && h > 0 => (w, h),
        _ => return Err(format!("{width}x{height} frame cannot be a JPEG")),
    };
    if rgb.len() != width * height * 3 {
        return Err(format!(
            "{width}x{height} frame holds {} bytes, expected {}",
            rgb.len(),
            width * height * 3
        ));
    }
    let encoder = jpeg_encoder::Encoder::new(&mut *out, quality.clamp(1, 100));
    encoder
        .encode(rgb, w, h, jpeg_encoder::ColorType::Rgb)
        .map_err(|e| format!("JPEG encoder: {e}"))
}

/// Decodes a JPEG into RGB bytes; returns `(width, height, rgb)`.
pub fn decode_jpeg(data: &[u8]) -> Result<(usize, usize, Vec<u8>), String> {
    use zune_jpeg::zune_core::bytestream::ZCursor;
    use zune_jpeg::zune_core::colorspace::ColorSpace;
    use zune_jpeg::zune_core::options::DecoderOptions;
    let options = DecoderOptions::default()
        .jpeg_set_out_colorspace(ColorSpace::RGB)
        .set_strict_mode(true);
    let mut decoder = zune_jpeg::JpegDecoder::new_with_options(ZCursor::new(data), options);
    let rgb = decoder.decode().map_err(|e| format!("JPEG: {e:?}"))?;
    let info = decoder.info().ok_or("JPEG without a frame header")?;
    let (w, h) = (info.width as usize, info.height as usize);
    if rgb.len() != w * h * 3 {
        return Err(format!(
            "JPEG decoded to {} bytes for {w}x{h} RGB",
            rgb.len()
        ));
    }
    Ok((w, h, rgb))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn compressed_image_round_trips_and_matches_hand_encoded_bytes() {
        let mut out = Vec::new();
        encode_compressed_image(&mut out, Duration::new(2, 5), "top", &[9, 8], "jpeg");
        // Hand-encoded: field 1 (len 4: 08 02 10 05), field 2 (len 2), field 3 "jpeg",
        // field 4 "top".
        let want = [
            0x0a, 4, 0x08, 2, 0x10, 5, 0x12, 2, 9, 8, 0x1a, 4, b'j', b'p', b'e', b'g', 0x22, 3,
            b't', b'o', b'p',
        ];
        assert_eq!(out, want);
        let back = decode_compressed_image(&out).unwrap();
        assert_eq!(back.time, Duration::new(2, 5));
        assert_eq!(back.frame_id, "top");
        assert_eq!(back.data, [9, 8]);
        assert_eq!(back.format, "jpeg");
        assert!(decode_compressed_image(&out[..out.len() - 1]).is_err());
    }

    #[test]
    fn jpeg_round_trip_is_close() {
        let (w, h) = (40, 24);
        let rgb: Vec<u8> = (0..w * h * 3)
            .map(|i| ((i / 3 % w) * 6 + (i % 3) * 20) as u8)
            .collect();
        let mut jpeg = Vec::new();
        encode_jpeg(&mut jpeg, &rgb, w, h, 95).unwrap();
        let (w2, h2, back) = decode_jpeg(&jpeg).unwrap();
        assert_eq!((w2, h2), (w, h));
        let mae: f64 = rgb
            .iter()
            .zip(&back)
            .map(|(a, b)| (*a as f64 - *b as f64).abs())
            .sum::<f64>()
            / rgb.len() as f64;
        assert!(mae < 3.0, "mean abs error {mae}");
        assert!(decode_jpeg(&jpeg[..jpeg.len() / 2]).is_err());
        assert!(encode_jpeg(&mut jpeg, &rgb[1..], w, h, 90).is_err());
    }
}
