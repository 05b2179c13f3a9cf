"""Resident memory per stored transition in Q2Opt's replay buffer at 472×472 (target ≤ 1.1 frame).

Builds ``Q2Opt("CnnPolicy", ...)`` on a 472×472 RGB env with BinGrasp's spaces (the buffer is SB3's
ReplayBuffer with ``optimize_memory_usage=True``: each uint8 frame stored once, the next
observation is the following slot), adds ``--transitions`` random transitions and measures the
growth of the process's resident set size (``/proc/self/statm``), divided by the number of
transitions and by one frame (472·472·3 bytes).

    python benchmarks/replay_memory.py [--transitions 2000] [--image-size 472]
"""

from __future__ import annotations

import argparse
import gc
import os

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sb3_q2opt import Q2Opt


def rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


class ImageEnv(gym.Env):
    def __init__(self, size: int) -> None:
        self.observation_space = spaces.Box(0, 255, (size, size, 3), np.uint8)
        self.action_space = spaces.Box(-1, 1, (6,), np.float32)
        self.binary_action_dims = (4, 5)

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action):
        return self.observation_space.sample(), 0.0, False, False, {}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--transitions", type=int, default=2000)
    p.add_argument("--image-size", type=int, default=472)
    args = p.parse_args()
    size, n = args.image_size, args.transitions
    frame = size * size * 3
    model = Q2Opt(
        "CnnPolicy", ImageEnv(size), buffer_size=n + 1, learning_starts=0, seed=0, device="cpu"
    )
    buf = model.replay_buffer
    rng = np.random.default_rng(0)
    obs = rng.integers(0, 256, (1, 3, size, size), dtype=np.uint8)
    action = np.zeros((1, 6), np.float32)
    gc.collect()
    before = rss_bytes()
    for i in range(n):
        nxt = rng.integers(0, 256, (1, 3, size, size), dtype=np.uint8)
        buf.add(obs, nxt, action, np.zeros(1, np.float32), np.array([i % 20 == 19]), [{}])
        obs = nxt
    gc.collect()
    per = (rss_bytes() - before) / n
    print(
        f"{size}x{size}: optimize_memory_usage={buf.optimize_memory_usage}, "
        f"obs dtype {buf.observations.dtype}, {n} transitions"
    )
    print(
        f"resident growth per transition: {per / 1e3:.1f} kB = {per / frame:.3f} x one frame "
        f"({frame / 1e3:.1f} kB) (target <= 1.1x)"
    )


if __name__ == "__main__":
    main()
