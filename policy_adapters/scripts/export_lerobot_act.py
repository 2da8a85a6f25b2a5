#!/usr/bin/env python3
"""Exports a LeRobot ACT policy into an AutoIntervene policy package (policy_adapters/README.md).

    # a trained policy (a local directory saved by LeRobot, or a Hub repo id):
    python export_lerobot_act.py --pretrained outputs/train/act_piper/checkpoints/last/pretrained_model \
        --out packages/act_piper
    # a randomly initialised policy (no download: pretrained backbone off), for tests:
    python export_lerobot_act.py --random-init --cameras top,left_wrist,right_wrist \
        --image-size 480x640 --out /tmp/act_random

The package holds:
- policy.toml: head "act", the camera order, image size and LeRobot's image mean/std, state and
  action normalisation statistics, the chunk horizon, and the tensor names. The statistics come
  from where the checkpoint's LeRobot version keeps them (lerobot_stats.py): LeRobot 0.3.x's
  Normalize/Unnormalize buffers in the policy, or LeRobot 0.4.x's processor pipeline files
  beside the checkpoint (policy_preprocessor.json and its normaliser state);
- act.onnx (ONNX Runtime) and/or act.pt (TorchScript, for the libtorch runtime): a wrapper around
  ``policy.model`` taking normalised ``images`` [1, C, 3, h, w] and ``state`` [1, S] and returning
  normalised ``actions`` [1, H, A] and ``embeddings`` [1, C, D] (each camera's backbone feature
  map, average-pooled: the policy's own visual encoding, which the monitor compares).

With --check FILE it also writes a random observation and the chunk LeRobot itself predicts for
it (``ACTPolicy.predict_action_chunk`` with its own normalisation: the policy's on 0.3, the
checkpoint's pre- and post-processor pipelines on 0.4), so that the exported package can be
checked end to end.
"""

import argparse
import json
import os
import sys
import tempfile
import warnings

import numpy as np
import torch
from torch import nn

STATE_DIM = 28

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from lerobot_stats import Stats, lerobot_processors  # noqa: E402


class ActExport(nn.Module):
    """The exported graph: LeRobot's ACT model plus the pooled per-camera backbone features."""

    def __init__(self, model, n_cameras):
        super().__init__()
        self.model = model
        self.n_cameras = n_cameras
        self._features = []
        model.backbone.register_forward_hook(
            lambda _m, _i, out: self._features.append(out["feature_map"]))

    def forward(self, images, state):
        self._features.clear()
        batch = {
            "observation.state": state,
            "observation.images": [images[:, i] for i in range(self.n_cameras)],
        }
        actions = self.model(batch)[0]
        embeddings = torch.stack([f.mean(dim=(2, 3)) for f in self._features], dim=1)
        return actions, embeddings


def build_random(cameras, height, width, state_dim, action_dim, chunk):
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy

    inputs = {"observation.state": PolicyFeature(FeatureType.STATE, (state_dim,))}
    for cam in cameras:
        inputs[f"observation.images.{cam}"] = PolicyFeature(FeatureType.VISUAL, (3, height, width))
    config = ACTConfig(
        input_features=inputs,
        output_features={"action": PolicyFeature(FeatureType.ACTION, (action_dim,))},
        pretrained_backbone_weights=None,
        chunk_size=chunk,
        n_action_steps=chunk,
        device="cpu",
    )
    g = torch.Generator().manual_seed(0)
    stats = {
        "observation.state": {
            "mean": torch.randn(state_dim, generator=g) * 0.1,
            "std": torch.rand(state_dim, generator=g) + 0.5,
        },
        "action": {
            "mean": torch.randn(action_dim, generator=g) * 0.1,
            "std": torch.rand(action_dim, generator=g) + 0.5,
        },
    }
    for cam in cameras:
        stats[f"observation.images.{cam}"] = {
            "mean": torch.tensor([0.485, 0.456, 0.406]).reshape(3, 1, 1),
            "std": torch.tensor([0.229, 0.224, 0.225]).reshape(3, 1, 1),
        }
    return ACTPolicy(config, dataset_stats=stats)


