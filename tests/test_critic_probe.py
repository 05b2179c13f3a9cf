"""benchmarks/critic_probe.py: what its critics are trained on (TD transitions, Monte Carlo
returns, or each episode's close alone)."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest

from sb3_q2opt import Q2Opt

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "critic_probe.py"
_spec = importlib.util.spec_from_file_location("critic_probe", _PATH)
critic_probe = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(critic_probe)


class _Env(gym.Env):
    observation_space = gym.spaces.Box(-1.0, 1.0, (3,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)

    def reset(self, *, seed=None, options=None):
        return np.zeros(3, np.float32), {}

    def step(self, action):
        return np.zeros(3, np.float32), 0.0, True, False, {}


def _episode(length: int, success: bool, offset: float) -> SimpleNamespace:
    rewards = np.full(length, -0.01)
    rewards[-1] = 1.0 if success else 0.0
    obs = offset + np.arange(length + 1, dtype=np.float32)[:, None] * np.ones(3, np.float32) / 10
    terminations = np.zeros(length, bool)
    terminations[-1] = True
    return SimpleNamespace(
        observations=obs,
        actions=np.zeros((length, 2), np.float32),
        rewards=rewards,
        terminations=terminations,
        truncations=np.zeros(length, bool),
    )


@pytest.mark.parametrize("mode", ["td", "mc", "close", "td-mc-close"])
def test_fill_buffer_stores_the_chosen_targets(mode):
    model = Q2Opt("MlpPolicy", _Env(), variant="qtopt", buffer_size=64, gamma=0.9)
    episodes = [_episode(4, True, 0.0), _episode(3, False, 0.5)]
    flags = (mode == "mc", mode == "close", mode == "td-mc-close")
    n = critic_probe.fill_buffer(model, episodes, *flags)
    buf = model.replay_buffer
    rewards, dones = buf.rewards[:n, 0], buf.dones[:n, 0]
    if mode == "td":
        assert n == 7
        np.testing.assert_allclose(rewards, [-0.01, -0.01, -0.01, 1.0, -0.01, -0.01, 0.0])
        np.testing.assert_array_equal(dones, [0, 0, 0, 1, 0, 0, 1])
    elif mode == "td-mc-close":  # TD, but each close (step before the end) ends with its return
        assert n == 7
        np.testing.assert_allclose(
            rewards, [-0.01, -0.01, -0.01 + 0.9, 1.0, -0.01, -0.01, 0.0], rtol=1e-6
        )
        np.testing.assert_array_equal(dones, [0, 0, 1, 1, 0, 1, 1])
    elif mode == "mc":
        assert n == 7 and dones.all()
        np.testing.assert_allclose(
            rewards[:4],
            [-0.01 - 0.009 - 0.0081 + 0.729, -0.019 + 0.81, -0.01 + 0.9, 1.0],
            rtol=1e-5,
        )
        np.testing.assert_allclose(rewards[4:], [-0.019, -0.01, 0.0], atol=1e-7)
    else:  # the step before each episode's end, with its return: -0.01 + 0.9 * final reward
        assert n == 2 and dones.all()
        np.testing.assert_allclose(rewards, [-0.01 + 0.9, -0.01], rtol=1e-6)
        np.testing.assert_allclose(buf.observations[:2, 0], [[0.2] * 3, [0.6] * 3], rtol=1e-6)


def test_close_share_marks_each_episodes_close_only():
    # the probe's close (each episode's second-to-last transition) is the library's
    # switch_rows="before_end", whatever the action; a 1-step episode has none
    model = Q2Opt(
        "MlpPolicy", _Env(), variant="qtopt", buffer_size=64, switch_share=0.5,
        switch_rows="before_end",
    )  # fmt: skip
    episodes = [_episode(4, True, 0.0), _episode(1, False, 0.5), _episode(3, False, 0.2)]
    n = critic_probe.fill_buffer(model, episodes)
    np.testing.assert_array_equal(np.flatnonzero(model.replay_buffer.switch[:n, 0]), [2, 4 + 1 + 1])
    # each episode's last close is the library's switch_rows="last_on", marked as the buffer
    # takes the episodes: episode 0 closes at 1, opens, closes again at 3; episode 2 is on
    episodes[0].actions[[1, 3], 1] = 1.0
    episodes[2].actions[:, 1] = 1.0  # on from its first step
    last_on = Q2Opt(
        "MlpPolicy", _Env(), variant="qtopt", buffer_size=64, switch_share=0.5, switch_dims=(1,),
        switch_rows="last_on",
    )  # fmt: skip
    n = critic_probe.fill_buffer(last_on, episodes)
    np.testing.assert_array_equal(np.flatnonzero(last_on.replay_buffer.switch[:n, 0]), [3, 5])
