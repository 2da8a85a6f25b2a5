"""Independent references for robot::camera::decode (driven by robot/tests/camera.rs).

  camera_reference.py yuyv IN W H STRIDE RANGE OUT
      IN holds packed YUYV bytes; OUT gets float64 RGB (before rounding), H x W x 3, from the
      BT.601 definition: the inverse of the R'G'B' -> Y'CbCr matrix (Kr = 0.299, Kb = 0.114),
      with limited (16..235 / 16..240) or full quantization, chroma shared by pixel pairs.
  camera_reference.py jpeg DIR SUBSAMPLING
      Writes DIR/image.jpg (a synthetic 160x120 picture encoded by Pillow at quality 85 with
      the standard Huffman tables, 4:2:2 if SUBSAMPLING is 1, 4:2:0 if 2) and DIR/image.rgb
      (Pillow's own decoding of that file, H x W x 3 bytes).
"""

import sys
from pathlib import Path

import numpy as np


def yuyv(src, w, h, stride, rng, out):
    raw = np.frombuffer(Path(src).read_bytes(), dtype=np.uint8)
    rows = np.stack([raw[r * stride : r * stride + 2 * w] for r in range(h)]).astype(np.float64)
    y = rows[:, 0::2]  # Y0, Y1 of every pair
    u = np.repeat(rows[:, 1::4], 2, axis=1)
    v = np.repeat(rows[:, 3::4], 2, axis=1)
    kr, kb = 0.299, 0.114
    kg = 1 - kr - kb
    # Forward matrix from normalised R'G'B' (0..1) to Y' (0..1) and Pb, Pr (-0.5..0.5).
    fwd = np.array(
        [
            [kr, kg, kb],
            [-0.5 * kr / (1 - kb), -0.5 * kg / (1 - kb), 0.5],
            [0.5, -0.5 * kg / (1 - kr), -0.5 * kb / (1 - kr)],
        ]
    )
    inv = np.linalg.inv(fwd)
    if rng == "limited":
        yn = (y - 16) / 219
        pb = (u - 128) / 224
        pr = (v - 128) / 224
    else:
        yn = y / 255
        pb = (u - 128) / 255
        pr = (v - 128) / 255
    ypp = np.stack([yn, pb, pr], axis=-1)
    rgb = ypp @ inv.T * 255
    Path(out).write_bytes(np.ascontiguousarray(rgb, dtype="<f8").tobytes())


def jpeg(out_dir, subsampling):
    from PIL import Image

    h, w = 120, 160
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    img = np.zeros((h, w, 3))
    img[..., 0] = 255 * xx / (w - 1)
    img[..., 1] = 255 * yy / (h - 1)
    img[..., 2] = 127 + 120 * np.sin(xx / 7) * np.cos(yy / 5)
    # Saturated blocks with hard edges, and a little noise: chroma edges and high frequencies.
    img[20:50, 30:70] = [250, 20, 20]
    img[60:100, 90:140] = [20, 40, 240]
    img += np.random.default_rng(7).normal(0, 6, img.shape)
    pic = Image.fromarray(np.clip(img, 0, 255).round().astype(np.uint8), "RGB")
    d = Path(out_dir)
    pic.save(d / "image.jpg", "JPEG", quality=85, subsampling=int(subsampling), optimize=False)
    back = np.asarray(Image.open(d / "image.jpg").convert("RGB"))
    (d / "image.rgb").write_bytes(np.ascontiguousarray(back).tobytes())


if __name__ == "__main__":
    if sys.argv[1] == "yuyv":
        src, w, h, stride, rng, out = sys.argv[2:8]
        yuyv(src, int(w), int(h), int(stride), rng, out)
    elif sys.argv[1] == "jpeg":
        jpeg(sys.argv[2], sys.argv[3])
    else:
        sys.exit(f"unknown mode {sys.argv[1]}")
