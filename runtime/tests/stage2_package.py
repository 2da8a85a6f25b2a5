#!/usr/bin/env python3
"""A tiny ACT-style policy package for the Stage II tests, and an independent re-encoding of a
recording with it.

    stage2_package.py make OUT_DIR
        writes OUT_DIR/policy.toml and OUT_DIR/act.onnx: cameras ["top", "wrist_left"],
        24x32 images (no resize), the first 14 state dims, H = 40 actions of A = 14, D = 8
        embeddings per view (a fixed-seed torch module).
    stage2_package.py embed PACKAGE_DIR RECORDING.mcap [OUT.safetensors]
        prints JSON {"embeddings": [[C*D floats] per step], "proposals": [[H*A] per step]}:
        every step's images decoded by Pillow from the recording (PyPI mcap and
        mcap-protobuf-support), normalised as policy.toml says, and run by onnxruntime; with
        OUT, also writes them as a trajectory file (SPEC section 1) with the recorded actions.
"""
import io
import json
import os
import sys
import warnings

import numpy as np

C, S, D, H, A, IMG_H, IMG_W = 2, 14, 8, 40, 14, 24, 32
MEAN = [0.485, 0.456, 0.406]
STD = [0.229, 0.224, 0.225]


def make(out):
    import torch
    from torch import nn

    torch.manual_seed(3)

    class Net(nn.Module):
        def __init__(self):
            super().__init__()
            self.conv = nn.Conv2d(3, D, 3, padding=1)
            self.head = nn.Linear(C * D + S, H * A)

        def forward(self, images, state):
            b = images.shape[0]
            f = torch.relu(self.conv(images.reshape(b * C, 3, IMG_H, IMG_W)))
            emb = torch.tanh(f.mean(dim=(2, 3)) * 4.0).reshape(b, C, D)
            act = 0.5 * torch.tanh(self.head(torch.cat([emb.reshape(b, C * D), state], 1)))
            return act.reshape(b, H, A), emb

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
cameras = ["top", "wrist_left"]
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


def embed(package, recording, out_path=None):
    import onnxruntime as ort
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory
    from PIL import Image

    sess = ort.InferenceSession(os.path.join(package, "act.onnx"), providers=["CPUExecutionProvider"])
    images = {"top": [], "wrist_left": []}
    states, actions = [], []
    proto = DecoderFactory()
    decoders = {}
    with open(recording, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            if channel.topic.startswith("/camera/"):
                if channel.id not in decoders:
                    decoders[channel.id] = proto.decoder_for(channel.message_encoding, schema)
                img = decoders[channel.id](message.data)
                rgb = np.asarray(Image.open(io.BytesIO(img.data)).convert("RGB"), np.float32)
                images[channel.topic[len("/camera/"):]].append(rgb)
            elif channel.topic == "/step":
                row = json.loads(message.data)
                states.append(row["state"][:S])
                actions.append(row["action"])
    mean, std = np.array(MEAN, np.float32), np.array(STD, np.float32)
    out = {"embeddings": [], "proposals": []}
    for k in range(len(states)):
        x = np.stack([((images[c][k] / 255.0 - mean) / std).transpose(2, 0, 1) for c in ["top", "wrist_left"]])
        act, emb = sess.run(None, {
            "observation.images": x[None].astype(np.float32),
            "observation.state": np.array([states[k]], np.float32),
        })
        out["embeddings"].append(emb.reshape(-1).tolist())
        out["proposals"].append(act.reshape(-1).tolist())
    json.dump(out, sys.stdout)
    if out_path:
        from safetensors.numpy import save_file

        t = len(states)
        save_file(
            {
                "embeddings": np.array(out["embeddings"], np.float32).reshape(t, C, D),
                "actions": np.array(actions, np.float32).reshape(t, A),
                "proposals": np.array(out["proposals"], np.float32).reshape(t, H, A),
            },
            out_path,
            metadata={"source": "demo", "success": "true"},
        )


if __name__ == "__main__":
    if sys.argv[1] == "make":
        make(sys.argv[2])
    else:
        embed(sys.argv[2], sys.argv[3], sys.argv[4] if len(sys.argv) > 4 else None)
