"""One ACT package whose chunk is the mean of several ACT packages' chunks (an analysis tool
for docs/results.md: do trainings that differ only in their seed fail in ways an average
removes?).

    .venv/bin/python scripts/analysis/average_act_packages.py OUT PKG1 PKG2 [...]

The packages must be `train --head act --backbone efficientnet-lite0` packages of one manifest
(the same normalisation; checked) over the same frozen backbone: the exported network runs the
backbone once and every head on its maps, and OUT/policy.toml is PKG1's with OUT's name. The
embeddings are the backbone's, the same for every package."""
import json
import os
import sys

import torch
from safetensors.torch import load_file

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..",
                                "training", "scripts"))
import train_policy as tp  # noqa: E402

if len(sys.argv) < 4:
    sys.exit(__doc__)
out, pkgs = sys.argv[1], sys.argv[2:]


def normalisation(p):
    text = open(os.path.join(p, "policy.toml")).read()
    return text[text.index("[action.normalization]"):text.index("[embedding]")]


for p in pkgs[1:]:
    if normalisation(p) != normalisation(pkgs[0]):
        sys.exit(f"{p}: another action normalisation than {pkgs[0]} (another manifest?)")
models = []
for p in pkgs:
    cfg = json.load(open(os.path.join(p, "training/model.json")))
    s = json.load(open(os.path.join(p, "training/summary.json")))
    cfg.update({k: v for k, v in s.items() if k.startswith("act_")})
    if cfg.get("head") != "act" or cfg.get("backbone") != "efficientnet_lite0":
        sys.exit(f"{p}: not an ACT package over the pretrained backbone")
    cfg.setdefault("image_mean", [0.485, 0.456, 0.406])
    cfg.setdefault("image_std", [0.229, 0.224, 0.225])
    m = tp.ActPolicy(cfg)
    m.load_state_dict(load_file(os.path.join(p, "training/weights.safetensors")), strict=True)
    models.append(m.eval())


class Ens(torch.nn.Module):
    def __init__(self, ms, as_dict):
        super().__init__()
        self.ms = torch.nn.ModuleList(ms)
        self.as_dict = as_dict

    def forward(self, images, state):
        b, c = images.shape[0], images.shape[1]
        f = self.ms[0].backbone(images.flatten(0, 1))
        acts, emb = [], None
        for m in self.ms:
            a, e = m.from_features(f, b, c, state)
            acts.append(a)
            emb = e if emb is None else emb
        a = torch.stack(acts).mean(0)
        return {"actions": a, "embeddings": emb} if self.as_dict else (a, emb)


os.makedirs(out, exist_ok=True)
c, (h, w) = cfg["cameras"], cfg["image"]
args = (torch.zeros(1, c, 3, h, w), torch.zeros(1, cfg["state_dim"]))
with torch.no_grad():
    tp.export(Ens(models, True), Ens(models, False), args, ["images", "state"],
              ["actions", "embeddings"], "act", out)
    # The exported mean is the mean of each package's own forward pass.
    x = (torch.rand(2, c, 3, h, w), torch.randn(2, cfg["state_dim"]))
    ref = torch.stack([m(*x)[0] for m in models]).mean(0)
    got = Ens(models, False)(*x)[0]
    diff = (ref - got).abs().max().item()
    if diff > 1e-5:
        sys.exit(f"the averaged network is off the packages' mean by {diff}")
t = open(os.path.join(pkgs[0], "policy.toml")).read()
t = t.replace(f'name = "{os.path.basename(pkgs[0])}"', f'name = "{os.path.basename(out)}"')
open(os.path.join(out, "policy.toml"), "w").write(t)
print("wrote", out)
