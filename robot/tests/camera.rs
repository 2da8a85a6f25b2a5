//! Camera frame decoding against independent references: the BT.601 definition evaluated in
//! float64 by numpy (YUYV), and Pillow (libjpeg) for JPEG, including Motion-JPEG frames whose
//! Huffman tables were stripped as UVC cameras send them. The Python side is
//! `tests/camera_reference.py`, run with the test environment's interpreter.

use robot::camera::decode::{scan_header, yuyv_to_rgb, MjpegDecoder, YuvRange};
use std::path::{Path, PathBuf};
use std::process::Command;

/// The interpreter named by AUTOINTERVENE_PYTHON (set by scripts/test-env.sh), else `python3`.
fn python() -> String {
    std::env::var("AUTOINTERVENE_PYTHON").unwrap_or_else(|_| "python3".to_string())
}

fn reference(args: &[&str]) {
    let py = python();
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/camera_reference.py");
    let out = Command::new(&py)
        .arg(&script)
        .args(args)
        .output()
        .unwrap_or_else(|e| {
            panic!(
                "cannot run {py} {}: {e}. Install the test environment with scripts/test.sh \
                 (or scripts/setup-test-env.sh and `source scripts/test-env.sh`)",
                script.display()
            )
        });
    assert!(
        out.status.success(),
        "{py} {} {args:?} failed ({}): {}\nThe camera references need numpy and Pillow \
         (scripts/requirements-test.txt, installed into .venv by scripts/test.sh)",
        script.display(),
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
}

/// A small deterministic generator (xorshift), so the YUYV bytes cover the whole byte range.
fn bytes(n: usize, mut s: u64) -> Vec<u8> {
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 24) as u8
        })
        .collect()
}

fn check_yuyv(range: YuvRange, name: &str) {
    let (w, h, stride) = (64usize, 37usize, 64 * 2 + 8);
    let src = bytes(stride * h, 0x9e37_79b9_7f4a_7c15);
    let dir = tempfile::tempdir().unwrap();
    let inp = dir.path().join("in.yuyv");
    let out = dir.path().join("out.f64");
    std::fs::write(&inp, &src).unwrap();
    reference(&[
        "yuyv",
        inp.to_str().unwrap(),
        &w.to_string(),
        &h.to_string(),
        &stride.to_string(),
        name,
        out.to_str().unwrap(),
    ]);
    let want: Vec<f64> = std::fs::read(&out)
        .unwrap()
        .chunks_exact(8)
        .map(|b| f64::from_le_bytes(b.try_into().unwrap()))
        .collect();
    let mut got = Vec::new();
    yuyv_to_rgb(&src, w, h, stride, range, &mut got).unwrap();
    assert_eq!(got.len(), want.len());
    let mut exact = 0;
    for (i, (&g, &r)) in got.iter().zip(&want).enumerate() {
        let r8 = r.round().clamp(0.0, 255.0);
        let d = (f64::from(g) - r8).abs();
        assert!(
            d <= 1.0,
            "{name} pixel {} channel {}: got {g}, reference {r:.3}",
            i / 3,
            i % 3
        );
        // Off by one only where the exact value sits on a rounding boundary.
        if d == 0.0 {
            exact += 1;
        } else {
            assert!((r - r.floor() - 0.5).abs() < 0.01, "{name}: {g} vs {r:.4}");
        }
    }
    assert!(
        exact * 1000 >= got.len() * 995,
        "{name}: only {exact} of {} exact",
        got.len()
    );
}

#[test]
fn yuyv_limited_range_matches_the_bt601_definition() {
    check_yuyv(YuvRange::Limited, "limited");
}

#[test]
fn yuyv_full_range_matches_the_bt601_definition() {
    check_yuyv(YuvRange::Full, "full");
}

/// Removes every DHT segment from a JPEG's header, the way UVC cameras send MJPEG frames.
fn strip_dht(jpeg: &[u8]) -> Vec<u8> {
    let (sos, has_dht) = scan_header(jpeg).unwrap();
    assert!(has_dht, "the reference JPEG should carry its tables");
    let mut out = jpeg[..2].to_vec();
    let mut i = 2;
    while i < sos {
        assert_eq!(jpeg[i], 0xff);
        let marker = jpeg[i + 1];
        let len = usize::from(u16::from_be_bytes([jpeg[i + 2], jpeg[i + 3]]));
        if marker != 0xc4 {
            out.extend_from_slice(&jpeg[i..i + 2 + len]);
        }
        i += 2 + len;
    }
    out.extend_from_slice(&jpeg[sos..]);
    assert!(!scan_header(&out).unwrap().1);
    out
}

