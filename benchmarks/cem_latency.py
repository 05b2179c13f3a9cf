"""Latency of one action by CEM (2 iterations × 64 samples) ÷ one with 1 sample × 1 iteration.

CnnPolicy (Q2F-Opt by default) at 64×64 (NatureCNN trunk) and 472×472 (QTOptCNN trunk). The image
trunk runs once per state, so CEM adds only the small action-dependent head (target: ≤ 1.5×).
Median of ``--repeats`` calls after a warm-up, interleaved; timings on a shared machine are noisy.
``--critics K``: also an ensemble of K critics acting on their mean score (``n_critics=K``, as
``q2opt ensemble`` and the recipe's snapshot ensemble of nine checkpoints make), by CEM 2 × 64,
÷ one critic by CEM 2 × 64: each CEM round scores the samples with every member.

    python benchmarks/cem_latency.py [--variant q2f] [--repeats 20] [--sizes 64 472] [--critics 9]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch as th
from gymnasium import spaces

from sb3_q2opt.policies import CnnPolicy


def make_policy(
    size: int, variant: str, iterations: int, samples: int, critics: int = 1
) -> CnnPolicy:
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
        n_critics=critics,
    )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--variant", default="q2f", choices=["qtopt", "q2r", "q2f"])
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--sizes", type=int, nargs="+", default=[64, 472])
    p.add_argument("--critics", type=int, nargs="*", default=[], help="ensemble sizes to time too")
    args = p.parse_args()
    if any(k < 1 for k in args.critics):
        p.error(f"--critics takes ensemble sizes >= 1, got {args.critics}")
    print(f"torch threads: {th.get_num_threads()}, variant {args.variant}, one observation")
    for size in args.sizes:
        policies = {
            "cem": make_policy(size, args.variant, 2, 64),
            "one": make_policy(size, args.variant, 1, 1),
            **{f"k{k}": make_policy(size, args.variant, 2, 64, k) for k in args.critics},
        }
        obs = np.random.default_rng(0).integers(0, 256, (3, size, size), dtype=np.uint8)
        times: dict[str, list[float]] = {name: [] for name in policies}
        for policy in policies.values():
            policy.predict(obs, deterministic=True)  # warm-up
        for _ in range(args.repeats):
            for name, policy in policies.items():
                start = time.perf_counter()
                policy.predict(obs, deterministic=True)
                times[name].append(time.perf_counter() - start)
        t = {name: float(np.median(ts)) for name, ts in times.items()}
        print(
            f"{size:4d}x{size:<4d} CEM 2x64: {1e3 * t['cem']:8.2f} ms   1x1: {1e3 * t['one']:8.2f} "
            f"ms   ratio {t['cem'] / t['one']:.2f}x (target <= 1.5x)"
        )
        for k in args.critics:
            print(
                f"{'':9s} {k} critics, CEM 2x64: {1e3 * t[f'k{k}']:8.2f} ms   ratio to one critic "
                f"{t[f'k{k}'] / t['cem']:.2f}x"
            )


if __name__ == "__main__":
    main()
