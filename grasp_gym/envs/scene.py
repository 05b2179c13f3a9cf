"""The static layout of the BinGrasp scene: the bin, the spawn area, the camera, the gripper's home.

Constants only (no simulator): :mod:`grasp_gym.envs.bin_grasp` builds the scene from them and the
controllers of :mod:`grasp_gym.policies` plan with them.
"""

from __future__ import annotations

from grasp_gym.sim import Camera

#: Body names of the static scene.
TRAY_NAME = "tray"
TABLE_NAME = "table"
#: Top of the tray's floor (m): the bin frame's z of the surface objects rest on.
BIN_FLOOR_Z = 0.015
#: Half side of the square area of the floor that spawned objects' footprints stay inside (m).
SPAWN_HALF_EXTENT = 0.15
#: The fixed over-the-shoulder camera: from behind and above the gripper, it sees the whole bin.
CAMERA = Camera(eye=(0.0, -0.47, 0.72), target=(0.0, 0.04, 0.09), fov=58.0)
#: Gripper start: above the bin centre, open, fingers along x (TCP x, y, z in m).
HOME_TCP = (0.0, 0.0, 0.25)

__all__ = ["BIN_FLOOR_Z", "CAMERA", "HOME_TCP", "SPAWN_HALF_EXTENT", "TABLE_NAME", "TRAY_NAME"]