def norm_section(stats, key, mode, stat_keys):
    mode = mode.value if hasattr(mode, "value") else str(mode)
    if mode == "IDENTITY":
        return {"mode": "identity"}
    buf = stats.get(key)
    out = {}
    for k in stat_keys[mode]:
        if k not in buf:
            sys.exit(f"normalisation statistic {key}.{k} is missing ({stats.source})")
        v = buf[k].detach().reshape(-1).to(torch.float64).numpy()
        if not np.all(np.isfinite(v)):
            sys.exit(f"normalisation statistic {key}.{k} is not set (inf); load a trained policy "
                     "or pass dataset statistics")
        out[k] = [float(x) for x in v]
    return {"mode": {"MEAN_STD": "mean_std", "MIN_MAX": "min_max"}[mode], **out}


def toml_value(v):
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    return repr(v)


def toml_table(name, d):
    lines = [f"[{name}]"] + [f"{k} = {toml_value(v)}" for k, v in d.items() if not isinstance(v, dict)]
    return "\n".join(lines) + "\n"


def write_atomic(path, text_or_bytes):
    d = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(dir=d, prefix=".tmp-")
    with os.fdopen(fd, "wb") as f:
        f.write(text_or_bytes.encode() if isinstance(text_or_bytes, str) else text_or_bytes)
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)


STAT_KEYS = {"MEAN_STD": ["mean", "std"], "MIN_MAX": ["min", "max"]}


def policy_io(policy, state_indices):
    """The cameras, the image size, the state and action sizes of a LeRobot policy, and which
    of the 28 state dims it reads (`state_indices`: comma separated, or None for the first S);
    exits with a message for what the package format cannot express."""
    cfg = policy.config
    cams = list(cfg.image_features)
    if not cams:
        sys.exit("the policy has no image features; the monitor needs per-camera embeddings")
    if cfg.env_state_feature:
        sys.exit("policies with an environment-state input are not supported by the package format")
    c, hh, ww = cfg.image_features[cams[0]].shape
    if any(tuple(cfg.image_features[k].shape) != (c, hh, ww) for k in cams):
        sys.exit("all cameras must share one input size")
    state_dim = cfg.robot_state_feature.shape[0]
    action_dim = cfg.action_feature.shape[0]
    indices = ([int(i) for i in state_indices.split(",")] if state_indices
               else list(range(state_dim)))
    if len(indices) != state_dim or max(indices) >= STATE_DIM:
        sys.exit(f"--state-indices must name {state_dim} of the {STATE_DIM} state dims")
    return cams, hh, ww, state_dim, action_dim, indices


