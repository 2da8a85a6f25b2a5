//! Camera pixel formats to RGB: packed YUYV (4:2:2, BT.601 as V4L2 defines it) and Motion-JPEG,
//! decoded with the pure-Rust `zune-jpeg`.
//!
//! **YUYV.** Each pair of pixels is `Y0 U Y1 V`; the pair shares its chroma (replicated, not
//! interpolated, as in V4L2's description of the format and in OpenCV's `COLOR_YUV2RGB_YUYV`).
//! V4L2's default encoding for these cameras is BT.601 (`Kr = 0.299`, `Kb = 0.114`) with limited
//! quantization (Y in 16..235, Cb/Cr in 16..240); a driver that reports full range gets the
//! full-range matrix (JFIF's). The matrix runs in 16-bit fixed point and rounds to nearest; it
//! is within one level of the exact float64 conversion, and equal to it almost everywhere.
//!
//! **MJPEG.** Many UVC cameras send baseline JPEG frames without a Huffman table segment (DHT):
//! Motion-JPEG's "AVI1" convention says the decoder must use the standard tables of ITU-T T.81
//! Annex K.3. [`MjpegDecoder`] looks for a DHT before the first SOS and, when there is none,
//! inserts those standard tables (whether or not the frame carries the AVI1 APP0 marker).

use super::CameraError;
use zune_jpeg::zune_core::bytestream::ZCursor;
use zune_jpeg::zune_core::colorspace::ColorSpace;
use zune_jpeg::zune_core::options::DecoderOptions;
use zune_jpeg::JpegDecoder;

/// A frame format as it arrives from a camera.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PixelFormat {
    /// Motion-JPEG (V4L2 `MJPG`): one baseline JPEG per frame.
    Mjpeg,
    /// Packed YUV 4:2:2 (V4L2 `YUYV`): `Y0 U Y1 V` per pixel pair.
    Yuyv,
}

impl PixelFormat {
    /// The V4L2 four-character code.
    pub fn fourcc(self) -> [u8; 4] {
        match self {
            PixelFormat::Mjpeg => *b"MJPG",
            PixelFormat::Yuyv => *b"YUYV",
        }
    }

    /// The format of a V4L2 four-character code, if it is one of ours.
    pub fn from_fourcc(code: [u8; 4]) -> Option<Self> {
        match &code {
            b"MJPG" => Some(PixelFormat::Mjpeg),
            b"YUYV" => Some(PixelFormat::Yuyv),
            _ => None,
        }
    }
}

impl std::fmt::Display for PixelFormat {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            PixelFormat::Mjpeg => "MJPG",
            PixelFormat::Yuyv => "YUYV",
        })
    }
}

/// Quantization of Y'CbCr samples.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum YuvRange {
    /// Y in 16..=235, Cb and Cr in 16..=240 (V4L2's default for BT.601).
    #[default]
    Limited,
    /// Every component in 0..=255 (JFIF).
    Full,
}

const FIX: i32 = 16;
const HALF: i32 = 1 << (FIX - 1);

/// The BT.601 matrix in 16-bit fixed point: (y offset, y gain, V->R, U->G, V->G, U->B).
struct Matrix {
    y0: i32,
    y: i32,
    rv: i32,
    gu: i32,
    gv: i32,
    bu: i32,
}

fn fixed(x: f64) -> i32 {
    (x * f64::from(1 << FIX)).round() as i32
}

impl Matrix {
    fn bt601(range: YuvRange) -> Matrix {
        let (kr, kb) = (0.299, 0.114);
        let kg = 1.0 - kr - kb;
        // Scale of Y and of chroma to full-range units.
        let (y0, ys, cs) = match range {
            YuvRange::Limited => (16, 255.0 / 219.0, 255.0 / 224.0),
            YuvRange::Full => (0, 1.0, 1.0),
        };
        Matrix {
            y0,
            y: fixed(ys),
            rv: fixed(cs * 2.0 * (1.0 - kr)),
            gu: fixed(cs * 2.0 * (1.0 - kb) * kb / kg),
            gv: fixed(cs * 2.0 * (1.0 - kr) * kr / kg),
            bu: fixed(cs * 2.0 * (1.0 - kb)),
        }
    }
}

#[inline(always)]
fn clamp8(v: i32) -> u8 {
    (v >> FIX).clamp(0, 255) as u8
}

