"""Grasping without replacement: the paper's real-robot evaluation protocol, in simulation.

Q2-Opt (Experimental Setup): "we attempt 6 consecutive grasps from a bin containing 6 objects
without replacement, repeated across 5 rounds". Each round fills the bin with ``objects`` fresh
objects (``reset(options={"num_objects": objects})``); each later attempt keeps what is left
(``reset(options={"keep_objects": True})``), so an object grasped (lifted out) leaves the bin.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from grasp_gym.envs.bin_grasp import BinGraspEnv


@dataclass(frozen=True)
class WithoutReplacementResult:
    """Outcome of :func:`evaluate_without_replacement`.

    :param successes: (rounds, attempts) bool array, True where the attempt lifted an object.
    :param objects_left: (rounds, attempts) int array, objects in the bin at the start of each
        attempt.
    """

    successes: np.ndarray
    objects_left: np.ndarray

    @property
    def success_rate(self) -> float:
        """Fraction of successful attempts over all rounds."""
        return float(np.mean(self.successes))

    @property
    def attempts(self) -> int:
        """Total number of grasp attempts."""
        return int(self.successes.size)


def evaluate_without_replacement(
    policy: Any,
    env: Any,
    objects: int = 6,
    attempts: int = 6,
    rounds: int = 5,
    seed: int | None = None,
    deterministic: bool = True,
) -> WithoutReplacementResult:
    """Attempt ``attempts`` grasps per round from a bin of ``objects``, without replacement.

    :param policy: anything with SB3's ``predict(obs, state, episode_start, deterministic)`` (a
        trained model, :class:`~grasp_gym.policies.ScriptedGraspPolicy`).
    :param env: a BinGrasp Gymnasium env (or a wrapper of one); not a VecEnv, whose automatic resets
        would refill the bin.
    :param objects: objects in the bin at the start of each round.
    :param attempts: grasp attempts (episodes) per round.
    :param rounds: rounds, each with a fresh bin.
    :param seed: seed of the first round's reset (each round r uses ``seed + r``); None: unseeded.
    :param deterministic: passed to ``policy.predict``.
    :return: The per-attempt successes and object counts.
    :raises ValueError: a count below 1, or ``env`` is a VecEnv or not a BinGrasp env.
    """
    for name, value in (("objects", objects), ("attempts", attempts), ("rounds", rounds)):
        if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
            raise ValueError(f"{name} must be an int >= 1, got {value!r}")
    if hasattr(env, "num_envs"):
        raise ValueError(
            "evaluate_without_replacement needs a single env, not a VecEnv (its automatic resets "
            "would refill the bin)"
        )
    if not isinstance(getattr(env, "unwrapped", None), BinGraspEnv):
        raise ValueError(
            f"evaluate_without_replacement requires a BinGrasp env, got {type(env).__name__}"
        )
    successes = np.zeros((rounds, attempts), dtype=bool)
    left = np.zeros((rounds, attempts), dtype=np.int64)
    for r in range(rounds):
        for k in range(attempts):
            if k == 0:
                options: dict[str, Any] = {"num_objects": int(objects)}
                obs, info = env.reset(seed=None if seed is None else seed + r, options=options)
            else:
                obs, info = env.reset(options={"keep_objects": True})
            left[r, k] = info["num_objects"]
            state, start = None, np.array([True])
            while True:
                action, state = policy.predict(
                    obs, state=state, episode_start=start, deterministic=deterministic
                )
                start = np.array([False])
                obs, _, terminated, truncated, info = env.step(action)
                if terminated or truncated:
                    break
            successes[r, k] = bool(info.get("is_success", False))
    return WithoutReplacementResult(successes=successes, objects_left=left)


__all__ = ["WithoutReplacementResult", "evaluate_without_replacement"]
