"""benchmarks/close_map.py: the grid of close actions, its scenes on disk, and one real scene
(replayed close actions on BinGrasp reproduce the state they were planned from)."""

from __future__ import annotations

import argparse
import importlib.util
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np

import grasp_gym  # noqa: F401 - registers BinGrasp-v1
from grasp_gym.policies import ScriptedGraspPolicy

_DIR = Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(_DIR))  # close_map imports critic_probe's roc_auc
_spec = importlib.util.spec_from_file_location("close_map", _DIR / "close_map.py")
close_map = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(close_map)


def test_cells_shift_only_x_and_y_by_the_offsets_and_terminate():
    action = np.array([0.1, -0.2, -0.5, 0.3, 1.0, -1.0], np.float32)
    cells = close_map.cell_actions(action, [-1, 0, 1], max_translation=0.05)
    assert cells.shape == (9, 6)
    np.testing.assert_array_equal(cells[4], [*action[:5], 1.0])  # the centre
    np.testing.assert_allclose(cells[0, :2], [0.1 - 0.2, -0.2 - 0.2], rtol=1e-6)  # (-1, -1) cm
    np.testing.assert_allclose(cells[5, :2], [0.1, 0.0], atol=1e-7)  # (0, +1) cm
    assert np.all(cells[:, 2:5] == action[2:5]) and np.all(cells[:, 5] == 1.0)
    far = close_map.cell_actions(np.array([0.95, 0, 0, 0, 1, -1], np.float32), [0, 2], 0.05)
    assert far[:, 0].max() == 1.0  # clipped to the action box


def test_scripted_scenes_replay_exactly_and_survive_a_round_trip(tmp_path):
    env = gym.make("BinGrasp-v1", image_size=40, obs_mode="rgb_wrist_proprio", object_split="test")
    scripted = ScriptedGraspPolicy(env, seed=0)
    args = argparse.Namespace(scenes=1, seed=7, offsets=[-1.0, 0.0, 1.0])
    scenes = close_map.collect_scenes(env, lambda o, st: scripted.predict(o, st), args)
    env.close()
    assert len(scenes["obs"]) + scenes["never"] == 1
    if scenes["never"]:
        return
    assert scenes["exact"][0] == 1.0  # every replay reached the recorded close state
    assert scenes["cells"][0].shape == (9, 6) and scenes["success"][0].shape == (9,)
    close_map.save_scenes(tmp_path / "s.npz", scenes)
    back = close_map.load_scenes(tmp_path / "s.npz")
    assert back["never"] == 0 and list(back["seed"]) == [7]
    np.testing.assert_array_equal(back["cells"][0], scenes["cells"][0])
    np.testing.assert_array_equal(back["success"][0], scenes["success"][0])
    for key in ("image", "wrist", "state"):
        np.testing.assert_array_equal(back["obs"][0][key], scenes["obs"][0][key])
