"""Q2Opt as an SB3 algorithm: arguments, VecEnvs, callbacks, exploration, targets, logging."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.callbacks import CheckpointCallback, EvalCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import configure
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.type_aliases import ReplayBufferSamples

from sb3_q2opt import Q2Opt
from sb3_q2opt.envs import ReachEnv
from sb3_q2opt.policies import QuantileCritic


def test_defaults_are_the_cpu_recipe_and_the_paper_is_a_preset(reach_env):
    from sb3_q2opt.presets import CPU, PAPER

    model = Q2Opt("MlpPolicy", reach_env(), seed=0)
    assert model.variant == "q2f" and model.gamma == 0.9 and model.kappa == 1.0
    assert (model.cem_iterations, model.cem_samples, model.cem_elites) == (2, 64, 6)
    assert model.exploration_steps == 5000 and model.epsilon == 0.2
    assert model.learning_rate == 1e-3 and model.batch_size == 64 and model.target_lag == 100
    assert all(getattr(model, k) == v for k, v in CPU.items())
    paper = Q2Opt("MlpPolicy", reach_env(), seed=0, **{**PAPER, "batch_size": 8})
    assert (paper.kappa, paper.learning_rate, paper.target_lag) == (0.002, 1e-4, 1000)
    assert PAPER["batch_size"] == 4096
    assert (model.n_quantiles, model.n_target_quantiles) == (32, 32)
    assert Q2Opt("MlpPolicy", reach_env(), variant="q2r").n_quantiles == 100
    assert isinstance(model.policy.optimizer, th.optim.Adam)
    assert model.binary_action_dims == (2,)
    assert model.policy.selector.cem.binary_dims == (2,)
    # memory-optimised replay, no timeout handling (every done is a termination)
    assert model.replay_buffer.optimize_memory_usage
    assert not model.replay_buffer.handle_timeout_termination


def test_bad_arguments(reach_env):
    with pytest.raises(ValueError, match="variant"):
        Q2Opt("MlpPolicy", reach_env(), variant="dqn")
    with pytest.raises(ValueError, match="nonsense"):
        Q2Opt("MlpPolicy", reach_env(), risk="nonsense(2)")
    with pytest.raises(ValueError, match="qtopt"):
        Q2Opt("MlpPolicy", reach_env(), variant="qtopt", risk="cvar(0.4)")
    with pytest.raises(ValueError, match="Box action space"):
        Q2Opt("MlpPolicy", "CartPole-v1")
    with pytest.raises(ValueError, match="exploration_policy"):
        Q2Opt("MlpPolicy", reach_env(), exploration_policy="greedy")
    with pytest.raises(ValueError, match="epsilon"):
        Q2Opt("MlpPolicy", reach_env(), epsilon=1.5)
    with pytest.raises(ValueError, match="weights"):
        Q2Opt("MlpPolicy", reach_env(), variant="q2r", n_quantiles=4, risk=[1.0, 1.0])
    with pytest.raises(ValueError, match="tau_sampling 'iid'"):
        Q2Opt("MlpPolicy", reach_env(), policy_tau_sampling="iid")

    class Unbounded(reach_env):
        def __init__(self):
            super().__init__()
            self.action_space = spaces.Box(-np.inf, np.inf, (3,), np.float32)

    with pytest.raises(ValueError, match="bounded"):
        Q2Opt("MlpPolicy", Unbounded())


@pytest.mark.parametrize("variant", ["qtopt", "q2r", "q2f"])
def test_learn_with_two_envs_logs_success_rate(variant, tmp_path, reach_env, fast):
    env = make_vec_env(lambda: reach_env(), n_envs=2, seed=0)
    model = Q2Opt("MlpPolicy", env, variant=variant, **fast)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(60, log_interval=5)
    assert model.num_timesteps == 60
    assert model._n_updates > 0
    logged = (tmp_path / "progress.csv").read_text().splitlines()[0].split(",")
    for key in ("rollout/success_rate", "train/loss", "train/q_mean", "rollout/epsilon"):
        assert key in logged
    if variant != "qtopt":
        assert "train/quantile_spread" in logged
    assert "train/cem_score" in logged
    actions, _ = model.predict(env.reset(), deterministic=True)
    assert actions.shape == (2, 3) and set(np.unique(actions[:, 2])) <= {-1.0, 1.0}


def test_eval_and_checkpoint_callbacks(tmp_path, reach_env, fast):
    env = reach_env()
    model = Q2Opt("MlpPolicy", env, **fast)
    eval_cb = EvalCallback(
        make_vec_env(reach_env, n_envs=1, seed=1),
        n_eval_episodes=3,
        eval_freq=20,
        log_path=str(tmp_path),
        verbose=0,
    )
    ckpt = CheckpointCallback(save_freq=25, save_path=str(tmp_path), name_prefix="q2")
    model.learn(50, callback=[eval_cb, ckpt])
    assert len(eval_cb.evaluations_successes) == 2
    assert len(eval_cb.evaluations_successes[0]) == 3
    assert np.load(tmp_path / "evaluations.npz")["successes"].shape == (2, 3)
    saved = sorted(p.name for p in tmp_path.glob("q2_*.zip"))
    assert saved == ["q2_25_steps.zip", "q2_50_steps.zip"]
    Q2Opt.load(tmp_path / "q2_50_steps.zip")


class TinyExtractor(BaseFeaturesExtractor):
    def __init__(self, observation_space, features_dim: int = 7):
        super().__init__(observation_space, features_dim)
        self.net = th.nn.Linear(int(np.prod(observation_space.shape)), features_dim)

    def forward(self, obs):
        return th.tanh(self.net(obs.flatten(1)))


def test_policy_kwargs_custom_features_extractor(reach_env, fast):
    model = Q2Opt(
        "MlpPolicy",
        reach_env(),
        policy_kwargs=dict(features_extractor_class=TinyExtractor, net_arch=[16, 8], hidden_dim=12),
        **fast,
    )
    for critic in (model.policy.critic, model.policy.critic_target1, model.policy.critic_target2):
        assert isinstance(critic.features_extractor, TinyExtractor)
        assert critic.features_dim == 7 and critic.net_args["hidden_dim"] == 12
    # each critic has its own extractor
    assert (
        model.policy.critic.features_extractor is not model.policy.critic_target1.features_extractor
    )
    model.learn(20)


def test_multi_input_policy_on_dict_obs(reach_env, fast):
    env = reach_env(image=40, dict_obs=True)
    model = Q2Opt("MultiInputPolicy", env, **fast)
    assert not model.replay_buffer.optimize_memory_usage  # SB3's DictReplayBuffer cannot
    model.learn(16)
    obs, _ = env.reset(seed=3)
    action, _ = model.predict(obs, deterministic=True)
    assert action.shape == (3,)


def test_cnn_policy_on_images_keeps_uint8_frames(reach_env, fast):
    model = Q2Opt("CnnPolicy", reach_env(image=40), **fast)
    assert model.replay_buffer.observations.dtype == np.uint8
    model.learn(14)
    assert model._n_updates > 0


class RecordingExplorer:
    """An exploration policy with SB3's predict that records what it was given."""

    def __init__(self):
        self.starts: list[np.ndarray] = []
        self.calls = 0

    def predict(self, obs, state=None, episode_start=None, deterministic=False):
        self.calls += 1
        self.starts.append(np.array(episode_start))
        n = obs.shape[0]
        state = np.zeros(n) if state is None else state + 1
        state[np.asarray(episode_start, dtype=bool)] = 0
        return np.tile([0.5, -0.5, 0.3], (n, 1)).astype(np.float32), state


