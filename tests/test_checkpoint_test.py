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
from sb3_q2opt.ensemble import CriticEnsemble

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
    rows = [{"checkpoint": c, "test_success": v} for c, v in (("7", "0.5"), ("final", "0.4"))]
    rows += [{"checkpoint": "ensemble_5-9", "test_success": "0.7"}]
    rows += [{"checkpoint": "average_7-9", "test_success": "0.45"}]
    assert checkpoint_test.combined_rows(rows) == {("ensemble", 5, 9): 0.7, ("average", 7, 9): 0.45}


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


def test_the_weight_average_is_the_mean_of_each_tensor_and_is_scored_as_one_more_row(
    tmp_path, fast, capsys
):
    import torch

    run = tmp_path / "q2f"
    (run / "checkpoints").mkdir(parents=True)
    env = gym.make("BinGrasp-v1", image_size=40, object_split="test", obs_mode="rgb_wrist_proprio")
    model = Q2Opt("MultiInputPolicy", env, variant="q2f", **fast)
    states = []
    for steps, shift in ((5, 0.0), (7, 1.0), (9, 5.0)):  # shifted copies: the mean is known
        with torch.no_grad():
            for p in model.policy.parameters():
                p.add_(shift)
        states.append({k: v.clone() for k, v in model.policy.state_dict().items()})
        model.save(run / "checkpoints" / f"rl_model_{steps}_steps.zip")
    env.close()
    paths = [run / "checkpoints" / f"rl_model_{n}_steps.zip" for n in (7, 9)]
    averaged = checkpoint_test.averaged_model(paths).policy.state_dict()
    for key, value in averaged.items():
        if value.is_floating_point():
            assert torch.allclose(value, (states[1][key] + states[2][key]) / 2, atol=1e-5), key
        else:
            assert torch.equal(value, states[1][key]), key
    some = next(k for k, v in states[0].items() if v.is_floating_point() and v.numel() > 1)
    assert not torch.allclose(averaged[some], states[1][some])  # the shift moved it: a real mean

    argv = [str(run), "--seed", "0", "--episodes", "1", "--image-size", "40", "--average", "6"]
    assert checkpoint_test.main(argv) == 0
    with (run / "checkpoint_test.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    assert [r["checkpoint"] for r in rows] == ["5", "7", "9", "average_7-9"]
    assert rows[-1]["env_steps"] == "" and rows[-1]["episodes"] == "1"
    assert "average_7-9: the mean of 2 checkpoints' weights" in capsys.readouterr().out
    assert checkpoint_test.main(argv) == 0  # resumes: the average is not scored twice
    with (run / "checkpoint_test.csv").open(newline="") as f:
        assert len(list(csv.DictReader(f))) == 4

    assert checkpoint_test.main([*argv[:-1], "9"]) == 2  # one checkpoint from 9 on
    assert "1 checkpoint(s) from there on, at least two are needed" in capsys.readouterr().err
    with pytest.raises(ValueError, match="at least two checkpoints, got 1"):
        checkpoint_test.averaged_model(paths[:1])
    with pytest.raises(SystemExit):
        checkpoint_test.main([*argv[:-1], "-1"])
    assert "--average must be >= 0 env steps" in capsys.readouterr().err


def test_a_weight_average_of_two_different_networks_is_refused_in_one_line(tmp_path, fast):
    env = gym.make("BinGrasp-v1", image_size=40, object_split="test", obs_mode="rgb_wrist_proprio")
    for variant in ("q2f", "qtopt"):
        Q2Opt("MultiInputPolicy", env, variant=variant, **fast).save(tmp_path / f"{variant}.zip")
    env.close()
    with pytest.raises(ValueError, match="has another network than") as err:
        checkpoint_test.averaged_model([tmp_path / "q2f.zip", tmp_path / "qtopt.zip"])
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("variant", ["q2f", "qtopt"])
def test_the_ensemble_scores_the_mean_of_its_members_scores(tmp_path, fast, variant):
    import numpy as np
    import torch

    env = gym.make("BinGrasp-v1", image_size=40, object_split="test", obs_mode="rgb_wrist_proprio")
    paths = []
    for seed in (0, 1):  # two differently initialised critics
        path = tmp_path / f"rl_model_{seed + 5}_steps.zip"
        Q2Opt("MultiInputPolicy", env, variant=variant, **{**fast, "seed": seed}).save(path)
        paths.append(path)
    obs, _ = env.reset(seed=0)
    members = [Q2Opt.load(p, device="cpu") for p in paths]
    ensemble = checkpoint_test.ensemble_model(paths)
    policy = ensemble.policy
    assert isinstance(policy.acting_critic, CriticEnsemble)
    obs_t, _ = policy.obs_to_tensor(obs)
    actions = torch.rand(1, 5, env.action_space.shape[0]) * 2 - 1
    taus = torch.rand(1, 4) if variant == "q2f" else None
    selector = policy.selector
    with torch.no_grad():
        psis = [
            selector.psi(c.quantiles(c.embed_state(obs_t), actions, taus))
            for c in (m.policy.acting_critic for m in members)
        ]
        crit = policy.acting_critic
        mixed = selector.psi(crit.quantiles(crit.embed_state(obs_t), actions, taus))
    assert not torch.allclose(psis[0], psis[1])  # the members disagree: a real mean
    assert torch.allclose(mixed, (psis[0] + psis[1]) / 2, atol=1e-5)

    # two copies of one critic act as that critic does, action for action
    twins = checkpoint_test.ensemble_model([paths[0], paths[0]])
    for seed in range(3):
        obs, _ = env.reset(seed=seed)
        np.testing.assert_allclose(
            twins.predict(obs, deterministic=True)[0],
            members[0].predict(obs, deterministic=True)[0],
            atol=1e-6,
        )
    env.close()


def test_the_ensemble_is_scored_as_one_more_row_and_refuses_a_foreign_member(
    tmp_path, fast, capsys
):
    run = tmp_path / "q2r"
    (run / "checkpoints").mkdir(parents=True)
    env = gym.make("BinGrasp-v1", image_size=40, object_split="test", obs_mode="rgb_wrist_proprio")
    for steps in (5, 7, 9):
        Q2Opt("MultiInputPolicy", env, variant="q2r", **{**fast, "seed": steps}).save(
            run / "checkpoints" / f"rl_model_{steps}_steps.zip"
        )
    Q2Opt("MultiInputPolicy", env, variant="qtopt", **fast).save(tmp_path / "qtopt.zip")
    env.close()
    argv = [str(run), "--seed", "0", "--episodes", "1", "--image-size", "40", "--ensemble", "6"]
    assert checkpoint_test.main(argv) == 0
    with (run / "checkpoint_test.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    assert [r["checkpoint"] for r in rows] == ["5", "7", "9", "ensemble_7-9"]
    assert "ensemble_7-9: the mean of 2 checkpoints' scores ψ" in capsys.readouterr().out
    assert checkpoint_test.main(argv) == 0  # resumes: not scored twice
    with (run / "checkpoint_test.csv").open(newline="") as f:
        assert len(list(csv.DictReader(f))) == 4

    assert checkpoint_test.main([*argv[:-1], "9"]) == 2
    assert "--ensemble 9: 1 checkpoint(s) from there on" in capsys.readouterr().err
    with pytest.raises(ValueError, match="cannot join an ensemble with") as err:
        checkpoint_test.ensemble_model(
            [tmp_path / "qtopt.zip", run / "checkpoints" / "rl_model_5_steps.zip"]
        )
    assert "\n" not in str(err.value)
    with pytest.raises(ValueError, match="at least two saved models, got 1"):
        checkpoint_test.ensemble_model([tmp_path / "qtopt.zip"])
    with pytest.raises(SystemExit):
        checkpoint_test.main([*argv[:-1], "-1"])
    assert "--ensemble must be >= 0 env steps" in capsys.readouterr().err

    # --every: only the checkpoints at multiples of it (5 and 9 are not multiples of 2)
    for steps in (6, 8):
        Q2Opt.load(run / "checkpoints" / "rl_model_5_steps.zip").save(
            run / "checkpoints" / f"rl_model_{steps}_steps.zip"
        )
    assert checkpoint_test.main([*argv, "--every", "2"]) == 0
    with (run / "checkpoint_test.csv").open(newline="") as f:
        labels = [r["checkpoint"] for r in csv.DictReader(f)]
    assert labels[-1] == "ensemble_6-8_every2"
    assert "ensemble_6-8_every2: the mean of 2 checkpoints' scores ψ" in capsys.readouterr().out
    assert checkpoint_test.combined_rows([{"checkpoint": labels[-1], "test_success": "1"}]) == {}
    with pytest.raises(SystemExit):
        checkpoint_test.main([*argv, "--every", "0"])
    assert "--every must be >= 1 env steps, got 0" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        checkpoint_test.main([*argv[:-2], "--every", "2"])
    assert "--every needs --average FROM or --ensemble FROM" in capsys.readouterr().err