def image_stats(policy, cams, stats):
    """The per-channel image mean and std the policy normalises with (one set for all cameras)."""
    vis_mode = policy.config.normalization_mapping["VISUAL"].value
    if vis_mode == "IDENTITY":
        return [0.0] * 3, [1.0] * 3
    if vis_mode != "MEAN_STD":
        sys.exit(f"image normalisation {vis_mode} is not supported (mean_std or identity)")
    vis = stats.get(cams[0])
    for k in cams[1:]:
        other = stats.get(k)
        if not (torch.equal(other["mean"], vis["mean"]) and torch.equal(other["std"], vis["std"])):
            sys.exit("cameras with different image statistics are not supported yet")
    return [float(x) for x in vis["mean"].reshape(-1)], [float(x) for x in vis["std"].reshape(-1)]


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--pretrained", help="LeRobot ACT checkpoint directory or Hub repo id")
    src.add_argument("--random-init", action="store_true", help="randomly initialised ACT (tests)")
    ap.add_argument("--out", required=True, help="package directory to write")
    ap.add_argument("--cameras", default="top,left_wrist,right_wrist", help="random init: camera names")
    ap.add_argument("--image-size", default="480x640", help="random init: HxW")
    ap.add_argument("--state-dim", type=int, default=14, help="random init: state dims used")
    ap.add_argument("--action-dim", type=int, default=14, help="random init: action dims")
    ap.add_argument("--chunk", type=int, default=100, help="random init: chunk size")
    ap.add_argument("--state-indices", default=None,
                    help="which of the 28 state dims the policy reads, comma separated "
                         "(default: the first S, i.e. the joint-and-gripper positions)")
    ap.add_argument("--format", default="onnx,torchscript", help="onnx, torchscript, or both")
    ap.add_argument("--check", default=None, help="also write an observation and LeRobot's chunk for it")
    a = ap.parse_args()

    torch.manual_seed(0)
    if a.random_init:
        h, w = (int(x) for x in a.image_size.lower().split("x"))
        policy = build_random(a.cameras.split(","), h, w, a.state_dim, a.action_dim, a.chunk)
    else:
        from lerobot.policies.act.modeling_act import ACTPolicy

        policy = ACTPolicy.from_pretrained(a.pretrained)
    policy.eval()
    cfg = policy.config
    cams, hh, ww, state_dim, action_dim, indices = policy_io(policy, a.state_indices)
    mapping = cfg.normalization_mapping
    stats = Stats.of(policy, a.pretrained)
    img_mean, img_std = image_stats(policy, cams, stats)

    os.makedirs(a.out, exist_ok=True)
    wrapper = ActExport(policy.model, len(cams)).eval()
    images = torch.rand(1, len(cams), 3, hh, ww)
    state = torch.randn(1, state_dim)
    formats = set(a.format.split(","))
    files = {}
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if "onnx" in formats:
            tmp = os.path.join(a.out, ".act.onnx.tmp")
            torch.onnx.export(wrapper, (images, state), tmp, input_names=["images", "state"],
                              output_names=["actions", "embeddings"], opset_version=17, dynamo=False)
            os.replace(tmp, os.path.join(a.out, "act.onnx"))
            files["onnx"] = "act.onnx"
        if "torchscript" in formats:
            traced = torch.jit.trace(wrapper, (images, state), check_trace=False)
            tmp = os.path.join(a.out, ".act.pt.tmp")
            traced.save(tmp)
            os.replace(tmp, os.path.join(a.out, "act.pt"))
            files["torchscript"] = "act.pt"
        emb_dim = wrapper(images, state)[1].shape[-1]

    text = "# Exported from a LeRobot ACT policy by policy_adapters/scripts/export_lerobot_act.py\n"
    text += 'format_version = 1\nhead = "act"\n'
    text += f"name = {toml_value(a.pretrained or 'lerobot-act-random-init')}\n\n"
    text += toml_table("observation", {"cameras": [k.split(".")[-1] for k in cams], "state_indices": indices})
    text += "\n" + toml_table("observation.image", {
        "height": hh, "width": ww, "resize": "bilinear", "channel_order": "rgb",
        "mean": img_mean, "std": img_std})
    text += "\n" + toml_table("observation.state_normalization", norm_section(
        stats, "observation.state", mapping["STATE"], STAT_KEYS))
    text += "\n" + toml_table("action", {"horizon": cfg.chunk_size, "dim": action_dim,
                                          "steps": cfg.n_action_steps})
    text += "\n" + toml_table("action.normalization", norm_section(
        stats, "action", mapping["ACTION"], STAT_KEYS))
    text += "\n" + toml_table("embedding", {"dim": int(emb_dim)})
    text += "\n" + toml_table("networks.policy", files)
    write_atomic(os.path.join(a.out, "policy.toml"), text)

    if a.check:
        from safetensors.numpy import save_file

        g = torch.Generator().manual_seed(1)
        obs_images = (torch.rand(len(cams), 3, hh, ww, generator=g) * 255).round().to(torch.uint8)
        full_state = torch.randn(STATE_DIM, generator=g)
        batch = {"observation.state": full_state[indices].unsqueeze(0)}
        for i, k in enumerate(cams):
            batch[k] = obs_images[i].unsqueeze(0).to(torch.float32) / 255.0
        processors = lerobot_processors(policy, a.pretrained)
        with torch.no_grad():
            if processors is None:  # LeRobot 0.3: the policy normalises
                chunk = policy.predict_action_chunk(batch)[0][: cfg.n_action_steps]
                normalized = policy.normalize_inputs(dict(batch))
            else:  # LeRobot 0.4: the checkpoint's own processor pipelines
                pre, post = processors
                normalized = pre(dict(batch))
                chunk = post(policy.predict_action_chunk(normalized))[0][: cfg.n_action_steps]
            feats = [policy.model.backbone(normalized[k])["feature_map"].mean(dim=(2, 3))[0] for k in cams]
        save_file({
            "images": obs_images.numpy(),
            "state": full_state.numpy().astype(np.float32),
            "expected_actions": chunk.numpy().astype(np.float32),
            "expected_embeddings": torch.stack(feats).numpy().astype(np.float32),
        }, a.check)
    print(f"statistics from {stats.source}")
    print(f"wrote {a.out} ({', '.join(files.values())}; {len(cams)} cameras {hh}x{ww}, "
          f"state {state_dim}, chunk {cfg.chunk_size}x{action_dim}, embeddings {emb_dim})")


if __name__ == "__main__":
    main()