def test_custom_exploration_policy_gets_episode_starts(reach_env, fast):
    explorer = RecordingExplorer()
    env = reach_env(max_steps=3, tol=0.0)  # 0.3 presses terminate: every episode lasts 1 step
    kwargs = {
        **fast,
        "exploration_policy": explorer,
        "exploration_steps": 6,
        "learning_starts": 100,
    }
    model = Q2Opt("MlpPolicy", env, **kwargs)
    model.learn(10)
    assert explorer.calls == 6
    assert all(s.tolist() == [True] for s in explorer.starts)
    # the buffer holds the canonical binary encoding: 0.3 -> +1
    stored = model.replay_buffer.actions[:6, 0]
    np.testing.assert_allclose(stored, np.tile([0.5, -0.5, 1.0], (6, 1)))


def test_scripted_exploration_falls_back_to_random_with_a_warning(reach_env, fast):
    model = Q2Opt("MlpPolicy", reach_env(), **{**fast, "exploration_policy": "scripted"})
    with pytest.warns(UserWarning, match="the env ReachEnv offers no such policy"):
        model.learn(5)
    assert model._exploration.predictor is None  # uniform random actions


def test_epsilon_greedy_after_exploration(reach_env, fast):
    # ε = 1: every action after exploration is uniform random, not CEM's deterministic choice
    model = Q2Opt("MlpPolicy", reach_env(), **{**fast, "epsilon": 1.0, "learning_starts": 1000})
    model.learn(40)
    assert model.current_epsilon == 1.0
    actions = model.replay_buffer.actions[10:40, 0]
    assert np.unique(actions[:, 0]).size == 30
    assert set(np.unique(actions[:, 2])) <= {-1.0, 1.0}


