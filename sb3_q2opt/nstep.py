"""n-step returns for Dict observations (SB3's ``NStepReplayBuffer`` takes Box ones only), and
on the teacher's episodes only (``n_steps_on="teacher"``, Dict or Box observations).

A sampled transition at t becomes

.. math::

    r_t + \\gamma r_{t+1} + \\dots + \\gamma^{k-1} r_{t+k-1}
        + \\gamma^{k}\\,(1 - d_{t+k-1})\\, V(s_{t+k}),

with k = n, or fewer where the episode ends (terminal or truncated) or the buffer's newest
transition comes first. The train step reads the per-sample discount γ^k from the batch's
``discounts`` (as with SB3's buffer); the Bellman target is otherwise unchanged.

With ``n_steps_on="teacher"`` only transitions added with ``infos[i]["teacher"] = True`` (the
exploration policy's steps, as :class:`~sb3_q2opt.Q2Opt` marks them, or a dataset filled with
``teacher=True``) take n-step returns; every other transition keeps the one-step target
(k = 1). An n-step return is an on-policy estimate: on a fixed teacher's episodes it carries the
outcome of a close back to the views before it in one update (the view-ranking probe of
docs/results.md 1j: within-scene AUC 0.72 at 1000 gradient steps against 0.47 one-step), while
on the agent's own ε-greedy episodes it mixes the value of an action with the exploration after
it (1j: 3-step returns on all transitions made the policy close in mid-air). DQfD (Hester et al.
2018, "Deep Q-learning from Demonstrations") likewise adds n-step returns for demonstrations.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from stable_baselines3.common.buffers import DictReplayBuffer, ReplayBuffer
from stable_baselines3.common.type_aliases import DictReplayBufferSamples, ReplayBufferSamples

__all__ = [
    "N_STEPS_ON",
    "NStepBoxReplayBuffer",
    "NStepDictReplayBuffer",
    "check_n_steps_on",
    "nstep_window",
]

#: Which transitions take n-step returns: every one, or the teacher's (exploration policy's) only.
N_STEPS_ON = ("all", "teacher")


def check_n_steps_on(value: Any) -> str:
    """Validate an ``n_steps_on`` setting ("all" or "teacher")."""
    if value not in N_STEPS_ON:
        raise ValueError(
            f"n_steps_on must be one of {', '.join(map(repr, N_STEPS_ON))}, got {value!r}"
        )
    return str(value)


#: Which rows ``switch_share`` draws: every switch of a watched dimension; per episode the
#: last step at which one turns on (the decisive close); or per episode its second-to-last
#: transition, whatever its action (the one whose target bootstraps from the last state's
#: value: one TD backup from the outcome; any env, no binary dimension needed). The last two
#: are marked when the episode ends.
SWITCH_ROWS = ("all", "last_on", "before_end")


def check_switch_rows(value: Any) -> str:
    """Validate a ``switch_rows`` setting ("all", "last_on" or "before_end")."""
    if value not in SWITCH_ROWS:
        raise ValueError(f"switch_rows must be one of {SWITCH_ROWS}, got {value!r}")
    return str(value)


def check_switch(
    share: Any, dims: Any, action_dim: int, rows: str = "all"
) -> tuple[float, tuple[int, ...]]:
    """Validate ``switch_share`` (in [0, 1)) and ``switch_dims`` (action indices); a share > 0
    needs at least one dimension unless ``rows`` is "before_end" (which watches none)."""
    if isinstance(share, bool) or not isinstance(share, int | float) or not 0.0 <= share < 1.0:
        raise ValueError(f"switch_share must be a number in [0, 1), got {share!r}")
    try:
        out = tuple(int(d) for d in dims)
    except TypeError:
        raise ValueError(f"switch_dims must be action indices, got {dims!r}") from None
    if any(not 0 <= d < action_dim for d in out):
        raise ValueError(f"switch_dims {out} outside the action's {action_dim} dimensions")
    if share > 0.0 and not out and rows != "before_end":
        raise ValueError("switch_share > 0 needs switch_dims (the env has no binary action dims)")
    return float(share), out


def nstep_window(
    rewards: np.ndarray,
    ends: np.ndarray,
    start: np.ndarray,
    env: np.ndarray,
    n: int | np.ndarray,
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
    :param n: window length, or each sample's (B,) (1: the one-step transition)
    :param gamma: discount
    :param newest: row of the newest transition (windows never run past it)
    :param size: buffer rows
    :param normalize: applied to the gathered (B, n) rewards first (VecNormalize), if given
    :return: the discounted reward sums (B,), the window's last rows (B,), the bootstrap
        discounts γ^k (B,)
    """
    per_sample = np.broadcast_to(np.asarray(n, dtype=np.int64), start.shape)
    offsets = np.arange(int(per_sample.max(initial=1)))
    rows = (start[:, None] + offsets[None, :]) % size  # (B, n)
    # a window stops at an episode end, at the newest row, or after its own n rows
    stop = (
        ends[rows, env[:, None]] | (rows == newest) | (offsets[None, :] == per_sample[:, None] - 1)
    )
    length = stop.argmax(axis=1) + 1  # the first row where it stops (inclusive): k in 1..n
    inside = offsets[None, :] < length[:, None]
    seq = rewards[rows, env[:, None]]
    if normalize is not None:
        seq = normalize(seq)
    returns = (seq * gamma**offsets * inside).sum(axis=1)
    last = (start + length - 1) % size
    return returns.astype(np.float32), last, (gamma**length).astype(np.float32)


