"""Where a LeRobot policy keeps its normalisation statistics, for the export scripts.

LeRobot 0.3.x keeps them in the policy (its Normalize / Unnormalize modules' ParameterDicts,
`buffer_<key>`); LeRobot 0.4.x moved them into the processor pipelines saved beside the
checkpoint (`policy_preprocessor.json`, whose `normalizer_processor` step names a safetensors
file of `<feature>.<stat>` tensors, inputs and action alike). `Stats.of(policy, pretrained)`
reads whichever the checkpoint has.
"""
import json
import os
import sys

import torch

PREPROCESSOR = "policy_preprocessor.json"


def checkpoint_dir(pretrained):
    """The local directory of a checkpoint (a Hub repo id is downloaded), or None."""
    if pretrained is None:
        return None
    if os.path.isdir(pretrained):
        return pretrained
    from huggingface_hub import snapshot_download

    return snapshot_download(pretrained)


class Stats:
    """Statistics by feature key: `get(key)` -> {"mean": tensor, "std": ..., "min": ..., "max": ...}."""

    def __init__(self, source, lookup):
        self.source = source
        self._lookup = lookup

    def get(self, key):
        return self._lookup(key)

    @staticmethod
    def of(policy, pretrained=None):
        d = checkpoint_dir(pretrained)
        if d is not None and os.path.isfile(os.path.join(d, PREPROCESSOR)):
            return Stats.from_processor(d)
        if hasattr(policy, "normalize_inputs"):
            return Stats.from_buffers(policy)
        sys.exit(f"{pretrained}: no {PREPROCESSOR} beside the checkpoint and no normalisation "
                 "buffers in the policy (LeRobot 0.4 keeps the statistics in the processor "
                 "files that lerobot-train saves with the checkpoint; copy them along)")

    @staticmethod
    def from_buffers(policy):
        """LeRobot 0.3.x: the Normalize (inputs) and Unnormalize (outputs) buffers."""

        def lookup(key):
            module = policy.unnormalize_outputs if key == "action" else policy.normalize_inputs
            buf = getattr(module, "buffer_" + key.replace(".", "_"))
            return {k: v.detach() for k, v in buf.items()}

        return Stats("policy buffers (LeRobot 0.3)", lookup)

    @staticmethod
    def from_processor(directory):
        """LeRobot 0.4.x: the normaliser step of the saved preprocessor pipeline."""
        from safetensors.torch import load_file

        path = os.path.join(directory, PREPROCESSOR)
        with open(path) as f:
            pipeline = json.load(f)
        steps = [s for s in pipeline.get("steps", [])
                 if s.get("registry_name") == "normalizer_processor"
                 or s.get("class", "").endswith("NormalizerProcessorStep")]
        if len(steps) != 1:
            sys.exit(f"{path}: expected one normalizer_processor step, found {len(steps)}")
        step = steps[0]
        state_file = step.get("state_file")
        if not state_file:
            sys.exit(f"{path}: the normalizer step has no state_file (no statistics were saved)")
        flat = load_file(os.path.join(directory, state_file))
        eps = step.get("config", {}).get("eps", 1e-8)
        if abs(eps - 1e-8) > 1e-12:
            sys.exit(f"{path}: normaliser eps = {eps}; the package format assumes LeRobot's 1e-8")

        def lookup(key):
            found = {k[len(key) + 1:]: v for k, v in flat.items()
                     if k.startswith(key + ".") and "." not in k[len(key) + 1:]}
            if not found:
                sys.exit(f"{os.path.join(directory, state_file)}: no statistics for {key}")
            return found

        return Stats(f"processor pipeline {path} (LeRobot 0.4)", lookup)


def lerobot_processors(policy, pretrained):
    """LeRobot 0.4's own pre- and post-processors for a checkpoint (None on 0.3)."""
    d = checkpoint_dir(pretrained)
    if d is None or not os.path.isfile(os.path.join(d, PREPROCESSOR)):
        return None
    from lerobot.policies.factory import make_pre_post_processors

    return make_pre_post_processors(policy.config, pretrained_path=d)


def as_float64_list(t):
    return [float(x) for x in torch.as_tensor(t).reshape(-1).to(torch.float64)]
