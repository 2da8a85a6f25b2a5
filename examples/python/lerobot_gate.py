#!/usr/bin/env python3
"""AutoIntervene gating a LeRobot ACT rollout loop: the monitor decides when the operator takes
over and when the policy resumes.

    python examples/python/lerobot_gate.py [--steps 150] [--seed 0]

Everything a real deployment has, at toy scale and offline (no robot, no hub download):

- a LeRobot ACT policy (the version the test environment installs), randomly initialised
  (`pretrained_backbone_weights=None`), three cameras, a 14-dim bimanual state and action;
- per-camera embeddings taken from the policy's own backbone by a forward hook (the ResNet
  feature map, average-pooled: the features the policy acts on), and the chunk from
  `predict_action_chunk`;
- a visual-action memory built from "demonstrations" (the teleoperator's actions, the frames
  encoded by that backbone), thresholds calibrated on held-out demonstrations;
- a rollout in the loop structure of LeRobot's record loop (observation, decide, act), where the
  scene is perturbed mid-task; the monitor cuts in to the teleoperator, the teleoperator
  restores the scene, the monitor hands control back, the policy is reset and proposes afresh.

The "world" is a synthetic scene: each camera sees a coloured block whose position follows
the task phase; the perturbation moves the block off its nominal path until the operator puts
it back. Frames are random beyond that (noise), as is the policy: the point is the gate, not
the task. One line is printed per evaluation, and a summary at the end.

In a real record loop, replace `World` with `robot.get_observation()` / `robot.send_action()`
and `World.teleop_action` with `teleop.get_action()`; README.md, "Python", shows the loop.
"""
import argparse
import sys

import numpy as np
import torch

import autointervene as ai

CAMERAS = ["overhead", "left_wrist", "right_wrist"]
H, W = 96, 128          # camera frames
STATE = ACTION = 14     # two 7-dim PiPER arms
CHUNK = 40              # ACT chunk_size = the memory's H_r
HZ = 30                 # actions per second; the monitor evaluates the policy at 5 Hz
EPISODE = 200           # steps of a demonstration (the rollout covers its first 150)


def make_policy(seed):
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy

    torch.manual_seed(seed)
    inputs = {"observation.state": PolicyFeature(FeatureType.STATE, (STATE,))}
    for cam in CAMERAS:
        inputs[f"observation.images.{cam}"] = PolicyFeature(FeatureType.VISUAL, (3, H, W))
    config = ACTConfig(
        input_features=inputs,
        output_features={"action": PolicyFeature(FeatureType.ACTION, (ACTION,))},
        pretrained_backbone_weights=None,
        chunk_size=CHUNK,
        n_action_steps=CHUNK,
        device="cpu",
    )
    stats = {
        "observation.state": {"mean": torch.zeros(STATE), "std": torch.ones(STATE)},
        "action": {"mean": torch.zeros(ACTION), "std": torch.ones(ACTION)},
    }
    for cam in CAMERAS:
        stats[f"observation.images.{cam}"] = {
            "mean": torch.tensor([0.485, 0.456, 0.406]).reshape(3, 1, 1),
            "std": torch.tensor([0.229, 0.224, 0.225]).reshape(3, 1, 1),
        }
    return ACTPolicy(config, dataset_stats=stats).eval()


class BackboneEmbeddings:
    """Collects the backbone's feature map for each camera during a forward pass (ACT runs its
    backbone once per camera, in the config's camera order) and pools it to [C, 512]."""

    def __init__(self, policy):
        self.maps = []
        policy.model.backbone.register_forward_hook(
            lambda _m, _i, out: self.maps.append(out["feature_map"]))

    def start(self):
        self.maps.clear()

    def embeddings(self):
        assert len(self.maps) == len(CAMERAS), len(self.maps)
        return torch.cat([m.mean(dim=(2, 3)) for m in self.maps], 0).numpy()


class World:
    """The synthetic scene and the teleoperator. `phase` advances one step per executed action;
    a perturbation pushes the block off its path until the operator has worked on it for
    `recovery` steps."""

    def __init__(self, rng, perturb_at=None, recovery=30):
        self.rng = rng
        self.t = 0
        self.offset = np.zeros(2)
        self.perturb_at = perturb_at
        self.recovery = recovery
        self.operator_steps = 0
        self.yy, self.xx = np.mgrid[0:H, 0:W]

    @property
    def perturbed(self):
        return bool(np.any(self.offset))

    def phase(self):
        return min(self.t / EPISODE, 1.0)

    def observation(self):
        p = self.phase()
        frames = np.empty((len(CAMERAS), 3, H, W), np.float32)
        for k in range(len(CAMERAS)):
            cy = H * (0.3 + 0.4 * p) + self.offset[0] * (k + 1)
            cx = W * (0.2 + 0.6 * (p if k != 1 else 1 - p)) + self.offset[1]
            block = ((abs(self.yy - cy) < 12) & (abs(self.xx - cx) < 16)).astype(np.float32)
            colour = np.array([0.9, 0.3 + 0.2 * k, 0.1], np.float32)
            if self.perturbed:
                colour = colour[::-1].copy()
            base = 0.25 + 0.1 * self.yy / H
            frames[k] = base + block[None] * (colour[:, None, None] - base)
        frames += self.rng.normal(scale=0.02, size=frames.shape).astype(np.float32)
        return np.clip(frames, 0, 1), self.state()

    def state(self):
        return self.teleop_action()

    def teleop_action(self):
        """What the teleoperator commands: the nominal joint path of the phase."""
        p = self.phase()
        j = np.arange(ACTION)
        return (0.5 * np.sin(2 * np.pi * p * (1 + j % 3) / 2 + j)).astype(np.float32)

    def step(self, by_operator):
        if self.perturb_at is not None and self.t == self.perturb_at:
            self.offset = np.array([25.0, -35.0])
        if by_operator and self.perturbed:
            self.operator_steps += 1
            if self.operator_steps >= self.recovery:
                self.offset[:] = 0
        self.t += 1


