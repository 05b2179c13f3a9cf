"""The paper's scripted exploration policy for BinGrasp.

Q2-Opt (Experimental Setup): "The scripted policy is lowering the end effector at a random
position at the level of the bin and attempts to grasp."
"""

from __future__ import annotations

from typing import Any

import numpy as np

#: Columns of the per-env plan kept in ``state``: target x, y, z, yaw; the expected TCP x, y, z,
#: yaw (open loop: where the commanded motions should have taken it); closed (0/1); steps taken.
_PLAN_COLS = 10


class ScriptedGraspPolicy:
    """Open-loop grasp at a random spot: move over it while descending, close, terminate.

    Each episode draws a target uniformly over the reachable floor of the bin (x, y in the
    workspace shrunk by ``margin``), a random gripper yaw in [-π/2, π/2) and a grasp height
    ``grasp_height`` above the bin floor. It then moves (full-speed, all axes at once) from the
    gripper's start pose to the target, closes the gripper, and terminates (the env lifts).
    It is open-loop: the plan (in ``state``) assumes every commanded motion completes.

    SB3-compatible ``predict``: works on one observation or a batch from a VecEnv (the number of
    envs is read from the observation); the plan is (re)drawn for an env where ``episode_start``
    is True or when ``state`` is None.

    Args:
        env: a :class:`~grasp_gym.envs.bin_grasp.BinGraspEnv`, any wrapper of one, or a VecEnv
            of them (its settings — step sizes, workspace, start pose — shape the plan).
        seed: seed of the policy's own random generator.
        margin: distance kept from the workspace's x/y border (m).
        grasp_height: TCP height above the bin floor at which it closes (m).

    Raises:
        ValueError: ``env`` is not (a wrapper or VecEnv of) a BinGrasp env.
    """

    def __init__(
        self, env: Any, seed: int | None = None, margin: float = 0.02, grasp_height: float = 0.005
    ) -> None:
        base = _bin_grasp_env(env)
        from grasp_gym.envs.bin_grasp import BIN_FLOOR_Z, HOME_TCP

        cfg = base["robot_config"]
        self.max_translation = float(cfg.max_translation)
        self.max_rotation = float(cfg.max_rotation)
        self.low = np.asarray(cfg.workspace_low, dtype=np.float64)
        self.high = np.asarray(cfg.workspace_high, dtype=np.float64)
        self.home = np.array([*HOME_TCP, 0.0])
        self.grasp_z = max(BIN_FLOOR_Z + float(grasp_height), self.low[2])
        self.margin = float(margin)
        self.max_steps = int(base["max_steps"])
        self.obs_mode = base["obs_mode"]
        self.rng = np.random.default_rng(seed)

    # ------------------------------------------------------------------ SB3 API
    def predict(
        self,
        observation: Any,
        state: np.ndarray | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Next action(s) and the updated plan.

        :param observation: one observation or a batch of them.
        :param state: the plans returned by the previous call, or None.
        :param episode_start: per env, whether its episode just started.
        :param deterministic: unused (the plan is drawn at the episode start).
        :return: actions ``(n_envs, 6)`` (``(6,)`` for an unbatched observation) and the plans.
        """
        n, batched = self._batch_size(observation)
        if state is None or np.asarray(state).shape != (n, _PLAN_COLS):
            plans = np.stack([self._new_plan() for _ in range(n)])
        else:
            plans = np.array(state, dtype=np.float64, copy=True)
            if episode_start is not None:
                starts = np.asarray(episode_start, dtype=bool).reshape(-1)
                for i in np.flatnonzero(starts):
                    plans[i] = self._new_plan()
        actions = np.stack([self._act(plans[i]) for i in range(n)]).astype(np.float32)
        return (actions if batched else actions[0]), plans

    # ------------------------------------------------------------------ internals
    def _batch_size(self, observation: Any) -> tuple[int, bool]:
        image = observation["image"] if isinstance(observation, dict) else observation
        image = np.asarray(image)
        if image.ndim == 4:
            return int(image.shape[0]), True
        if image.ndim == 3:
            return 1, False
        raise ValueError(f"expected an image observation (H, W, 3) or a batch, got {image.shape}")

    def _new_plan(self) -> np.ndarray:
        lo, hi = self.low[:2] + self.margin, self.high[:2] - self.margin
        xy = self.rng.uniform(lo, hi)
        yaw = self.rng.uniform(-np.pi / 2, np.pi / 2)
        return np.array([*xy, self.grasp_z, yaw, *self.home, 0.0, 0.0])

    def _act(self, plan: np.ndarray) -> np.ndarray:
        target, expected = plan[:4], plan[4:8]
        scale = np.array([self.max_translation] * 3 + [self.max_rotation])
        steps_left = self.max_steps - int(plan[9])
        action = np.zeros(6)
        action[5] = -1.0  # binary dimensions as -1 / +1 (CEM's encoding): do not terminate
        remaining = target - expected
        if plan[8] == 0 and np.any(np.abs(remaining) > 1e-6) and steps_left > 2:
            move = np.clip(remaining / scale, -1.0, 1.0)
            action[:4] = move
            action[4] = -1.0  # open while approaching
            plan[4:8] = expected + move * scale
        elif plan[8] == 0 and steps_left > 1:
            action[4] = 1.0  # close in place
            plan[8] = 1.0
        else:
            action[4] = 1.0
            action[5] = 1.0  # terminate, still closed: the env lifts and checks
        plan[9] += 1
        return action


def _bin_grasp_env(env: Any) -> dict[str, Any]:
    """Settings of the BinGrasp env behind ``env`` (env, wrapper or VecEnv), else ValueError."""
    from grasp_gym.envs.bin_grasp import BinGraspEnv

    names = ("robot_config", "max_steps", "obs_mode")
    unwrapped = getattr(env, "unwrapped", None)
    if isinstance(unwrapped, BinGraspEnv):
        return {k: getattr(unwrapped, k) for k in names}
    if hasattr(env, "get_attr") and hasattr(env, "num_envs"):  # an SB3 VecEnv
        from grasp_gym.envs.robot import RobotConfig

        try:
            values = {k: env.get_attr(k, indices=[0])[0] for k in names}
        except Exception:  # noqa: BLE001 - a missing attribute means "not a BinGrasp VecEnv"
            values = None
        if values is not None and isinstance(values["robot_config"], RobotConfig):
            return values
    raise ValueError(
        f"ScriptedGraspPolicy requires a BinGrasp env (BinGraspEnv, a wrapper of one, or a "
        f"VecEnv of them), got {type(env).__name__}"
    )


__all__ = ["ScriptedGraspPolicy"]
