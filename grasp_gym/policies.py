"""BinGrasp's own controllers: the paper's scripted exploration policy and a privileged oracle.

Q2-Opt (Experimental Setup): "The scripted policy is lowering the end effector at a random
position at the level of the bin and attempts to grasp." :data:`NAMED_POLICIES` is the env's
``named_policies`` table (see :mod:`sb3_q2opt.protocol`).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping
from typing import Any

import numpy as np

from grasp_gym.envs.robot import GantryGripper, RobotConfig
from grasp_gym.envs.scene import BIN_FLOOR_Z, HOME_TCP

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

    :param env: a :class:`~grasp_gym.envs.bin_grasp.BinGraspEnv`, any wrapper of one, or a
        VecEnv of them (its settings — step sizes, workspace, start pose — shape the plan).
    :param seed: seed of the policy's own random generator.
    :param margin: distance kept from the workspace's x/y border (m).
    :param grasp_height: TCP height above the bin floor at which it closes (m).
    :raises ValueError: ``env`` is not (a wrapper or VecEnv of) a BinGrasp env.
    """

    def __init__(
        self, env: Any, seed: int | None = None, margin: float = 0.02, grasp_height: float = 0.005
    ) -> None:
        base = _bin_grasp_settings(env)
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


def _is_vec_env(env: Any) -> bool:
    return hasattr(env, "get_attr") and hasattr(env, "num_envs")


def _bin_grasp_settings(env: Any) -> dict[str, Any]:
    """Settings of the BinGrasp env behind ``env`` (env, wrapper or VecEnv).

    A BinGrasp env is one whose ``robot_config`` is a :class:`~grasp_gym.envs.robot.RobotConfig`.

    :raises ValueError: ``env`` is none of these
    """
    names = ("robot_config", "max_steps", "obs_mode")
    try:
        if _is_vec_env(env):
            values = {k: env.get_attr(k, indices=[0])[0] for k in names}
        else:
            values = {k: getattr(env.unwrapped, k) for k in names}
    except Exception:  # noqa: BLE001 - a missing attribute (in a worker, too): not BinGrasp
        values = {}
    if not isinstance(values.get("robot_config"), RobotConfig):
        raise ValueError(
            f"ScriptedGraspPolicy requires a BinGrasp env (BinGraspEnv, a wrapper of one, or a "
            f"VecEnv of them), got {type(env).__name__}"
        )
    return values


# ---------------------------------------------------------------------------------------------- #
# The privileged near-optimal policy of the paper's batch-RL experiment
# ---------------------------------------------------------------------------------------------- #

#: Columns of the oracle's per-episode state: phase (0 new, 1 approach, 2 descend, 3 closed),
#: chosen object's number (``object_<k>``), gripper yaw (rad), grasp TCP height (m), steps taken.
_ORACLE_COLS = 5
#: Gripper geometry (``assets/gantry_gripper.urdf``), in the palm frame whose x is the closing axis.
_FINGER_REACH = 0.057  # outer face of an open finger from the TCP along x (m)
_FINGER_HALF_WIDTH = 0.0125  # finger half-width along y (m)
_FINGER_LENGTH = 0.06  # fingers span z in [TCP, TCP + 0.06]
_PALM_HALF = (0.065, 0.0175)  # palm half-extent along x, y; it spans z in [TCP + 0.06, TCP + 0.09]
_MAX_GRASP_WIDTH = 0.078  # widest object section the open gripper (9 cm gap) is sent to
_YAWS = np.linspace(-np.pi / 2, np.pi / 2, 36, endpoint=False)


