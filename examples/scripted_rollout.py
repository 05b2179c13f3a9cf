"""Run the scripted grasping policy on BinGrasp-v0, print its success rate, save an episode strip.

Usage::

    python examples/scripted_rollout.py --episodes 20 --image-size 128 --out scripted_episode.png

The strip shows every observation of the first episode (the reset image, then one per step;
the last one is taken after the env's end-of-episode lift), left to right.
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np

import grasp_gym  # noqa: F401 - registers BinGrasp-v0
from grasp_gym import ScriptedGraspPolicy


def rollout(env: gym.Env, policy: ScriptedGraspPolicy, seed: int) -> tuple[bool, list[np.ndarray]]:
    """One episode; returns its success and its observations."""
    obs, _ = env.reset(seed=seed)
    frames = [obs]
    state, start = None, np.array([True])
    while True:
        action, state = policy.predict(obs, state, start)
        start = np.array([False])
        obs, _, terminated, truncated, info = env.step(action)
        frames.append(obs)
        if terminated or truncated:
            return bool(info["is_success"]), frames


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--image-size", type=int, default=128)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--object-split", default="train", choices=["train", "test"])
    parser.add_argument("--out", default="scripted_episode.png", help="PNG strip of episode 0")
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error("--episodes must be >= 1")

    env = gym.make("BinGrasp-v0", image_size=args.image_size, object_split=args.object_split)
    policy = ScriptedGraspPolicy(env, seed=args.seed)
    successes, strip = [], None
    start = time.perf_counter()
    for episode in range(args.episodes):
        success, frames = rollout(env, policy, seed=args.seed + episode)
        successes.append(success)
        if strip is None:
            strip = np.concatenate(frames, axis=1)
    elapsed = time.perf_counter() - start
    env.close()
    rate = float(np.mean(successes))
    print(
        f"scripted policy: {sum(successes)}/{len(successes)} successful grasps "
        f"(success rate {rate:.2f}) in {elapsed:.1f} s"
    )
    import matplotlib.image

    matplotlib.image.imsave(args.out, strip)
    print(f"wrote {args.out} ({strip.shape[1]}x{strip.shape[0]} px)")


if __name__ == "__main__":
    main()
