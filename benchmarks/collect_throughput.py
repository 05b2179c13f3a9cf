"""Dataset collection throughput: steps/s of ``sb3_q2opt.datasets.collect`` with 1 and 2 workers.

Anchor: the same env and policy stepped in a bare loop without recording
(``sb3_q2opt.rollout.run_episodes``, the same reset and policy seeds), so the table shows what
recording costs and what a second worker buys. Env creation is counted (each run makes its envs,
workers are spawned processes that import torch and the env); after an untimed warm-up episode
pair. On a 2-core machine shared with others, numbers are noisy.

    python benchmarks/collect_throughput.py [--env BinGrasp-v1] [--image-size 64]
        [--policy scripted|random] [--episodes 12]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import gymnasium as gym
import numpy as np

import grasp_gym  # noqa: F401  (registers BinGrasp-v1)
from sb3_q2opt import datasets
from sb3_q2opt.protocol import make_named_policy
from sb3_q2opt.rollout import run_episodes


def bare_loop(env_id: str, env_kwargs: dict, policy: str, seed: int, episodes: int) -> int:
    """Steps of ``episodes`` episodes run as ``collect`` runs them, nothing stored."""
    env = gym.make(env_id, **env_kwargs)
    steps = 0
    for j in range(episodes):
        reset_seed, policy_seed = (
            int(s) for s in np.random.SeedSequence(seed, spawn_key=(j,)).generate_state(2)
        )
        # "random" is built in; any other name is one of the env's own controllers, fresh
        predictor = None if policy == "random" else make_named_policy(env, policy, policy_seed)
        (episode,) = run_episodes(env, predictor, 1, seeds=[reset_seed])
        steps += len(episode)
    env.close()
    return steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="BinGrasp-v1")
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--policy", default="scripted")
    parser.add_argument("--episodes", type=int, default=12)
    args = parser.parse_args()

    env_kwargs = {"image_size": args.image_size}
    bare_loop(args.env, env_kwargs, args.policy, 1, 2)  # warm-up (imports, caches), not timed
    start = time.perf_counter()
    steps = bare_loop(args.env, env_kwargs, args.policy, 0, args.episodes)
    bare = steps / (time.perf_counter() - start)
    print(
        f"{args.env} {args.image_size}x{args.image_size}, policy {args.policy}, "
        f"{args.episodes} episodes, {steps} steps"
    )
    print(f"{'run':<22} {'steps/s':>8} {'ratio':>6}")
    print(f"{'bare loop (anchor)':<22} {bare:>8.1f} {1.0:>5.2f}x")
    with tempfile.TemporaryDirectory() as root:
        for workers in (1, 2):
            start = time.perf_counter()
            ds = datasets.collect(
                args.env,
                env_kwargs=env_kwargs,
                policy=args.policy,
                episodes=args.episodes,
                dataset_id=f"bench/collect-w{workers}-v0",
                workers=workers,
                seed=0,
                progress_bar=False,
                data_path=root,
            )
            rate = ds.total_steps / (time.perf_counter() - start)
            size = sum(
                os.path.getsize(os.path.join(d, f))
                for d, _, fs in os.walk(ds.storage.data_path)
                for f in fs
            )
            print(
                f"{f'collect, {workers} worker(s)':<22} {rate:>8.1f} {rate / bare:>5.2f}x"
                f"   ({ds.total_steps} steps, {size / 1e6:.1f} MB on disk)"
            )


if __name__ == "__main__":
    main()
