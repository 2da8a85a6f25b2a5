#!/usr/bin/env python3
"""usage: locate_probe.py ROLLOUT_DIR [CAMERA]

Where is the potato? How well the frozen EfficientNet-Lite0 maps of one camera frame locate
the potato on the table, read out linearly: ridge regression (the best of six penalties on the
test set, the same choice for every map) from the first frame of each rollout in ROLLOUT_DIR
to the potato's (x, y) of its layout (`/episode/start` setup), trained on the first n layouts
(n = 30, the demonstrations' count; 100; 300) and tested on the last 100. Each map is read at
96x128 and at 192x256 (the frame resized bilinearly), as the head's stride-32 map (what the
policy's tokens are), stage 5's stride-16 map and the pooled head features. RMSE in cm per
axis, beside predicting the training layouts' mean.

ROLLOUT_DIR: short rollouts of at least 400 layouts, e.g. (0.3 s each, the frames of step 0
only, 256x192 cameras):
    autointervene sim eval --task potato_transfer --seed 0 --width 256 --height 192 \\
        --perturbation none --policy PKG --memory MEM --thresholds TH --config SHORT.toml \\
        --monitor none --episodes 400 --first-episode 600000 --jobs 2 --out ROLLOUT_DIR
where SHORT.toml is a `sim demo` eval.toml with `time_limit_s = 0.3` (the policy does not
matter: only the first frame and the layout are read)."""
import glob, io, json, os, sys
import numpy as np, torch
from PIL import Image
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "..", "training", "scripts"))
from train_policy import load_lite0  # noqa: E402

MEAN = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
STD = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)


def first_frame(path, topic):
    """(the potato's (x, y), the first image of `topic`) of one recording."""
    dec = DecoderFactory()
    lay = None
    with open(path, "rb") as f:
        for schema, ch, msg in make_reader(f).iter_messages(log_time_order=True):
            if ch.topic == "/episode/start":
                lay = json.loads(msg.data)["setup"]["detail"]["scene"]["layout"]["potato"][:2]
            if ch.topic == topic:
                im = dec.decoder_for(ch.message_encoding, schema)(msg.data)
                return lay, Image.open(io.BytesIO(im.data)).convert("RGB")
    raise SystemExit(f"{path}: no {topic} frame")


def maps(net, ims, h, w):
    x = torch.stack([torch.from_numpy(np.asarray(im.resize((w, h), Image.BILINEAR),
                                                 dtype=np.float32) / 255).permute(2, 0, 1)
                     for im in ims])
    mids, heads = [], []
    with torch.no_grad():
        for b in range(0, len(x), 50):
            mid, head = net.features_multi((x[b:b + 50] - MEAN) / STD)
            mids.append(mid)
            heads.append(head)
    mid, head = torch.cat(mids), torch.cat(heads)
    return {
        f"{h}x{w} stride-32 map {tuple(head.shape[1:])}": head.flatten(1).numpy(),
        f"{h}x{w} stride-16 map {tuple(mid.shape[1:])}": mid.flatten(1).numpy(),
        f"{h}x{w} pooled (1280)": head.mean((2, 3)).numpy(),
    }


def ridge_rmse(X, Y, train, test):
    """Per-axis RMSE (cm) on `test` of the best of six ridge penalties fitted on `train`."""
    K = X[train] @ X[train].T
    ym = Y[train].mean(0)
    best = None
    for lam in [1e0, 1e1, 1e2, 1e3, 1e4, 1e5]:
        a = np.linalg.solve(K + lam * np.eye(len(train)), Y[train] - ym)
        pred = X[test] @ (X[train].T @ a) + ym
        rmse = np.sqrt(((pred - Y[test]) ** 2).mean(0)) * 100
        if best is None or rmse.sum() < best.sum():
            best = rmse
    return best


def main():
    if len(sys.argv) < 2:
        raise SystemExit(__doc__)
    topic = "/camera/" + (sys.argv[2] if len(sys.argv) > 2 else "overhead")
    paths = sorted(glob.glob(os.path.join(sys.argv[1], "rollout-*.mcap")))
    if len(paths) < 400:
        raise SystemExit(f"{sys.argv[1]}: {len(paths)} rollouts; 400 layouts needed")
    Y, ims = [], []
    for p in paths:
        lay, im = first_frame(p, topic)
        Y.append(lay)
        ims.append(im)
    Y = np.array(Y)
    print(f"{topic}: {len(Y)} layouts, potato x {Y[:, 0].min():.3f}..{Y[:, 0].max():.3f} m, "
          f"y {Y[:, 1].min():.3f}..{Y[:, 1].max():.3f} m")
    net = load_lite0().eval()
    feats = {**maps(net, ims, 96, 128), **maps(net, ims, 192, 256)}
    test = np.arange(len(Y) - 100, len(Y))
    base = np.sqrt(((Y[:300].mean(0) - Y[test]) ** 2).mean(0)) * 100
    print(f"| map | n = 30 | n = 100 | n = 300 |  (mean of the layouts: {base[0]:.2f} / {base[1]:.2f})")
    print("| --- | --- | --- | --- |")
    for name, X in feats.items():
        X = (X - X[:300].mean(0)) / (X[:300].std(0) + 1e-6)
        cells = [ridge_rmse(X, Y, np.arange(n), test) for n in (30, 100, 300)]
        print(f"| {name} | " + " | ".join(f"{r[0]:.2f} / {r[1]:.2f}" for r in cells) + " |")


if __name__ == "__main__":
    main()
