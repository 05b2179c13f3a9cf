"""Resident memory growth of BinGrasp-v1 over many resets (issue #2: <= 20 MB over 300 resets).

PyBullet is known to leak around ``resetSimulation`` and reloading bodies; this measures the
resident set size (``VmRSS`` from ``/proc/self/status``, Linux) of one process that resets one env
``--resets`` times, after ``--warmup`` untimed resets (first-use allocations: renderer context,
object caches, the OS page cache). It prints the RSS every ``--every`` resets, the growth from the
end of the warm-up to the last reset, and the slope over the second half (a leak keeps growing;
a cache saturates). The numbers in docs/env.md were measured on BinGrasp-v0: v1 simulates the
same bodies and shapes.

Usage::

    python benchmarks/env_memory.py                      # 300 resets at 64x64
    python benchmarks/env_memory.py --image-size 472 --steps 5
    python benchmarks/env_memory.py --image-size 472 --resets 900 --rebuild-every 100

``--rebuild-every N`` closes the env and makes a new one (a new pybullet client, in the same
process) every N resets, as a distributed collector's ``rebuild_env_every`` does: does that give
the renderer's memory back?
"""

from __future__ import annotations

import argparse
import sys
import time

import gymnasium as gym
import numpy as np

TARGET_MB = 20.0
ENV_ID = "grasp_gym:BinGrasp-v1"


def rss_mb() -> float:
    """Resident set size of this process in MB (10^6 bytes), from /proc/self/status (Linux)."""
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) * 1024 / 1e6  # kB (KiB) -> MB
    except OSError as exc:
        raise RuntimeError("env_memory.py reads /proc/self/status (Linux only)") from exc
    raise RuntimeError("no VmRSS line in /proc/self/status")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--resets", type=int, default=300)
    parser.add_argument("--warmup", type=int, default=20, help="resets before the baseline")
    parser.add_argument("--steps", type=int, default=0, help="random steps after each reset")
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--num-objects", type=int, default=10)
    parser.add_argument("--renderer", default="auto")
    parser.add_argument(
        "--object-split",
        default="train",
        help="train (900 objects) or test (100: caches fill fast)",
    )
    parser.add_argument("--every", type=int, default=50, help="print the RSS every N resets")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--quick", action="store_true", help="--resets 100 --warmup 10")
    parser.add_argument(
        "--rebuild-every",
        type=int,
        default=0,
        help="close the env and make a new one every N resets (0: never)",
    )
    args = parser.parse_args(argv)
    if args.quick:
        args.resets, args.warmup = 100, 10
    if args.resets < 2 or args.warmup < 0 or args.steps < 0 or args.every < 1:
        parser.error("need --resets >= 2, --warmup >= 0, --steps >= 0, --every >= 1")
    if args.rebuild_every < 0:
        parser.error("need --rebuild-every >= 0")

    def make() -> gym.Env:
        return gym.make(
            ENV_ID,
            image_size=args.image_size,
            num_objects=args.num_objects,
            renderer=args.renderer,
            object_split=args.object_split,
        )

    start_rss = rss_mb()
    env = make()
    rng = np.random.default_rng(args.seed)
    env.reset(seed=args.seed)
    done = 0

    def one_reset() -> None:
        nonlocal env, done
        done += 1
        if args.rebuild_every and done % args.rebuild_every == 0:
            env.close()
            env = make()
            env.reset(seed=args.seed + done)
        env.reset()
        for _ in range(args.steps):
            action = rng.uniform(-1.0, 1.0, size=6).astype(np.float32)
            action[5] = -1.0  # never terminate early
            _, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                break

    for _ in range(args.warmup):
        one_reset()
    base = rss_mb()
    renderer = getattr(env.unwrapped, "renderer", "?")
    print(
        f"BinGrasp-v1 {args.image_size}x{args.image_size}, {args.num_objects} objects, renderer "
        f"{renderer}, {args.object_split} objects, {args.steps} steps per reset, "
        f"{f'a new env every {args.rebuild_every} resets' if args.rebuild_every else 'one env'}; "
        f"RSS before the env {start_rss:.1f} MB, "
        f"after {args.warmup} warm-up resets {base:.1f} MB"
    )
    samples = [(0, base)]
    t0 = time.perf_counter()
    for i in range(1, args.resets + 1):
        one_reset()
        if i % args.every == 0 or i == args.resets:
            samples.append((i, rss_mb()))
            print(f"  reset {i:4d}: RSS {samples[-1][1]:8.1f} MB  (+{samples[-1][1] - base:.1f})")
    seconds = time.perf_counter() - t0
    env.close()

    growth = samples[-1][1] - base
    half = [s for s in samples if s[0] >= args.resets // 2]
    slope = (half[-1][1] - half[0][1]) / max(half[-1][0] - half[0][0], 1) * 100.0
    verdict = "met" if growth <= TARGET_MB else "NOT met"
    print(
        f"RSS growth over {args.resets} resets: {growth:.1f} MB (target <= {TARGET_MB:.0f} MB) "
        f"[{verdict}]; second-half slope {slope:.2f} MB per 100 resets; "
        f"{seconds / args.resets:.3f} s per reset (shared CPU: noisy)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