/// Converts one packed YUYV image (`stride` bytes per row, at least `2 * width`) to RGB into
/// `out` (resized to `height * width * 3`). `width` must be even.
pub fn yuyv_to_rgb(
    src: &[u8],
    width: usize,
    height: usize,
    stride: usize,
    range: YuvRange,
    out: &mut Vec<u8>,
) -> Result<(), CameraError> {
    if width == 0 || height == 0 || !width.is_multiple_of(2) {
        return Err(CameraError::BadFrame {
            reason: format!("YUYV frame of {width}x{height}: width must be even and non-zero"),
        });
    }
    if stride < 2 * width {
        return Err(CameraError::BadFrame {
            reason: format!("YUYV stride {stride} is shorter than a row of {width} pixels"),
        });
    }
    let need = stride * (height - 1) + 2 * width;
    if src.len() < need {
        return Err(CameraError::BadFrame {
            reason: format!(
                "YUYV frame of {width}x{height} (stride {stride}) needs {need} bytes, got {}",
                src.len()
            ),
        });
    }
    let m = Matrix::bt601(range);
    out.resize(width * height * 3, 0);
    for (row, dst) in out.chunks_exact_mut(width * 3).enumerate() {
        let line = &src[row * stride..row * stride + 2 * width];
        for (px, rgb) in line.chunks_exact(4).zip(dst.chunks_exact_mut(6)) {
            let u = i32::from(px[1]) - 128;
            let v = i32::from(px[3]) - 128;
            let r = m.rv * v + HALF;
            let g = HALF - m.gu * u - m.gv * v;
            let b = m.bu * u + HALF;
            for (k, y) in [px[0], px[2]].into_iter().enumerate() {
                let y = m.y * (i32::from(y) - m.y0);
                rgb[3 * k] = clamp8(y + r);
                rgb[3 * k + 1] = clamp8(y + g);
                rgb[3 * k + 2] = clamp8(y + b);
            }
        }
    }
    Ok(())
}

/// The standard Huffman tables of ITU-T T.81 Annex K.3 (luminance and chrominance, DC and AC)
/// as one DHT segment, marker included: what Motion-JPEG frames without a DHT are coded with.
pub const STANDARD_DHT: [u8; 420] = standard_dht();

