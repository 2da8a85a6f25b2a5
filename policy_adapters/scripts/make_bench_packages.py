#!/usr/bin/env python3
"""Writes the packages BENCHMARKS.md times: real LeRobot architectures with random weights (no
download), at the paper's camera setup (3 cameras, 14-dim joint state, 14-dim actions).

    python make_bench_packages.py OUT_DIR

- OUT/act: LeRobot ACT (ResNet18, chunk 100), cameras 480x640, via export_lerobot_act.py.
- OUT/dp_ddim10, OUT/dp_ddpm100: LeRobot Diffusion Policy (ResNet18 + spatial softmax encoder,
  1D conditional UNet 512-1024-2048, horizon 16, n_obs_steps 1), cameras 240x320, DDIM 10 steps
  and DDPM 100 steps.
- OUT/fm_euler10, OUT/fm_heun5: the same UNet as the velocity field of a Flow Matching head
  (float time), Euler 10 steps and Heun 5 steps.

Files are hundreds of MB; nothing here is committed.
"""

import os
import subprocess
import sys
import warnings

import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from export_lerobot_diffusion import DpDenoiser, DpEncoder  # noqa: E402
CAMS = ["top", "left_wrist", "right_wrist"]


def export(module, args, path, ins, outs):
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(module, args, path + ".onnx", input_names=ins, output_names=outs,
                          opset_version=17, dynamo=False)
        torch.jit.trace(module, args, check_trace=False).save(path + ".pt")


def main():
    out = sys.argv[1]
    os.makedirs(out, exist_ok=True)
    subprocess.run([sys.executable, os.path.join(HERE, "export_lerobot_act.py"), "--random-init",
                    "--image-size", "480x640", "--out", os.path.join(out, "act")], check=True)

    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionModel

    h, w, s_dim, a_dim, horizon = 240, 320, 14, 14, 16
    inputs = {"observation.state": PolicyFeature(FeatureType.STATE, (s_dim,))}
    for c in CAMS:
        inputs[f"observation.images.{c}"] = PolicyFeature(FeatureType.VISUAL, (3, h, w))
    cfg = DiffusionConfig(input_features=inputs,
                          output_features={"action": PolicyFeature(FeatureType.ACTION, (a_dim,))},
                          n_obs_steps=1, horizon=horizon, n_action_steps=8, crop_shape=None,
                          pretrained_backbone_weights=None, device="cpu")
    torch.manual_seed(0)
    model = DiffusionModel(cfg).eval()
    models = os.path.join(out, "dp_models")
    os.makedirs(models, exist_ok=True)
    images, state = torch.rand(1, 3, 3, h, w), torch.randn(1, s_dim)
    enc = DpEncoder(model, 3, 1).eval()
    emb, cond = enc(images, state)
    export(enc, (images, state), os.path.join(models, "encoder"), ["images", "state"], ["embeddings", "cond"])
    den = DpDenoiser(model).eval()
    sample = torch.randn(1, horizon, a_dim)
    export(den, (sample, torch.tensor([5]), cond), os.path.join(models, "denoiser"),
           ["sample", "timestep", "cond"], ["prediction"])
    export(den, (sample, torch.tensor([0.5]), cond), os.path.join(models, "velocity"),
           ["sample", "time", "cond"], ["velocity"])

    zeros = ", ".join(["0.0"] * s_dim)
    ones = ", ".join(["1.0"] * s_dim)
    amin = ", ".join(["-1.0"] * a_dim)
    amax = ", ".join(["1.0"] * a_dim)
    common = f"""format_version = 1
[observation]
cameras = {CAMS!r}
state_indices = {list(range(s_dim))!r}
[observation.image]
height = {h}
width = {w}
[observation.state_normalization]
mode = "mean_std"
mean = [{zeros}]
std = [{ones}]
[action]
horizon = {horizon}
dim = {a_dim}
offset = 0
steps = 8
[action.normalization]
mode = "min_max"
min = [{amin}]
max = [{amax}]
[embedding]
dim = {emb.shape[-1]}
[networks.encoder]
onnx = "../dp_models/encoder.onnx"
torchscript = "../dp_models/encoder.pt"
""".replace("'", '"')
    variants = {
        "dp_ddim10": ("diffusion", "denoiser", 'scheduler = "ddim"\nnum_inference_steps = 10'),
        "dp_ddpm100": ("diffusion", "denoiser", 'scheduler = "ddpm"\nnum_inference_steps = 100'),
        "fm_euler10": ("flow_matching", "velocity", 'integrator = "euler"\nnum_steps = 10'),
        "fm_heun5": ("flow_matching", "velocity", 'integrator = "heun"\nnum_steps = 5'),
    }
    for name, (head, net, sampler) in variants.items():
        d = os.path.join(out, name)
        os.makedirs(d, exist_ok=True)
        text = f'head = "{head}"\n' + common + (
            f'[networks.{net}]\nonnx = "../dp_models/{net}.onnx"\ntorchscript = "../dp_models/{net}.pt"\n'
            f"[sampler]\n{sampler}\ncond_dim = {cond.shape[-1]}\n")
        with open(os.path.join(d, "policy.toml"), "w") as f:
            f.write(text)
    print("wrote", out)


if __name__ == "__main__":
    main()
