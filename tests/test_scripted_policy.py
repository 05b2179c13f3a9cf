"""ScriptedGraspPolicy: SB3 predict contract, plans per episode, and grasps that really lift."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import DummyVecEnv

import grasp_gym  # noqa: F401 - registers BinGrasp-v1
from grasp_gym import ScriptedGraspPolicy
from grasp_gym.envs.bin_grasp import BinGraspEnv


@pytest.fixture(scope="module")
def env():
    e = BinGraspEnv(image_size=32)
    yield e
    e.close()


def test_success_rate_on_seeded_episodes(env):
    """The proof that grasps physically lift objects: a minimum success rate (measured: 0.5+)."""
    policy = ScriptedGraspPolicy(env, seed=0)
    successes, lifted_heights = [], []
    for seed in range(16):
        obs, _ = env.reset(seed=seed)
        state, start = None, np.array([True])
        while True:
            action, state = policy.predict(obs, state, start)
            start = np.array([False])
            obs, reward, terminated, _, info = env.step(action)
            if terminated:
                break
        successes.append(info["is_success"])
        assert reward == (1.0 if info["is_success"] else 0.0)  # v1: no penalty on the last step
        if info["is_success"]:  # the lifted object is the highest one
            lifted_heights.append(max(env.sim.bounds(n)[0][2] for n in env.object_names))
    assert sum(successes) >= 4, successes
    assert min(lifted_heights) > env.rim_height  # held clear of the bin


def test_unbatched_and_plan_shape(env):
    policy = ScriptedGraspPolicy(env, seed=1)
    obs, _ = env.reset(seed=0)
    action, state = policy.predict(obs)
    assert action.shape == (6,) and action.dtype == np.float32
    assert np.all(np.abs(action) <= 1.0)
    assert action[4] < 0 and action[5] < 0  # approaching, open, not terminating
    assert state.shape[0] == 1


def test_plan_ends_with_close_then_terminate(env):
    policy = ScriptedGraspPolicy(env, seed=2)
    obs, _ = env.reset(seed=0)
    actions, state = [], None
    for _ in range(env.max_steps):
        action, state = policy.predict(obs, state)
        actions.append(action)
        obs, _, terminated, _, _ = env.step(action)
        if terminated:
            break
    assert terminated and len(actions) < env.max_steps
    assert actions[-2][4] > 0 and actions[-2][5] < 0  # close in place
    assert actions[-1][4] > 0 and actions[-1][5] > 0  # terminate closed
    assert np.all(actions[-2][:4] == 0)


def test_reseeded_policy_is_reproducible(env):
    obs, _ = env.reset(seed=0)
    a1, _ = ScriptedGraspPolicy(env, seed=5).predict(obs)
    a2, _ = ScriptedGraspPolicy(env, seed=5).predict(obs)
    a3, _ = ScriptedGraspPolicy(env, seed=6).predict(obs)
    np.testing.assert_array_equal(a1, a2)
    assert not np.array_equal(a1, a3)


def test_batched_vec_env_and_episode_start():
    venv = DummyVecEnv(
        [lambda: gym.make("BinGrasp-v1", image_size=32, num_objects=3) for _ in range(2)]
    )
    try:
        policy = ScriptedGraspPolicy(venv, seed=0)
        obs = venv.reset()
        actions, state = policy.predict(obs)
        assert actions.shape == (2, 6) and state.shape[0] == 2
        again, state2 = policy.predict(obs, state, episode_start=np.array([True, False]))
        # env 1 continues its plan (second step); env 0 restarts with a fresh plan.
        assert not np.array_equal(state2[0, :4], state[0, :4])
        np.testing.assert_array_equal(state2[1, :4], state[1, :4])
        mean, _ = evaluate_policy(policy, venv, n_eval_episodes=2, warn=False)
        assert -1.0 < mean <= 1.0
    finally:
        venv.close()


def test_wrapped_env_accepted_and_others_rejected():
    env = gym.make("BinGrasp-v1", image_size=32, num_objects=1)
    try:
        ScriptedGraspPolicy(env)  # a wrapper of a BinGraspEnv
    finally:
        env.close()
    with pytest.raises(ValueError, match="requires a BinGrasp env"):
        ScriptedGraspPolicy(gym.make("CartPole-v1"))
    with pytest.raises(ValueError, match="requires a BinGrasp env"):
        ScriptedGraspPolicy(object())