const DC_LUMA_BITS: [u8; 16] = [0, 1, 5, 1, 1, 1, 1, 1, 1, 0, 0, 0, 0, 0, 0, 0];
const DC_CHROMA_BITS: [u8; 16] = [0, 3, 1, 1, 1, 1, 1, 1, 1, 1, 1, 0, 0, 0, 0, 0];
const DC_VALUES: [u8; 12] = [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11];
const AC_LUMA_BITS: [u8; 16] = [0, 2, 1, 3, 3, 2, 4, 3, 5, 5, 4, 4, 0, 0, 1, 0x7d];
const AC_LUMA_VALUES: [u8; 162] = [
    0x01, 0x02, 0x03, 0x00, 0x04, 0x11, 0x05, 0x12, 0x21, 0x31, 0x41, 0x06, 0x13, 0x51, 0x61, 0x07,
    0x22, 0x71, 0x14, 0x32, 0x81, 0x91, 0xa1, 0x08, 0x23, 0x42, 0xb1, 0xc1, 0x15, 0x52, 0xd1, 0xf0,
    0x24, 0x33, 0x62, 0x72, 0x82, 0x09, 0x0a, 0x16, 0x17, 0x18, 0x19, 0x1a, 0x25, 0x26, 0x27, 0x28,
    0x29, 0x2a, 0x34, 0x35, 0x36, 0x37, 0x38, 0x39, 0x3a, 0x43, 0x44, 0x45, 0x46, 0x47, 0x48, 0x49,
    0x4a, 0x53, 0x54, 0x55, 0x56, 0x57, 0x58, 0x59, 0x5a, 0x63, 0x64, 0x65, 0x66, 0x67, 0x68, 0x69,
    0x6a, 0x73, 0x74, 0x75, 0x76, 0x77, 0x78, 0x79, 0x7a, 0x83, 0x84, 0x85, 0x86, 0x87, 0x88, 0x89,
    0x8a, 0x92, 0x93, 0x94, 0x95, 0x96, 0x97, 0x98, 0x99, 0x9a, 0xa2, 0xa3, 0xa4, 0xa5, 0xa6, 0xa7,
    0xa8, 0xa9, 0xaa, 0xb2, 0xb3, 0xb4, 0xb5, 0xb6, 0xb7, 0xb8, 0xb9, 0xba, 0xc2, 0xc3, 0xc4, 0xc5,
    0xc6, 0xc7, 0xc8, 0xc9, 0xca, 0xd2, 0xd3, 0xd4, 0xd5, 0xd6, 0xd7, 0xd8, 0xd9, 0xda, 0xe1, 0xe2,
    0xe3, 0xe4, 0xe5, 0xe6, 0xe7, 0xe8, 0xe9, 0xea, 0xf1, 0xf2, 0xf3, 0xf4, 0xf5, 0xf6, 0xf7, 0xf8,
    0xf9, 0xfa,
];
const AC_CHROMA_BITS: [u8; 16] = [0, 2, 1, 2, 4, 4, 3, 4, 7, 5, 4, 4, 0, 1, 2, 0x77];
const AC_CHROMA_VALUES: [u8; 162] = [
    0x00, 0x01, 0x02, 0x03, 0x11, 0x04, 0x05, 0x21, 0x31, 0x06, 0x12, 0x41, 0x51, 0x07, 0x61, 0x71,
    0x13, 0x22, 0x32, 0x81, 0x08, 0x14, 0x42, 0x91, 0xa1, 0xb1, 0xc1, 0x09, 0x23, 0x33, 0x52, 0xf0,
    0x15, 0x62, 0x72, 0xd1, 0x0a, 0x16, 0x24, 0x34, 0xe1, 0x25, 0xf1, 0x17, 0x18, 0x19, 0x1a, 0x26,
    0x27, 0x28, 0x29, 0x2a, 0x35, 0x36, 0x37, 0x38, 0x39, 0x3a, 0x43, 0x44, 0x45, 0x46, 0x47, 0x48,
    0x49, 0x4a, 0x53, 0x54, 0x55, 0x56, 0x57, 0x58, 0x59, 0x5a, 0x63, 0x64, 0x65, 0x66, 0x67, 0x68,
    0x69, 0x6a, 0x73, 0x74, 0x75, 0x76, 0x77, 0x78, 0x79, 0x7a, 0x82, 0x83, 0x84, 0x85, 0x86, 0x87,
    0x88, 0x89, 0x8a, 0x92, 0x93, 0x94, 0x95, 0x96, 0x97, 0x98, 0x99, 0x9a, 0xa2, 0xa3, 0xa4, 0xa5,
    0xa6, 0xa7, 0xa8, 0xa9, 0xaa, 0xb2, 0xb3, 0xb4, 0xb5, 0xb6, 0xb7, 0xb8, 0xb9, 0xba, 0xc2, 0xc3,
    0xc4, 0xc5, 0xc6, 0xc7, 0xc8, 0xc9, 0xca, 0xd2, 0xd3, 0xd4, 0xd5, 0xd6, 0xd7, 0xd8, 0xd9, 0xda,
    0xe2, 0xe3, 0xe4, 0xe5, 0xe6, 0xe7, 0xe8, 0xe9, 0xea, 0xf2, 0xf3, 0xf4, 0xf5, 0xf6, 0xf7, 0xf8,
    0xf9, 0xfa,
];

const fn standard_dht() -> [u8; 420] {
    let mut s = [0u8; 420];
    // FF C4, length 418 (= 2 + 4 * 17 + 12 + 162 + 12 + 162).
    s[0] = 0xff;
    s[1] = 0xc4;
    s[2] = 0x01;
    s[3] = 0xa2;
    let mut at = 4;
    // (class << 4 | id, bits, values): DC 0, AC 0, DC 1, AC 1.
    let tables: [(u8, &[u8; 16], &[u8]); 4] = [
        (0x00, &DC_LUMA_BITS, &DC_VALUES),
        (0x10, &AC_LUMA_BITS, &AC_LUMA_VALUES),
        (0x01, &DC_CHROMA_BITS, &DC_VALUES),
        (0x11, &AC_CHROMA_BITS, &AC_CHROMA_VALUES),
    ];
    let mut t = 0;
    while t < 4 {
        let (tc, bits, vals) = tables[t];
        s[at] = tc;
        at += 1;
        let mut i = 0;
        while i < 16 {
            s[at] = bits[i];
            at += 1;
            i += 1;
        }
        let mut i = 0;
        while i < vals.len() {
            s[at] = vals[i];
            at += 1;
            i += 1;
        }
        t += 1;
    }
    assert!(at == 420);
    s
}

