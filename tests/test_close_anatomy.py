"""benchmarks/close_anatomy.py: failed episodes sorted by kind, close statistics, and the
wrapper's privileged facts on a real BinGrasp step."""

from __future__ import annotations

import csv
import importlib.util
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from sb3_q2opt.rollout import Episode

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "close_anatomy.py"
_spec = importlib.util.spec_from_file_location("close_anatomy", _PATH)
close_anatomy = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(close_anatomy)

OPEN, CLOSE = -1.0, 1.0


def episode(steps, success):
    """steps: (gripper command, close facts or None, closure after the step) per step."""
    actions = np.zeros((len(steps), 6), np.float32)
    infos = [{}]
    for t, (grip, facts, closure) in enumerate(steps):
        actions[t, 4] = grip
        info = {"finger_closure": closure}
        if facts is not None:
            info["close"] = facts
        infos.append(info)
    infos[-1]["is_success"] = success
    n = len(steps)
    return Episode(actions, np.zeros(n), np.zeros(n, bool), np.zeros(n, bool), infos)


def test_failures_are_sorted_by_kind_and_closes_counted():
    eps = [
        # success: a close 1 cm from an object at the floor that held
        episode([(OPEN, None, 0.0), (CLOSE, (0.01, 0.01), 0.5)], True),
        # never closed
        episode([(OPEN, None, 0.0)], False),
        # closed on nothing in mid-air, re-opened, closed on nothing at the floor
        episode([(CLOSE, (0.06, 0.10), 1.0), (OPEN, None, 0.0), (CLOSE, (0.04, 0.0), 1.0)], False),
        # held something, then let go
        episode([(CLOSE, (0.03, 0.0), 0.6), (OPEN, None, 0.0)], False),
        # held to the end and lost it in the lift
        episode([(CLOSE, (0.05, 0.0), 0.7), (CLOSE, None, 0.7)], False),
    ]
    eps[-1].actions[1, :2] = (0.6, 0.8)  # dragged what it held 1 step of max_translation
    for ep in eps:  # each stops by its terminate action (dim 5) ...
        ep.actions[-1, 5] = 1.0
    eps[2].actions[-1, 5] = -1.0  # ... but this one, which used up its step budget
    row = close_anatomy.anatomy(eps)
    assert row["success"] == pytest.approx(0.2)
    for kind in ("never closed", "closed only on nothing", "held, re-opened"):
        assert row[kind] == pytest.approx(0.2), kind
    assert row["held to the end, lost"] == pytest.approx(0.2)
    assert row["failed, out of steps"] == pytest.approx(0.2)
    assert row["closes per episode"] == pytest.approx(5 / 5)
    assert row["on nothing"] == pytest.approx(2 / 5)
    assert row["mid-air"] == pytest.approx(1 / 5)
    assert row["distance held (cm)"] == pytest.approx(3.0)  # median of 1, 3, 5 cm
    assert row["distance on nothing (cm)"] == pytest.approx(5.0)  # median of 6, 4 cm
    assert row["steps after the hold, success"] == 0  # the close was its last step
    assert row["steps after the hold, lost"] == 1
    assert row["|xy| after the hold, success"] == 0
    assert row["|xy| after the hold, lost"] == pytest.approx(1.0)


def test_wrapper_reads_the_distance_and_height_at_a_close_only():
    import grasp_gym  # noqa: F401 - registers BinGrasp-v1

    env = close_anatomy.CloseFacts(gym.make("BinGrasp-v1", image_size=32, obs_mode="rgb_proprio"))
    env.reset(seed=3)
    base = env.unwrapped
    _, _, _, _, info = env.step(np.array([0, 0, -1, 0, OPEN, -1], np.float32))
    assert "close" not in info
    tcp = base.robot.tcp()
    centres = np.array([base.sim.base_pose(n)[0] for n in base.object_names])
    expected = np.min(np.linalg.norm(centres[:, :2] - tcp[:2], axis=1))
    _, _, _, _, info = env.step(np.array([0, 0, 0, 0, CLOSE, -1], np.float32))
    distance, height = info["close"]
    assert distance == pytest.approx(expected)
    assert 0.0 <= height < 0.3
    _, _, _, _, info = env.step(np.array([0, 0, 0, 0, CLOSE, -1], np.float32))
    assert "close" not in info  # already closed: not a new close
    env.close()


