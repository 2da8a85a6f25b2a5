#!/usr/bin/env python3
"""Writes the tiny test models of policy_adapters: ONNX and TorchScript files of the same
deterministic torch modules, one set per head, plus broken variants for the validation tests.

    python make_test_models.py OUT_DIR

Every file is a few kilobytes. Weights come from a fixed torch seed, so reruns give the same
numbers. The modules follow the export contract in policy_adapters/README.md:

- ACT ``policy``: (images [1,C,3,h,w], state [1,S]) -> (actions [1,H,A], embeddings [1,C,D]);
  the ONNX model uses LeRobot-style tensor names, and the TorchScript module returns a dict.
- ``encoder``: (images, state) -> (embeddings [1,C,D], cond [1,K]).
- ``encoder_h2``: the same with an observation history of 2 (``n_obs_steps = 2``): images
  [1,2,C,3,h,w] and state [1,2,S], oldest first; embeddings of the newest frame, a conditioning
  vector from both.
- ``denoiser``: (sample [1,H,A], timestep [1] int64, cond) -> prediction [1,H,A]
  (``denoiser_ft``: the same with a float32 timestep).
- ``velocity``: (sample, time [1] float32, cond) -> velocity [1,H,A].
- ``act_nan``: like ``policy`` but its actions are NaN for a normalised state[0] below 0.5.
"""

import math
import os
import sys
import warnings

import torch
from torch import nn

# Dimensions shared with policy_adapters/tests (fixtures.rs).
C, S, D, K, H, A, IMG_H, IMG_W = 2, 14, 8, 12, 6, 4, 8, 10


class Encoder(nn.Module):
    """Per-camera conv features, pooled, as embeddings; a conditioning vector from all views and
    the state."""

    def __init__(self):
        super().__init__()
        self.conv = nn.Conv2d(3, D, 3, padding=1)
        self.cond = nn.Linear(C * D + S, K)

    def forward(self, images, state):
        b = images.shape[0]
        feats = torch.relu(self.conv(images.reshape(b * C, 3, IMG_H, IMG_W)))
        emb = torch.tanh(feats.mean(dim=(2, 3))).reshape(b, C, D)
        cond = torch.tanh(self.cond(torch.cat([emb.reshape(b, C * D), state], dim=1)))
        return emb, cond


class HistoryEncoder(nn.Module):
    """Encoder over a history of N observations (oldest first), as Diffusion Policy's: every
    frame through the same conv features; the conditioning vector sees all frames and states;
    the embeddings are the newest frame's."""

    def __init__(self, n):
        super().__init__()
        self.n = n
        self.conv = nn.Conv2d(3, D, 3, padding=1)
        self.cond = nn.Linear(n * (C * D + S), K)

    def forward(self, images, state):
        b, n = images.shape[0], self.n
        feats = torch.relu(self.conv(images.reshape(b * n * C, 3, IMG_H, IMG_W)))
        emb = torch.tanh(feats.mean(dim=(2, 3))).reshape(b, n, C, D)
        x = torch.cat([emb.reshape(b, n * C * D), state.reshape(b, n * S)], dim=1)
        return emb[:, -1], torch.tanh(self.cond(x))


class ActNet(nn.Module):
    def __init__(self, as_dict, nan=False):
        super().__init__()
        self.encoder = Encoder()
        self.head = nn.Linear(K, H * A)
        self.as_dict = as_dict
        self.nan = nan

    def forward(self, images, state):
        emb, cond = self.encoder(images, state)
        actions = (2.0 * torch.tanh(self.head(cond))).reshape(-1, H, A)
        if self.nan:
            actions = actions * torch.sqrt(state[:, :1] - 0.5).unsqueeze(2)
        if self.as_dict:
            return {"action": actions, "embeddings": emb}
        return actions, emb


def time_features(t):
    t = t.to(torch.float32).reshape(-1, 1)
    freqs = torch.exp(-math.log(1000.0) * torch.arange(4, dtype=torch.float32) / 4.0)
    return torch.cat([torch.sin(t * freqs), torch.cos(t * freqs)], dim=1)


class Denoiser(nn.Module):
    """A small conditional MLP, non-linear in the sample so that every step matters."""

    def __init__(self):
        super().__init__()
        self.hidden = nn.Linear(H * A + 8 + K, 32)
        self.out = nn.Linear(32, H * A)

    def forward(self, sample, t, cond):
        b = sample.shape[0]
        x = torch.cat([sample.reshape(b, H * A), time_features(t).expand(b, 8), cond], dim=1)
        return self.out(torch.tanh(self.hidden(x))).reshape(b, H, A)


def export(module, args, stem, out_dir, input_names, output_names):
    module.eval()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            module,
            args,
            os.path.join(out_dir, stem + ".onnx"),
            input_names=input_names,
            output_names=output_names,
            opset_version=17,
            dynamo=False,
        )
        traced = torch.jit.trace(module, args, strict=False)
    traced.save(os.path.join(out_dir, stem + ".pt"))


def main():
    if len(sys.argv) != 2:
        sys.exit("usage: make_test_models.py OUT_DIR")
    out_dir = sys.argv[1]
    os.makedirs(out_dir, exist_ok=True)
    torch.manual_seed(1234)
    images = torch.rand(1, C, 3, IMG_H, IMG_W)
    state = torch.randn(1, S)
    sample = torch.randn(1, H, A)
    cond = torch.randn(1, K)

    act = ActNet(as_dict=False)
    export(act, (images, state), "act", out_dir,
           ["observation.images", "observation.state"], ["action", "embeddings"])
    # The TorchScript ACT returns a dict, to exercise outputs found by name.
    act_dict = ActNet(as_dict=True)
    act_dict.load_state_dict(act.state_dict())
    torch.jit.trace(act_dict.eval(), (images, state), strict=False).save(
        os.path.join(out_dir, "act.pt"))

    act_nan = ActNet(as_dict=False, nan=True)
    act_nan.load_state_dict(act.state_dict())
    export(act_nan, (images, state), "act_nan", out_dir,
           ["observation.images", "observation.state"], ["action", "embeddings"])

    encoder = Encoder()
    export(encoder, (images, state), "encoder", out_dir, ["images", "state"], ["embeddings", "cond"])
    history = HistoryEncoder(2)
    export(history, (torch.rand(1, 2, C, 3, IMG_H, IMG_W), torch.randn(1, 2, S)), "encoder_h2",
           out_dir, ["images", "state"], ["embeddings", "cond"])
    denoiser = Denoiser()
    export(denoiser, (sample, torch.tensor([7], dtype=torch.int64), cond), "denoiser", out_dir,
           ["sample", "timestep", "cond"], ["prediction"])
    export(denoiser, (sample, torch.tensor([7.0]), cond), "denoiser_ft", out_dir,
           ["sample", "timestep", "cond"], ["prediction"])
    velocity = Denoiser()
    export(velocity, (sample, torch.tensor([0.5]), cond), "velocity", out_dir,
           ["sample", "time", "cond"], ["velocity"])
    with open(os.path.join(out_dir, "garbage.onnx"), "wb") as f:
        f.write(b"this is not a model")
    with open(os.path.join(out_dir, "garbage.pt"), "wb") as f:
        f.write(b"this is not a model")


if __name__ == "__main__":
    main()
