"""grasp_gym: the Q2-Opt paper's simulated bin-grasping MDP as Gymnasium environments.

``import grasp_gym`` registers every id in :data:`ENV_IDS` (``BinGrasp-v1``, and ``BinGrasp-v0``
for models and results made with the first release); ``gym.make("grasp_gym:BinGrasp-v1")``
imports the package itself (Gymnasium 1.x has no entry-point plugins).
"""

from __future__ import annotations

import gymnasium as gym

__version__ = "0.1.0"

ENV_IDS: list[str] = []

for _name, _kwargs in [("BinGrasp-v0", {"version": 0}), ("BinGrasp-v1", {"version": 1})]:
    if _name not in gym.registry:
        gym.register(
            id=_name,
            entry_point="grasp_gym.envs.bin_grasp:BinGraspEnv",
            kwargs=_kwargs,
            # The episode limit (20 steps) lives inside the env: the step limit ends the episode
            # with the lift-and-check, so it is a termination, not a TimeLimit truncation.
        )
    ENV_IDS.append(_name)


def __getattr__(name: str):
    # Lazy public names so that ``import grasp_gym`` stays light (no pybullet until an env exists).
    if name == "BinGraspEnv":
        from grasp_gym.envs.bin_grasp import BinGraspEnv

        return BinGraspEnv
    if name in ("ScriptedGraspPolicy", "OracleGraspPolicy"):
        from grasp_gym import policies

        return getattr(policies, name)
    if name in ("evaluate_without_replacement", "WithoutReplacementResult"):
        from grasp_gym import evaluation

        return getattr(evaluation, name)
    raise AttributeError(f"module 'grasp_gym' has no attribute {name!r}")


__all__ = [
    "ENV_IDS",
    "BinGraspEnv",
    "ScriptedGraspPolicy",
    "OracleGraspPolicy",
    "evaluate_without_replacement",
    "WithoutReplacementResult",
]