class OracleGraspPolicy:
    """Privileged near-optimal grasping: the paper's "near-optimal policy" for batch RL.

    Unlike :class:`ScriptedGraspPolicy` it reads the true scene from the simulator of the env it
    was given: every object's pose and (for procedural objects) its convex-hull vertices
    (``random_urdfs`` objects: their bounding box). At the first step of an episode it scores
    every (object, gripper yaw) pair, yaw on a 5° grid over [-π/2, π/2):

    * the object's width along the closing axis (x of the palm) must fit the open gripper
      (< 7.8 cm) — the narrowest yaw is preferred;
    * the volumes the open fingers and the palm sweep at the grasp height must not hit another
      object (their bounding boxes in the grasp frame) — a blocked pair is discarded;
    * ties are broken by a small random jitter from the policy's generator (``seed``).

    It then moves closed-loop (from the measured tool pose, re-reading the object's pose every
    step): over the object at full speed while turning to the chosen yaw, down to the grasp
    height (the fingertips 5 mm above the floor, or higher for tall objects so that the palm
    stays clear of the object's top), closes, and terminates (the env lifts and checks). When
    nothing passes the checks it takes the narrowest object anyway.

    SB3-compatible ``predict`` on one env: accepts an unbatched observation or a batch of one;
    the plan lives in ``state`` and is redrawn where ``episode_start`` is True or ``state`` is
    None.

    :param env: a :class:`~grasp_gym.envs.bin_grasp.BinGraspEnv`, any wrapper of one, or a VecEnv
        of one such env in this process (e.g. a 1-env ``DummyVecEnv``): the policy reads the
        env's simulator, so it cannot drive several envs or envs in other processes.
    :param seed: seed of the tie-breaking jitter.
    :param grasp_height: lowest TCP height above the bin floor at which it closes (m).
    :raises ValueError: ``env`` is another VecEnv, or not (a wrapper of) a BinGrasp env.
    """

    def __init__(self, env: Any, seed: int | None = None, grasp_height: float = 0.005) -> None:
        if _is_vec_env(env):
            inner = getattr(env, "envs", None)  # DummyVecEnv (also through VecEnvWrappers)
            if not isinstance(inner, list) or len(inner) != 1:
                raise ValueError(
                    "OracleGraspPolicy reads one simulator: it drives a VecEnv only when that "
                    "holds one env in this process (a 1-env DummyVecEnv); give it a BinGraspEnv "
                    f"or a wrapper of one, got {type(env).__name__} of {env.num_envs} env(s)"
                )
            env = inner[0]
        base = getattr(env, "unwrapped", None)
        if not isinstance(getattr(base, "robot", None), GantryGripper):
            raise ValueError(
                "OracleGraspPolicy requires a BinGrasp env (BinGraspEnv or a wrapper of one), "
                f"got {type(env).__name__}"
            )
        self.env = base
        cfg = base.robot_config
        self.max_translation = float(cfg.max_translation)
        self.max_rotation = float(cfg.max_rotation)
        self.low = np.asarray(cfg.workspace_low, dtype=np.float64)
        self.high = np.asarray(cfg.workspace_high, dtype=np.float64)
        self.grasp_z = max(BIN_FLOOR_Z + float(grasp_height), float(self.low[2]))
        self.max_steps = int(base.max_steps)
        self.rng = np.random.default_rng(seed)

    # ------------------------------------------------------------------ SB3 API
    def predict(
        self,
        observation: Any,
        state: np.ndarray | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Next action and the updated plan.

        :param observation: the env's current observation (unbatched, or a batch of one).
        :param state: the plan returned by the previous call, or None.
        :param episode_start: whether the episode just started (shape ``(1,)`` or a bool).
        :param deterministic: unused (the choice is made from the scene at the episode start).
        :return: the action ``(6,)`` (``(1, 6)`` for a batched observation) and the plan.
        """
        image = observation["image"] if isinstance(observation, dict) else observation
        image = np.asarray(image)
        if image.ndim == 4:
            if image.shape[0] != 1:
                raise ValueError(
                    "OracleGraspPolicy drives one env, got a batch of "
                    f"{image.shape[0]} observations"
                )
            batched = True
        elif image.ndim == 3:
            batched = False
        else:
            raise ValueError(
                f"expected an image observation (H, W, 3) or a batch, got {image.shape}"
            )
        start = episode_start is not None and bool(np.asarray(episode_start).reshape(-1)[0])
        if state is None or np.asarray(state).shape != (1, _ORACLE_COLS) or start:
            plan = np.zeros((1, _ORACLE_COLS))
        else:
            plan = np.array(state, dtype=np.float64, copy=True)
        action = self._act(plan[0]).astype(np.float32)
        return (action[None] if batched else action), plan

    # ------------------------------------------------------------------ scene
    def _scene(self) -> dict[str, np.ndarray]:
        sim = self.env.sim
        return {name: sim.body_vertices(name) for name in self.env.object_names}

    @staticmethod
    def _grasp_frame(points: np.ndarray, yaw: float) -> np.ndarray:
        """Points in a frame whose x is the closing axis at ``yaw`` (z unchanged)."""
        c, s = np.cos(yaw), np.sin(yaw)
        u = points[:, 0] * c + points[:, 1] * s
        v = -points[:, 0] * s + points[:, 1] * c
        return np.stack([u, v, points[:, 2]], axis=1)

    def _grasp_height(self, points: np.ndarray) -> float:
        top = float(points[:, 2].max())
        # The palm (TCP + 0.06 m and up) must stay above the object's top.
        return float(np.clip(max(self.grasp_z, top - _FINGER_LENGTH + 0.01), self.low[2], 0.2))

    def _choose(self) -> tuple[str, float, float] | None:
        """(object name, yaw, grasp height) of the best-scored grasp, or None for an empty bin."""
        scene = self._scene()
        if not scene:
            return None
        best: tuple[float, str, float, float] | None = None
        fallback: tuple[float, str, float, float] | None = None
        for name, pts in scene.items():
            z_grasp = self._grasp_height(pts)
            others = [p for n, p in scene.items() if n != name]
            for yaw in _YAWS:
                local = self._grasp_frame(pts, yaw)
                width = float(np.ptp(local[:, 0]))
                centre = (local[:, :2].min(axis=0) + local[:, :2].max(axis=0)) / 2.0
                jitter = float(self.rng.uniform(0.0, 1e-3))
                score = width + jitter
                if fallback is None or score < fallback[0]:
                    fallback = (score, name, float(yaw), z_grasp)
                if width > _MAX_GRASP_WIDTH:
                    continue
                if any(self._blocks(o, yaw, centre, z_grasp) for o in others):
                    continue
                if best is None or score < best[0]:
                    best = (score, name, float(yaw), z_grasp)
        chosen = best or fallback
        assert chosen is not None
        return chosen[1], chosen[2], chosen[3]

    def _blocks(self, other: np.ndarray, yaw: float, centre: np.ndarray, z_grasp: float) -> bool:
        """Whether another object's box meets the open fingers' or the palm's volume."""
        local = self._grasp_frame(other, yaw)
        lo, hi = local.min(axis=0), local.max(axis=0)
        lo[:2] -= centre
        hi[:2] -= centre
        margin = 0.004
        fingers = (
            np.array([-_FINGER_REACH - margin, -_FINGER_HALF_WIDTH - margin, z_grasp]),
            np.array([_FINGER_REACH + margin, _FINGER_HALF_WIDTH + margin, z_grasp + 0.09]),
        )
        palm = (
            np.array([-_PALM_HALF[0] - margin, -_PALM_HALF[1] - margin, z_grasp + _FINGER_LENGTH]),
            np.array([_PALM_HALF[0] + margin, _PALM_HALF[1] + margin, z_grasp + 0.09]),
        )
        return any(bool(np.all(lo < b_hi) and np.all(hi > b_lo)) for b_lo, b_hi in (fingers, palm))

    # ------------------------------------------------------------------ control
    def _target(self, plan: np.ndarray) -> np.ndarray | None:
        """Current grasp point (x, y) of the chosen object, or None if it is gone."""
        name = f"object_{int(plan[1])}"
        if name not in self.env.object_names:
            return None
        local = self._grasp_frame(self.env.sim.body_vertices(name), plan[2])
        u, v = (local[:, :2].min(axis=0) + local[:, :2].max(axis=0)) / 2.0
        c, s = np.cos(plan[2]), np.sin(plan[2])
        return np.array([u * c - v * s, u * s + v * c])

    def _act(self, plan: np.ndarray) -> np.ndarray:
        steps_left = self.max_steps - int(plan[4])
        plan[4] += 1
        action = np.zeros(6)
        action[4], action[5] = -1.0, -1.0
        if plan[0] == 0:
            choice = self._choose()
            if choice is None:
                action[4] = action[5] = 1.0  # empty bin: nothing to grasp
                return action
            name, yaw, z_grasp = choice
            plan[:4] = (1.0, float(name.rsplit("_", 1)[1]), yaw, z_grasp)
        if plan[0] == 3 or steps_left <= 1:
            action[4] = action[5] = 1.0  # closed (or out of time): terminate, the env lifts
            return action
        tcp = self.env.robot.tcp()
        xy = self._target(plan)
        if xy is None:
            xy = tcp[:2]
        xy = np.clip(xy, self.low[:2], self.high[:2])
        z_grasp = plan[3]
        yaw_err = float(np.angle(np.exp(1j * (plan[2] - tcp[3]))))
        xy_err = xy - tcp[:2]
        aligned = bool(np.all(np.abs(xy_err) < 0.004) and abs(yaw_err) < 0.03)
        if plan[0] == 1 and aligned:
            plan[0] = 2
        # Approach over the object with the fingertips 6 cm above the grasp height, then descend.
        z_goal = z_grasp if plan[0] == 2 else max(z_grasp + 0.06, tcp[2] - self.max_translation)
        dz = z_goal - tcp[2]
        if (plan[0] == 2 and abs(dz) < 0.003) or steps_left <= 2:
            action[4] = 1.0  # in place (or last chance before the step limit): close
            plan[0] = 3
            return action
        move = np.array([*xy_err, dz]) / self.max_translation
        action[:3] = np.clip(move, -1.0, 1.0)
        action[3] = np.clip(yaw_err / self.max_rotation, -1.0, 1.0)
        return action


# ---------------------------------------------------------------------------------------------- #
# The env's named_policies table
# ---------------------------------------------------------------------------------------------- #


class _ReadOnlyMapping(Mapping[str, Any]):
    """A read-only mapping that pickles (``types.MappingProxyType`` does not)."""

    def __init__(self, items: Mapping[str, Any]) -> None:
        self._items = dict(items)

    def __getitem__(self, key: str) -> Any:
        return self._items[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._items)

    def __len__(self) -> int:
        return len(self._items)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self._items!r})"


#: ``BinGraspEnv.named_policies``: the controllers by name, each called as ``factory(env, seed)``
#: (module-level classes, so the table pickles by reference).
NAMED_POLICIES: Mapping[str, Callable[..., Any]] = _ReadOnlyMapping(
    {"scripted": ScriptedGraspPolicy, "oracle": OracleGraspPolicy}
)

__all__ = ["NAMED_POLICIES", "OracleGraspPolicy", "ScriptedGraspPolicy"]
