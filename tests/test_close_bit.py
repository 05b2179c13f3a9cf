"""benchmarks/close_bit.py: the close bit set and cleared on one motion, the height bands, and one
real greedy episode on BinGrasp (open-gripper states only, up to the first close)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import gymnasium as gym
import numpy as np

import grasp_gym  # noqa: F401 - registers BinGrasp-v1
from sb3_q2opt import Q2Opt

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "close_bit.py"
_spec = importlib.util.spec_from_file_location("close_bit", _PATH)
close_bit = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(close_bit)


def test_the_pair_differs_in_the_close_bit_only_and_never_terminates():
    low, high = -np.ones(6, np.float32), np.ones(6, np.float32)
    action = np.array([0.3, -0.2, -0.9, 0.1, -1.0, 1.0], np.float32)
    pair = close_bit.with_close_bit(action, low, high)
    np.testing.assert_array_equal(pair[:, :4], [action[:4], action[:4]])  # the same motion
    np.testing.assert_array_equal(pair[:, 4:], [[1.0, -1.0], [-1.0, -1.0]])
    assert action[5] == 1.0  # the caller's action is not changed


def test_summary_by_height_band():
    rows = [
        {"height": 0.02, "closes": 1, "psi_close": 0.5, "psi_open": 0.4},
        {"height": 0.03, "closes": 0, "psi_close": 0.1, "psi_open": 0.4},
        {"height": 0.15, "closes": 0, "psi_close": 0.2, "psi_open": 0.3},
    ]
    got = close_bit.summarise(rows)
    assert [g[:3] for g in got] == [("0.00-0.05 m", 2, 0.5), ("0.10-0.20 m", 1, 0.0)]
    np.testing.assert_allclose([g[3] for g in got], [-0.1, -0.1])
    np.testing.assert_allclose([g[4] for g in got], [0.5, 0.0])


def test_a_greedy_episode_is_scored_while_the_gripper_is_open():
    env = gym.make("BinGrasp-v1", image_size=40, obs_mode="rgb_wrist_proprio", object_split="test")
    model = Q2Opt("MultiInputPolicy", env, variant="q2f", cem_samples=8, cem_iterations=1, seed=0)
    rows = close_bit.open_gripper_steps(model, env, seed=3)
    env.close()
    assert rows and [r["step"] for r in rows] == list(range(len(rows)))
    assert all(np.isfinite([r["psi_close"], r["psi_open"], r["height"]]).all() for r in rows)
    assert all(r["closes"] == 0 for r in rows[:-1])  # it stops at the first close
    assert 0.0 <= rows[0]["height"] < 0.5


def test_the_plot_is_drawn_from_the_csv_alone(tmp_path):
    csv_path = tmp_path / "gaps.csv"
    csv_path.write_text(
        "model,scene_seed,step,height,closes,psi_close,psi_open\n"
        "runs/a/q2f/checkpoints/m.zip,1,0,0.2,0,0.1,0.2\n"
        "runs/a/q2f/checkpoints/m.zip,1,1,0.03,1,0.4,0.3\n"
        "runs/b/q2f/checkpoints/m.zip,1,0,0.2,1,0.3,0.2\n"
    )
    close_bit.plot_gaps(csv_path, tmp_path / "gaps.png")
    assert (tmp_path / "gaps.png").stat().st_size > 1000
