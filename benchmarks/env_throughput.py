"""Env throughput: BinGrasp-v1 against PyBullet's own KukaDiverseObjectEnv, side by side.

Issue #2 ("Speed and memory") and DESIGN.md ("Benchmarks"): same image size, 10 objects, uniform
random actions, steps per second INCLUDING resets and each env's end-of-episode grasp check,
medians over repeated runs, printed with the ratio to the anchor and the targets (>= 10x at 64x64,
>= 8x at 472x472, median BinGrasp reset <= 0.25 s).

- Anchor: ``KukaDiverseObjectEnv(renders=False, isDiscrete=False, removeHeightHack=True,
  maxSteps=20, numObjects=10, width=S, height=S)`` (see ``benchmarks/_anchor.py``), actions
  uniform in [-1, 1]^4; its episodes end at the step limit or when the gripper gets low enough for
  its scripted grasp (16-20 steps with random actions).
- BinGrasp-v1: ``gym.make("grasp_gym:BinGrasp-v1", image_size=S, num_objects=10)``, the five
  motion and gripper dims uniform in [-1, 1], the terminate dim held at -1, so every episode runs
  to the 20-step limit and ends with the env's lift-and-check.
- BinGrasp-v1 in SB3's ``SubprocVecEnv`` with 2 workers (transitions per second, auto-resets
  included).

The numbers in docs/env.md were measured on BinGrasp-v0 before v1 existed: the same physics (v1
adds only a finger-joint read per step).

Every measurement runs in a fresh Python process (the anchor uses pybullet's global client), the
configurations interleaved within each repeat so that they share the machine's noise. Each
process builds its env, does one untimed reset, then times whole episodes (reset + steps) until
at least ``--steps`` steps have been taken.

Usage::

    python benchmarks/env_throughput.py            # sizes 64 and 472, 40 steps, 5 repeats
    python benchmarks/env_throughput.py --quick    # 20 steps (one episode), 3 repeats
    python benchmarks/env_throughput.py --sizes 64 --steps 60 --repeats 7 --no-vec
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import random
import statistics
import subprocess
import sys
import time
from typing import Any

import gymnasium as gym
import numpy as np
from _anchor import make_anchor  # benchmarks/ is the script's folder: first on sys.path
from stable_baselines3.common.vec_env import SubprocVecEnv

ENV_ID = "grasp_gym:BinGrasp-v1"
NUM_OBJECTS = 10
MAX_STEPS = 20
TARGET_RATIO = {64: 10.0, 472: 8.0}
TARGET_RESET_S = 0.25


# ---------------------------------------------------------------------------------------------
# Workers (each runs in its own process; prints one JSON line)
# ---------------------------------------------------------------------------------------------


def _worker_anchor(size: int, steps: int, seed: int) -> dict[str, Any]:
    random.seed(seed)
    np.random.seed(seed)  # the anchor draws object choice and placement from the global RNGs
    env = make_anchor(size, num_objects=NUM_OBJECTS, max_steps=MAX_STEPS)
    env.reset()  # untimed warm-up (loads the URDFs into the OS cache)
    act_rng = np.random.default_rng(seed)
    resets, lengths, total = [], [], 0
    start = time.perf_counter()
    while total < steps:
        t0 = time.perf_counter()
        obs = env.reset()
        resets.append(time.perf_counter() - t0)
        assert obs.shape == (size, size, 3)
        done, n = False, 0
        while not done:
            _, _, done, _ = env.step(act_rng.uniform(-1.0, 1.0, size=4))
            n += 1
        lengths.append(n)
        total += n
    seconds = time.perf_counter() - start
    return {"steps": total, "seconds": seconds, "resets": resets, "lengths": lengths}


def _bingrasp_action(rng: np.random.Generator, n: int | None = None) -> np.ndarray:
    shape = (6,) if n is None else (n, 6)
    action = rng.uniform(-1.0, 1.0, size=shape).astype(np.float32)
    action[..., 5] = -1.0  # terminate held off: every episode runs to the step limit
    return action


def _worker_bingrasp(size: int, steps: int, seed: int, renderer: str) -> dict[str, Any]:
    env = gym.make(ENV_ID, image_size=size, num_objects=NUM_OBJECTS, renderer=renderer)
    env.reset(seed=seed)  # untimed warm-up
    act_rng = np.random.default_rng(seed)
    resets, lengths, successes, total = [], [], [], 0
    start = time.perf_counter()
    while total < steps:
        t0 = time.perf_counter()
        obs, _ = env.reset()
        resets.append(time.perf_counter() - t0)
        image = obs["image"] if isinstance(obs, dict) else obs
        assert image.shape == (size, size, 3)
        done, n = False, 0
        while not done:
            _, _, terminated, truncated, info = env.step(_bingrasp_action(act_rng))
            done = terminated or truncated
            n += 1
        lengths.append(n)
        successes.append(bool(info.get("is_success", False)))
        total += n
    seconds = time.perf_counter() - start
    out = {"steps": total, "seconds": seconds, "resets": resets, "lengths": lengths}
    out.update(renderer=str(getattr(env.unwrapped, "renderer", "?")), successes=successes)
    env.close()
    return out


def _worker_vec(size: int, steps: int, seed: int, renderer: str, n_envs: int) -> dict[str, Any]:
    make = functools.partial(
        gym.make, ENV_ID, image_size=size, num_objects=NUM_OBJECTS, renderer=renderer
    )
    vec = SubprocVecEnv([make] * n_envs)
    vec.seed(seed)
    vec.reset()  # untimed warm-up
    act_rng = np.random.default_rng(seed)
    per_env = -(-steps // n_envs)  # ceil: same total transitions as the single-env runs
    per_env = -(-per_env // MAX_STEPS) * MAX_STEPS  # whole episodes (all envs end together)
    start = time.perf_counter()
    vec.reset()
    for _ in range(per_env):
        vec.step(_bingrasp_action(act_rng, n_envs))  # auto-resets at episode ends are timed
    seconds = time.perf_counter() - start
    rend = str(vec.get_attr("renderer")[0])
    vec.close()
    out = {"steps": per_env * n_envs, "seconds": seconds, "resets": [], "lengths": []}
    return out | {"renderer": rend}


def _worker_main(spec: str) -> None:
    args = json.loads(spec)
    kind = args.pop("kind")
    fn = {"anchor": _worker_anchor, "bingrasp": _worker_bingrasp, "vec": _worker_vec}[kind]
    result = fn(**args)
    print("RESULT " + json.dumps(result), flush=True)


def _run(kind: str, timeout: float, **kwargs: Any) -> dict[str, Any] | None:
    spec = json.dumps({"kind": kind, **kwargs})
    try:
        proc = subprocess.run(
            [sys.executable, os.path.abspath(__file__), "--worker", spec],
            capture_output=True,
            text=True,
            timeout=timeout,
        )
    except subprocess.TimeoutExpired:
        print(f"  {kind} {kwargs}: timed out after {timeout:.0f} s", file=sys.stderr)
        return None
    for line in proc.stdout.splitlines():
        if line.startswith("RESULT "):
            return json.loads(line[len("RESULT ") :])
    tail = "\n".join((proc.stderr or proc.stdout).strip().splitlines()[-8:])
    print(f"  {kind} {kwargs}: failed (exit {proc.returncode})\n{tail}", file=sys.stderr)
    return None


# ---------------------------------------------------------------------------------------------
# Driver
# ---------------------------------------------------------------------------------------------


def _median(values: list[float]) -> float:
    return statistics.median(values) if values else float("nan")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[64, 472], help="image sizes")
    parser.add_argument("--steps", type=int, default=40, help="min steps per timed run")
    parser.add_argument("--repeats", type=int, default=5, help="timed runs per configuration")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--renderer", default="auto", help="BinGrasp renderer: auto|egl|tiny")
    parser.add_argument("--n-envs", type=int, default=2, help="SubprocVecEnv workers")
    parser.add_argument("--no-vec", action="store_true", help="skip the SubprocVecEnv runs")
    parser.add_argument("--no-anchor", action="store_true", help="skip the anchor runs")
    parser.add_argument("--quick", action="store_true", help="--steps 20 --repeats 3")
    parser.add_argument("--timeout", type=float, default=600.0, help="seconds per run")
    parser.add_argument("--json", help="also write the raw results to this file")
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        _worker_main(args.worker)
        return 0
    if args.quick:
        args.steps, args.repeats = 20, 3
    if args.steps < 1 or args.repeats < 1 or any(s < 1 for s in args.sizes):
        parser.error("--steps, --repeats and --sizes must be positive")

    skip = {"anchor": args.no_anchor, "bingrasp": False, "vec": args.no_vec}
    kinds = [k for k, off in skip.items() if not off]
    results: dict[tuple[str, int], list[dict[str, Any]]] = {
        (k, s): [] for k in kinds for s in args.sizes
    }
    print(
        f"env throughput: {NUM_OBJECTS} objects, uniform random actions, {args.steps}+ steps per "
        f"run (whole episodes, resets included), {args.repeats} repeats, medians; "
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs"
    )
    for rep in range(args.repeats):
        for size in args.sizes:
            for kind in kinds:
                kw: dict[str, Any] = {"size": size, "steps": args.steps, "seed": args.seed + rep}
                if kind != "anchor":
                    kw["renderer"] = args.renderer
                if kind == "vec":
                    kw["n_envs"] = args.n_envs
                res = _run(kind, args.timeout, **kw)
                if res is not None:
                    results[(kind, size)].append(res)
                    rate = res["steps"] / res["seconds"]
                    where = f"repeat {rep + 1}/{args.repeats} {kind:8s} {size:4d}px"
                    print(f"  {where}: {rate:7.2f} steps/s")

    def sps(kind: str, size: int) -> float:
        return _median([r["steps"] / r["seconds"] for r in results.get((kind, size), [])])

    def reset(kind: str, size: int) -> float:
        return _median([t for r in results.get((kind, size), []) for t in r["resets"]])

    def ep_len(kind: str, size: int) -> float:
        return _median([float(n) for r in results.get((kind, size), []) for n in r["lengths"]])

    print()
    print("| size | env | steps/s (median) | reset s (median) | episode length | renderer |")
    print("|---|---|---|---|---|---|")
    names = {
        "anchor": "KukaDiverseObjectEnv (anchor)",
        "bingrasp": "BinGrasp-v1",
        "vec": f"BinGrasp-v1, SubprocVecEnv x{args.n_envs}",
    }
    for size in args.sizes:
        for kind in kinds:
            runs = results[(kind, size)]
            rend = runs[0].get("renderer", "?") if runs else "-"
            if kind == "anchor":
                rend = "pybullet default (TinyRenderer)"
            length = ep_len(kind, size) if kind != "vec" else MAX_STEPS
            rs = f"{reset(kind, size):.3f}" if kind != "vec" else "-"
            print(
                f"| {size} | {names[kind]} | {sps(kind, size):.2f} | {rs} | {length:.0f} | {rend} |"
            )
    print()
    for size in args.sizes:
        target = TARGET_RATIO.get(size)
        tgt = f"target >= {target:.0f}x" if target else "no target at this size"
        if "anchor" in kinds:
            ratio = sps("bingrasp", size) / sps("anchor", size)
            ok = "" if target is None else (" [met]" if ratio >= target else " [NOT met]")
            print(f"{size}px: BinGrasp-v1 / anchor = {ratio:.2f}x ({tgt}){ok}")
            if "vec" in kinds:
                vratio = sps("vec", size) / sps("anchor", size)
                print(f"{size}px: SubprocVecEnv x{args.n_envs} / anchor = {vratio:.2f}x")
        if "vec" in kinds:
            print(
                f"{size}px: SubprocVecEnv x{args.n_envs} / BinGrasp-v1 = "
                f"{sps('vec', size) / sps('bingrasp', size):.2f}x"
            )
        r = reset("bingrasp", size)
        ok = " [met]" if r <= TARGET_RESET_S else " [NOT met]"
        line = f"{size}px: median BinGrasp-v1 reset {r:.3f} s (target <= {TARGET_RESET_S} s){ok}"
        if "anchor" in kinds:
            line += f"; anchor reset {reset('anchor', size):.2f} s"
        print(line)
    print("(a shared 2-core CPU: timings are noisy; the ratios come from interleaved runs)")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump({f"{k}/{s}": v for (k, s), v in results.items()}, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
