#!/usr/bin/env python3
"""usage: centre_package.py SRC_PKG TRAIN_DEMOS_DIR DST_PKG

A copy of an ACT package whose ONNX graph outputs centred embeddings: embeddings - mu, with
mu the per-view mean of the package's own embedding over training-demo frames (every 10th)."""
import glob, os, shutil, sys
import numpy as np, onnx, torch
from onnx import helper, numpy_helper
sys.path.insert(0, os.path.dirname(__file__))
src, demos, dst = sys.argv[1], sys.argv[2], sys.argv[3]
import embed_probe as E
m = torch.jit.load(os.path.join(src, "act.pt")).m
fs = []
for p in sorted(glob.glob(f"{demos}/*.mcap")):
    fr, _ = E.frames(p)
    with torch.no_grad():
        f = m.backbone(torch.stack([im for _, im in fr]).flatten(0, 1))
    fs.append(f.mean(dim=(2, 3)).reshape(len(fr), 3, -1))
mu = torch.cat(fs).mean(0).numpy().astype(np.float32)  # [3, D]
print("mu norm per view", np.linalg.norm(mu, axis=1))
shutil.rmtree(dst, ignore_errors=True); shutil.copytree(src, dst)
g = onnx.load(os.path.join(src, "act.onnx"))
out = [o for o in g.graph.output if o.name == "embeddings"][0]
# rename the producer's output, then Sub a constant into the old name
for n in g.graph.node:
    n.output[:] = ["embeddings_raw" if o == "embeddings" else o for o in n.output]
g.graph.initializer.append(numpy_helper.from_array(mu[None], name="embedding_mean"))
g.graph.node.append(helper.make_node("Sub", ["embeddings_raw", "embedding_mean"], ["embeddings"]))
onnx.checker.check_model(g)
onnx.save(g, os.path.join(dst, "act.onnx"))
os.remove(os.path.join(dst, "act.pt"))
t = open(os.path.join(dst, "policy.toml")).read().replace('torchscript = "act.pt"\n', "")
open(os.path.join(dst, "policy.toml"), "w").write(t)
print("wrote", dst)
