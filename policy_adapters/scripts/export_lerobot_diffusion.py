#!/usr/bin/env python3
"""Exports a LeRobot Diffusion Policy into an AutoIntervene policy package
(policy_adapters/README.md), with its observation history.

    # a trained policy (a local directory saved by LeRobot, or a Hub repo id):
    python export_lerobot_diffusion.py --pretrained outputs/train/dp_piper/checkpoints/last/pretrained_model \
        --out packages/dp_piper
    # a randomly initialised policy (no download: pretrained backbone off), for tests:
    python export_lerobot_diffusion.py --random-init --cameras top,wrist --image-size 96x96 \
        --down-dims 32,64 --out /tmp/dp_random

The package holds:
- policy.toml: head "diffusion", `n_obs_steps`, the camera order and image size, LeRobot's
  image, state and action normalisation statistics, the horizon with the proposed steps
  (`offset = n_obs_steps - 1`, `steps = n_action_steps`, as LeRobot's `generate_actions` cuts
  them), and the noise scheduler's settings under `[sampler]`;
- encoder.onnx / encoder.pt: normalised ``images`` [1, n, C, 3, h, w] and ``state`` [1, n, S]
  (oldest first; without the n axis when n_obs_steps = 1) to ``embeddings`` [1, C, F] (each
  camera's feature of the newest frame: the policy's own visual encoding, crop included) and
  ``cond`` (LeRobot's own ``_prepare_global_conditioning``);
- denoiser.onnx / denoiser.pt: LeRobot's 1D conditional UNet, ``sample`` [1, H, A],
  ``timestep`` [1] int64, ``cond`` -> ``prediction`` [1, H, A].

With --check FILE --noise NOISE it also writes a sequence of n_obs_steps + 1 random observations
and what LeRobot itself generates after the last one: ``generate_actions`` on the history of
the last n (its own normalisation before, its own unnormalisation after), with the Gaussian
draws taken from NOISE (noise_0, noise_1, ...: the adapter's draws, in its order) so that the
package's proposal can be compared with LeRobot's exactly.
"""

import argparse
import os
import sys
import warnings

import numpy as np
import torch
from torch import nn

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from export_lerobot_act import (  # noqa: E402
    STAT_KEYS, STATE_DIM, image_stats, norm_section, policy_io, toml_table, toml_value, write_atomic)
from lerobot_stats import Stats, lerobot_processors  # noqa: E402


class DpEncoder(nn.Module):
    """LeRobot's global conditioning over the history, plus the newest frame's per-camera
    features (captured from the RGB encoder while the conditioning computes them)."""

    def __init__(self, model, n_cameras, n_obs):
        super().__init__()
        self.model = model
        self.n_cameras = n_cameras
        self.n_obs = n_obs
        self._features = []
        for enc in rgb_encoders(model):
            enc.register_forward_hook(lambda _m, _i, out: self._features.append(out))

    def forward(self, images, state):
        if self.n_obs == 1:
            images, state = images.unsqueeze(1), state.unsqueeze(1)
        self._features.clear()
        cond = self.model._prepare_global_conditioning(
            {"observation.state": state, "observation.images": images})
        if len(self._features) == 1:  # shared encoder: rows ordered (step, camera)
            newest = self._features[0].reshape(self.n_obs, self.n_cameras, -1)[-1]
        else:  # one encoder per camera: rows ordered by step
            newest = torch.stack([f[-1] for f in self._features])
        return newest.unsqueeze(0), cond


class FixedCenterCrop(nn.Module):
    """torchvision's CenterCrop for one known input size, as constant slices: the same pixels
    (offsets rounded as torchvision rounds them), but traceable for ONNX export, where
    torchvision's computes its offsets from traced tensors and fails."""

    def __init__(self, in_hw, crop_hw):
        super().__init__()
        (h, w), (ch, cw) = in_hw, crop_hw
        if ch > h or cw > w:
            sys.exit(f"crop {ch}x{cw} is larger than the images ({h}x{w})")
        self.top, self.left = int(round((h - ch) / 2.0)), int(round((w - cw) / 2.0))
        self.ch, self.cw = ch, cw

    def forward(self, x):
        return x[..., self.top:self.top + self.ch, self.left:self.left + self.cw]


