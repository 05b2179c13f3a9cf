"""Distributed Q2-Opt against single-process ``Q2Opt.learn``: throughput on this machine.

Anchor: single-process ``Q2Opt.learn`` with the same settings, same env, same number of env
steps. For each (collectors K, Bellman updaters M) the distributed run (local Ray, started once)
is timed beside it, interleaved over ``--repeats`` rounds; medians are printed:

- env steps/s and gradient steps/s (over the whole ``learn`` call), and their ratios to the anchor;
- the achieved samples per insert (sampled transitions / inserted transitions);
- the time to the first gradient step (from ``learn()``; the anchor's is its ``learning_starts``
  env steps);
- the driver's CPU seconds (the driver should only pass references).

    python benchmarks/distributed_throughput.py                       # 64 px, (1,1) (2,1) (1,2)
    python benchmarks/distributed_throughput.py --configs 1,1 2,2 4,2 --image-size 472
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from typing import Any

import gymnasium as gym
import ray
import torch as th
from stable_baselines3.common.callbacks import BaseCallback

import grasp_gym  # noqa: F401 - registers BinGrasp
from sb3_q2opt import Q2Opt
from sb3_q2opt.distributed import DistributedQ2Opt
from sb3_q2opt.distributed.ray_driver import init_ray


class FirstUpdate(BaseCallback):
    """Records when the model's first gradient step happened (single process)."""

    def __init__(self) -> None:
        super().__init__()
        self.start = time.perf_counter()
        self.first: float | None = None

    def _on_step(self) -> bool:
        if self.first is None and self.model._n_updates > 0:
            self.first = time.perf_counter() - self.start
        return True


class FirstUpdateDistributed(BaseCallback):
    """The same for a distributed run (its learner's gradient steps, as the driver sees them)."""

    def __init__(self, run: DistributedQ2Opt) -> None:
        super().__init__()
        self.run, self.start, self.first = run, time.perf_counter(), None

    def _on_step(self) -> bool:
        if self.first is None and self.run.actors:
            steps = ray.get(self.run.actors["learner"].stats.remote())["gradient_steps"]
            if steps > 0:
                self.first = time.perf_counter() - self.start
        return True


def single(settings: dict[str, Any], env_kwargs: dict[str, Any], steps: int) -> dict[str, float]:
    env = gym.make("BinGrasp-v1", **env_kwargs)
    model = Q2Opt("MultiInputPolicy", env, **settings)
    cb = FirstUpdate()
    cpu, t = time.process_time(), time.perf_counter()
    model.learn(steps, callback=cb)
    wall = time.perf_counter() - t
    env.close()
    return {
        "env_steps_s": model.num_timesteps / wall,
        "grad_steps_s": model._n_updates / wall,
        "spi": model._n_updates * model.batch_size / model.num_timesteps,
        "first_update_s": cb.first or float("nan"),
        "driver_cpu_s": time.process_time() - cpu,
    }


def distributed(
    settings: dict[str, Any], env_kwargs: dict[str, Any], steps: int, k: int, m: int
) -> dict[str, float]:
    run = DistributedQ2Opt(
        "MultiInputPolicy",
        "BinGrasp-v1",
        env_kwargs=env_kwargs,
        collectors=k,
        bellman_updaters=m,
        **settings,
    )
    cb = FirstUpdateDistributed(run)
    cpu, t = time.process_time(), time.perf_counter()
    run.learn(steps, callback=cb, log_interval=1e9)
    wall = time.perf_counter() - t
    stats = run.stats
    return {
        "env_steps_s": run.num_timesteps / wall,
        "grad_steps_s": stats["gradient_steps"] / wall,
        "spi": stats["sampled"] / max(stats["inserted"], 1),
        "first_update_s": cb.first or float("nan"),
        "driver_cpu_s": time.process_time() - cpu,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--configs", nargs="+", default=["1,1", "2,1", "1,2"], help="K,M pairs")
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--steps", type=int, default=1500, help="env steps per run")
    p.add_argument("--repeats", type=int, default=2)
    args = p.parse_args()
    th.set_num_threads(1)
    init_ray(None, num_cpus=8, object_store_memory=2 * 1024**3, log_to_driver=False)
    env_kwargs = {"image_size": args.image_size, "obs_mode": "rgb_proprio"}
    settings = {"exploration_steps": args.steps // 3, "learning_starts": args.steps // 5, "seed": 0}
    configs = [tuple(int(x) for x in c.split(",")) for c in args.configs]
    results: dict[str, list[dict[str, float]]] = {}
    for _ in range(args.repeats):  # interleaved: anchor, then each config, every round
        results.setdefault("single process", []).append(single(settings, env_kwargs, args.steps))
        for k, m in configs:
            row = distributed(settings, env_kwargs, args.steps, k, m)
            results.setdefault(f"distributed K={k} M={m}", []).append(row)
    ray.shutdown()
    anchor = {
        key: statistics.median(r[key] for r in results["single process"])
        for key in results["single process"][0]
    }
    print(
        f"BinGrasp-v1 {args.image_size}px rgb_proprio, {args.steps} env steps per run, "
        f"{os.cpu_count()} CPUs, medians of {args.repeats}; anchor: single-process Q2Opt.learn\n"
    )
    print(
        "| run | env steps/s | × anchor | gradient steps/s | × anchor | samples/insert | "
        "first gradient step (s) | driver CPU (s) |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for name, rows in results.items():
        med = {key: statistics.median(r[key] for r in rows) for key in rows[0]}
        env_x = med["env_steps_s"] / anchor["env_steps_s"]
        grad_x = med["grad_steps_s"] / anchor["grad_steps_s"]
        print(
            f"| {name} | {med['env_steps_s']:.1f} | {env_x:.2f} "
            f"| {med['grad_steps_s']:.1f} | {grad_x:.2f} "
            f"| {med['spi']:.1f} | {med['first_update_s']:.1f} | {med['driver_cpu_s']:.1f} |"
        )


if __name__ == "__main__":
    main()
