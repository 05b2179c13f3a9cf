"""Arm + gripper control for BinGrasp: Cartesian tool displacement, yaw, open/close, lift.

The robot is a low-poly 4-DOF Cartesian (gantry) arm with a parallel two-finger gripper
(``grasp_gym/assets/gantry_gripper.urdf``), mounted beside the bin. Its joint values *are* the
tool-centre point (TCP, between the fingertips) in the bin's frame, so a tool displacement needs
no inverse kinematics and the motion is exactly the commanded Cartesian one; every motion is
still simulated (position-controlled joint motors with force and speed limits), so the gripper
pushes objects, is stopped by them, and reports contact forces.

It replaces PyBullet's Kuka iiwa + gripper (``kuka_with_gripper2.sdf``), whose weak, under-actuated
fingers drop most objects and whose IK and high-poly meshes dominate the step time.
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources

import numpy as np

from grasp_gym.sim import Sim

ROBOT_NAME = "robot"
ASSET = "gantry_gripper.urdf"

# Joint order in the URDF: y_slide, x_slide, z_slide, yaw, left_finger, right_finger.
_ARM_JOINT_NAMES = ("x_slide", "y_slide", "z_slide", "yaw")
_FINGER_JOINT_NAMES = ("left_finger", "right_finger")
FINGER_LINK_NAMES = ("left_finger", "right_finger")


@dataclass(frozen=True)
class RobotConfig:
    """Control scales and limits of the gripper.

    :param max_translation: tool displacement per step for an action of magnitude 1, per axis (m).
    :param max_rotation: yaw rotation per step for an action of magnitude 1 (rad).
    :param workspace_low: lowest (x, y, z) of the TCP in the bin frame (m); z is above the table.
    :param workspace_high: highest (x, y, z) of the TCP (m).
    :param arm_speed: speed cap of the x, y, z joints (m/s).
    :param yaw_speed: speed cap of the yaw joint (rad/s).
    :param arm_force: force limit of the x, y, z motors (N).
    :param yaw_torque: torque limit of the yaw motor (N m).
    :param finger_open: half-opening of the open gripper (m); the open gap is twice this.
    :param finger_force: closing force of each finger (N).
    :param finger_speed: finger speed cap (m/s).
    :param finger_friction: lateral friction of the finger pads.
    :param lift_height: TCP height after the end-of-episode lift (m).
    :param lift_speed: top TCP speed during the lift (m/s).
    :param lift_acceleration: the lift ramps its speed up at this rate (m/s^2), so that a held
        object is not jerked out of the fingers.
    """

    max_translation: float = 0.05
    max_rotation: float = 0.25
    workspace_low: tuple[float, float, float] = (-0.15, -0.15, 0.010)
    workspace_high: tuple[float, float, float] = (0.15, 0.15, 0.30)
    arm_speed: float = 0.8
    yaw_speed: float = 4.0
    arm_force: float = 300.0
    yaw_torque: float = 20.0
    finger_open: float = 0.045
    finger_force: float = 20.0
    finger_speed: float = 0.8
    finger_friction: float = 2.0
    lift_height: float = 0.30
    lift_speed: float = 0.8
    lift_acceleration: float = 6.0

    def validate(self) -> None:
        """Raise ValueError on a non-physical setting."""
        for name in (
            "max_translation",
            "max_rotation",
            "arm_speed",
            "yaw_speed",
            "arm_force",
            "yaw_torque",
            "finger_open",
            "finger_force",
            "finger_speed",
            "lift_speed",
            "lift_acceleration",
        ):
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0:
                raise ValueError(f"{name} must be a positive finite number, got {value!r}")
        if self.finger_open > 0.05:
            raise ValueError(f"finger_open must be <= 0.05 m (joint limit), got {self.finger_open}")
        lo, hi = np.asarray(self.workspace_low), np.asarray(self.workspace_high)
        if lo.shape != (3,) or hi.shape != (3,) or not np.all(lo < hi):
            raise ValueError(
                "workspace_low must be below workspace_high on every axis, got "
                f"{self.workspace_low} and {self.workspace_high}"
            )
        if not lo[2] < self.lift_height:
            raise ValueError(f"lift_height must be above workspace_low z, got {self.lift_height}")


class GantryGripper:
    """The arm in one :class:`~grasp_gym.sim.Sim`; loaded once and reset per episode.

    :param sim: the simulation that owns the robot body.
    :param config: control scales and limits.
    """

    def __init__(self, sim: Sim, config: RobotConfig) -> None:
        config.validate()
        self.sim = sim
        self.config = config
        path = str(resources.files("grasp_gym") / "assets" / ASSET)
        sim.load_urdf(ROBOT_NAME, path, fixed_base=True)
        names = sim.joint_names(ROBOT_NAME)
        self.arm_joints = [names.index(n) for n in _ARM_JOINT_NAMES]
        self.finger_joints = [names.index(n) for n in _FINGER_JOINT_NAMES]
        self.finger_links = tuple(self.finger_joints)  # link index == joint index in pybullet
        self.links = frozenset(range(-1, len(names)))
        sim.disable_joint_damping(ROBOT_NAME)
        # A parallel gripper: the fingers move together (their joint axes are mirrored).
        sim.couple_joints(ROBOT_NAME, self.finger_joints[0], self.finger_joints[1], ratio=-1.0)
        for link in self.finger_links:
            sim.set_dynamics(
                ROBOT_NAME, link, lateralFriction=config.finger_friction, spinningFriction=0.01
            )
        self._lo = np.asarray(config.workspace_low, dtype=np.float64)
        self._hi = np.asarray(config.workspace_high, dtype=np.float64)
        self.target = np.zeros(4)  # x, y, z, yaw
        self.closed = False
        self._lift_time: float | None = None  # seconds since the lift started, while lifting

    @property
    def body(self) -> int:
        """pybullet id of the robot."""
        return self.sim.body(ROBOT_NAME)

    def reset(self, tcp: np.ndarray, yaw: float) -> None:
        """Teleport the arm to ``tcp`` (x, y, z) and ``yaw``, gripper open, motors holding."""
        self.target = np.array([*np.clip(tcp, self._lo, self._hi), float(yaw)])
        self.closed = False
        self._lift_time = None
        open_q = self.config.finger_open
        self.sim.reset_joints(
            ROBOT_NAME, self.arm_joints + self.finger_joints, [*self.target, open_q, open_q]
        )
        self._command()

    def finger_opening(self) -> float:
        """Measured half-opening of the gripper (m): the mean finger joint position, as a real
        gripper's finger encoders report it (``finger_open`` when open, about 0 when closed on
        nothing, the object's half-width when holding one)."""
        return float(np.mean(self.sim.joint_positions(ROBOT_NAME, self.finger_joints)))

    def finger_closure(self) -> float:
        """``1 − opening / finger_open`` clipped to [0, 1]: 0 open, 1 closed on nothing."""
        return float(np.clip(1.0 - self.finger_opening() / self.config.finger_open, 0.0, 1.0))

    def tcp(self) -> np.ndarray:
        """Current (x, y, z, yaw) of the tool-centre point."""
        return self.sim.joint_positions(ROBOT_NAME, self.arm_joints)

    def apply_action(self, motion: np.ndarray, close: bool) -> None:
        """Set new motor targets from a normalised action.

        :param motion: (4,) in [-1, 1]: dx, dy, dz (scaled by ``max_translation``) and dphi (scaled
            by ``max_rotation``); the target is clipped to the workspace.
        :param close: close the gripper (else open it).
        """
        cfg = self.config
        # Displace from the current TCP, not the previous target: a blocked motion does not wind
        # up an unreachable target.
        current = self.tcp()
        xyz = np.clip(current[:3] + cfg.max_translation * motion[:3], self._lo, self._hi)
        yaw = float(np.clip(current[3] + cfg.max_rotation * motion[3], -np.pi, np.pi))
        self.target = np.array([*xyz, yaw])
        self.closed = bool(close)
        self._lift_time = None
        self._command()

    def start_lift(self) -> None:
        """Command the TCP straight up to ``lift_height`` (gripper state unchanged)."""
        current = self.tcp()
        self.target = np.array([current[0], current[1], self.config.lift_height, current[3]])
        self._lift_time = 0.0
        self._command()

    def tick(self, dt: float) -> None:
        """Advance the lift's speed ramp by one physics step of ``dt`` s (no-op otherwise)."""
        if self._lift_time is None:
            return
        self._lift_time += dt
        self._command()

    def _command(self) -> None:
        cfg = self.config
        if self._lift_time is None:
            speed = cfg.arm_speed
        else:
            speed = min(cfg.lift_speed, cfg.lift_acceleration * max(self._lift_time, 1e-3))
        self.sim.set_joint_targets(
            ROBOT_NAME,
            self.arm_joints,
            self.target,
            forces=[cfg.arm_force] * 3 + [cfg.yaw_torque],
            max_velocities=[speed] * 3 + [cfg.yaw_speed],
            position_gain=0.5,
        )
        finger_q = 0.0 if self.closed else cfg.finger_open
        self.sim.set_joint_targets(
            ROBOT_NAME,
            self.finger_joints,
            [finger_q, finger_q],
            forces=[cfg.finger_force] * 2,
            max_velocities=[cfg.finger_speed] * 2,
            position_gain=0.5,
        )

    def motion_done(self, tol: float = 1e-3, yaw_tol: float = 2e-3, vel_tol: float = 0.02) -> bool:
        """Whether the arm reached (or stalled short of) its target and the fingers stopped."""
        q = self.sim.joint_positions(ROBOT_NAME, self.arm_joints)
        qd = self.sim.joint_velocities(ROBOT_NAME, self.arm_joints + self.finger_joints)
        reached = bool(
            np.all(np.abs(q[:3] - self.target[:3]) < tol) and abs(q[3] - self.target[3]) < yaw_tol
        )
        fingers_still = bool(np.all(np.abs(qd[4:]) < vel_tol))
        arm_still = bool(np.all(np.abs(qd[:4]) < vel_tol))
        # Reached, or stalled against something (every joint at rest short of its target).
        return fingers_still and (reached or arm_still)


__all__ = ["FINGER_LINK_NAMES", "GantryGripper", "ROBOT_NAME", "RobotConfig"]
