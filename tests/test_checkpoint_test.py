"""benchmarks/checkpoint_test.py: which saved models a run has, in env-step order; every one scored
once on the same test episodes (a re-run adds nothing); bad input is one line."""

from __future__ import annotations

import csv
import importlib.util
from pathlib import Path

import gymnasium as gym
import pytest

import grasp_gym  # noqa: F401 - registers BinGrasp-v1
from sb3_q2opt import Q2Opt

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "checkpoint_test.py"
_spec = importlib.util.spec_from_file_location("checkpoint_test", _PATH)
checkpoint_test = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(checkpoint_test)


def test_checkpoints_are_listed_by_env_steps_then_the_final_model(tmp_path):
    (tmp_path / "checkpoints").mkdir()
    for name in (
        "rl_model_10000_steps.zip",
        "rl_model_5000_steps.zip",  # before 10000 though after it as a string
        "rl_model_replay_buffer_10000_steps.pkl",  # not a model
        "resume.json",
        "rl_model_x_steps.zip",  # not SB3's name
    ):
        (tmp_path / "checkpoints" / name).write_text("")
    (tmp_path / "model.zip").write_text("")
    found = checkpoint_test.checkpoints(tmp_path)
    assert [(label, steps) for label, steps, _ in found] == [
        ("5000", 5000),
        ("10000", 10000),
        ("final", None),
    ]
    assert found[-1][2] == tmp_path / "model.zip"


def test_each_checkpoint_is_scored_once_on_the_same_episodes(tmp_path, fast):
    run = tmp_path / "q2f"
    (run / "checkpoints").mkdir(parents=True)
    env = gym.make("BinGrasp-v1", image_size=40, object_split="test", obs_mode="rgb_wrist_proprio")
    model = Q2Opt("MultiInputPolicy", env, variant="q2f", **fast)
    model.save(run / "checkpoints" / "rl_model_7_steps.zip")
    model.save(run / "model.zip")  # the same network twice: the same score, episode by episode
    env.close()
    argv = [str(run), "--seed", "0", "--episodes", "2", "--image-size", "40"]
    assert checkpoint_test.main(argv) == 0
    with (run / "checkpoint_test.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    assert [r["checkpoint"] for r in rows] == ["7", "final"]
    assert [r["env_steps"] for r in rows] == ["7", ""]
    for key in ("episodes", "test_success", "mean_length", "high_force_contacts"):
        assert rows[0][key] == rows[1][key], key
    assert rows[0]["episodes"] == "2"

    assert checkpoint_test.main(argv) == 0  # resumes: nothing left to score
    with (run / "checkpoint_test.csv").open(newline="") as f:
        assert len(list(csv.DictReader(f))) == 2

    (run / "eval.csv").write_text(
        "timesteps,success_rate,mean_reward,episodes,wall_s\n7,0.5,0,20,1\n"
    )
    assert checkpoint_test.main([*argv, "--plot-only", "--plot", str(tmp_path / "c.png")]) == 0
    assert (tmp_path / "c.png").stat().st_size > 0


def test_bad_input_is_one_line(tmp_path, capsys):
    with pytest.raises(SystemExit):
        checkpoint_test.main([str(tmp_path / "nowhere"), "--seed", "0"])
    assert "no such run folder" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        checkpoint_test.main([str(tmp_path), "--seed", "0"])
    assert "has no checkpoints/rl_model_<N>_steps.zip and no model.zip" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        checkpoint_test.main([str(tmp_path), "--seed", "0", "--episodes", "0"])
    assert "--episodes must be >= 1" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        checkpoint_test.main([str(tmp_path), "--seed", "0", "--plot-only", "--plot", "x.png"])
    assert "no such csv" in capsys.readouterr().err
