"""n-step returns for Dict observations (SB3's ``NStepReplayBuffer`` takes Box ones only).

A sampled transition at t becomes

.. math::

    r_t + \\gamma r_{t+1} + \\dots + \\gamma^{k-1} r_{t+k-1}
        + \\gamma^{k}\\,(1 - d_{t+k-1})\\, V(s_{t+k}),

with k = n, or fewer where the episode ends (terminal or truncated) or the buffer's newest
transition comes first. The train step reads the per-sample discount γ^k from the batch's
``discounts`` (as with SB3's buffer); the Bellman target is otherwise unchanged.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from stable_baselines3.common.buffers import DictReplayBuffer
from stable_baselines3.common.type_aliases import DictReplayBufferSamples

__all__ = ["NStepDictReplayBuffer", "nstep_window"]


def nstep_window(
    rewards: np.ndarray,
    ends: np.ndarray,
    start: np.ndarray,
    env: np.ndarray,
    n: int,
    gamma: float,
    newest: int,
    size: int,
    normalize: Any = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """
    The n-step windows of transitions ``(start[i], env[i])`` of a ring buffer.

    :param rewards: (size, n_envs) rewards
    :param ends: (size, n_envs) bool, True where an episode ends (terminal or truncated)
    :param start: (B,) buffer rows of the sampled transitions
    :param env: (B,) env columns
    :param n: window length
    :param gamma: discount
    :param newest: row of the newest transition (windows never run past it)
    :param size: buffer rows
    :param normalize: applied to the gathered (B, n) rewards first (VecNormalize), if given
    :return: the discounted reward sums (B,), the window's last rows (B,), the bootstrap
        discounts γ^k (B,)
    """
    offsets = np.arange(n)
    rows = (start[:, None] + offsets[None, :]) % size  # (B, n)
    stop = ends[rows, env[:, None]] | (rows == newest)
    # the first row where the window stops (inclusive), else its last
    length = np.where(stop.any(axis=1), stop.argmax(axis=1), n - 1) + 1  # k in 1..n
    inside = offsets[None, :] < length[:, None]
    seq = rewards[rows, env[:, None]]
    if normalize is not None:
        seq = normalize(seq)
    returns = (seq * gamma**offsets * inside).sum(axis=1)
    last = (start + length - 1) % size
    return returns.astype(np.float32), last, (gamma**length).astype(np.float32)


class NStepDictReplayBuffer(DictReplayBuffer):
    """
    SB3's ``DictReplayBuffer`` that samples n-step returns (each frame still stored once per
    transition, as DictReplayBuffer does).

    :param n_steps: n of the n-step return (1: plain one-step transitions)
    :param gamma: discount of the return (the algorithm's γ)
    :raises ValueError: ``n_steps`` < 1, ``gamma`` outside [0, 1], or
        ``optimize_memory_usage=True`` (DictReplayBuffer has no such mode)
    """

    def __init__(self, *args: Any, n_steps: int = 3, gamma: float = 0.99, **kwargs: Any) -> None:
        if isinstance(n_steps, bool) or not isinstance(n_steps, int | np.integer) or n_steps < 1:
            raise ValueError(f"n_steps must be an int >= 1, got {n_steps!r}")
        if not 0.0 <= float(gamma) <= 1.0:
            raise ValueError(f"gamma must be in [0, 1], got {gamma!r}")
        super().__init__(*args, **kwargs)
        self.n_steps = int(n_steps)
        self.gamma = float(gamma)

    def _get_samples(self, batch_inds: np.ndarray, env: Any = None) -> DictReplayBufferSamples:
        env_inds = np.random.randint(0, high=self.n_envs, size=(len(batch_inds),))
        ends = self.dones.astype(bool) | self.timeouts.astype(bool)
        returns, last, discounts = nstep_window(
            self.rewards,
            ends,
            batch_inds,
            env_inds,
            self.n_steps,
            self.gamma,
            (self.pos - 1) % self.buffer_size,
            self.buffer_size,
            None if env is None else (lambda r: self._normalize_reward(r, env)),
        )
        obs = self._normalize_obs(
            {k: o[batch_inds, env_inds] for k, o in self.observations.items()}, env
        )
        next_obs = self._normalize_obs(
            {k: o[last, env_inds] for k, o in self.next_observations.items()}, env
        )
        # a truncated window's end bootstraps; only a real termination masks the value out
        dones = self.dones[last, env_inds] * (1.0 - self.timeouts[last, env_inds])
        return DictReplayBufferSamples(
            observations={k: self.to_torch(o) for k, o in obs.items()},
            actions=self.to_torch(self.actions[batch_inds, env_inds]),
            next_observations={k: self.to_torch(o) for k, o in next_obs.items()},
            dones=self.to_torch(dones.reshape(-1, 1)),
            rewards=self.to_torch(returns.reshape(-1, 1)),
            discounts=self.to_torch(discounts.reshape(-1, 1)),
        )