def rgb_encoders(model):
    return list(model.rgb_encoder) if isinstance(model.rgb_encoder, nn.ModuleList) else [model.rgb_encoder]


class DpDenoiser(nn.Module):
    def __init__(self, model):
        super().__init__()
        self.unet = model.unet

    def forward(self, sample, timestep, cond):
        return self.unet(sample, timestep, global_cond=cond)


def build_random(a):
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    h, w = (int(x) for x in a.image_size.lower().split("x"))
    cams = a.cameras.split(",")
    inputs = {"observation.state": PolicyFeature(FeatureType.STATE, (a.state_dim,))}
    for cam in cams:
        inputs[f"observation.images.{cam}"] = PolicyFeature(FeatureType.VISUAL, (3, h, w))
    crop = tuple(int(x) for x in a.crop.split("x")) if a.crop else None
    config = DiffusionConfig(
        input_features=inputs,
        output_features={"action": PolicyFeature(FeatureType.ACTION, (a.action_dim,))},
        n_obs_steps=a.n_obs_steps,
        horizon=a.horizon,
        n_action_steps=a.n_action_steps,
        crop_shape=crop,
        down_dims=tuple(int(x) for x in a.down_dims.split(",")),
        noise_scheduler_type=a.scheduler.upper(),
        num_inference_steps=a.inference_steps,
        pretrained_backbone_weights=None,
        device="cpu",
    )
    g = torch.Generator().manual_seed(0)

    def stats_of(dim):
        # A dataset's statistics hold all four (LeRobot reads `mean` whatever the mode).
        lo = -1.0 - torch.rand(dim, generator=g)
        hi = lo + 2.0 + torch.rand(dim, generator=g)
        return {"min": lo, "max": hi, "mean": 0.5 * (lo + hi), "std": 0.25 * (hi - lo)}

    stats = {"observation.state": stats_of(a.state_dim), "action": stats_of(a.action_dim)}
    for cam in cams:
        stats[f"observation.images.{cam}"] = {
            "mean": torch.tensor([0.485, 0.456, 0.406]).reshape(3, 1, 1),
            "std": torch.tensor([0.229, 0.224, 0.225]).reshape(3, 1, 1),
        }
    return DiffusionPolicy(config, dataset_stats=stats)


def sampler_settings(cfg, cond_dim, seed):
    """LeRobot builds diffusers' DDPMScheduler / DDIMScheduler from these fields and leaves the
    rest at diffusers' defaults; the package spells the defaults out."""
    s = {
        "scheduler": cfg.noise_scheduler_type.lower(),
        "cond_dim": int(cond_dim),
        "num_train_timesteps": cfg.num_train_timesteps,
        "num_inference_steps": cfg.num_inference_steps or cfg.num_train_timesteps,
        "beta_schedule": cfg.beta_schedule,
        "beta_start": float(cfg.beta_start),
        "beta_end": float(cfg.beta_end),
        "prediction_type": cfg.prediction_type,
        "clip_sample": bool(cfg.clip_sample),
        "clip_sample_range": float(cfg.clip_sample_range),
        "timestep_spacing": "leading",
        "steps_offset": 0,
        "timestep_dtype": "i64",
        "seed": seed,
    }
    if s["scheduler"] == "ddpm":
        s["variance_type"] = "fixed_small"
    else:
        s["set_alpha_to_one"] = True
        s["eta"] = 0.0
    return s


def export(module, args, out_dir, stem, ins, outs, formats):
    files = {}
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if "onnx" in formats:
            tmp = os.path.join(out_dir, f".{stem}.onnx.tmp")
            torch.onnx.export(module, args, tmp, input_names=ins, output_names=outs,
                              opset_version=17, dynamo=False)
            os.replace(tmp, os.path.join(out_dir, stem + ".onnx"))
            files["onnx"] = stem + ".onnx"
        if "torchscript" in formats:
            tmp = os.path.join(out_dir, f".{stem}.pt.tmp")
            torch.jit.trace(module, args, check_trace=False).save(tmp)
            os.replace(tmp, os.path.join(out_dir, stem + ".pt"))
            files["torchscript"] = stem + ".pt"
    return files