class _NStepReturns:
    """What the n-step buffers share: the settings, the teacher marks and the windows."""

    def _setup_nstep(
        self,
        n_steps: Any,
        gamma: Any,
        n_steps_on: Any,
        switch_dims: Any = (),
        switch_share: Any = 0.0,
        switch_rows: Any = "all",
    ) -> None:
        if isinstance(n_steps, bool) or not isinstance(n_steps, int | np.integer) or n_steps < 1:
            raise ValueError(f"n_steps must be an int >= 1, got {n_steps!r}")
        if not 0.0 <= float(gamma) <= 1.0:
            raise ValueError(f"gamma must be in [0, 1], got {gamma!r}")
        self.n_steps = int(n_steps)
        self.gamma = float(gamma)
        self.n_steps_on = check_n_steps_on(n_steps_on)
        self.switch_rows = check_switch_rows(switch_rows)
        self.switch_share, self.switch_dims = check_switch(
            switch_share, switch_dims, int(np.prod(self.action_space.shape)), self.switch_rows
        )
        # "last_on": each env's row where a watched dimension last turned on in this episode
        self._last_on = np.full(self.n_envs, -1, dtype=np.int64)
        # per row and env: added as the teacher's step (n-step return) or not (one-step)
        self.teacher = np.zeros((self.buffer_size, self.n_envs), dtype=bool)
        # per row and env: a binary action dimension switched there (sampled with switch_share)
        self.switch = np.zeros((self.buffer_size, self.n_envs), dtype=bool)
        # each env's binary dimensions at its last step (all off when an episode starts)
        self._binary_on = np.zeros((self.n_envs, len(self.switch_dims)), dtype=bool)

    def _marks(self) -> np.ndarray:
        if "teacher" not in vars(self):  # a buffer pickled before the marks: all the agent's
            self.teacher = np.zeros((self.buffer_size, self.n_envs), dtype=bool)
        return self.teacher

    def add(self, obs: Any, next_obs: Any, action: Any, reward: Any, done: Any, infos: Any) -> None:
        self._marks()[self.pos] = [bool(info.get("teacher", False)) for info in infos]
        dims = list(getattr(self, "switch_dims", ()))
        rows = getattr(self, "switch_rows", "all")
        ended = np.asarray(done, dtype=bool).reshape(-1)
        if rows == "before_end":  # mark the episode's step before this one when it ends
            self.switch[self.pos] = False
            if self.full or self.pos > 0:  # the row before, unless it ended an episode
                prev = (self.pos - 1) % self.buffer_size
                self.switch[prev, ended & ~self.dones[prev].astype(bool)] = True
        elif dims:
            on = np.asarray(action).reshape(self.n_envs, -1)[:, dims] > 0
            if rows == "all":
                self.switch[self.pos] = (on != self._binary_on).any(axis=1)
            else:  # mark the episode's last turn-on when it ends
                self.switch[self.pos] = False
                turned_on = (on & ~self._binary_on).any(axis=1)
                last = np.where(turned_on, self.pos, self._last_on)
                for e in np.flatnonzero(ended & (last >= 0)):
                    self.switch[last[e], e] = True
                self._last_on = np.where(ended, -1, last)
            self._binary_on = on & ~ended.reshape(-1, 1)
        super().add(obs, next_obs, action, reward, done, infos)  # type: ignore[misc]

    def sample(self, batch_size: int, env: Any = None) -> Any:
        """A batch: ``switch_share`` of it (binomially) from the marked rows (``switch_rows``),
        the rest uniform over the filled rows."""
        upper = self.buffer_size if self.full else self.pos
        rows = np.random.randint(0, upper, size=batch_size)
        env_inds = np.random.randint(0, high=self.n_envs, size=batch_size)
        if getattr(self, "switch_share", 0.0) > 0.0:
            flagged = np.flatnonzero(self.switch[:upper].ravel())
            k = np.random.binomial(batch_size, self.switch_share) if len(flagged) else 0
            if k:
                rows[:k], env_inds[:k] = np.divmod(
                    flagged[np.random.randint(len(flagged), size=k)], self.n_envs
                )
        return self._samples_at(rows, env_inds, env)

    def _get_samples(self, batch_inds: np.ndarray, env: Any = None) -> Any:
        env_inds = np.random.randint(0, high=self.n_envs, size=(len(batch_inds),))
        return self._samples_at(batch_inds, env_inds, env)

    def _window(
        self, batch_inds: np.ndarray, env_inds: np.ndarray, env: Any
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(returns, last rows, bootstrap discounts γ^k, dones at the last rows) of the samples."""
        n: int | np.ndarray = self.n_steps
        if getattr(self, "n_steps_on", "all") == "teacher":
            n = np.where(self._marks()[batch_inds, env_inds], self.n_steps, 1)
        returns, last, discounts = nstep_window(
            self.rewards,
            self.dones.astype(bool) | self.timeouts.astype(bool),
            batch_inds,
            env_inds,
            n,
            self.gamma,
            (self.pos - 1) % self.buffer_size,
            self.buffer_size,
            None if env is None else (lambda r: self._normalize_reward(r, env)),
        )
        # a truncated window's end bootstraps; only a real termination masks the value out
        dones = self.dones[last, env_inds] * (1.0 - self.timeouts[last, env_inds])
        return returns, last, discounts, dones


class NStepDictReplayBuffer(_NStepReturns, DictReplayBuffer):
    """
    SB3's ``DictReplayBuffer`` that samples n-step returns (each frame still stored once per
    transition, as DictReplayBuffer does).

    :param n_steps: n of the n-step return (1: plain one-step transitions)
    :param gamma: discount of the return (the algorithm's γ)
    :param n_steps_on: "all" (every transition) or "teacher" (only those added with
        ``infos[i]["teacher"]``; one-step returns elsewhere)
    :param switch_dims: binary action dimensions (on where > 0, off at an episode's start)
        whose switches mark a transition
    :param switch_share: expected share of each batch drawn from the marked transitions
        (0: uniform sampling)
    :param switch_rows: which transitions are marked: "all" (every switch of a watched
        dimension), "last_on" (per episode, the last step at which one turns on: the close
        the outcome followed) or "before_end" (per episode, its second-to-last transition,
        whatever its action; no ``switch_dims`` needed); the last two marked when the episode
        ends
    :raises ValueError: ``n_steps`` < 1, ``gamma`` outside [0, 1], a bad ``n_steps_on`` or
        switch setting, or
        ``optimize_memory_usage=True`` (DictReplayBuffer has no such mode)
    """

    def __init__(
        self,
        *args: Any,
        n_steps: int = 3,
        gamma: float = 0.99,
        n_steps_on: str = "all",
        switch_dims: tuple[int, ...] = (),
        switch_share: float = 0.0,
        switch_rows: str = "all",
        **kwargs: Any,
    ) -> None:
        check_n_steps_on(n_steps_on)
        super().__init__(*args, **kwargs)
        self._setup_nstep(n_steps, gamma, n_steps_on, switch_dims, switch_share, switch_rows)

    def _samples_at(
        self, batch_inds: np.ndarray, env_inds: np.ndarray, env: Any = None
    ) -> DictReplayBufferSamples:
        returns, last, discounts, dones = self._window(batch_inds, env_inds, env)
        obs = self._normalize_obs(
            {k: o[batch_inds, env_inds] for k, o in self.observations.items()}, env
        )
        next_obs = self._normalize_obs(
            {k: o[last, env_inds] for k, o in self.next_observations.items()}, env
        )
        return DictReplayBufferSamples(
            observations={k: self.to_torch(o) for k, o in obs.items()},
            actions=self.to_torch(self.actions[batch_inds, env_inds]),
            next_observations={k: self.to_torch(o) for k, o in next_obs.items()},
            dones=self.to_torch(dones.reshape(-1, 1)),
            rewards=self.to_torch(returns.reshape(-1, 1)),
            discounts=self.to_torch(discounts.reshape(-1, 1)),
        )


class NStepBoxReplayBuffer(_NStepReturns, ReplayBuffer):
    """
    SB3's ``ReplayBuffer`` (Box observations) with the n-step returns of
    :class:`NStepDictReplayBuffer`, for ``n_steps_on="teacher"``, which SB3's
    ``NStepReplayBuffer`` has no notion of (with "all" the two sample the same windows).

    :param n_steps: n of the n-step return
    :param gamma: discount of the return
    :param n_steps_on: "all" or "teacher"
    :param switch_dims: as :class:`NStepDictReplayBuffer`
    :param switch_share: as :class:`NStepDictReplayBuffer`
    :param switch_rows: as :class:`NStepDictReplayBuffer`
    :raises ValueError: as :class:`NStepDictReplayBuffer`, or ``optimize_memory_usage=True``
        (next observations are read from the window's last row)
    """

    def __init__(
        self,
        *args: Any,
        n_steps: int = 3,
        gamma: float = 0.99,
        n_steps_on: str = "all",
        switch_dims: tuple[int, ...] = (),
        switch_share: float = 0.0,
        switch_rows: str = "all",
        **kwargs: Any,
    ) -> None:
        check_n_steps_on(n_steps_on)
        if kwargs.get("optimize_memory_usage"):
            raise ValueError(
                "NStepBoxReplayBuffer stores next observations per transition: "
                "pass optimize_memory_usage=False"
            )
        super().__init__(*args, **kwargs)
        self._setup_nstep(n_steps, gamma, n_steps_on, switch_dims, switch_share, switch_rows)

    def _samples_at(
        self, batch_inds: np.ndarray, env_inds: np.ndarray, env: Any = None
    ) -> ReplayBufferSamples:
        returns, last, discounts, dones = self._window(batch_inds, env_inds, env)
        obs = self._normalize_obs(self.observations[batch_inds, env_inds], env)
        next_obs = self._normalize_obs(self.next_observations[last, env_inds], env)
        return ReplayBufferSamples(
            observations=self.to_torch(obs),
            actions=self.to_torch(self.actions[batch_inds, env_inds]),
            next_observations=self.to_torch(next_obs),
            dones=self.to_torch(dones.reshape(-1, 1)),
            rewards=self.to_torch(returns.reshape(-1, 1)),
            discounts=self.to_torch(discounts.reshape(-1, 1)),
        )
