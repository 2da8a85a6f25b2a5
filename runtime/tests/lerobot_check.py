#!/usr/bin/env python3
"""Loads an `autointervene export lerobot` dataset with LeRobot 0.4.4's own `LeRobotDataset`
(offline), checks it against what the Rust test expects, draws from it with the manifest's
weights, and runs one training step of LeRobot's ACT on a batch. Prints one JSON object.

    lerobot_check.py DATASET_DIR EXPECT.json

EXPECT: {"frames", "episodes", "fps", "cameras", "tasks", "intervention": [per frame],
"sample_weight": [per frame] or null, "state": [[28] per frame], "action": [[14] per frame],
"image_means": {camera: [[3] per frame]}, "previous_episodes": [episode indices of D(k)]}

Run with LeRobot 0.4.4 importable (scripts/test-env.sh sets AUTOINTERVENE_LEROBOT04, a
`pip install --no-deps --target` overlay of lerobot 0.4.4 and datasets 4 over the test venv).
"""
import json
import math
import os
import sys

os.environ["HF_HUB_OFFLINE"] = "1"
os.environ.setdefault("HF_HOME", os.path.join(sys.argv[1] + ".hf-home"))

import numpy as np
import torch

import lerobot
from lerobot.configs.types import FeatureType
from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
from lerobot.datasets.utils import dataset_to_policy_features
from lerobot.policies.act.configuration_act import ACTConfig
from lerobot.policies.act.modeling_act import ACTPolicy
from lerobot.policies.factory import make_pre_post_processors


def main(root, expect_path):
    expect = json.load(open(expect_path))
    out = {"lerobot": lerobot.__version__ if hasattr(lerobot, "__version__") else None, "errors": []}

    def check(ok, what):
        if not ok:
            out["errors"].append(what)

    from importlib.metadata import version

    out["lerobot"] = version("lerobot")
    meta = LeRobotDatasetMetadata("local/autointervene", root=root)
    check(meta.total_frames == expect["frames"], f"total_frames {meta.total_frames}")
    check(meta.total_episodes == expect["episodes"], f"total_episodes {meta.total_episodes}")
    check(meta.fps == expect["fps"], f"fps {meta.fps}")
    chunk = 10
    ds = LeRobotDataset(
        "local/autointervene",
        root=root,
        delta_timestamps={"action": [i / meta.fps for i in range(chunk)]},
    )
    check(len(ds) == expect["frames"], f"len {len(ds)}")
    check(ds.num_episodes == expect["episodes"], f"num_episodes {ds.num_episodes}")
    cams = [f"observation.images.{c}" for c in expect["cameras"]]
    check(sorted(meta.camera_keys) == sorted(cams), f"camera keys {meta.camera_keys}")
    check(meta.video_keys == [], f"video keys {meta.video_keys}")
    worst_img = 0.0
    for k in range(len(ds)):
        item = ds[k]
        check(int(item["intervention"]) == expect["intervention"][k], f"intervention of frame {k}")
        if expect["sample_weight"] is not None:
            # LeRobot hands float columns over as float32 tensors.
            check(item["sample_weight"].item() == float(np.float32(expect["sample_weight"][k])),
                  f"sample_weight of frame {k}")
        check(np.array_equal(item["observation.state"].numpy(), np.array(expect["state"][k], np.float32)),
              f"state of frame {k}")
        # action[0] of the chunk is this frame's action.
        check(np.array_equal(item["action"][0].numpy(), np.array(expect["action"][k], np.float32)),
              f"action of frame {k}")
        check(item["task"] == expect["tasks"][int(item["task_index"])], f"task of frame {k}")
        for c, key in zip(expect["cameras"], cams):
            img = item[key]
            check(img.dtype == torch.float32 and img.shape[0] == 3, f"image {key} {img.shape}")
            mean = img.mean(dim=(1, 2)).numpy()
            worst_img = max(worst_img, float(np.abs(mean - np.array(expect["image_means"][c][k])).max()))
    out["worst_image_mean_error"] = worst_img
    # Episode boundaries pad the action chunk (LeRobot's action_is_pad).
    last = expect["frames"] - 1
    out["last_frame_pad"] = ds[last]["action_is_pad"].tolist()

    # The manifest's weights through PyTorch's weighted sampler (the stored float64 values,
    # read by pyarrow, must be the manifest's exactly).
    if expect["sample_weight"] is not None:
        import pyarrow.parquet as pq

        stored = [v for f in sorted(__import__("glob").glob(os.path.join(root, "data/*/*.parquet")))
                  for v in pq.read_table(f)["sample_weight"].to_pylist()]
        check(stored == expect["sample_weight"], "stored sample weights")
        w = torch.tensor(stored, dtype=torch.float64)
        ep = torch.tensor(ds.hf_dataset["episode_index"])
        prev = torch.isin(ep, torch.tensor(expect["previous_episodes"]))
        out["previous_weight"] = float(w[prev].sum() / w.sum())
        g = torch.Generator().manual_seed(0)
        draws = list(torch.utils.data.WeightedRandomSampler(w, 60000, replacement=True, generator=g))
        out["previous_draws"] = float(prev[torch.tensor(draws)].double().mean())

    # One ACT training step on a batch of the dataset.
    features = dataset_to_policy_features(meta.features)
    outputs = {k: f for k, f in features.items() if f.type is FeatureType.ACTION}
    inputs = {k: f for k, f in features.items() if k not in outputs}
    out["policy_inputs"] = sorted(inputs)
    cfg = ACTConfig(
        input_features=inputs, output_features=outputs, chunk_size=chunk, n_action_steps=chunk,
        pretrained_backbone_weights=None, dim_model=32, n_heads=2, dim_feedforward=64,
        n_encoder_layers=1, n_decoder_layers=1, latent_dim=8, device="cpu",
    )
    torch.manual_seed(0)
    policy = ACTPolicy(cfg)
    policy.train()
    pre, _ = make_pre_post_processors(cfg, dataset_stats=meta.stats)
    loader = torch.utils.data.DataLoader(ds, batch_size=8, shuffle=True, num_workers=0)
    batch = pre(next(iter(loader)))
    before = [p.detach().clone() for p in policy.parameters()]
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-3)
    loss, info = policy.forward(batch)
    loss.backward()
    opt.step()
    changed = sum(int(not torch.equal(a, b.detach())) for a, b in zip(before, policy.parameters()))
    out["loss"] = float(loss.detach())
    out["loss_finite"] = math.isfinite(out["loss"])
    out["parameters_changed"] = changed
    out["batch_images"] = list(batch[cams[0]].shape)
    json.dump(out, sys.stdout)
    print()


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