def test_target_networks_are_delayed_as_documented(reach_env, fast):
    model = Q2Opt("MlpPolicy", reach_env(), **{**fast, "tau": 0.5, "target_lag": 3})
    model.learn(10)  # learning_starts = 10: no update yet
    policy = model.policy

    def flat(net: QuantileCritic) -> th.Tensor:
        return th.nn.utils.parameters_to_vector(net.parameters()).detach().clone()

    theta1_before, theta2_before = flat(policy.critic_target1), flat(policy.critic_target2)
    n0 = model._n_updates
    model.set_logger(configure(None, []))
    model.train(gradient_steps=1, batch_size=8)
    # θ̄1 ← 0.5 θ + 0.5 θ̄1
    th.testing.assert_close(
        flat(policy.critic_target1), 0.5 * flat(policy.critic) + 0.5 * theta1_before
    )
    steps_to_copy = 3 - (n0 + 1) % 3
    if steps_to_copy < 3:
        th.testing.assert_close(flat(policy.critic_target2), theta2_before)
        model.train(gradient_steps=steps_to_copy, batch_size=8)
    th.testing.assert_close(flat(policy.critic_target2), flat(policy.critic_target1))
    assert not any(p.requires_grad for p in policy.critic_target1.parameters())


class SwappedBuffer:
    """A buffer-like object: only SB3's sample() (what batch RL swaps in)."""

    def __init__(self, source):
        self.source, self.calls = source, 0

    def sample(self, batch_size, env=None):
        self.calls += 1
        data = self.source.sample(batch_size, env=env)
        assert isinstance(data, ReplayBufferSamples)
        return data


def test_train_only_samples_through_replay_buffer_sample(reach_env, fast):
    model = Q2Opt("MlpPolicy", reach_env(), **{**fast, "variant": "q2r"})
    model.learn(30)
    model.replay_buffer = SwappedBuffer(model.replay_buffer)
    before = th.nn.utils.parameters_to_vector(model.policy.critic.parameters()).detach().clone()
    model.train(gradient_steps=4, batch_size=8)
    assert model.replay_buffer.calls == 4
    after = th.nn.utils.parameters_to_vector(model.policy.critic.parameters())
    assert not th.allclose(before, after)


def test_qtopt_warns_once_on_rewards_outside_unit_interval(reach_env, fast):
    class Penalty(reach_env):
        def step(self, action):
            obs, r, term, trunc, info = super().step(action)
            return obs, r - 0.01, term, trunc, info

    model = Q2Opt("MlpPolicy", Penalty(), **{**fast, "variant": "qtopt"})
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model.learn(20)
    msgs = [str(w.message) for w in caught if "[0, 1]" in str(w.message)]
    assert len(msgs) == 1 and "clipped" in msgs[0] and "q2r" in msgs[0]


