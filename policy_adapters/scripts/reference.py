#!/usr/bin/env python3
"""Independent reference for policy_adapters' tests: computes the proposal a package should give
for one observation, with PyTorch preprocessing, onnxruntime's Python API or torch.jit driving the
networks step by step, and diffusers' DDPMScheduler / DDIMScheduler (or numpy, for the flow
matching integrators) doing the sampling.

    python reference.py --package DIR --runtime ort|tch --observation OBS.safetensors \
        --noise NOISE.safetensors --out OUT.safetensors
    python reference.py --jobs JOBS.json   # a list of {package, runtime, observation, noise, out}

With ``observation.n_obs_steps = n > 1`` the networks take the last n observations, oldest
first: ``--previous`` lists the observations proposed on before this one (oldest first; a job's
``previous`` key), and a history shorter than n is padded with copies of its oldest
observation, as LeRobot's observation queues are filled on the first step.

NOISE holds noise_0, noise_1, ... ([H, A] each): the adapter's Gaussian draws in order
(x_T or x(0) first, then each step's variance noise). The sampler math here is diffusers' own,
not a transcription of the Rust code.
"""

import argparse
import os
import tomllib

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.numpy import load_file, save_file

EPS = 1e-8


def normalize(x, norm):
    mode = norm["mode"]
    if mode == "identity":
        return x
    if mode == "mean_std":
        return (x - np.asarray(norm["mean"], np.float32)) / (np.asarray(norm["std"], np.float32) + EPS)
    lo, hi = np.asarray(norm["min"], np.float32), np.asarray(norm["max"], np.float32)
    return (x - lo) / (hi - lo + EPS) * 2 - 1


def unnormalize(y, norm):
    mode = norm["mode"]
    if mode == "identity":
        return y
    if mode == "mean_std":
        return y * np.asarray(norm["std"], np.float32) + np.asarray(norm["mean"], np.float32)
    lo, hi = np.asarray(norm["min"], np.float32), np.asarray(norm["max"], np.float32)
    return (y + 1) / 2 * (hi - lo) + lo


class Net:
    """One network of the package, run through onnxruntime (by name) or torch.jit (by position)."""

    def __init__(self, pkg_dir, spec, runtime, in_roles, out_roles):
        self.runtime = runtime
        self.in_names = [spec.get("inputs", {}).get(r, r) for r in in_roles]
        self.out_names = [spec.get("outputs", {}).get(r, r) for r in out_roles]
        if runtime == "ort":
            import onnxruntime as ort

            self.sess = ort.InferenceSession(
                os.path.join(pkg_dir, spec["onnx"]), providers=["CPUExecutionProvider"])
        else:
            self.mod = torch.jit.load(os.path.join(pkg_dir, spec["torchscript"]))
            self.mod.eval()

    def __call__(self, *inputs):
        if self.runtime == "ort":
            return self.sess.run(self.out_names, dict(zip(self.in_names, inputs)))
        with torch.no_grad():
            out = self.mod(*[torch.from_numpy(np.ascontiguousarray(x)) for x in inputs])
        if isinstance(out, dict):
            out = [out[n] for n in self.out_names]
        elif isinstance(out, torch.Tensor):
            out = [out]
        return [o.numpy() for o in out]


def preprocess_images(images, cfg):
    img = cfg["observation"]["image"]
    x = torch.from_numpy(images)
    x = x.to(torch.float32) / 255.0 if x.dtype == torch.uint8 else x.to(torch.float32)
    h, w = img["height"], img["width"]
    mode = img.get("resize", "bilinear")
    if mode == "bilinear":
        x = F.interpolate(x, size=(h, w), mode="bilinear", align_corners=False, antialias=False)
    elif mode == "nearest":
        x = F.interpolate(x, size=(h, w), mode="nearest")
    if img.get("channel_order", "rgb") == "bgr":
        x = x.flip(1)
    mean = torch.tensor(img.get("mean", [0.0] * 3)).reshape(1, 3, 1, 1)
    std = torch.tensor(img.get("std", [1.0] * 3)).reshape(1, 3, 1, 1)
    x = (x - mean) / (std + EPS)
    return x.unsqueeze(0).numpy().astype(np.float32)


def make_scheduler(s):
    from diffusers import DDIMScheduler, DDPMScheduler

    common = dict(
        num_train_timesteps=s.get("num_train_timesteps", 100),
        beta_start=s.get("beta_start", 1e-4),
        beta_end=s.get("beta_end", 0.02),
        beta_schedule=s.get("beta_schedule", "squaredcos_cap_v2"),
        prediction_type=s.get("prediction_type", "epsilon"),
        clip_sample=s.get("clip_sample", True),
        clip_sample_range=s.get("clip_sample_range", 1.0),
        timestep_spacing=s.get("timestep_spacing", "leading"),
        steps_offset=s.get("steps_offset", 0),
    )
    if s["scheduler"] == "ddpm":
        return DDPMScheduler(variance_type=s.get("variance_type", "fixed_small"), **common)
    return DDIMScheduler(set_alpha_to_one=s.get("set_alpha_to_one", True), **common)


