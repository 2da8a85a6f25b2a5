#!/usr/bin/env python3
"""usage: embed_probe.py PKG LB_DIR HANDOFF_DIR

Does the policy's visual embedding see a 5 cm box shift? Per-view min cosine similarity of
query frames against a memory of training-demo frames, for several readouts of the same
backbone features: the package's (global mean), centred, and a 3x4 spatial grid (what the
policy's own transformer attends to)."""
import io, json, os, sys, glob
import numpy as np, torch, torch.nn.functional as F
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from PIL import Image

CAMS = ["/camera/overhead", "/camera/left_wrist", "/camera/right_wrist"]
STRIDE = 10

def frames(path, t_min=None):
    """[(time, [3 images as float tensors 3x48x64])] every STRIDE-th frame set."""
    dec = DecoderFactory(); decs = {}
    per = {c: [] for c in CAMS}; shift = None
    with open(path, "rb") as f:
        for schema, ch, msg in make_reader(f).iter_messages(log_time_order=True):
            if ch.topic == "/world" and shift is None:
                e = json.loads(msg.data)
                if e["kind"] == "perturbation": shift = e["time"]
            if ch.topic in per:
                if ch.id not in decs: decs[ch.id] = dec.decoder_for(ch.message_encoding, schema)
                per[ch.topic].append(decs[ch.id](msg.data))
    n = min(len(v) for v in per.values())
    out = []
    for i in range(0, n, STRIDE):
        t = per[CAMS[0]][i].timestamp.seconds + per[CAMS[0]][i].timestamp.nanos * 1e-9
        ims = []
        for c in CAMS:
            im = Image.open(io.BytesIO(per[c][i].data)).convert("RGB").resize((64, 48), Image.BILINEAR)
            a = torch.from_numpy(np.asarray(im, dtype=np.float32) / 255.0).permute(2, 0, 1)
            ims.append((a - 0.5) / 0.5)
        out.append((t, torch.stack(ims)))
    return out, shift

@torch.no_grad()
def feats(bb, ims):  # [N, 3, 3, 48, 64] -> backbone maps [N, 3, D, 6, 8]
    n = ims.shape[0]
    f = bb(ims.flatten(0, 1))
    return f.reshape(n, 3, *f.shape[1:])

def readouts(f):
    pooled = f.mean(dim=(3, 4))
    grid = F.avg_pool2d(f.flatten(0, 1), 2).reshape(f.shape[0], 3, -1)
    return {"pooled (package)": pooled, "grid 3x4": grid}

def load(bb, paths, after_shift=False):
    fs = []
    for p in paths:
        fr, shift = frames(p)
        keep = [im for t, im in fr if not after_shift or (shift is not None and t >= shift + 0.5)]
        if keep: fs.append(feats(bb, torch.stack(keep)))
    return torch.cat(fs)


def main():
    pkg, lb, hand = sys.argv[1], sys.argv[2], sys.argv[3]
    bb = torch.jit.load(os.path.join(pkg, "act.pt")).m.backbone
    mem = load(bb, sorted(glob.glob(f"{lb}/demos/train/*.mcap")))
    cal = load(bb, sorted(glob.glob(f"{lb}/demos/calibration/*.mcap")))
    pert = load(bb, sorted(glob.glob(f"{hand}/autointervene-perturbed/*.mcap")), after_shift=True)
    print(f"memory {mem.shape[0]} frame sets, calibration {cal.shape[0]}, perturbed after the shift {pert.shape[0]}")
    R_mem, R_cal, R_pert = readouts(mem), readouts(cal), readouts(pert)
    for name in R_mem:
        for centred in (False, True):
            M, C, P = R_mem[name], R_cal[name], R_pert[name]
            if centred:
                mu = M.mean(0, keepdim=True); M, C, P = M - mu, C - mu, P - mu
            M, C, P = (F.normalize(x, dim=-1) for x in (M, C, P))
            def best(Q):  # per query: max over memory of min over views of cos
                s = torch.einsum("qcd,mcd->qmc", Q, M).min(dim=2).values
                return s.max(dim=1).values
            sc, sp = best(C), best(P)
            q05 = torch.quantile(sc, 0.05).item()
            print(f"{name:18s} centred={centred!s:5s} calibration: median {sc.median():.4f} q05 {q05:.4f} | "
                  f"after shift: median {sp.median():.4f}, below q05: {(sp < q05).float().mean():.2f}")


if __name__ == "__main__":
    main()
