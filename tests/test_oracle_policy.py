"""OracleGraspPolicy: the privileged near-optimal policy of the batch-RL experiment."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.vec_env import DummyVecEnv

import grasp_gym  # noqa: F401  (registers BinGrasp-v1)
from grasp_gym.policies import OracleGraspPolicy, ScriptedGraspPolicy
from sb3_q2opt import datasets

EPISODES = 12


def _success_rate(env: gym.Env, policy, episodes: int, seed0: int = 0) -> tuple[float, list]:
    successes, actions = [], []
    for ep in range(episodes):
        obs, _ = env.reset(seed=seed0 + ep)
        state, start = None, True
        while True:
            action, state = policy.predict(obs, state=state, episode_start=np.array([start]))
            start = False
            actions.append(np.asarray(action).copy())
            obs, _, terminated, truncated, info = env.step(action)
            if terminated or truncated:
                break
        successes.append(bool(info["is_success"]))
    return float(np.mean(successes)), actions


@pytest.fixture(scope="module")
def env():
    e = gym.make("BinGrasp-v1", image_size=32, num_objects=(8, 12))
    yield e
    e.close()


def test_beats_scripted_policy(env):
    oracle, _ = _success_rate(env, OracleGraspPolicy(env, seed=0), EPISODES)
    scripted, _ = _success_rate(env, ScriptedGraspPolicy(env, seed=0), EPISODES)
    assert oracle >= 0.8, oracle
    assert oracle > scripted, (oracle, scripted)


def test_deterministic_given_seed(env):
    _, a = _success_rate(env, OracleGraspPolicy(env, seed=3), 2, seed0=100)
    _, b = _success_rate(env, OracleGraspPolicy(env, seed=3), 2, seed0=100)
    assert len(a) == len(b)
    np.testing.assert_array_equal(np.stack(a), np.stack(b))


def test_actions_valid_and_episode_ends_by_terminating(env):
    _, actions = _success_rate(env, OracleGraspPolicy(env, seed=1), 1, seed0=7)
    acts = np.stack(actions)
    assert acts.dtype == np.float32 and acts.shape[1] == 6
    assert np.all(acts >= -1.0) and np.all(acts <= 1.0)
    assert set(np.unique(acts[:, 4:])) <= {-1.0, 1.0}  # binary dims encoded as -1 / +1
    assert acts[-1, 5] == 1.0 and np.all(acts[:-1, 5] == -1.0)
    assert len(acts) < env.unwrapped.max_steps  # it terminates itself, well before the limit


def test_batched_observation_and_state_reset(env):
    policy = OracleGraspPolicy(env, seed=0)
    obs, _ = env.reset(seed=5)
    action, state = policy.predict(obs[None], state=None, episode_start=np.array([True]))
    assert action.shape == (1, 6) and state.shape[0] == 1
    # episode_start=True discards the old plan: the same scene gives the same first action.
    again, _ = OracleGraspPolicy(env, seed=0).predict(obs, episode_start=np.array([True]))
    np.testing.assert_array_equal(action[0], again)
    with pytest.raises(ValueError, match="one env"):
        policy.predict(np.stack([obs, obs]))


def test_drives_a_one_env_dummy_vec_env_only():
    def make():
        return gym.make("BinGrasp-v1", image_size=32, num_objects=1)

    one, two = DummyVecEnv([make]), DummyVecEnv([make, make])
    try:
        policy = OracleGraspPolicy(one, seed=0)
        assert policy.env is one.envs[0].unwrapped
        with pytest.raises(ValueError, match="VecEnv"):
            OracleGraspPolicy(two)
    finally:
        one.close()
        two.close()


def test_rejects_other_envs():
    other = gym.make("CartPole-v1")
    with pytest.raises(ValueError, match="requires a BinGrasp env"):
        OracleGraspPolicy(other)
    other.close()


def test_collect_with_the_oracle_records_successful_episodes(tmp_path, monkeypatch):
    """``collect(policy="oracle")`` binds the privileged policy to collect's own env."""
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    ds = datasets.collect(
        "BinGrasp-v1",
        env_kwargs={"image_size": 48},
        policy="oracle",
        episodes=3,
        dataset_id="bingrasp/privileged-v0",
        seed=5,
        progress_bar=False,
    )
    assert ds.total_episodes == 3
    rewards = [float(ep.rewards.sum()) for ep in ds.iterate_episodes()]
    assert sum(r > 0.5 for r in rewards) >= 2, rewards  # the oracle lifts objects
    assert ds.storage.metadata["q2opt"]["policy"] == "oracle"