def batch_of(images, state):
    batch = {"observation.state": torch.from_numpy(state)[None]}
    for k, cam in enumerate(CAMERAS):
        batch[f"observation.images.{cam}"] = torch.from_numpy(images[k])[None]
    return batch


def propose(policy, hook, images, state):
    hook.start()
    chunk = policy.predict_action_chunk(batch_of(images, state))[0].numpy()
    return hook.embeddings(), chunk


def record_demonstrations(policy, hook, n, seed, with_proposals):
    """Demonstrations by the teleoperator: its actions, the frames encoded by the policy's
    backbone, and (for calibration) the policy's proposal at every step."""
    out = []
    for i in range(n):
        world = World(np.random.default_rng(seed + i))
        emb = np.zeros((EPISODE, len(CAMERAS), 512), np.float32)
        act = np.zeros((EPISODE, ACTION), np.float32)
        props = np.zeros((EPISODE, CHUNK, ACTION), np.float32) if with_proposals else None
        for t in range(EPISODE):
            images, state = world.observation()
            if with_proposals:
                emb[t], props[t] = propose(policy, hook, images, state)
            else:
                hook.start()
                with torch.no_grad():
                    x = policy.normalize_inputs(batch_of(images, state))
                    for cam in CAMERAS:
                        policy.model.backbone(x[f"observation.images.{cam}"])
                emb[t] = hook.embeddings()
            act[t] = world.teleop_action()
            world.step(by_operator=True)
        out.append(ai.Trajectory(emb, act, props, name=f"demo_{seed + i:03d}", source="demo"))
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--demos", type=int, default=4)
    args = ap.parse_args()
    torch.set_num_threads(2)

    policy = make_policy(args.seed)
    hook = BackboneEmbeddings(policy)
    # The paper's monitor (H_r = 40, K = 16, 5 Hz policy / 30 Hz operator evaluations), except
    # that the action-risk thresholds are the largest calibration values (alpha_r = 0): a
    # random policy's chunks are noise beside the teleoperator's actions, so here the visual
    # support decides. With a trained policy keep the paper's alpha_r (0.05 / 0.30).
    config = ai.Config.parse(
        "[calibration]\nalpha_s_pol = 0.05\nalpha_r_pol = 0.0\nalpha_s_op = 0.30\nalpha_r_op = 0.0\n",
        "lerobot_gate.py")
    print(f"policy: LeRobot ACT, {sum(p.numel() for p in policy.parameters()) / 1e6:.1f} M "
          f"parameters (random), cameras {CAMERAS} at {W}x{H}")

    demos = record_demonstrations(policy, hook, args.demos, 100, with_proposals=False)
    memory = ai.Memory.build(demos, config)
    calibration = record_demonstrations(policy, hook, 2, 200, with_proposals=True)
    thresholds = ai.calibrate(memory, config, calibration, backend="cpu")
    print(f"memory: {memory}")
    print(f"thresholds: {thresholds}")

    monitor = ai.Monitor(memory, config, thresholds, backend="auto")
    print(f"retrieval: {monitor.backend}")
    sched = config.to_dict()["schedule"]
    stride = {"policy": round(HZ / sched["policy_eval_hz"]),
              "operator": round(HZ / sched["operator_eval_hz"])}

    world = World(np.random.default_rng(args.seed + 7), perturb_at=70)
    monitor.reset("policy")
    policy.reset()
    next_eval = round(sched["warmup_s"] * HZ)
    queue = []                          # the policy's actions for the steps until the next evaluation
    authority = "policy"
    counts = {"policy": 0, "operator": 0}
    switches = []
    for t in range(args.steps):
        images, state = world.observation()
        if t == 0:
            queue = list(propose(policy, hook, images, state)[1])  # the warm-up's chunk
        if t == next_eval:
            emb, chunk = propose(policy, hook, images, state)
            ev = monitor.evaluate(emb, chunk, t)
            s = "-" if ev.visual_support is None else f"{ev.visual_support:.3f}"
            r = "-" if ev.action_risk_smoothed is None else f"{ev.action_risk_smoothed:.3f}"
            print(f"step {t:3d} {ev.mode:8s} s={s} r_bar={r} {ev.reason:8s} c={ev.counter} "
                  f"-> {ev.authority}{'  SWITCH' if ev.switched else ''}"
                  f"{'  (scene perturbed)' if world.perturbed else ''}")
            if ev.switched:
                switches.append((t, ev.authority))
                if ev.authority == "policy":
                    policy.reset()  # a fresh proposal on every return of control
                    emb, chunk = propose(policy, hook, images, state)
            authority = ev.authority
            next_eval = t + stride[authority]
            if authority == "policy":
                queue = list(chunk[: stride["policy"]])
        if authority == "policy" and queue:
            action = queue.pop(0)       # robot.send_action(policy action)
        else:
            action = world.teleop_action()  # teleop.get_action() -> robot.send_action
        assert np.all(np.isfinite(action))
        counts[authority] += 1
        world.step(by_operator=authority == "operator")

    print(f"summary: {counts['policy']} steps by the policy, {counts['operator']} by the operator; "
          f"switches: {', '.join(f'step {s} -> {who}' for s, who in switches) or 'none'}")
    cut_in = [s for s, who in switches if who == "operator"]
    cut_out = [s for s, who in switches if who == "policy"]
    if not cut_in or not cut_out or cut_in[0] < 70:
        print("expected a cut-in after the perturbation at step 70 and a hand-back", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
