#!/usr/bin/env python3
"""The networks of `autointervene train`: definition, optimisation loop and export.

The Rust side (crate `training`) reads the recordings, normalises states and actions with the
package's statistics, draws every batch from the manifest's sampling weights and writes them
all to DATA (safetensors); this script only runs the networks. It is embedded in the
`autointervene` binary and written next to the data at run time.

    train_policy.py CONFIG.json

CONFIG names the data file, the output directory and every hyper-parameter (see `Config` in
training/src/config.rs). Progress goes to stdout as one JSON object per line:
{"event": "start", ...}, {"event": "log", "step": k, "loss": x, "lr": y, "elapsed": s},
{"event": "done", ...}. Outputs in OUT: the networks as TorchScript (`*.pt`, traced) and ONNX
(`*.onnx`, opset 17), and the state dict at WEIGHTS (safetensors, for `--init`).

Determinism: torch.manual_seed(seed), deterministic algorithms, a fixed thread count; batches
come from the Rust sampler, so a seed reproduces the run on the same machine and thread count.
"""

import json
import math
import os
import sys
import time

import torch
import torch.nn as nn
import torch.nn.functional as F
from safetensors.torch import load_file, save_file


# ----------------------------------------------------------------------------- building blocks


class Backbone(nn.Module):
    """A small CNN: four 3x3/5x5 convolutions (strides 2, 2, 2, 1), GroupNorm, ReLU.

    [N, 3, h, w] -> [N, D, h/8, w/8]; the average-pooled map is the view's embedding."""

    def __init__(self, dim, width):
        super().__init__()
        chans = [3, width, 2 * width, 2 * width, dim]
        strides = [2, 2, 2, 1]
        layers = []
        for i in range(4):
            k = 5 if i == 0 else 3
            layers += [
                nn.Conv2d(chans[i], chans[i + 1], k, stride=strides[i], padding=k // 2),
                nn.GroupNorm(8, chans[i + 1]),
                nn.ReLU(),
            ]
        self.net = nn.Sequential(*layers)

    def forward(self, x):
        return self.net(x)


def feature_size(h, w):
    for _ in range(3):
        h, w = (h + 1) // 2, (w + 1) // 2
    return h, w


class SpatialSoftmax(nn.Module):
    """Expected image coordinates (in [-1, 1]) of K learned keypoint heat maps."""

    def __init__(self, dim, keypoints, fh, fw):
        super().__init__()
        self.conv = nn.Conv2d(dim, keypoints, 1)
        ys = torch.linspace(-1.0, 1.0, fh) if fh > 1 else torch.zeros(1)
        xs = torch.linspace(-1.0, 1.0, fw) if fw > 1 else torch.zeros(1)
        gy, gx = torch.meshgrid(ys, xs, indexing="ij")
        self.register_buffer("grid", torch.stack([gx.reshape(-1), gy.reshape(-1)], dim=1))

    def forward(self, f):
        n = f.shape[0]
        logits = self.conv(f).flatten(2)  # [N, K, P]
        attn = torch.softmax(logits, dim=-1)
        return (attn @ self.grid).reshape(n, -1)  # [N, 2K]


class ObsEncoder(nn.Module):
    """Images + state -> per-view embeddings [B, C, D] and the conditioning tokens.

    ACT's observation encoder: every view's 2x2-pooled feature-map cells (1x1 convolution to
    d_model, sinusoidal position, camera embedding), one token per view for its spatial-softmax
    keypoints, and a state token go through `enc_layers` transformer blocks; `cond` is the
    resulting T tokens flattened to [B, T * d_model]. It runs once per proposal, the denoiser
    cross-attends to it at every step of the sampler.

    Conditioning on the cells rather than on one pooled vector per view is what lets the
    denoiser place the fingers: conditioned on pooled features and keypoints alone (five
    tokens), the Diffusion Policy head closed beside the potato in 20 of 20 rollouts and Flow
    Matching picked it up in 3, where ACT, attending to the cells, picked it up in 12."""

    def __init__(self, cfg):
        super().__init__()
        d, k, dm = cfg["embedding_dim"], cfg["keypoints"], cfg["d_model"]
        c = cfg["cameras"]
        fh, fw = feature_size(*cfg["image"])
        self.pool = 2 if fh >= 4 and fw >= 4 else 1
        ph, pw = fh // self.pool, fw // self.pool
        self.backbone = Backbone(d, cfg["width"])
        self.keypoints = SpatialSoftmax(d, k, fh, fw)
        self.proj = nn.Conv2d(d, dm, 1)
        self.kp = nn.Linear(2 * k, dm)
        self.state = nn.Linear(cfg["state_dim"], dm)
        self.register_buffer("pos", sinusoid(ph * pw, dm))
        self.camera = nn.Parameter(torch.randn(c, dm) * 0.02)
        self.blocks = nn.ModuleList(Block(dm, cfg["heads"], cfg["ff"], False)
                                    for _ in range(cfg["enc_layers"]))
        self.tokens = 1 + c + c * ph * pw
        self.cond_dim = self.tokens * dm

    def forward(self, images, state):
        b, c = images.shape[0], images.shape[1]
        f = self.backbone(images.flatten(0, 1))
        emb = f.mean(dim=(2, 3)).reshape(b, c, -1)
        kp = self.kp(self.keypoints(f)).reshape(b, c, -1) + self.camera[None]
        if self.pool > 1:
            f = F.avg_pool2d(f, self.pool)
        tok = self.proj(f).flatten(2).transpose(1, 2) + self.pos[None]  # [B*C, P, dm]
        p, dm = tok.shape[1], tok.shape[2]
        tok = tok.reshape(b, c, p, dm) + self.camera[None, :, None]
        mem = torch.cat([self.state(state)[:, None], kp, tok.reshape(b, c * p, dm)], dim=1)
        for blk in self.blocks:
            mem = blk(mem)
        return emb, mem.reshape(b, -1)


class Attention(nn.Module):
    def __init__(self, d, heads):
        super().__init__()
        self.heads = heads
        self.q = nn.Linear(d, d)
        self.k = nn.Linear(d, d)
        self.v = nn.Linear(d, d)
        self.o = nn.Linear(d, d)

    def forward(self, x, mem):
        b, n, d = x.shape
        m = mem.shape[1]
        h = self.heads
        q = self.q(x).reshape(b, n, h, d // h).transpose(1, 2)
        k = self.k(mem).reshape(b, m, h, d // h).transpose(1, 2)
        v = self.v(mem).reshape(b, m, h, d // h).transpose(1, 2)
        a = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(d // h), dim=-1)
        return self.o((a @ v).transpose(1, 2).reshape(b, n, d))


class Block(nn.Module):
    """Pre-norm transformer block; with `cross`, a cross-attention to the memory as well."""

    def __init__(self, d, heads, ff, cross):
        super().__init__()
        self.n1 = nn.LayerNorm(d)
        self.attn = Attention(d, heads)
        self.cross = Attention(d, heads) if cross else None
        self.n2 = nn.LayerNorm(d) if cross else None
        self.n3 = nn.LayerNorm(d)
        self.ff = nn.Sequential(nn.Linear(d, ff), nn.GELU(), nn.Linear(ff, d))

    def forward(self, x, mem=None):
        y = self.n1(x)
        x = x + self.attn(y, y)
        if self.cross is not None:
            x = x + self.cross(self.n2(x), mem)
        return x + self.ff(self.n3(x))


def sinusoid(n, d):
    pos = torch.arange(n, dtype=torch.float32)[:, None]
    i = torch.arange(d // 2, dtype=torch.float32)[None]
    ang = pos / (10000.0 ** (2 * i / d))
    return torch.cat([torch.sin(ang), torch.cos(ang)], dim=1)


class ActPolicy(nn.Module):
    """ACT-style chunk regression (no CVAE: the latent ACT uses at inference is zero anyway).

    Backbone features of every view (2x2-pooled) + a state token -> transformer encoder; H
    learned queries -> transformer decoder (cross-attention to the encoder) -> [B, H, A]."""

    def __init__(self, cfg):
        super().__init__()
        d, dm = cfg["embedding_dim"], cfg["d_model"]
        c = cfg["cameras"]
        fh, fw = feature_size(*cfg["image"])
        self.pool = 2 if fh >= 4 and fw >= 4 else 1
        ph, pw = fh // self.pool, fw // self.pool
        self.backbone = Backbone(d, cfg["width"])
        self.proj = nn.Conv2d(d, dm, 1)
        self.state = nn.Linear(cfg["state_dim"], dm)
        self.register_buffer("pos", sinusoid(ph * pw, dm))
        self.camera = nn.Parameter(torch.randn(c, dm) * 0.02)
        self.queries = nn.Parameter(torch.randn(cfg["horizon"], dm) * 0.02)
        heads, ff = cfg["heads"], cfg["ff"]
        self.encoder = nn.ModuleList(Block(dm, heads, ff, False) for _ in range(cfg["enc_layers"]))
        self.decoder = nn.ModuleList(Block(dm, heads, ff, True) for _ in range(cfg["dec_layers"]))
        self.norm = nn.LayerNorm(dm)
        self.head = nn.Linear(dm, cfg["action_dim"])

    def forward(self, images, state):
        b, c = images.shape[0], images.shape[1]
        f = self.backbone(images.flatten(0, 1))
        emb = f.mean(dim=(2, 3)).reshape(b, c, -1)
        if self.pool > 1:
            f = F.avg_pool2d(f, self.pool)
        tok = self.proj(f).flatten(2).transpose(1, 2) + self.pos[None]  # [B*C, P, dm]
        p, dm = tok.shape[1], tok.shape[2]
        tok = tok.reshape(b, c, p, dm) + self.camera[None, :, None]
        mem = torch.cat([self.state(state)[:, None], tok.reshape(b, c * p, dm)], dim=1)
        for blk in self.encoder:
            mem = blk(mem)
        x = self.queries[None].expand(b, -1, -1)
        for blk in self.decoder:
            x = blk(x, mem)
        return self.head(self.norm(x)), emb


class TimeEmbedding(nn.Module):
    def __init__(self, d):
        super().__init__()
        self.d = d
        self.mlp = nn.Sequential(nn.Linear(d, 4 * d), nn.Mish(), nn.Linear(4 * d, d))

    def forward(self, t):
        half = self.d // 2
        freq = torch.exp(torch.arange(half, dtype=torch.float32) * (-math.log(10000.0) / (half - 1)))
        ang = t[:, None] * freq[None]
        return self.mlp(torch.cat([torch.sin(ang), torch.cos(ang)], dim=1))


class Denoiser(nn.Module):
    """The denoiser (Diffusion Policy) or velocity field (Flow Matching): a transformer over
    the H noisy actions (Diffusion Policy's transformer variant, pi0's action expert).

    Each action is a token (linear in, sinusoidal position, + time embedding); the memory is the
    encoder's conditioning tokens (cut from `cond`) and one for the time; blocks of
    self-attention, cross-attention to the memory, MLP.

    With `alphas_cumprod` (Diffusion Policy) the output is epsilon through an analytic skip,
    eps = sqrt(1 - a_t) x_t + sqrt(a_t) F(x_t, t, cond): at high noise eps is nearly x_t and
    comes for free, and F is the v of Salimans and Ho."""

    def __init__(self, cfg, alphas_cumprod=None):
        super().__init__()
        dm = cfg["d_model"]
        self.dm = dm
        self.inp = nn.Linear(cfg["action_dim"], dm)
        self.register_buffer("pos", sinusoid(cfg["horizon"], dm))
        self.time = TimeEmbedding(dm)
        self.blocks = nn.ModuleList(Block(dm, cfg["heads"], cfg["ff"], True)
                                    for _ in range(cfg["dec_layers"]))
        self.norm = nn.LayerNorm(dm)
        self.out = nn.Linear(dm, cfg["action_dim"])
        self.skip = alphas_cumprod is not None
        if self.skip:
            self.register_buffer("ab", torch.tensor(alphas_cumprod, dtype=torch.float32))

    def forward(self, x, t, cond):
        b = x.shape[0]
        te = self.time(t)
        mem = torch.cat([cond.reshape(b, -1, self.dm), te[:, None]], dim=1)
        h = self.inp(x) + self.pos[None] + te[:, None]
        for blk in self.blocks:
            h = blk(h, mem)
        f = self.out(self.norm(h))
        if self.skip:
            a = self.ab[t.to(torch.int64)][:, None, None]
            return (1.0 - a).sqrt() * x + a.sqrt() * f
        return f


class IterativePolicy(nn.Module):
    """Encoder + denoiser (Diffusion Policy) or encoder + velocity field (Flow Matching)."""

    def __init__(self, cfg):
        super().__init__()
        self.encoder = ObsEncoder(cfg)
        ab = cfg["alphas_cumprod"] if cfg["head"] == "diffusion" else None
        self.net = Denoiser(cfg, ab)


# ----------------------------------------------------------------------------- export wrappers


class ActExport(nn.Module):
    def __init__(self, m, as_dict):
        super().__init__()
        self.m, self.as_dict = m, as_dict

    def forward(self, images, state):
        actions, emb = self.m(images, state)
        return {"actions": actions, "embeddings": emb} if self.as_dict else (actions, emb)


class EncoderExport(nn.Module):
    def __init__(self, m, as_dict):
        super().__init__()
        self.m, self.as_dict = m, as_dict

    def forward(self, images, state):
        emb, cond = self.m(images, state)
        return {"embeddings": emb, "cond": cond} if self.as_dict else (emb, cond)


class StepExport(nn.Module):
    """denoiser(sample, timestep i64 [1], cond) or velocity(sample, time f32 [1], cond)."""

    def __init__(self, net, out, as_dict):
        super().__init__()
        self.net, self.out, self.as_dict = net, out, as_dict

    def forward(self, sample, t, cond):
        y = self.net(sample, t.to(torch.float32).expand(sample.shape[0]), cond)
        return {self.out: y} if self.as_dict else y


def export(module_dict, module_tuple, args, ins, outs, stem, out_dir):
    tmp = os.path.join(out_dir, f".{stem}.onnx.tmp")
    torch.onnx.export(module_tuple, args, tmp, input_names=ins, output_names=outs,
                      opset_version=17, dynamo=False)
    os.replace(tmp, os.path.join(out_dir, stem + ".onnx"))
    tmp = os.path.join(out_dir, f".{stem}.pt.tmp")
    torch.jit.trace(module_dict, args, strict=False, check_trace=False).save(tmp)
    os.replace(tmp, os.path.join(out_dir, stem + ".pt"))


# ----------------------------------------------------------------------------- training


def emit(**event):
    sys.stdout.write(json.dumps(event) + "\n")
    sys.stdout.flush()


def main():
    if len(sys.argv) != 2:
        sys.exit("usage: train_policy.py CONFIG.json")
    with open(sys.argv[1]) as f:
        cfg = json.load(f)
    torch.manual_seed(cfg["seed"])
    torch.use_deterministic_algorithms(True)
    # Deterministic mode also fills every new uninitialised tensor with NaN (a check for code
    # that reads memory before writing it); at these sizes that fill is a tenth of a step.
    # Nothing here reads memory it did not write, so the results are the same without it.
    torch.utils.deterministic.fill_uninitialized_memory = False
    torch.set_num_threads(cfg["threads"])
    gen = torch.Generator().manual_seed(cfg["seed"] + 1)

    data = load_file(cfg["data"])
    images = data["images"]  # u8 [N, C, 3, h, w]
    state = data["state"]  # f32 [N, S], normalised
    actions = data["actions"]  # f32 [N, A], normalised
    row_end = data["row_end"]  # i64 [N]: one past the last row of the row's trajectory
    batches = data["batches"]  # i64 [steps, B]: the rows of each batch
    steps, batch = batches.shape
    horizon = cfg["horizon"]
    ar = torch.arange(horizon)[None]
    mean = torch.tensor(cfg["image_mean"]).reshape(1, 1, 3, 1, 1)
    std = torch.tensor(cfg["image_std"]).reshape(1, 1, 3, 1, 1)
    shift = cfg["augment_shift"]

    head = cfg["head"]
    model = ActPolicy(cfg) if head == "act" else IterativePolicy(cfg)
    if cfg.get("init"):
        model.load_state_dict(load_file(cfg["init"]), strict=True)
    params = sum(p.numel() for p in model.parameters())
    # foreach: the multi-tensor update (the default on GPUs), a quarter of the per-tensor
    # loop's overhead over these networks' many small tensors.
    opt = torch.optim.AdamW(model.parameters(), lr=cfg["lr"], betas=(0.95, 0.999),
                            weight_decay=cfg["weight_decay"], foreach=True)
    warmup = cfg["warmup"]

    def lr_at(k):
        if k < warmup:
            return cfg["lr"] * (k + 1) / warmup
        p = (k - warmup) / max(1, steps - warmup)
        return cfg["lr"] * 0.5 * (1.0 + math.cos(math.pi * p))

    if head == "diffusion":
        ab = torch.tensor(cfg["alphas_cumprod"], dtype=torch.float64)
        sqrt_ab = ab.sqrt().float()
        sqrt_1mab = (1.0 - ab).sqrt().float()
        t_train = ab.shape[0]
        weight = torch.clamp((1.0 - ab) / ab, min=1.0).float()
    time_scale = cfg.get("time_scale", 1.0)

    emit(event="start", parameters=params, steps=steps, batch=batch, rows=images.shape[0])
    t0 = time.time()
    acc, acc_n = 0.0, 0
    model.train()
    for k in range(steps):
        rows = batches[k]
        img = images[rows].to(torch.float32) / 255.0
        img = (img - mean) / (std + 1e-8)
        if shift > 0:
            b, c, _, h, w = img.shape
            pad = F.pad(img.flatten(0, 1), (shift, shift, shift, shift), mode="replicate")
            ox = torch.randint(0, 2 * shift + 1, (b * c,), generator=gen)
            oy = torch.randint(0, 2 * shift + 1, (b * c,), generator=gen)
            img = torch.stack([pad[i, :, oy[i]:oy[i] + h, ox[i]:ox[i] + w]
                               for i in range(b * c)]).reshape(b, c, 3, h, w)
        st = state[rows]
        idx = rows[:, None] + ar
        valid = idx < row_end[rows][:, None]
        idx = torch.minimum(idx, row_end[rows][:, None] - 1)
        target = actions[idx]  # [B, H, A]; past the end: the last action, repeated
        for g in opt.param_groups:
            g["lr"] = lr_at(k)
        if head == "act":
            pred, _ = model(img, st)
            mask = valid[..., None].to(torch.float32)
            loss = ((pred - target).abs() * mask).sum() / (mask.sum() * target.shape[-1])
        else:
            _, cond = model.encoder(img, st)
            noise = torch.randn(target.shape, generator=gen)
            if head == "diffusion":
                t = torch.randint(0, t_train, (batch,), generator=gen)
                a1 = sqrt_ab[t][:, None, None]
                a2 = sqrt_1mab[t][:, None, None]
                pred = model.net(a1 * target + a2 * noise, t.to(torch.float32), cond)
                # Epsilon MSE weighted by max(1, 1/SNR_t): at low SNR this is the x_0 error,
                # which the uniform weight all but ignores (and so learns the observation's
                # effect slowly); at high SNR it is the plain epsilon loss.
                per = ((pred - noise) ** 2).mean(dim=(1, 2))
                loss = (per * weight[t]).mean()
            else:
                t = torch.rand((batch,), generator=gen)
                tt = t[:, None, None]
                x_t = (1.0 - tt) * noise + tt * target
                pred = model.net(x_t, t * time_scale, cond)
                loss = F.mse_loss(pred, target - noise)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0, foreach=True)
        opt.step()
        value = loss.item()
        if not math.isfinite(value):
            emit(event="error", step=k, message=f"loss is {value} at step {k}")
            sys.exit(3)
        acc += value
        acc_n += 1
        if (k + 1) % cfg["log_every"] == 0 or k + 1 == steps:
            emit(event="log", step=k + 1, loss=acc / acc_n, lr=lr_at(k), elapsed=time.time() - t0)
            acc, acc_n = 0.0, 0
    train_s = time.time() - t0

    model.eval()
    out = cfg["out"]
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, cfg["weights"])
    t1 = time.time()
    c, (h, w) = cfg["cameras"], cfg["image"]
    ex_img = torch.zeros(1, c, 3, h, w)
    ex_state = torch.zeros(1, cfg["state_dim"])
    ex_chunk = torch.zeros(1, horizon, cfg["action_dim"])
    with torch.no_grad():
        if head == "act":
            export(ActExport(model, True), ActExport(model, False), (ex_img, ex_state),
                   ["images", "state"], ["actions", "embeddings"], "act", out)
        else:
            enc = model.encoder
            export(EncoderExport(enc, True), EncoderExport(enc, False), (ex_img, ex_state),
                   ["images", "state"], ["embeddings", "cond"], "encoder", out)
            ex_cond = torch.zeros(1, enc.cond_dim)
            if head == "diffusion":
                t = torch.zeros(1, dtype=torch.int64)
                export(StepExport(model.net, "prediction", True),
                       StepExport(model.net, "prediction", False), (ex_chunk, t, ex_cond),
                       ["sample", "timestep", "cond"], ["prediction"], "denoiser", out)
            else:
                t = torch.zeros(1)
                export(StepExport(model.net, "velocity", True),
                       StepExport(model.net, "velocity", False), (ex_chunk, t, ex_cond),
                       ["sample", "time", "cond"], ["velocity"], "velocity", out)
    cond_dim = 0 if head == "act" else model.encoder.cond_dim
    emit(event="done", train_seconds=train_s, export_seconds=time.time() - t1, cond_dim=cond_dim,
         parameters=params)


if __name__ == "__main__":
    main()