def test_learn_offline_delegates_to_offline(monkeypatch, reach_env, fast):
    from sb3_q2opt import q2opt

    calls = []

    def fake(model, dataset, steps, callback=None, progress_bar=False):
        calls.append((model, dataset, steps, callback, progress_bar))

    monkeypatch.setattr(q2opt, "learn_offline", fake)
    model = Q2Opt("MlpPolicy", reach_env(), **fast)
    assert model.learn_offline("bingrasp/x-v0", 5, progress_bar=True) is model
    assert calls == [(model, "bingrasp/x-v0", 5, None, True)]


def test_random_binary_probs_set_how_often_a_switch_is_on(reach_env, fast):
    from sb3_q2opt.exploration import Exploration

    model = Q2Opt("MlpPolicy", reach_env(), **fast)
    np.random.seed(0)
    for p in (0.0, 0.05, 0.5, 1.0):
        actions = Exploration(binary_probs=p).random_actions(20_000, model.policy)
        on = actions[:, 2] > 0
        assert set(np.unique(actions[:, 2])) <= {-1.0, 1.0}
        assert abs(on.mean() - p) < 0.01, (p, on.mean())
        assert abs(actions[:, 0].mean()) < 0.02 and actions[:, 0].min() < -0.99  # uniform
    # 0.5 keeps the uniform draw of the first release (u > 0 is on)
    np.random.seed(1)
    u = np.random.uniform(-1.0, 1.0, size=(5, 3)).astype(np.float32)
    np.random.seed(1)
    a = Exploration(binary_probs=0.5).random_actions(5, model.policy)
    np.testing.assert_array_equal(a[:, :2], u[:, :2])
    np.testing.assert_array_equal(a[:, 2], np.where(u[:, 2] > 0, 1.0, -1.0))


def test_terminate_probability_keeps_random_episodes_going(reach_env, fast):
    # ReachEnv's only binary dimension ends the episode: with probability 0 it never ends early
    env = reach_env(max_steps=5)
    kwargs = {**fast, "random_binary_probs": 0.0, "learning_starts": 99, "exploration_steps": 40}
    model = Q2Opt("MlpPolicy", env, **kwargs)
    model.learn(40)
    assert (model.replay_buffer.actions[:40, 0, 2] == -1.0).all()
    assert model.replay_buffer.dones[:40, 0].sum() == 8  # every episode ran its 5 steps


def test_exploration_mix_keeps_the_exploration_policy_driving_episodes(reach_env, fast):
    explorer = RecordingExplorer()
    kwargs = {**fast, "exploration_policy": explorer, "exploration_steps": 6, "epsilon": 0.0}
    model = Q2Opt("MlpPolicy", reach_env(max_steps=3, tol=0.0), **kwargs, exploration_mix=1.0)
    model.learn(20)
    assert explorer.calls == 20  # asked at every step, before and after the hand-over
    np.testing.assert_allclose(
        model.replay_buffer.actions[:20, 0], np.tile([0.5, -0.5, 1.0], (20, 1))
    )
    # with no mix the explorer stops at the hand-over
    explorer = RecordingExplorer()
    model = Q2Opt(
        "MlpPolicy", reach_env(max_steps=3, tol=0.0), **{**kwargs, "exploration_policy": explorer}
    )
    model.learn(20)
    assert explorer.calls == 6


def test_bad_exploration_settings(reach_env):
    for kwargs, match in [
        ({"random_binary_probs": 1.5}, "random_binary_probs"),
        ({"random_binary_probs": (0.5, 0.5)}, "2 values but the env has 1"),
        ({"exploration_mix": -0.1}, "exploration_mix"),
        ({"exploration_steps": -1}, "exploration_steps"),
    ]:
        with pytest.raises(ValueError, match=match):
            Q2Opt("MlpPolicy", reach_env(), **kwargs)


