"""Run the scripted grasping policy on BinGrasp-v1, print its success rate, save an episode strip.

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

import grasp_gym  # noqa: F401 - registers BinGrasp-v1
from grasp_gym import ScriptedGraspPolicy
from sb3_q2opt.rollout import run_episodes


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

    env = gym.make("BinGrasp-v1", image_size=args.image_size, object_split=args.object_split)
    policy = ScriptedGraspPolicy(env, seed=args.seed)
    start = time.perf_counter()
    # Episode 0 with its observations (for the strip), then the rest (seeds seed+1, ...) without.
    first = run_episodes(env, policy, 1, seeds=[args.seed], record_observations=True)
    rest = run_episodes(
        env, policy, args.episodes - 1, seeds=range(args.seed + 1, args.seed + args.episodes)
    )
    elapsed = time.perf_counter() - start
    env.close()
    successes = [bool(ep.success) for ep in first + rest]
    strip = np.concatenate(first[0].observations, axis=1)
    rate = float(np.mean(successes))
    print(
        f"scripted policy: {sum(successes)}/{len(successes)} successful grasps "
        f"(success rate {rate:.2f}) in {elapsed:.1f} s"
    )
    import matplotlib.image  # lazily: only this step draws, and matplotlib is slow to import

    matplotlib.image.imsave(args.out, strip)
    print(f"wrote {args.out} ({strip.shape[1]}x{strip.shape[0]} px)")


if __name__ == "__main__":
    main()
