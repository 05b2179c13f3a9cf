"""Grasping without replacement: grasped objects leave the bin; bad input."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.vec_env import DummyVecEnv

from grasp_gym import ScriptedGraspPolicy, WithoutReplacementResult, evaluate_without_replacement
from grasp_gym.envs.bin_grasp import BinGraspEnv


@pytest.fixture(scope="module")
def env():
    e = BinGraspEnv(image_size=32)
    yield e
    e.close()


def test_grasped_objects_leave_the_bin(env):
    policy = ScriptedGraspPolicy(env, seed=0)
    result = evaluate_without_replacement(policy, env, objects=4, attempts=4, rounds=2, seed=1)
    assert isinstance(result, WithoutReplacementResult)
    assert result.successes.shape == (2, 4) and result.successes.dtype == bool
    assert result.attempts == 8
    assert result.success_rate == pytest.approx(result.successes.mean())
    assert result.successes.any(), "the seeded rounds must contain a grasp for this test to bite"
    left = result.objects_left
    assert np.all(left[:, 0] == 4)
    for r in range(2):
        for k in range(3):
            # A successful attempt removes its object (others may also have been knocked out).
            assert left[r, k + 1] <= left[r, k] - int(result.successes[r, k])


def test_reproducible(env):
    a = evaluate_without_replacement(ScriptedGraspPolicy(env, seed=3), env, 3, 2, 1, seed=4)
    b = evaluate_without_replacement(ScriptedGraspPolicy(env, seed=3), env, 3, 2, 1, seed=4)
    np.testing.assert_array_equal(a.successes, b.successes)
    np.testing.assert_array_equal(a.objects_left, b.objects_left)


@pytest.mark.parametrize("kwargs", [{"objects": 0}, {"attempts": 0}, {"rounds": -1}])
def test_bad_counts(env, kwargs):
    with pytest.raises(ValueError, match=next(iter(kwargs))):
        evaluate_without_replacement(ScriptedGraspPolicy(env), env, **kwargs)


def test_rejects_vec_env_and_other_envs(env):
    venv = DummyVecEnv([lambda: env])
    with pytest.raises(ValueError, match="VecEnv"):
        evaluate_without_replacement(ScriptedGraspPolicy(env), venv)
    with pytest.raises(ValueError, match="BinGrasp"):
        evaluate_without_replacement(ScriptedGraspPolicy(env), gym.make("CartPole-v1"))


def test_acting_through_switches_the_network_and_restores_it(reach_env):
    from q2opt.evaluation import acting_through
    from sb3_q2opt import Q2Opt

    model = Q2Opt("MlpPolicy", reach_env(), variant="qtopt", learning_starts=0, seed=0)
    assert model.policy.acting_critic is model.policy.critic_target1  # the default: θ̄1
    with acting_through(model, "online") as m:
        assert m is model and model.policy.acting_critic is model.policy.critic
    assert model.policy.acting_critic is model.policy.critic_target1
    with pytest.raises(ValueError):
        with acting_through(model, "neither"):
            pass
    assert model.policy.cem_config.acting_critic == "average"  # a bad name changes nothing


def test_eval_csv_wall_clock_counts_from_the_start_of_a_resumed_run(tmp_path, env):
    """A resumed run's rows go on from its earlier parts' time (``wall_before``), not from 0."""
    import csv

    from q2opt.evaluation import EvalCsvCallback

    fresh = EvalCsvCallback(env, tmp_path / "a.csv", eval_freq=0, n_eval_episodes=1)
    resumed = EvalCsvCallback(
        env, tmp_path / "b.csv", eval_freq=0, n_eval_episodes=1, wall_before=2874.8
    )
    assert fresh.add_row(0.5, 0.4, 20)["wall_s"] < 60
    row = resumed.add_row(0.5, 0.4, 20)
    assert 2874.8 <= row["wall_s"] < 2874.8 + 60
    with open(tmp_path / "b.csv") as fh:
        assert float(next(csv.DictReader(fh))["wall_s"]) == row["wall_s"]
