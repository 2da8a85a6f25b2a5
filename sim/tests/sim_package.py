#!/usr/bin/env python3
"""A tiny ACT-style policy package for the simulated rig's rollout tests.

    sim_package.py OUT_DIR

writes OUT_DIR/policy.toml and OUT_DIR/act.onnx: the sim's three cameras (overhead,
left_wrist, right_wrist) at 36x48 (no resize), the 28-dim state, H = 24 actions of A = 14,
D = 8 embeddings per view (a fixed-seed torch module). Its actions are the followers' current
positions plus a bounded image- and state-dependent offset (up to 0.3 rad / 3 cm of gripper):
a policy that wanders near where the arms are, never one that completes a task.
"""
import os
import sys
import warnings

C, S, D, H, A, IMG_H, IMG_W = 3, 28, 8, 24, 14, 36, 48
MEAN = [0.485, 0.456, 0.406]
STD = [0.229, 0.224, 0.225]


def make(out):
    import torch
    from torch import nn

    torch.manual_seed(11)

    class Net(nn.Module):
        def __init__(self):
            super().__init__()
            self.conv = nn.Conv2d(3, D, 3, padding=1)
            self.head = nn.Linear(C * D + S, H * A)
            scale = torch.full((A,), 0.3)
            scale[6] = scale[13] = 0.03
            self.register_buffer("scale", scale)

        def forward(self, images, state):
            b = images.shape[0]
            f = torch.relu(self.conv(images.reshape(b * C, 3, IMG_H, IMG_W)))
            emb = torch.tanh(f.mean(dim=(2, 3)) * 4.0).reshape(b, C, D)
            off = torch.tanh(self.head(torch.cat([emb.reshape(b, C * D), state], 1)))
            act = state[:, None, :A] + self.scale * off.reshape(b, H, A)
            return act, emb

    os.makedirs(out, exist_ok=True)
    net = Net().eval()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            net,
            (torch.rand(1, C, 3, IMG_H, IMG_W), torch.randn(1, S)),
            os.path.join(out, "act.onnx"),
            input_names=["observation.images", "observation.state"],
            output_names=["action", "embeddings"],
            opset_version=17,
            dynamo=False,
        )
    with open(os.path.join(out, "policy.toml"), "w") as f:
        f.write(f"""format_version = 1
head = "act"

[observation]
cameras = ["overhead", "left_wrist", "right_wrist"]
state_indices = {list(range(S))}

[observation.image]
height = {IMG_H}
width = {IMG_W}
resize = "none"
channel_order = "rgb"
mean = {MEAN}
std = {STD}

[observation.state_normalization]
mode = "identity"

[action]
horizon = {H}
dim = {A}

[action.normalization]
mode = "identity"

[embedding]
dim = {D}

[networks.policy]
onnx = "act.onnx"
inputs = {{ images = "observation.images", state = "observation.state" }}
outputs = {{ actions = "action" }}
""")


if __name__ == "__main__":
    make(sys.argv[1])
