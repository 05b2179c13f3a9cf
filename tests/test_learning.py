"""Each variant learns a small continuous task and clearly beats a random policy."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

from sb3_q2opt import Q2Opt


class RandomPolicy:
    def __init__(self, space, seed):
        self.space = space
        self.space.seed(seed)

    def predict(self, obs, state=None, episode_start=None, deterministic=False):
        return np.stack([self.space.sample() for _ in range(len(obs))]), state


def _success(policy, env_class, seed: int, episodes: int = 100) -> float:
    env = Monitor(env_class(max_steps=2))
    env.reset(seed=seed)
    rewards, _ = evaluate_policy(policy, env, n_eval_episodes=episodes, return_episode_rewards=True)
    return float(np.mean(np.array(rewards) > 0.5))


@pytest.fixture(autouse=True)
def one_thread():
    # small MLPs: one thread avoids oversubscription on a shared 2-core machine
    threads = th.get_num_threads()
    th.set_num_threads(1)
    yield
    th.set_num_threads(threads)


@pytest.mark.slow
@pytest.mark.parametrize(
    "variant, acting_critic",
    [("qtopt", "online"), ("q2r", "online"), ("q2f", "online"), ("q2f", "average")],
)
def test_variant_beats_random(variant, acting_critic, reach_env):
    # Reach the 2-D target shown in the observation within ±0.4 and press terminate, in at most
    # 2 steps: random acting succeeds ~16% of the time (0.5·0.16 at step 1 + 0.5·0.16 at step 2).
    env = reach_env(max_steps=2)
    # Q2Opt's defaults (the CPU recipe: κ = 1, Adam 1e-3, θ̄2 lag 100, ε = 0.2, ...); only the
    # budget is this task's: 100 random steps, then learning, 500 steps in all
    model = Q2Opt(
        "MlpPolicy",
        env,
        variant=variant,
        buffer_size=5000,
        learning_starts=100,
        exploration_steps=100,
        exploration_policy="random",
        acting_critic=acting_critic,  # "average": acting (and exploring) with θ̄1
        seed=0,
    )
    model.learn(500)
    learned = _success(model, reach_env, seed=123)
    random = _success(RandomPolicy(env.action_space, 0), reach_env, seed=123)
    assert random < 0.3
    assert learned > max(0.6, random + 0.35), (variant, acting_critic, learned, random)


@pytest.mark.slow
def test_a_critic_ensemble_beats_random(reach_env):
    # two critics in turn, two gradient steps per env step: each member gets the updates of
    # the one-critic test above (docs/results.md 1z)
    env = reach_env(max_steps=2)
    model = Q2Opt(
        "MlpPolicy",
        env,
        variant="q2f",
        buffer_size=5000,
        learning_starts=100,
        exploration_steps=100,
        exploration_policy="random",
        gradient_steps=2,
        policy_kwargs={"n_critics": 2},
        seed=0,
    )
    model.learn(500)
    learned = _success(model, reach_env, seed=123)
    random = _success(RandomPolicy(env.action_space, 0), reach_env, seed=123)
    assert learned > max(0.6, random + 0.35), (learned, random)
