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
  does all the work), and the CPU seconds of all the run's processes (the driver and every Ray
  process it started, sampled with the store): on a machine shared with other jobs a run of
  many processes gets a larger share of the CPU than one process, so compare work per CPU
  second too.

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


def _descendants_cpu() -> dict[int, float]:
    """CPU seconds (user + system) of each descendant of this process, from /proc (Linux;
    elsewhere none)."""
    tick = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
    parent, cpu = {}, {}
    try:
        entries = [e for e in os.listdir("/proc") if e.isdigit()]
    except OSError:
        return {}
    for entry in entries:
        try:
            with open(f"/proc/{entry}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:
            continue  # gone meanwhile
        pid = int(entry)
        parent[pid] = int(fields[1])  # after "pid (name)": state, ppid, ...; utime, stime 11, 12
        cpu[pid] = (int(fields[11]) + int(fields[12])) / tick
    mine, out = {os.getpid()}, {}
    for _ in range(8):  # driver -> raylet -> worker, a few levels at most
        grown = {p for p, pp in parent.items() if pp in mine} - mine
        if not grown:
            break
        mine |= grown
    for pid in mine - {os.getpid()}:
        out[pid] = cpu[pid]
    return out


class StorePeak:
    """While it runs, a thread samples the most object-store bytes in use (the raylet's store
    statistics of whichever Ray instance this process is connected to) and the CPU seconds of
    this process's descendants (a local Ray instance's processes, its workers among them)."""

    def __init__(self, every_s: float = 0.25) -> None:
        self.every_s, self.peak = every_s, 0
        self.cpu: dict[int, float] = {}  # descendant pid -> its CPU seconds when last seen
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._poll, daemon=True)

    @property
    def children_cpu_s(self) -> float:
        return sum(self.cpu.values())

    def _sample_cpu(self) -> None:
        self.cpu.update(_descendants_cpu())

    def _poll(self) -> None:
        state, address = None, None
        while not self._stop.is_set():
            self._sample_cpu()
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
        "wall_s": wall,
        "env_steps_s": model.num_timesteps / wall,
        "grad_steps_s": model._n_updates / wall,
        "spi": model._n_updates * model.batch_size / model.num_timesteps,
        "first_update_s": cb.first or float("nan"),
        "ray_init_s": float("nan"),
        "actors_s": float("nan"),
        "learning_starts_s": float("nan"),
        "peak_store_mb": float("nan"),
        "driver_cpu_s": time.process_time() - cpu,
        "all_cpu_s": time.process_time() - cpu,
    }


def distributed(
    settings: dict[str, Any],
    env_kwargs: dict[str, Any],
    steps: int,
    k: int,
    m: int,
    error_buffer: float | None = None,
) -> dict[str, float]:
    run = DistributedQ2Opt(
        "MultiInputPolicy",
        "BinGrasp-v1",
        env_kwargs=env_kwargs,
        collectors=k,
        bellman_updaters=m,
        error_buffer=error_buffer,
        **settings,
    )
    cpu, t = time.process_time(), time.perf_counter()
    with StorePeak() as store:
        run.learn(steps, log_interval=1e9)  # starts (and stops) its own local Ray instance
    wall = time.perf_counter() - t
    driver_cpu = time.process_time() - cpu
    stats, timeline = run.stats, run.stats["timeline"]
    return {
        "wall_s": wall,
        "env_steps_s": run.num_timesteps / wall,
        "grad_steps_s": stats["gradient_steps"] / wall,
        "spi": stats["sampled"] / max(stats["inserted"], 1),
        "first_update_s": timeline.get("first_gradient_step", float("nan")),
        "ray_init_s": timeline["ray_init"],
        "actors_s": max(timeline["actors_ready"].values()),
        "learning_starts_s": timeline.get("learning_starts", float("nan")),
        "peak_store_mb": store.peak / 2**20,
        "driver_cpu_s": driver_cpu,
        "all_cpu_s": driver_cpu + store.children_cpu_s,
    }


def _table(results: dict[str, list[dict[str, float]]], anchor_name: str) -> list[str]:
    def med(rows: list[dict[str, float]]) -> dict[str, float]:
        return {key: statistics.median(r[key] for r in rows) for key in rows[0]}

    anchor = med(results[anchor_name])
    lines = [
        "| run | env steps/s | × anchor | gradient steps/s | × anchor | samples/insert "
        "| first gradient step (s) | Ray start / last actor up / learning_starts in (s) "
        "| peak object store (MB) | driver CPU (s) | all processes' CPU (s) "
        "| gradient steps per CPU s |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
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
            f"| {r['driver_cpu_s']:.1f} | {r['all_cpu_s']:.0f} "
            f"| {r['grad_steps_s'] * r['wall_s'] / r['all_cpu_s']:.2f} |"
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
    p.add_argument(
        "--error-buffer",
        type=float,
        default=None,
        help="the rate limiter's slack in transitions (default: DistributedQ2Opt's, one "
        "episode of the env's step limit: 20 steps for BinGrasp-v1)",
    )
    p.add_argument("--json", default=None, help="also write every run's numbers here")
    p.add_argument("--out", default=None, help="also write the table (markdown) here")
    args = p.parse_args()
    if args.steps < 50 or args.repeats < 1:
        p.error("--steps must be at least 50 and --repeats at least 1")
    th.set_num_threads(1)  # as every actor: one thread each
    env_kwargs = {"image_size": args.image_size, "obs_mode": "rgb_proprio"}
    settings: dict[str, Any] = {
        "exploration_steps": args.steps // 3,
        "learning_starts": args.steps // 5,
        "buffer_size": args.steps,  # holds the whole run (Q2Opt's 100000 at 472 px: 62 GiB)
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
                    lambda k=k, m=m: distributed(
                        settings, env_kwargs, args.steps, k, m, args.error_buffer
                    ),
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
    head = (
        f"BinGrasp-v1 {args.image_size}px rgb_proprio, {args.steps} env steps per run, "
        f"settings {settings}, error buffer {args.error_buffer or 'default'}, "
        f"{os.cpu_count()} CPUs (load average at the end "
        f"{os.getloadavg()[0]:.1f}), medians of {args.repeats}; anchor: single-process "
        "Q2Opt.learn"
    )
    table = "\n".join([head, "", *_table(results, anchor_name)])
    print("\n" + table)
    if args.out:
        with open(args.out, "w") as f:
            f.write(table + "\n")


if __name__ == "__main__":
    main()
