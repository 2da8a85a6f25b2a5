#!/usr/bin/env python3
"""Writes a randomly initialised LeRobot 0.4.x checkpoint directory, as `lerobot-train` saves
one: config.json + model.safetensors, and the processor pipelines beside them
(policy_preprocessor.json / policy_postprocessor.json with their normaliser states in
safetensors files): in LeRobot 0.4 the normalisation statistics live there, not in the policy.

    PYTHONPATH=.lerobot04 python make_lerobot04_checkpoint.py --policy act|diffusion --out DIR
        [--cameras top,left_wrist,right_wrist] [--image-size 96x128]

Random dataset statistics (fixed seed) so that normalisation matters; no download (pretrained
backbone off). Used by python/tests/test_lerobot04_export.py to check the export scripts
against LeRobot 0.4.4's own inference.
"""
import argparse

import torch


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--policy", choices=["act", "diffusion"], required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--cameras", default="top,left_wrist,right_wrist")
    ap.add_argument("--image-size", default="96x128")
    ap.add_argument("--state-dim", type=int, default=14)
    ap.add_argument("--action-dim", type=int, default=14)
    a = ap.parse_args()

    import lerobot
    from lerobot.configs.types import FeatureType, PolicyFeature

    assert lerobot.__version__.startswith("0.4"), f"LeRobot {lerobot.__version__}, not 0.4.x"
    torch.manual_seed(0)
    h, w = (int(x) for x in a.image_size.lower().split("x"))
    cams = a.cameras.split(",")
    inputs = {"observation.state": PolicyFeature(FeatureType.STATE, (a.state_dim,))}
    for cam in cams:
        inputs[f"observation.images.{cam}"] = PolicyFeature(FeatureType.VISUAL, (3, h, w))
    outputs = {"action": PolicyFeature(FeatureType.ACTION, (a.action_dim,))}
    g = torch.Generator().manual_seed(0)
    stats = {
        "observation.state": {
            "mean": torch.randn(a.state_dim, generator=g) * 0.1,
            "std": torch.rand(a.state_dim, generator=g) + 0.5,
            "min": -torch.rand(a.state_dim, generator=g) - 1.0,
            "max": torch.rand(a.state_dim, generator=g) + 1.0,
        },
        "action": {
            "mean": torch.randn(a.action_dim, generator=g) * 0.1,
            "std": torch.rand(a.action_dim, generator=g) + 0.5,
            "min": -torch.rand(a.action_dim, generator=g) - 1.0,
            "max": torch.rand(a.action_dim, generator=g) + 1.0,
        },
    }
    for cam in cams:
        stats[f"observation.images.{cam}"] = {
            "mean": torch.tensor([0.485, 0.456, 0.406]).reshape(3, 1, 1),
            "std": torch.tensor([0.229, 0.224, 0.225]).reshape(3, 1, 1),
        }
    if a.policy == "act":
        from lerobot.policies.act.configuration_act import ACTConfig
        from lerobot.policies.act.modeling_act import ACTPolicy
        from lerobot.policies.act.processor_act import make_act_pre_post_processors

        config = ACTConfig(input_features=inputs, output_features=outputs,
                           pretrained_backbone_weights=None, chunk_size=20, n_action_steps=20,
                           device="cpu")
        policy = ACTPolicy(config)
        pre, post = make_act_pre_post_processors(config, dataset_stats=stats)
    else:
        from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
        from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
        from lerobot.policies.diffusion.processor_diffusion import make_diffusion_pre_post_processors

        config = DiffusionConfig(input_features=inputs, output_features=outputs,
                                 pretrained_backbone_weights=None, crop_shape=None,
                                 down_dims=(32, 64), n_obs_steps=2, horizon=16,
                                 n_action_steps=8, noise_scheduler_type="DDIM",
                                 num_inference_steps=10, device="cpu")
        policy = DiffusionPolicy(config)
        pre, post = make_diffusion_pre_post_processors(config, dataset_stats=stats)
    policy.save_pretrained(a.out)
    pre.save_pretrained(a.out)
    post.save_pretrained(a.out)
    print(f"wrote {a.out}: LeRobot {lerobot.__version__} {a.policy} checkpoint with processors")


if __name__ == "__main__":
    main()
