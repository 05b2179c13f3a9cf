"""Latency of one action by CEM (2 iterations × 64 samples) ÷ one with 1 sample × 1 iteration.

CnnPolicy (Q2F-Opt by default) at 64×64 (NatureCNN trunk) and 472×472 (QTOptCNN trunk). The image
trunk runs once per state, so CEM adds only the small action-dependent head (target: ≤ 1.5×).
Median of ``--repeats`` calls after a warm-up, interleaved; timings on a shared machine are noisy.

    python benchmarks/cem_latency.py [--variant q2f] [--repeats 20] [--sizes 64 472]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch as th
from gymnasium import spaces

from sb3_q2opt.policies import CnnPolicy


def make_policy(size: int, variant: str, iterations: int, samples: int) -> CnnPolicy:
    th.manual_seed(0)
    return CnnPolicy(
        spaces.Box(0, 255, (3, size, size), np.uint8),
        spaces.Box(-1, 1, (6,), np.float32),
        lambda _: 1e-4,
        variant=variant,
        binary_action_dims=(4, 5),
        cem_iterations=iterations,
        cem_samples=samples,
        cem_elites=min(6, samples),
    )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--variant", default="q2f", choices=["qtopt", "q2r", "q2f"])
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--sizes", type=int, nargs="+", default=[64, 472])
    args = p.parse_args()
    print(f"torch threads: {th.get_num_threads()}, variant {args.variant}, one observation")
    for size in args.sizes:
        cem = make_policy(size, args.variant, 2, 64)
        one = make_policy(size, args.variant, 1, 1)
        obs = np.random.default_rng(0).integers(0, 256, (3, size, size), dtype=np.uint8)
        times: dict[str, list[float]] = {"cem": [], "one": []}
        for policy in (cem, one):
            policy.predict(obs, deterministic=True)  # warm-up
        for _ in range(args.repeats):
            for name, policy in (("cem", cem), ("one", one)):
                start = time.perf_counter()
                policy.predict(obs, deterministic=True)
                times[name].append(time.perf_counter() - start)
        t_cem, t_one = np.median(times["cem"]), np.median(times["one"])
        print(
            f"{size:4d}x{size:<4d} CEM 2x64: {1e3 * t_cem:8.2f} ms   1x1: {1e3 * t_one:8.2f} ms   "
            f"ratio {t_cem / t_one:.2f}x (target <= 1.5x)"
        )


if __name__ == "__main__":
    main()
