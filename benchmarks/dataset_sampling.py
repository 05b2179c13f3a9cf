"""Batch sampling from a Minari dataset (``DatasetReplay``) vs SB3's in-memory ``ReplayBuffer``.

Both hold the same transitions: random 64x64x3 uint8 frames in episodes of 20 steps, added to an
SB3 ``ReplayBuffer`` which is then exported with ``export_replay_buffer``. Prints samples/s of
each and the ratio dataset / buffer (target >= 0.8x) at batch 64 and 256, for the dataset fully
cached (it fits the budget) and streamed (a cache of 10% of the frames). A second anchor is the
same buffer with SB3's ``to_torch`` copy (``th.tensor``, slow for uint8 batches on some CPU torch
builds) replaced by ``th.from_numpy`` of the gathered batch, which is what ``DatasetReplay`` does:
the ratio against it compares the gathering itself.

    python benchmarks/dataset_sampling.py [--transitions 20000] [--image-size 64] [--seconds 2]

Timings on a shared machine are noisy; the ratio is what to compare.
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer

from sb3_q2opt import datasets


def _rate(fn, seconds: float) -> float:
    fn()  # warm-up
    n, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        fn()
        n += 1
    return n / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--transitions", type=int, default=20_000)
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--episode-steps", type=int, default=20)
    parser.add_argument("--seconds", type=float, default=2.0)
    args = parser.parse_args()

    size = args.image_size
    obs_space = spaces.Box(0, 255, (size, size, 3), np.uint8)
    act_space = spaces.Box(-1, 1, (6,), np.float32)
    rng = np.random.default_rng(0)
    buf = ReplayBuffer(args.transitions, obs_space, act_space, device="cpu", n_envs=1)
    obs = rng.integers(0, 256, (1, size, size, 3), dtype=np.uint8)
    for t in range(args.transitions):
        nxt = rng.integers(0, 256, (1, size, size, 3), dtype=np.uint8)
        done = (t + 1) % args.episode_steps == 0
        buf.add(
            obs,
            nxt,
            rng.uniform(-1, 1, (1, 6)).astype(np.float32),
            np.array([-0.01]),
            np.array([done]),
            [{}],
        )
        obs = rng.integers(0, 256, (1, size, size, 3), dtype=np.uint8) if done else nxt

    with tempfile.TemporaryDirectory() as root:
        t0 = time.perf_counter()
        ds = datasets.export_replay_buffer(buf, "bench/sampling-v0", data_path=root)
        print(
            f"exported {ds.total_steps} transitions ({ds.total_episodes} episodes) "
            f"in {time.perf_counter() - t0:.1f} s"
        )
        frame = size * size * 3
        cached = datasets.DatasetReplay(
            ds, obs_space, act_space, device="cpu", seed=0, preload=True
        )
        n_frames = ds.total_steps + ds.total_episodes
        streamed = datasets.DatasetReplay(
            ds, obs_space, act_space, device="cpu", seed=0, cache_bytes=n_frames * frame // 10
        )
        fast = ReplayBuffer(args.transitions, obs_space, act_space, device="cpu", n_envs=1)
        for name in ("observations", "next_observations", "actions", "rewards", "dones"):
            setattr(fast, name, getattr(buf, name))
        fast.full, fast.pos = buf.full, buf.pos
        fast.to_torch = lambda array, copy=True: th.from_numpy(np.ascontiguousarray(array))
        print(
            f"{'batch':>6} {'buffer/s':>9} {'buf(np)/s':>9} {'dataset/s':>9} "
            f"{'ratio':>6} {'vs np':>6} {'streamed/s':>10} {'ratio':>6}"
        )
        for batch in (64, 256):
            r_buf = _rate(lambda b=batch: buf.sample(b), args.seconds)
            r_np = _rate(lambda b=batch: fast.sample(b), args.seconds)
            r_ds = _rate(lambda b=batch: cached.sample(b), args.seconds)
            r_st = _rate(lambda b=batch: streamed.sample(b), args.seconds)
            print(
                f"{batch:>6} {r_buf:>9.0f} {r_np:>9.0f} {r_ds:>9.0f} {r_ds / r_buf:>5.2f}x "
                f"{r_ds / r_np:>5.2f}x {r_st:>10.0f} {r_st / r_buf:>5.2f}x"
            )
        cached.close()
        streamed.close()


if __name__ == "__main__":
    main()