def run_job(a):
    with open(os.path.join(a.package, "policy.toml"), "rb") as f:
        cfg = tomllib.load(f)
    obs = load_file(a.observation)
    noise = load_file(a.noise)
    draws = iter([noise[f"noise_{i}"] for i in range(len(noise))])

    idx = cfg["observation"].get("state_indices", list(range(28)))

    def inputs(o):
        st = normalize(o["state"].astype(np.float32)[idx], cfg["observation"]["state_normalization"])
        return preprocess_images(o["images"], cfg), st.reshape(1, -1).astype(np.float32)

    n_obs = cfg["observation"].get("n_obs_steps", 1)
    if n_obs == 1:
        images, state = inputs(obs)
    else:
        seen = [load_file(p) for p in (getattr(a, "previous", None) or [])] + [obs]
        seen = seen[-n_obs:]
        seen = [seen[0]] * (n_obs - len(seen)) + seen
        frames = [inputs(o) for o in seen]
        images = np.stack([f[0][0] for f in frames])[None]  # [1, n, C, 3, h, w]
        state = np.stack([f[1][0] for f in frames])[None]  # [1, n, S]
    nets = cfg["networks"]
    s = cfg.get("sampler", {})
    head = cfg["head"]

    if head == "act":
        policy = Net(a.package, nets["policy"], a.runtime, ["images", "state"], ["actions", "embeddings"])
        actions, emb = policy(images, state)
    else:
        encoder = Net(a.package, nets["encoder"], a.runtime, ["images", "state"], ["embeddings", "cond"])
        emb, cond = encoder(images, state)
        if head == "diffusion":
            import diffusers.schedulers.scheduling_ddim as ddim_mod
            import diffusers.schedulers.scheduling_ddpm as ddpm_mod

            def injected_noise(shape, **_):
                return torch.from_numpy(next(draws).reshape(shape))

            # diffusers draws its variance noise through randn_tensor; feed it the adapter's draws.
            ddpm_mod.randn_tensor = injected_noise
            ddim_mod.randn_tensor = injected_noise
            den = Net(a.package, nets["denoiser"], a.runtime, ["sample", "timestep", "cond"], ["prediction"])
            sched = make_scheduler(s)
            sched.set_timesteps(s.get("num_inference_steps", sched.config.num_train_timesteps))
            t_dtype = np.float32 if s.get("timestep_dtype", "i64") == "f32" else np.int64
            x = torch.from_numpy(next(draws).reshape(1, *noise["noise_0"].shape))
            for t in sched.timesteps:
                pred = den(x.numpy(), np.array([int(t)], dtype=t_dtype), cond)[0]
                kwargs = {"eta": s.get("eta", 0.0)} if s["scheduler"] == "ddim" else {}
                x = sched.step(torch.from_numpy(pred), t, x, **kwargs).prev_sample
            actions = x.numpy()
        elif head == "flow_matching":
            vel = Net(a.package, nets["velocity"], a.runtime, ["sample", "time", "cond"], ["velocity"])
            n, scale, method = s["num_steps"], s.get("time_scale", 1.0), s["integrator"]
            x = next(draws).reshape(1, *noise["noise_0"].shape).astype(np.float64)
            h = 1.0 / n

            def v(x, t):
                return vel(x.astype(np.float32), np.array([t * scale], np.float32), cond)[0].astype(np.float64)

            for k in range(n):
                t = k * h
                if method == "euler":
                    x = x + h * v(x, t)
                elif method == "midpoint":
                    x = x + h * v(x + 0.5 * h * v(x, t), t + 0.5 * h)
                else:
                    v1 = v(x, t)
                    x = x + 0.5 * h * (v1 + v(x + h * v1, t + h))
            actions = x.astype(np.float32)
        else:
            raise SystemExit(f"unknown head {head}")

    act = cfg["action"]
    offset = act.get("offset", 0)
    steps = act.get("steps", act["horizon"] - offset)
    actions = unnormalize(actions[0][offset:offset + steps], act["normalization"]).astype(np.float32)
    save_file({"embeddings": np.ascontiguousarray(emb[0], np.float32),
               "actions": np.ascontiguousarray(actions)}, a.out)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--jobs")
    ap.add_argument("--package")
    ap.add_argument("--runtime", choices=["ort", "tch"])
    ap.add_argument("--observation")
    ap.add_argument("--previous", nargs="*", default=[])
    ap.add_argument("--noise")
    ap.add_argument("--out")
    a = ap.parse_args()
    if a.jobs:
        import json

        with open(a.jobs) as f:
            for job in json.load(f):
                run_job(argparse.Namespace(**job))
    else:
        run_job(a)


if __name__ == "__main__":
    main()
