"""Gradient steps per second: Q2Opt (default Q2F-Opt) against SB3's SAC, in the same run.

Both use SB3's NatureCNN features extractor on 64×64 RGB images and batch 64; both buffers are
prefilled with the same random transitions and ``model.train(gradient_steps=K, batch_size=64)``
is timed (after a warm-up). Prints steps/s of each and the ratio (target: Q2Opt ≥ 1.0× SAC).
Timings on a shared machine are noisy; run it twice.

    python benchmarks/train_throughput.py [--variant q2f] [--steps 10] [--rounds 3]
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.logger import configure
from stable_baselines3.common.torch_layers import NatureCNN

from sb3_q2opt import Q2Opt


class ImageEnv(gym.Env):
    """A random-image env with BinGrasp's spaces (only its spaces matter here)."""

    def __init__(self, size: int) -> None:
        self.observation_space = spaces.Box(0, 255, (size, size, 3), np.uint8)
        self.action_space = spaces.Box(-1, 1, (6,), np.float32)
        self.binary_action_dims = (4, 5)

    def reset(self, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action):
        return self.observation_space.sample(), 0.0, False, False, {}


def prefill(model, n: int, size: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    obs = rng.integers(0, 256, (n + 1, 1, 3, size, size), dtype=np.uint8)
    actions = rng.uniform(-1, 1, (n, 1, 6)).astype(np.float32)
    actions[..., 4:] = np.sign(actions[..., 4:])
    rewards = rng.choice([-0.01, 0.0, 1.0], size=(n, 1)).astype(np.float32)  # BinGrasp-v1's
    dones = rng.random((n, 1)) < 0.1
    for i in range(n):
        model.replay_buffer.add(obs[i], obs[i + 1], actions[i], rewards[i], dones[i], [{}])


def steps_per_second(model, steps: int, batch: int) -> float:
    start = time.perf_counter()
    model.train(gradient_steps=steps, batch_size=batch)
    return steps / (time.perf_counter() - start)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--variant", default="q2f", choices=["qtopt", "q2r", "q2f"])
    p.add_argument("--steps", type=int, default=10, help="gradient steps per round")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--transitions", type=int, default=1000)
    args = p.parse_args()
    th.manual_seed(0)
    env = ImageEnv(args.image_size)
    common = dict(buffer_size=args.transitions + 10, seed=0, device="cpu")
    sac = SAC(
        "CnnPolicy",
        env,
        policy_kwargs=dict(features_extractor_class=NatureCNN),
        optimize_memory_usage=True,
        replay_buffer_kwargs=dict(handle_timeout_termination=False),
        **common,
    )
    q2 = Q2Opt(
        "CnnPolicy",
        env,
        variant=args.variant,
        policy_kwargs=dict(features_extractor_class=NatureCNN),
        **common,
    )
    for model in (sac, q2):
        prefill(model, args.transitions, args.image_size, seed=1)
    for model in (sac, q2):
        model.set_logger(configure(None, []))
        model.train(gradient_steps=3, batch_size=args.batch_size)  # warm-up
    # interleaved rounds, so that both see the same load on a shared machine
    sac_runs, q2_runs = [], []
    for _ in range(args.rounds):
        sac_runs.append(steps_per_second(sac, args.steps, args.batch_size))
        q2_runs.append(steps_per_second(q2, args.steps, args.batch_size))
    ratios = np.array(q2_runs) / np.array(sac_runs)
    size = f"{args.image_size}x{args.image_size}"
    print(
        f"torch threads: {th.get_num_threads()}, {size}, batch {args.batch_size}, "
        f"{args.rounds} rounds"
    )
    print(f"SAC CnnPolicy        : {np.median(sac_runs):6.2f} gradient steps/s (median)")
    print(f"Q2Opt {args.variant:5s} CnnPolicy: {np.median(q2_runs):6.2f} gradient steps/s (median)")
    print(
        f"ratio Q2Opt / SAC    : {np.median(ratios):.2f}x median of rounds "
        f"(min {ratios.min():.2f}, max {ratios.max():.2f}; target >= 1.0x)"
    )


if __name__ == "__main__":
    main()