fn pil_jpeg(dir: &Path, subsampling: &str) -> (Vec<u8>, Vec<u8>) {
    reference(&["jpeg", dir.to_str().unwrap(), subsampling]);
    (
        std::fs::read(dir.join("image.jpg")).unwrap(),
        std::fs::read(dir.join("image.rgb")).unwrap(),
    )
}

fn check_mjpeg(subsampling: &str) {
    let dir = tempfile::tempdir().unwrap();
    let (jpeg, pil_rgb) = pil_jpeg(dir.path(), subsampling);
    let stripped = strip_dht(&jpeg);
    assert!(stripped.len() + 400 < jpeg.len());

    // A plain JPEG decoder cannot read the stripped frame (it has no AVI1 marker either).
    let mut plain = zune_jpeg::JpegDecoder::new(zune_jpeg::zune_core::bytestream::ZCursor::new(
        &stripped[..],
    ));
    assert!(
        plain.decode().is_err(),
        "zune-jpeg decoded a DHT-less frame on its own"
    );

    let mut dec = MjpegDecoder::new();
    let mut full = Vec::new();
    assert_eq!(dec.decode(&jpeg, &mut full).unwrap(), (160, 120));
    let mut got = Vec::new();
    assert_eq!(dec.decode(&stripped, &mut got).unwrap(), (160, 120));
    // The inserted tables are the ones the encoder used: the same pixels, bit for bit.
    assert_eq!(got, full, "the standard tables decode differently");

    // Against libjpeg (through Pillow): IDCT and chroma upsampling differ slightly between
    // decoders, so compare statistics (measured: mean 0.18 / 0.35, max 4 / 5 levels for 4:2:2 /
    // 4:2:0); a wrong Huffman table would produce garbage instead.
    assert_eq!(got.len(), pil_rgb.len());
    let diffs: Vec<u32> = got
        .iter()
        .zip(&pil_rgb)
        .map(|(&a, &b)| u32::from(a.abs_diff(b)))
        .collect();
    let mean = diffs.iter().sum::<u32>() as f64 / diffs.len() as f64;
    let max = *diffs.iter().max().unwrap();
    let within2 = diffs.iter().filter(|&&d| d <= 2).count() as f64 / diffs.len() as f64;
    assert!(
        mean < 0.6 && max <= 8 && within2 > 0.99,
        "subsampling {subsampling}: mean |diff| {mean:.3}, max {max}, share within 2: {within2:.4}"
    );
}

#[test]
fn mjpeg_422_without_dht_decodes_like_libjpeg() {
    check_mjpeg("1");
}

#[test]
fn mjpeg_420_without_dht_decodes_like_libjpeg() {
    check_mjpeg("2");
}

#[test]
fn corrupt_mjpeg_is_a_bad_frame_not_a_panic() {
    let dir = tempfile::tempdir().unwrap();
    let (jpeg, _) = pil_jpeg(dir.path(), "1");
    let stripped = strip_dht(&jpeg);
    let mut dec = MjpegDecoder::new();
    let mut out = Vec::new();
    // Truncated at every 97th byte: an error, never a panic.
    for cut in (0..stripped.len()).step_by(97) {
        assert!(
            dec.decode(&stripped[..cut], &mut out).is_err(),
            "cut at {cut}"
        );
    }
    // Cut inside the entropy-coded data (as a frame loses its tail on the bus): refused, not
    // decoded to a half-grey picture.
    let e = dec
        .decode(&stripped[..stripped.len() - 500], &mut out)
        .unwrap_err();
    assert!(
        e.to_string().starts_with("bad frame: truncated JPEG"),
        "{e}"
    );
    // Zero padding after EOI (some drivers' bytesused covers it) is fine.
    let mut padded = stripped.clone();
    padded.extend_from_slice(&[0; 64]);
    assert_eq!(dec.decode(&padded, &mut out).unwrap(), (160, 120));
}