/// Where a JPEG's header ends: the offset of the first SOS marker, and whether a DHT segment
/// comes before it.
pub fn scan_header(jpeg: &[u8]) -> Result<(usize, bool), String> {
    if jpeg.len() < 4 || jpeg[0] != 0xff || jpeg[1] != 0xd8 {
        return Err(format!(
            "not a JPEG (no SOI marker; {} bytes starting {:02x?})",
            jpeg.len(),
            &jpeg[..jpeg.len().min(4)]
        ));
    }
    let mut i = 2;
    let mut dht = false;
    loop {
        // Markers may be preceded by any number of 0xFF fill bytes.
        if i >= jpeg.len() || jpeg[i] != 0xff {
            return Err(format!(
                "JPEG header broken at byte {i}: expected a marker before the scan"
            ));
        }
        while i < jpeg.len() && jpeg[i] == 0xff {
            i += 1;
        }
        let Some(&marker) = jpeg.get(i) else {
            return Err("JPEG ends inside its header".into());
        };
        match marker {
            0xda => return Ok((i - 1, dht)),
            0xd9 => return Err("JPEG ends (EOI) before any scan".into()),
            0x01 | 0xd0..=0xd7 => {
                i += 1;
                continue;
            }
            0xc4 => dht = true,
            _ => {}
        }
        let Some(len) = jpeg.get(i + 1..i + 3) else {
            return Err("JPEG ends inside a marker segment".into());
        };
        let len = usize::from(u16::from_be_bytes([len[0], len[1]]));
        if len < 2 {
            return Err(format!(
                "JPEG marker {marker:02X} at byte {} has length {len}",
                i - 1
            ));
        }
        i += 1 + len;
    }
}

/// Decodes Motion-JPEG frames to RGB, supplying the standard Huffman tables to frames that
/// omit them. Keeps its scratch buffer between frames.
#[derive(Debug, Default)]
pub struct MjpegDecoder {
    patched: Vec<u8>,
}

impl MjpegDecoder {
    /// A decoder.
    pub fn new() -> Self {
        Self::default()
    }