def test_protocol_reads_a_subproc_vec_env_without_the_attributes(reach_env):
    from stable_baselines3.common.vec_env import SubprocVecEnv

    from sb3_q2opt import protocol

    class Plain(gym.Env):  # no binary_action_dims, named_policies or action_alternatives
        observation_space = spaces.Box(-1, 1, (2,), np.float32)
        action_space = spaces.Box(-1, 1, (2,), np.float32)

    vec = SubprocVecEnv([Plain, reach_env])
    try:
        assert protocol.binary_action_dims(vec) == ()
        assert protocol.named_policies(vec) == {}
        assert protocol.action_alternatives(vec) is None
        assert vec.get_attr("binary_action_dims", indices=[1]) == [(2,)]  # workers still alive
    finally:
        vec.close()


def test_exploration_epsilon_makes_the_exploration_policy_stochastic(reach_env, fast):
    explorer = RecordingExplorer()  # always [0.5, -0.5, press]
    kwargs = {**fast, "exploration_policy": explorer, "exploration_steps": 400}
    kwargs.update(learning_starts=1000, buffer_size=500, exploration_epsilon=0.25)
    model = Q2Opt("MlpPolicy", reach_env(max_steps=3, tol=0.0), **kwargs)
    model.learn(400)
    actions = model.replay_buffer.actions[:400, 0]
    scripted = np.all(actions == np.array([0.5, -0.5, 1.0], np.float32), axis=1)
    assert 0.65 < scripted.mean() < 0.85  # a quarter of the steps are random
    with pytest.raises(ValueError, match="exploration_epsilon"):
        Q2Opt("MlpPolicy", reach_env(), exploration_epsilon=2.0)


class _TowardsTarget:
    """A named policy of the env below: heads for the target shown in the observation."""

    def __init__(self, env, seed=None):
        self.env, self.seed = env, seed

    def predict(self, obs, state=None, episode_start=None, deterministic=False):
        obs = np.asarray(obs, dtype=np.float32).reshape(-1, 3)
        return np.c_[obs[:, :2], np.ones(len(obs), np.float32)], state


def test_any_env_can_offer_its_own_exploration_policy(reach_env, fast):
    # the env-to-algorithm protocol (sb3_q2opt.protocol) is not BinGrasp's alone
    class OwnPolicyEnv(reach_env):
        named_policies = {"scripted": _TowardsTarget}

    kwargs = {**fast, "exploration_policy": "scripted", "exploration_steps": 30}
    kwargs["learning_starts"] = 100
    model = Q2Opt("MlpPolicy", OwnPolicyEnv(), **kwargs)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no "offers no such policy" fallback warning
        model.learn(30)
    assert isinstance(model._exploration.predictor, _TowardsTarget)
    assert model._exploration.predictor.seed == model.seed
    assert model.ep_success_buffer and all(model.ep_success_buffer)  # it always reaches
    with pytest.raises(ValueError, match="offers no such policy.*scripted"):
        Q2Opt("MlpPolicy", OwnPolicyEnv(), exploration_policy="oracle")


def _two_corners(observation, action):
    """An ``action_alternatives`` rule: any action that presses becomes one of two fixed ones."""
    if action[2] <= 0:
        return None
    return np.array([[0.5, 0.5, 1.0], [-0.5, -0.5, 1.0]], np.float32)


class _RuleEnv(ReachEnv):
    action_alternatives = staticmethod(_two_corners)


