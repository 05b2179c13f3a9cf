"""When do a policy's high-force contacts happen? A probe for experiment 3 (docs/reproduction.md).

Under the safety protocol the learned policies make 4-8x as many high-force contacts per step as
the scripted policy that taught them (> 50 N, ``info["high_force_contacts"]``). This runs each
policy on the same unseen-object test episodes and splits every step by what the action did, so
the contacts can be put on one kind of motion:

- ``last step``: the step that terminates (its force includes the env's lift to 0.30 m);
- ``closing``: the gripper command goes from open to closed;
- ``closed``: the gripper stays closed (moving while holding, or pressing on a miss);
- ``open, down``: the gripper is open and the action moves it down (dz < 0);
- ``open, other``: open, level or up.

For each kind: its share of the steps, its share of the high-force steps, the high-force rate per
step and the mean ``max_contact_force``. Then: success among the episodes whose first close was
above the threshold ("pressed"), at or below it ("light"), and those with no close before the
last step, which tells whether pressing at the close pays.

    python benchmarks/contact_probe.py scripted runs/repro10k/train/q2f/seed2/q2f/model.zip \\
        --obs-mode rgb_wrist_proprio --episodes 30
"""

from __future__ import annotations

import argparse
from collections import defaultdict

import gymnasium as gym
import numpy as np
import torch

import grasp_gym  # noqa: F401 - registers BinGrasp-v1
from q2opt.evaluation import evaluate, success_rate
from sb3_q2opt import Q2Opt
from sb3_q2opt.protocol import make_named_policy

KINDS = ("last step", "closing", "closed", "open, down", "open, other")


def step_kinds(actions: np.ndarray, terminations: np.ndarray) -> list[str]:
    """The kind of each step of one episode (see the module docstring)."""
    kinds, closed = [], False
    for a, last in zip(actions, terminations, strict=True):
        close = bool(a[4] > 0)
        if last:
            kind = "last step"
        elif close and not closed:
            kind = "closing"
        elif close:
            kind = "closed"
        else:
            kind = "open, down" if a[2] < 0 else "open, other"
        kinds.append(kind)
        closed = close
    return kinds


def tally(episodes: list, threshold: float) -> dict[str, dict[str, float]]:
    """Per kind: steps, high-force steps and the summed force, over ``episodes``."""
    out: dict[str, dict[str, float]] = defaultdict(lambda: {"steps": 0, "high": 0, "force": 0.0})
    for ep in episodes:
        forces = [float(i["max_contact_force"]) for i in ep.infos[1:]]
        for kind, force in zip(step_kinds(ep.actions, ep.terminations), forces, strict=True):
            out[kind]["steps"] += 1
            out[kind]["high"] += force > threshold
            out[kind]["force"] += force
    return out


def success_by_close_force(episodes: list, threshold: float) -> dict[str, tuple[int, int]]:
    """(successes, episodes) among the episodes whose first close was above ``threshold``
    ("pressed"), at or below it ("light"), and those that never closed before the last step."""
    out = {"pressed": [0, 0], "light": [0, 0], "no close": [0, 0]}
    for ep in episodes:
        kinds = step_kinds(ep.actions, ep.terminations)
        forces = [float(i["max_contact_force"]) for i in ep.infos[1:]]
        first = next((f for k, f in zip(kinds, forces, strict=True) if k == "closing"), None)
        key = "no close" if first is None else ("pressed" if first > threshold else "light")
        out[key][0] += bool(ep.success)
        out[key][1] += 1
    return {k: (v[0], v[1]) for k, v in out.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("policies", nargs="+", help="'scripted' or saved Q2Opt models (.zip)")
    parser.add_argument("--env", default="BinGrasp-v1")
    parser.add_argument("--obs-mode", default="rgb_wrist_proprio")
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--seed", type=int, default=4, help="first reset seed (4: seed 2's test)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    env = gym.make(
        args.env, image_size=args.image_size, object_split="test", obs_mode=args.obs_mode
    )
    threshold = env.unwrapped.high_force_threshold
    print(
        f"{args.env} {args.image_size} px, {args.episodes} unseen-object episodes from reset "
        f"seed {args.seed}; high force > {threshold:g} N"
    )
    for name in args.policies:
        if name == "scripted":
            policy = make_named_policy(env, "scripted", args.seed)
        else:
            policy = Q2Opt.load(name, device="cpu")
        episodes = evaluate(policy, env, args.episodes, args.seed)
        counts = tally(episodes, threshold)
        steps = sum(c["steps"] for c in counts.values())
        high = sum(c["high"] for c in counts.values())
        success = success_rate(episodes)
        print(
            f"\n{name}: success {success:.2f}, {steps / len(episodes):.1f} steps/episode, "
            f"{high / steps:.2f} high-force contacts per step"
        )
        print(
            "| step kind | share of steps | share of high-force steps | high-force rate | "
            "mean force (N) |"
        )
        print("|---|---|---|---|---|")
        for kind in KINDS:
            c = counts.get(kind)
            if not c or not c["steps"]:
                continue
            print(
                f"| {kind} | {c['steps'] / steps:.2f} | {c['high'] / max(high, 1):.2f} | "
                f"{c['high'] / c['steps']:.2f} | {c['force'] / c['steps']:.0f} |"
            )
        by_close = success_by_close_force(episodes, threshold)
        print(
            "success by the first close's force: "
            + ", ".join(
                f"{k} {w}/{n}" + (f" ({w / n:.2f})" if n else "") for k, (w, n) in by_close.items()
            )
        )
    env.close()


if __name__ == "__main__":
    main()