    /// Decodes one frame into `out` (resized to `height * width * 3` RGB bytes); returns
    /// `(width, height)`.
    pub fn decode(
        &mut self,
        jpeg: &[u8],
        out: &mut Vec<u8>,
    ) -> Result<(usize, usize), CameraError> {
        let bad = |reason: String| CameraError::BadFrame { reason };
        let (sos, has_dht) = scan_header(jpeg).map_err(bad)?;
        // A frame cut short on the bus would decode to a partly grey image without complaint:
        // insist on the EOI marker (drivers may pad the buffer with zeros after it).
        let end = jpeg.iter().rposition(|&b| b != 0).unwrap_or(0);
        if end < sos + 2 || jpeg[end - 1..=end] != [0xff, 0xd9] {
            return Err(bad(format!(
                "truncated JPEG: no EOI marker at the end of {} bytes",
                jpeg.len()
            )));
        }
        let data: &[u8] = if has_dht {
            jpeg
        } else {
            self.patched.clear();
            self.patched.extend_from_slice(&jpeg[..sos]);
            self.patched.extend_from_slice(&STANDARD_DHT);
            self.patched.extend_from_slice(&jpeg[sos..]);
            &self.patched
        };
        let options = DecoderOptions::default()
            .jpeg_set_out_colorspace(ColorSpace::RGB)
            .set_strict_mode(false);
        let mut dec = JpegDecoder::new_with_options(ZCursor::new(data), options);
        dec.decode_headers()
            .map_err(|e| bad(format!("JPEG header: {e:?}")))?;
        let (w, h) = dec
            .dimensions()
            .ok_or_else(|| bad("JPEG without dimensions".into()))?;
        let size = dec
            .output_buffer_size()
            .ok_or_else(|| bad("JPEG without an output size".into()))?;
        if size != w * h * 3 {
            return Err(bad(format!(
                "JPEG of {w}x{h} decodes to {size} bytes, not RGB"
            )));
        }
        out.resize(size, 0);
        dec.decode_into(out)
            .map_err(|e| bad(format!("JPEG data: {e:?}")))?;
        Ok((w, h))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn yuyv1(y: u8, u: u8, v: u8, range: YuvRange) -> [u8; 3] {
        let mut out = Vec::new();
        yuyv_to_rgb(&[y, u, y, v], 2, 1, 4, range, &mut out).unwrap();
        assert_eq!(out[..3], out[3..]);
        [out[0], out[1], out[2]]
    }

    #[test]
    fn yuyv_limited_range_hand_computed() {
        let l = YuvRange::Limited;
        // Black and white points of limited range.
        assert_eq!(yuyv1(16, 128, 128, l), [0, 0, 0]);
        assert_eq!(yuyv1(235, 128, 128, l), [255, 255, 255]);
        // Mid grey: 1.164383 * (126 - 16) = 128.08.
        assert_eq!(yuyv1(126, 128, 128, l), [128, 128, 128]);
        // BT.601 75 % colour bars (SMPTE EG 1 values, Y'CbCr 8 bit): red is Y 65, Cb 100,
        // Cr 212 -> R = 1.1644*49 + 1.5960*84 = 191.1, G = 57.05 + 10.97 - 68.29 = -0.27 -> 0,
        // B = 57.05 - 56.48 = 0.57 -> 1.
        assert_eq!(yuyv1(65, 100, 212, l), [191, 0, 1]);
        // 75 % green: Y 112, Cb 72, Cr 58 -> R = 111.78 - 111.72 = 0.06, G = 111.78 + 21.94 +
        // 56.91 = 190.63, B = 111.78 - 112.96 -> 0.
        assert_eq!(yuyv1(112, 72, 58, l), [0, 191, 0]);
        // Chroma saturates: a blue far outside the gamut clamps to 255.
        assert_eq!(yuyv1(235, 240, 128, l)[2], 255);
    }

    #[test]
    fn yuyv_full_range_hand_computed() {
        let f = YuvRange::Full;
        assert_eq!(yuyv1(0, 128, 128, f), [0, 0, 0]);
        assert_eq!(yuyv1(255, 128, 128, f), [255, 255, 255]);
        // Y 76, Cb 85, Cr 255 (JFIF red): R = 76 + 1.402 * 127 = 254.05, G = 76 + 0.344136 * 43
        // - 0.714136 * 127 = -0.1 -> 0, B = 76 - 1.772 * 43 = -0.2 -> 0.
        assert_eq!(yuyv1(76, 85, 255, f), [254, 0, 0]);
    }

    #[test]
    fn yuyv_pairs_share_chroma_and_rows_honour_stride() {
        // 2x2 pixels, stride 6 (2 padding bytes per row).
        let src = [
            16, 128, 235, 128, 9, 9, // row 0: black, white
            235, 128, 16, 128, 9, 9, // row 1: white, black
        ];
        let mut out = Vec::new();
        yuyv_to_rgb(&src, 2, 2, 6, YuvRange::Limited, &mut out).unwrap();
        let w = [255u8; 3];
        let k = [0u8; 3];
        assert_eq!(out, [k, w, w, k].concat());
    }

    #[test]
    fn yuyv_rejects_bad_geometry() {
        let mut out = Vec::new();
        let e = yuyv_to_rgb(&[0; 6], 3, 1, 6, YuvRange::Limited, &mut out).unwrap_err();
        assert!(e.to_string().contains("even"), "{e}");
        let e = yuyv_to_rgb(&[0; 7], 2, 2, 4, YuvRange::Limited, &mut out).unwrap_err();
        assert!(e.to_string().contains("needs 8 bytes, got 7"), "{e}");
        let e = yuyv_to_rgb(&[0; 16], 4, 2, 6, YuvRange::Limited, &mut out).unwrap_err();
        assert!(e.to_string().contains("stride 6"), "{e}");
    }

    #[test]
    fn standard_dht_is_well_formed() {
        // Length field and per-table counts (bits sum to the number of values: 12, 162).
        assert_eq!(u16::from_be_bytes([STANDARD_DHT[2], STANDARD_DHT[3]]), 418);
        let mut at = 4;
        for (tc, n) in [(0x00, 12), (0x10, 162), (0x01, 12), (0x11, 162)] {
            assert_eq!(STANDARD_DHT[at], tc);
            let bits: usize = STANDARD_DHT[at + 1..at + 17]
                .iter()
                .map(|&b| b as usize)
                .sum();
            assert_eq!(bits, n);
            at += 17 + n;
        }
        assert_eq!(at, 420);
    }

    #[test]
    fn header_scan_errors_are_clear() {
        assert!(scan_header(b"GIF89a").unwrap_err().contains("no SOI"));
        assert!(scan_header(&[0xff, 0xd8, 0xff, 0xd9])
            .unwrap_err()
            .contains("before any scan"));
        assert!(scan_header(&[0xff, 0xd8, 0xff, 0xe0, 0x00, 0x10, 1])
            .unwrap_err()
            .contains("broken at byte 20"));
        let mut m = MjpegDecoder::new();
        let e = m.decode(&[0, 1, 2, 3], &mut Vec::new()).unwrap_err();
        assert!(matches!(e, CameraError::BadFrame { .. }), "{e}");
    }
}