def check(policy, cams, indices, hh, ww, noise_path, out_path, processors=None):
    """A sequence of n + 1 observations and LeRobot's chunk after the last, with NOISE's draws.
    `processors`: LeRobot 0.4's (pre, post) pipelines of the checkpoint; None on 0.3 (the
    policy normalises)."""
    import diffusers.schedulers.scheduling_ddim as ddim_mod
    import diffusers.schedulers.scheduling_ddpm as ddpm_mod
    from safetensors.numpy import load_file, save_file

    cfg = policy.config
    n = cfg.n_obs_steps
    g = torch.Generator().manual_seed(1)
    steps = n + 1
    images = (torch.rand(steps, len(cams), 3, hh, ww, generator=g) * 255).round().to(torch.uint8)
    states = torch.randn(steps, STATE_DIM, generator=g)
    normalized = []
    for k in range(steps):
        batch = {"observation.state": states[k, indices].unsqueeze(0)}
        for i, cam in enumerate(cams):
            batch[cam] = images[k, i].unsqueeze(0).to(torch.float32) / 255.0
        nb = policy.normalize_inputs(batch) if processors is None else processors[0](dict(batch))
        normalized.append((nb["observation.state"], torch.stack([nb[c] for c in cams], dim=-4)))
    history = normalized[-n:]
    batch = {
        "observation.state": torch.stack([s for s, _ in history], dim=1),
        "observation.images": torch.stack([im for _, im in history], dim=1),
    }
    noise = load_file(noise_path)
    draws = iter([torch.from_numpy(noise[f"noise_{i}"]) for i in range(len(noise))])

    def next_draw(shape):
        return next(draws).reshape(shape).to(torch.float32)

    saved = (torch.randn, ddpm_mod.randn_tensor, ddim_mod.randn_tensor)
    torch.randn = lambda *args, size=None, **kw: next_draw(size if size is not None else args)
    ddpm_mod.randn_tensor = lambda shape, **_: next_draw(shape)
    ddim_mod.randn_tensor = lambda shape, **_: next_draw(shape)
    try:
        with torch.no_grad():
            actions = policy.diffusion.generate_actions(batch)
            if processors is None:
                actions = policy.unnormalize_outputs({"action": actions})["action"][0]
            else:
                actions = processors[1](actions)[0]
            feats = []
            policy.diffusion.rgb_encoder.register_forward_hook(lambda _m, _i, out: feats.append(out))
            policy.diffusion._prepare_global_conditioning(batch)
    finally:
        torch.randn, ddpm_mod.randn_tensor, ddim_mod.randn_tensor = saved
    emb = feats[0].reshape(n, len(cams), -1)[-1]
    save_file({
        "images": images.numpy(),
        "state": states.numpy().astype(np.float32),
        "expected_actions": actions.numpy().astype(np.float32),
        "expected_embeddings": emb.numpy().astype(np.float32),
    }, out_path)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--pretrained", help="LeRobot Diffusion Policy checkpoint directory or Hub repo id")
    src.add_argument("--random-init", action="store_true", help="randomly initialised policy (tests)")
    ap.add_argument("--out", required=True, help="package directory to write")
    ap.add_argument("--cameras", default="top,left_wrist,right_wrist", help="random init: camera names")
    ap.add_argument("--image-size", default="96x96", help="random init: HxW")
    ap.add_argument("--crop", default="84x84", help="random init: centre crop HxW ('' for none)")
    ap.add_argument("--state-dim", type=int, default=14, help="random init: state dims used")
    ap.add_argument("--action-dim", type=int, default=14, help="random init: action dims")
    ap.add_argument("--n-obs-steps", type=int, default=2, help="random init: observation history")
    ap.add_argument("--horizon", type=int, default=16, help="random init: chunk horizon")
    ap.add_argument("--n-action-steps", type=int, default=8, help="random init: steps executed")
    ap.add_argument("--down-dims", default="512,1024,2048", help="random init: UNet widths")
    ap.add_argument("--scheduler", default="ddim", choices=["ddpm", "ddim"], help="random init")
    ap.add_argument("--inference-steps", type=int, default=10, help="random init: sampling steps")
    ap.add_argument("--state-indices", default=None,
                    help="which of the 28 state dims the policy reads, comma separated "
                         "(default: the first S, i.e. the joint-and-gripper positions)")
    ap.add_argument("--seed", type=int, default=0, help="the package's sampler seed")
    ap.add_argument("--format", default="onnx,torchscript", help="onnx, torchscript, or both")
    ap.add_argument("--check", default=None, help="also write observations and LeRobot's chunk (needs --noise)")
    ap.add_argument("--noise", default=None, help="with --check: the Gaussian draws to sample with")
    a = ap.parse_args()
    if a.check and not a.noise:
        sys.exit("--check needs --noise (the adapter's draws, so that both sample alike)")

    torch.manual_seed(0)
    if a.random_init:
        policy = build_random(a)
    else:
        from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

        policy = DiffusionPolicy.from_pretrained(a.pretrained)
    policy.eval()
    cfg = policy.config
    cams, hh, ww, state_dim, action_dim, indices = policy_io(policy, a.state_indices)
    n = cfg.n_obs_steps
    mapping = cfg.normalization_mapping
    stats = Stats.of(policy, a.pretrained)
    img_mean, img_std = image_stats(policy, cams, stats)

    os.makedirs(a.out, exist_ok=True)
    formats = set(a.format.split(","))
    model = policy.diffusion
    hist = (n,) if n > 1 else ()
    images = torch.rand(1, *hist, len(cams), 3, hh, ww)
    state = torch.randn(1, *hist, state_dim)
    encoder = DpEncoder(model, len(cams), n).eval()
    crops = [(enc, enc.center_crop) for enc in rgb_encoders(model) if enc.do_crop]
    for enc, _ in crops:
        enc.center_crop = FixedCenterCrop((hh, ww), cfg.crop_shape)
    with torch.no_grad():
        emb, cond = encoder(images, state)
    enc_files = export(encoder, (images, state), a.out, "encoder", ["images", "state"],
                       ["embeddings", "cond"], formats)
    for enc, original in crops:  # LeRobot's own crop again, for the check
        enc.center_crop = original
    sample = torch.randn(1, cfg.horizon, action_dim)
    den_files = export(DpDenoiser(model).eval(), (sample, torch.tensor([5]), cond), a.out, "denoiser",
                       ["sample", "timestep", "cond"], ["prediction"], formats)

    text = "# Exported from a LeRobot Diffusion Policy by policy_adapters/scripts/export_lerobot_diffusion.py\n"
    text += 'format_version = 1\nhead = "diffusion"\n'
    text += f"name = {toml_value(a.pretrained or 'lerobot-diffusion-random-init')}\n\n"
    text += toml_table("observation", {"cameras": [k.split(".")[-1] for k in cams],
                                       "state_indices": indices, "n_obs_steps": n})
    text += "\n" + toml_table("observation.image", {
        "height": hh, "width": ww, "resize": "bilinear", "channel_order": "rgb",
        "mean": img_mean, "std": img_std})
    text += "\n" + toml_table("observation.state_normalization", norm_section(
        stats, "observation.state", mapping["STATE"], STAT_KEYS))
    text += "\n" + toml_table("action", {"horizon": cfg.horizon, "dim": action_dim,
                                          "offset": n - 1, "steps": cfg.n_action_steps})
    text += "\n" + toml_table("action.normalization", norm_section(
        stats, "action", mapping["ACTION"], STAT_KEYS))
    text += "\n" + toml_table("embedding", {"dim": int(emb.shape[-1])})
    text += "\n" + toml_table("networks.encoder", enc_files)
    text += "\n" + toml_table("networks.denoiser", den_files)
    text += "\n" + toml_table("sampler", sampler_settings(cfg, cond.shape[-1], a.seed))
    write_atomic(os.path.join(a.out, "policy.toml"), text)

    if a.check:
        check(policy, cams, indices, hh, ww, a.noise, a.check, lerobot_processors(policy, a.pretrained))
    print(f"statistics from {stats.source}")
    print(f"wrote {a.out} ({', '.join(list(enc_files.values()) + list(den_files.values()))}; "
          f"{len(cams)} cameras {hh}x{ww}, n_obs_steps {n}, state {state_dim}, "
          f"chunk {cfg.horizon}x{action_dim} from step {n - 1}, embeddings {emb.shape[-1]})")


if __name__ == "__main__":
    main()
