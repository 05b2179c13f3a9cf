"""The one episode loop: run a predictor on a Gymnasium env for N episodes, a record per episode.

Used by evaluation (``q2opt train/eval``), dataset collection, the benchmarks and the examples.
A *predictor* is anything with SB3's ``predict(obs, state, episode_start, deterministic)``: a
``Q2Opt`` model, any SB3 model, or an env's own controller (see :mod:`sb3_q2opt.protocol`);
``None`` acts with uniform random actions from the env's action space.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

from sb3_q2opt.protocol import binary_action_dims

__all__ = [
    "Episode",
    "check_binary_probs",
    "random_action_fn",
    "run_episodes",
    "stack_observations",
]


@dataclass
class Episode:
    """One finished episode.

    :param actions: (T, ...) the actions sent to ``env.step``
    :param rewards: (T,) float64
    :param terminations: (T,) bool
    :param truncations: (T,) bool
    :param infos: T + 1 info dicts: the reset's, then each step's
    :param seed: the reset seed (None: unseeded)
    :param observations: T + 1 observations (the reset's first), or None when not recorded
    """

    actions: np.ndarray
    rewards: np.ndarray
    terminations: np.ndarray
    truncations: np.ndarray
    infos: list[dict[str, Any]]
    seed: int | None = None
    observations: list[Any] | None = field(default=None, repr=False)

    def __len__(self) -> int:
        return len(self.rewards)

    @property
    def total_reward(self) -> float:
        """The undiscounted return."""
        return float(np.sum(self.rewards))

    @property
    def success(self) -> bool | None:
        """``info["is_success"]`` of the last step; None when the env never reports it."""
        last = self.infos[-1]
        return bool(last["is_success"]) if "is_success" in last else None


def stack_observations(frames: list[Any]) -> np.ndarray | dict[str, np.ndarray]:
    """Stack T observations into (T, ...) arrays (one per key for Dict observations).

    :param frames: observations, all of one structure
    """
    if isinstance(frames[0], Mapping):
        return {k: np.stack([np.asarray(f[k]) for f in frames]) for k in frames[0]}
    return np.stack([np.asarray(f) for f in frames])


def _check_count(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 0:
        raise ValueError(f"{name} must be an int >= 0, got {value!r}")
    return int(value)


def check_binary_probs(probs: Any, dims: Sequence[int] | None) -> np.ndarray | None:
    """``probs`` as one probability per binary dimension in ``dims`` (None stays None; with
    ``dims=None``, not yet known, only the values are checked).

    :raises ValueError: a value outside [0, 1], or neither one value nor one per dimension
    """
    if probs is None:
        return None
    try:
        p = np.atleast_1d(np.asarray(probs, dtype=np.float64))
    except (TypeError, ValueError):
        p = np.full(1, np.nan)
    if p.ndim != 1 or not np.all((p >= 0.0) & (p <= 1.0)):
        raise ValueError(f"random_binary_probs must be numbers in [0, 1], got {probs!r}")
    if dims is None:
        return p
    if len(p) not in (1, len(dims)):
        raise ValueError(
            f"random_binary_probs has {len(p)} values but the env has {len(dims)} binary "
            f"action dimensions {tuple(dims)}"
        )
    return np.broadcast_to(p, (len(dims),)).copy()


def random_action_fn(
    env: gym.Env, probs: Any, rng: np.random.Generator
) -> Callable[[], np.ndarray]:
    """A draw of one random action: ``env.action_space.sample()``, its binary dimensions on
    with ``probs`` (from ``rng``) where given.

    :raises ValueError: ``probs`` given for an env without binary dimensions in a Box action
        space, or not as :func:`check_binary_probs` wants
    """
    dims = list(binary_action_dims(env))
    p = check_binary_probs(probs, dims)
    space = env.action_space
    if p is None:
        return space.sample
    if not (dims and isinstance(space, gym.spaces.Box)):
        raise ValueError(
            f"random_binary_probs={probs!r} but the env has no binary_action_dims in a Box "
            f"action space (action space {space}, binary_action_dims {tuple(dims)})"
        )

    def draw() -> np.ndarray:
        action = np.array(space.sample())
        on = rng.random(len(dims)) < p
        action[dims] = np.where(on, space.high[dims], space.low[dims])
        return action

    return draw


def run_episodes(
    env: gym.Env,
    policy: Any,
    episodes: int = 1,
    *,
    seeds: Iterable[int | None] | None = None,
    reset_options: Mapping[str, Any] | None = None,
    deterministic: bool = True,
    epsilon: float = 0.0,
    rng: np.random.Generator | None = None,
    random_binary_probs: Sequence[float] | None = None,
    record_observations: bool = False,
    on_episode: Callable[[Episode], None] | None = None,
) -> list[Episode]:
    """
    Run ``policy`` on ``env`` for ``episodes`` episodes, each from ``env.reset`` to termination
    or truncation.

    :param env: a single Gymnasium env (not a VecEnv: its automatic resets hide episode ends)
    :param policy: a predictor (SB3's ``predict``) or None for uniform random actions
    :param episodes: number of episodes
    :param seeds: reset seed of each episode (None: only the first reset is unseeded, as
        Gymnasium continues its RNG); must hold at least ``episodes`` values
    :param reset_options: ``options`` of every ``env.reset``
    :param deterministic: passed to ``policy.predict``
    :param epsilon: probability of replacing each action by ``env.action_space.sample()``
    :param rng: random source of the epsilon draws (default: a fresh ``default_rng(0)``)
    :param random_binary_probs: in random actions (``policy=None`` and the ε draws), the
        probability that each of the env's binary action dimensions (its ``binary_action_dims``,
        :mod:`sb3_q2opt.protocol`) is on (at its upper bound, else its lower), one value per
        dimension or one for all, drawn from ``rng``; None: ``env.action_space.sample()`` as it is
        (BinGrasp's terminate then comes with probability 0.5)
    :param record_observations: keep every observation in :attr:`Episode.observations`
    :param on_episode: called with each finished episode (e.g. a progress bar's update)
    :return: the episodes, in order
    :raises ValueError: a VecEnv, a negative count, an epsilon outside [0, 1], too few seeds,
        a policy without ``predict``, or ``random_binary_probs`` that
        :func:`random_action_fn` refuses
    """
    if hasattr(env, "num_envs") and hasattr(env, "env_method"):
        raise ValueError("run_episodes needs a single gymnasium.Env, not a VecEnv")
    episodes = _check_count("episodes", episodes)
    if not 0.0 <= float(epsilon) <= 1.0:
        raise ValueError(f"epsilon must be in [0, 1], got {epsilon!r}")
    if policy is not None and not callable(getattr(policy, "predict", None)):
        raise ValueError(f"policy must have SB3's predict() or be None, got {policy!r}")
    seed_list = [None] * episodes if seeds is None else list(seeds)[:episodes]
    if len(seed_list) < episodes:
        raise ValueError(f"{episodes} episodes need {episodes} seeds, got {len(seed_list)}")
    rng = np.random.default_rng(0) if rng is None else rng
    random_action = random_action_fn(env, random_binary_probs, rng)
    out: list[Episode] = []
    for seed in seed_list:
        obs, info = env.reset(
            seed=seed, options=None if reset_options is None else dict(reset_options)
        )
        frames = [obs] if record_observations else None
        actions, rewards, terms, truncs, infos = [], [], [], [], [info]
        state, start = None, np.ones(1, dtype=bool)
        while True:
            if policy is None:
                action = random_action()
            else:
                action, state = policy.predict(
                    obs, state=state, episode_start=start, deterministic=deterministic
                )
                start = np.zeros(1, dtype=bool)
            # ε-greedy: a uniformly random action with probability ε (the paper's 0.2)
            if epsilon > 0.0 and rng.random() < epsilon:
                action = random_action()
            action = np.asarray(action, dtype=getattr(env.action_space, "dtype", None))
            obs, reward, terminated, truncated, info = env.step(action)
            if frames is not None:
                frames.append(obs)
            actions.append(action)
            rewards.append(float(reward))
            terms.append(bool(terminated))
            truncs.append(bool(truncated))
            infos.append(info)
            if terminated or truncated:
                break
        episode = Episode(
            actions=np.stack(actions),
            rewards=np.asarray(rewards, dtype=np.float64),
            terminations=np.asarray(terms, dtype=bool),
            truncations=np.asarray(truncs, dtype=bool),
            infos=infos,
            seed=seed,
            observations=frames,
        )
        out.append(episode)
        if on_episode is not None:
            on_episode(episode)
    return out