class _Fixed:
    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        return np.array([0.5, -0.5, 0.2, 0.1, 1.0, -1.0], np.float32), state


@pytest.mark.parametrize(
    ("gripper_state", "stops"),
    [((1.0, 0.5), True), ((1.0, 0.99), False), ((0.0, 0.0), False)],  # hold / empty / open
)
def test_stop_on_hold_terminates_in_place_only_while_holding(gripper_state, stops):
    obs = {"state": np.array([*gripper_state, 0.02, 10.0], np.float32)}
    action, _ = close_anatomy.StopOnHold(_Fixed()).predict(obs)
    expected = [0, 0, 0, 0, 1, 1] if stops else [0.5, -0.5, 0.2, 0.1, 1.0, -1.0]
    np.testing.assert_allclose(action, expected)


def test_csv_and_plot_by_env_steps(tmp_path):
    ok = episode([(CLOSE, (0.01, 0.0), 0.5)], True)
    lost = episode([(CLOSE, (0.03, 0.0), 0.6)], False)
    rows = [
        ({"policy": "scripted", "seed": 0, "env_steps": None}, close_anatomy.anatomy([ok, lost])),
        ({"policy": "a/5k.zip", "seed": 0, "env_steps": 5000}, close_anatomy.anatomy([lost, lost])),
        ({"policy": "a/10k.zip", "seed": 0, "env_steps": 10000}, close_anatomy.anatomy([ok, ok])),
        ({"policy": "b/5k.zip", "seed": 1, "env_steps": 5000}, close_anatomy.anatomy([ok, lost])),
    ]
    close_anatomy.write_csv(rows, tmp_path / "a.csv")
    with open(tmp_path / "a.csv") as fh:
        saved = list(csv.DictReader(fh))
    assert [(r["policy"], r["seed"], r["env_steps"]) for r in saved] == [
        ("scripted", "0", ""),
        ("a/5k.zip", "0", "5000"),
        ("a/10k.zip", "0", "10000"),
        ("b/5k.zip", "1", "5000"),
    ]
    assert [float(r["success"]) for r in saved] == [0.5, 0.0, 1.0, 0.5]
    assert [float(r["held to the end, lost"]) for r in saved] == [0.5, 1.0, 0.0, 0.5]
    close_anatomy.plot_by_steps(rows, tmp_path / "plots" / "a.png")
    assert (tmp_path / "plots" / "a.png").stat().st_size > 1000
    back = close_anatomy.read_csv(tmp_path / "a.csv")
    assert [m for m, _ in back] == [m for m, _ in rows]
    assert [r["success"] for _, r in back] == [r["success"] for _, r in rows]


def test_from_csv_merges_earlier_files_without_running_anything(tmp_path, monkeypatch, capsys):
    ok = episode([(CLOSE, (0.01, 0.0), 0.5)], True)
    scripted = ({"policy": "scripted", "seed": 0, "env_steps": None}, close_anatomy.anatomy([ok]))
    a = ({"policy": "a/5k.zip", "seed": 0, "env_steps": 5000}, close_anatomy.anatomy([ok]))
    b = ({"policy": "a/10k.zip", "seed": 0, "env_steps": 10000}, close_anatomy.anatomy([ok]))
    close_anatomy.write_csv([scripted, a], tmp_path / "1.csv")
    close_anatomy.write_csv([scripted, b], tmp_path / "2.csv")
    argv = ["close_anatomy.py", "--from-csv", str(tmp_path / "1.csv"), str(tmp_path / "2.csv")]
    argv += ["--csv", str(tmp_path / "all.csv"), "--plot", str(tmp_path / "all.png")]
    monkeypatch.setattr("sys.argv", argv)
    close_anatomy.main()
    assert capsys.readouterr().out == "3 rows from 2 files\n"  # the scripted row once
    assert [m["policy"] for m, _ in close_anatomy.read_csv(tmp_path / "all.csv")] == [
        "scripted",
        "a/5k.zip",
        "a/10k.zip",
    ]
    assert (tmp_path / "all.png").is_file()
