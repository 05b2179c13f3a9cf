"""Distributed Q2-Opt against single-process ``Q2Opt.learn``: throughput on this machine.

Anchor: single-process ``Q2Opt.learn`` with the same settings, same env, same number of env
steps. For each (collectors K, Bellman updaters M) the distributed run is timed beside it,
interleaved over ``--repeats`` rounds (anchor, then every (K, M), each round); medians are
printed:

- env steps/s and gradient steps/s (over the whole ``learn`` call), and their ratios to the
  anchor;
- the achieved samples per insert (sampled transitions / inserted transitions; the anchor's:
  gradient steps × batch / env steps);
- the time to the first gradient step from ``learn()``: a distributed run starts its own local
  Ray instance there, as a user's does, and ``run.stats["timeline"]`` splits the time into Ray's
  start, the last actor's start and ``learning_starts`` inserted (the anchor's time is its
  ``learning_starts`` env steps);
- the peak object-store bytes, sampled every 0.25 s from the raylet's store statistics (what
  ``ray memory --stats-only`` reads; Ray's own data benchmarks sample it the same way);
- the driver's CPU seconds (the distributed driver only passes references; the anchor's process
  does all the work).

    python benchmarks/distributed_throughput.py --repeats 3            # 64 px, all five (K, M)
    python benchmarks/distributed_throughput.py --image-size 472 --steps 200 --batch-size 16 \\
        --train-freq 4 --repeats 1
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import threading
import time
from typing import Any

import gymnasium as gym
import ray
import torch as th
from ray._private.internal_api import get_memory_info_reply, get_state_from_address
from stable_baselines3.common.callbacks import BaseCallback

import grasp_gym  # noqa: F401 - registers BinGrasp
from sb3_q2opt import Q2Opt
from sb3_q2opt.distributed import DistributedQ2Opt

CONFIGS = ["1,1", "2,1", "1,2", "2,2", "4,2"]


class FirstUpdate(BaseCallback):
    """When the model's first gradient step happened, from the start of ``learn`` (one process:
    callbacks run after every env step, and a gradient step follows ``learning_starts``)."""

    def __init__(self) -> None:
        super().__init__()
        self.start = time.perf_counter()
        self.first: float | None = None

    def _on_step(self) -> bool:
        if self.first is None and self.model._n_updates > 0:
            self.first = time.perf_counter() - self.start
        return True


class StorePeak:
    """The most object-store bytes in use while it runs (a thread polling the raylet's store
    statistics of whichever Ray instance this process is connected to at the time)."""

    def __init__(self, every_s: float = 0.25) -> None:
        self.every_s, self.peak = every_s, 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._poll, daemon=True)

    def _poll(self) -> None:
        state, address = None, None
        while not self._stop.is_set():
            try:
                if ray.is_initialized():
                    now = ray.get_runtime_context().gcs_address
                    if state is None or now != address:
                        state, address = get_state_from_address(now), now
                    used = get_memory_info_reply(state).store_stats.object_store_bytes_used
                    self.peak = max(self.peak, int(used))
            except Exception:  # noqa: BLE001 - Ray starting or shutting down: poll again
                state = None
            self._stop.wait(self.every_s)

    def __enter__(self) -> StorePeak:
        self._thread.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self._stop.set()
        self._thread.join()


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
        "ray_init_s": float("nan"),
        "actors_s": float("nan"),
        "learning_starts_s": float("nan"),
        "peak_store_mb": float("nan"),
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
    cpu, t = time.process_time(), time.perf_counter()
    with StorePeak() as store:
        run.learn(steps, log_interval=1e9)  # starts (and stops) its own local Ray instance
    wall = time.perf_counter() - t
    stats, timeline = run.stats, run.stats["timeline"]
    return {
        "env_steps_s": run.num_timesteps / wall,
        "grad_steps_s": stats["gradient_steps"] / wall,
        "spi": stats["sampled"] / max(stats["inserted"], 1),
        "first_update_s": timeline.get("first_gradient_step", float("nan")),
        "ray_init_s": timeline["ray_init"],
        "actors_s": max(timeline["actors_ready"].values()),
        "learning_starts_s": timeline.get("learning_starts", float("nan")),
        "peak_store_mb": store.peak / 2**20,
        "driver_cpu_s": time.process_time() - cpu,
    }


def _table(results: dict[str, list[dict[str, float]]], anchor_name: str) -> list[str]:
    def med(rows: list[dict[str, float]]) -> dict[str, float]:
        return {key: statistics.median(r[key] for r in rows) for key in rows[0]}

    anchor = med(results[anchor_name])
    lines = [
        "| run | env steps/s | × anchor | gradient steps/s | × anchor | samples/insert "
        "| first gradient step (s) | Ray start / last actor up / learning_starts in (s) "
        "| peak object store (MB) | driver CPU (s) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, rows in results.items():
        r = med(rows)
        split = (
            "–"
            if r["ray_init_s"] != r["ray_init_s"]
            else f"{r['ray_init_s']:.1f} / {r['actors_s']:.1f} / {r['learning_starts_s']:.1f}"
        )
        peak = "–" if r["peak_store_mb"] != r["peak_store_mb"] else f"{r['peak_store_mb']:.0f}"
        lines.append(
            f"| {name} | {r['env_steps_s']:.2f} | {r['env_steps_s'] / anchor['env_steps_s']:.2f} "
            f"| {r['grad_steps_s']:.2f} | {r['grad_steps_s'] / anchor['grad_steps_s']:.2f} "
            f"| {r['spi']:.1f} | {r['first_update_s']:.1f} | {split} | {peak} "
            f"| {r['driver_cpu_s']:.1f} |"
        )
    return lines


def _pair(text: str) -> tuple[int, int]:
    try:
        k, m = (int(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected K,M (e.g. 2,1), got {text!r}") from None
    if k < 1 or m < 1:
        raise argparse.ArgumentTypeError(f"K and M must be at least 1, got {text!r}")
    return k, m


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--configs", nargs="+", type=_pair, default=[_pair(c) for c in CONFIGS])
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--steps", type=int, default=800, help="env steps per run")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--batch-size", type=int, default=None, help="default: Q2Opt's (64)")
    p.add_argument("--train-freq", type=int, default=None, help="env steps per gradient step")
    p.add_argument("--json", default=None, help="also write every run's numbers here")
    args = p.parse_args()
    if args.steps < 50 or args.repeats < 1:
        p.error("--steps must be at least 50 and --repeats at least 1")
    th.set_num_threads(1)  # as every actor: one thread each
    env_kwargs = {"image_size": args.image_size, "obs_mode": "rgb_proprio"}
    settings: dict[str, Any] = {
        "exploration_steps": args.steps // 3,
        "learning_starts": args.steps // 5,
        "seed": 0,
    }
    if args.batch_size is not None:
        settings["batch_size"] = args.batch_size
    if args.train_freq is not None:
        settings["train_freq"] = args.train_freq
    results: dict[str, list[dict[str, float]]] = {}
    anchor_name = "single process"
    for i in range(args.repeats):  # interleaved: anchor, then each config, every round
        for name, job in [
            (anchor_name, lambda: single(settings, env_kwargs, args.steps)),
            *[
                (
                    f"distributed K={k} M={m}",
                    lambda k=k, m=m: distributed(settings, env_kwargs, args.steps, k, m),
                )
                for k, m in args.configs
            ],
        ]:
            row = job()
            results.setdefault(name, []).append(row)
            shown = ", ".join(f"{key} {value:.2f}" for key, value in row.items())
            print(f"round {i + 1}/{args.repeats} {name}: {shown}", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"argv": sys.argv[1:], "settings": settings, "results": results}, f, indent=1)
    print(
        f"\nBinGrasp-v1 {args.image_size}px rgb_proprio, {args.steps} env steps per run, "
        f"settings {settings}, {os.cpu_count()} CPUs, medians of {args.repeats}; "
        "anchor: single-process Q2Opt.learn\n"
    )
    print("\n".join(_table(results, anchor_name)))


if __name__ == "__main__":
    main()
