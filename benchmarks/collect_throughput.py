"""Dataset collection throughput: steps/s of ``sb3_q2opt.data.collect`` with 1 and 2 workers.

Anchor: the same env and policy stepped in a bare loop without recording (same episodes, same
seeds), so the table shows what recording costs and what a second worker buys. Env creation is
counted (each run makes its envs, workers are spawned processes that import torch and the env);
after an untimed warm-up episode pair. On a 2-core machine shared with others, numbers are noisy.

    python benchmarks/collect_throughput.py [--env BinGrasp-v0] [--image-size 64]
        [--policy scripted|random] [--episodes 12]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import gymnasium as gym


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="BinGrasp-v0")
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--policy", default="scripted")
    parser.add_argument("--episodes", type=int, default=12)
    args = parser.parse_args()

    import grasp_gym  # noqa: F401  (registers BinGrasp-v0)
    from sb3_q2opt import data

    env_kwargs = {"image_size": args.image_size}
    spec = data._parse_policy(args.policy, "bench/none-v0", True)

    # warm-up (imports, object generation caches), not timed
    env = gym.make(args.env, **env_kwargs)
    for reset_seed, policy_seed in data._episode_seeds(1, 2):
        data._run_episode(env, data._Actor(spec, env, 0.0), reset_seed, policy_seed, ())
    env.close()
    # anchor: bare loop, same seeds and policy, nothing stored
    start = time.perf_counter()
    env = gym.make(args.env, **env_kwargs)
    actor = data._Actor(spec, env, 0.0)
    steps = 0
    for reset_seed, policy_seed in data._episode_seeds(0, args.episodes):
        steps += len(data._run_episode(env, actor, reset_seed, policy_seed, data.INFO_KEYS))
    env.close()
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
            ds = data.collect(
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