def test_the_env_s_action_alternatives_replace_a_chosen_action_by_the_one_scored_highest(fast):
    env = _RuleEnv(max_steps=3)
    model = Q2Opt("MlpPolicy", env, action_alternatives=True, **fast)
    plain = Q2Opt("MlpPolicy", env, **fast)  # same seed and weights: CEM alone
    assert model.policy.alternatives is _two_corners and plain.policy.alternatives is None
    obs = np.stack([env.reset(seed=s)[0] for s in range(32)])
    cem, _ = plain.predict(obs, deterministic=True)
    acted, _ = model.predict(obs, deterministic=True)
    press = cem[:, 2] > 0
    assert press.any() and (~press).any()
    np.testing.assert_array_equal(acted[~press], cem[~press])  # the rule kept them (None)
    options = _two_corners(obs[0], np.array([0, 0, 1.0]))
    for row, action in zip(obs[press], acted[press], strict=True):
        best = options[int(np.argmax(model.policy.score_actions(row, options)))]
        np.testing.assert_array_equal(action, best)
    assert model.policy.replaced == int(press.sum())
    singles = 0
    for row in obs:  # one observation, not batched
        one = model.predict(row, deterministic=True)[0]
        alone = plain.predict(row, deterministic=True)[0]
        assert one.shape == (3,)
        if alone[2] > 0:
            best = options[int(np.argmax(model.policy.score_actions(row, options)))]
            np.testing.assert_array_equal(one, best)
            singles += 1
        else:
            np.testing.assert_array_equal(one, alone)
    assert singles
    # in training too: after the hand-over every greedy press is one of the two
    kwargs = {**fast, "exploration_steps": 0, "epsilon": 0.0, "learning_starts": 100}
    learner = Q2Opt("MlpPolicy", _RuleEnv(max_steps=3), action_alternatives=True, **kwargs)
    learner.learn(60)
    taken = learner.replay_buffer.actions[: learner.replay_buffer.pos, 0]
    pressed = taken[taken[:, 2] > 0]
    assert len(pressed) and all((options == a).all(axis=1).any() for a in pressed)
    assert learner.policy.replaced == len(pressed)  # ε = 0: every press is the rule's


def test_action_alternatives_are_saved_as_a_flag_and_the_rule_comes_from_the_env(tmp_path, fast):
    model = Q2Opt("MlpPolicy", _RuleEnv(max_steps=3), action_alternatives=True, **fast)
    model.save(tmp_path / "m.zip")
    obs = np.stack([_RuleEnv(max_steps=3).reset(seed=s)[0] for s in range(16)])
    acted, _ = model.predict(obs, deterministic=True)
    with_env = Q2Opt.load(tmp_path / "m.zip", env=_RuleEnv(max_steps=3))
    assert with_env.action_alternatives and with_env.policy.alternatives is _two_corners
    np.testing.assert_array_equal(with_env.predict(obs, deterministic=True)[0], acted)
    bare = Q2Opt.load(tmp_path / "m.zip")
    with pytest.warns(UserWarning, match="action_alternatives but has no env"):
        bare.predict(obs, deterministic=True)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # once
        bare.predict(obs, deterministic=True)
    bare.bind_alternatives(_RuleEnv())
    np.testing.assert_array_equal(bare.predict(obs, deterministic=True)[0], acted)
    from q2opt.evaluation import evaluate

    fresh = Q2Opt.load(tmp_path / "m.zip")
    evaluate(fresh, _RuleEnv(max_steps=3), 2, seed=0)  # binds the env it evaluates on
    assert fresh.policy.alternatives is _two_corners


def test_action_alternatives_refuse_an_env_without_a_rule_and_a_non_flag(fast):
    with pytest.raises(ValueError, match="env offers no action_alternatives rule"):
        Q2Opt("MlpPolicy", ReachEnv(), action_alternatives=True, **fast)
    with pytest.raises(ValueError, match="action_alternatives must be True or False, got 'yes'"):
        Q2Opt("MlpPolicy", ReachEnv(), action_alternatives="yes", **fast)
    model = Q2Opt("MlpPolicy", _RuleEnv(), action_alternatives=True, **fast)
    env = model.env
    with pytest.raises(ValueError, match="env offers no action_alternatives rule"):
        model.set_env(ReachEnv())
    assert model.env is env and model.policy.alternatives is _two_corners  # nothing lost

    class BadRuleEnv(ReachEnv):
        action_alternatives = staticmethod(lambda obs, action: np.zeros((2, 5), np.float32))

    bad = Q2Opt("MlpPolicy", BadRuleEnv(), action_alternatives=True, **fast)
    with pytest.raises(
        ValueError, match=r"returned shape \(2, 5\); it must return None or \(K, 3\)"
    ):
        bad.predict(np.zeros(3, np.float32))
