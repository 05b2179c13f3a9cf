"""Critic heads, trunks and CEM acting of Q2OptPolicy."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.torch_layers import NatureCNN

from sb3_q2opt.policies import (
    AutoCNN,
    CnnPolicy,
    CosineEmbedding,
    MlpPolicy,
    MultiInputPolicy,
    QTOptCNN,
)

OBS = spaces.Box(-1, 1, (3,), np.float32)
ACT = spaces.Box(-1, 1, (4,), np.float32)


def lr(_):
    return 1e-3


def make(variant="q2f", obs=OBS, act=ACT, cls=MlpPolicy, **kw):
    th.manual_seed(0)
    return cls(obs, act, lr, variant=variant, binary_action_dims=(3,), cem_samples=16, **kw)


def test_cosine_embedding_matches_the_formula():
    emb = CosineEmbedding(5, n_cos=64)
    taus = th.tensor([[0.0, 0.3, 1.0]])
    w, b = emb.linear.weight, emb.linear.bias  # (5, 64), (5,)
    for k, tau in enumerate(taus[0].tolist()):
        basis = th.tensor([math.cos(math.pi * i * tau) for i in range(64)])
        th.testing.assert_close(emb(taus)[0, k], th.relu(w @ basis + b))


@pytest.mark.parametrize(
    ("variant", "k"), [("qtopt", 1), ("q2r", 100), ("q2f", 7)], ids=["qtopt", "q2r", "q2f"]
)
def test_critic_output_shapes(variant, k):
    policy = make(variant)
    critic = policy.critic
    emb = critic.embed_state(th.zeros(2, 3))
    taus = th.rand(2, 7) if variant == "q2f" else None
    out = critic.quantiles(emb, th.zeros(2, 5, 4), taus)
    assert out.shape == (2, 5, k)
    # forward on single actions agrees with the batched form
    single = critic(th.zeros(2, 3), th.zeros(2, 4), taus)
    th.testing.assert_close(single, out[:, 0])


def test_q2f_needs_taus():
    critic = make("q2f").critic
    with pytest.raises(ValueError, match="taus"):
        critic.quantiles(critic.embed_state(th.zeros(2, 3)), th.zeros(2, 5, 4), None)


def test_trunk_runs_once_per_state_in_cem():
    policy = make("q2f", cem_iterations=3)
    calls = []
    trunk = policy.acting_critic.features_extractor
    trunk.register_forward_hook(lambda m, i, o: calls.append(i[0].shape))
    policy.predict(np.zeros((4, 3), np.float32), deterministic=True)
    assert calls == [th.Size([4, 3])]


@pytest.mark.parametrize("variant", ["qtopt", "q2r", "q2f"])
def test_deterministic_predict_is_reproducible(variant):
    policy = make(variant)
    obs = np.random.default_rng(0).uniform(-1, 1, (5, 3)).astype(np.float32)
    a1, _ = policy.predict(obs, deterministic=True)
    a2, _ = policy.predict(obs, deterministic=True)
    np.testing.assert_array_equal(a1, a2)
    assert a1.shape == (5, 4)
    assert set(np.unique(a1[:, 3])) <= {-1.0, 1.0}
    th.manual_seed(1)
    b1, _ = policy.predict(obs, deterministic=False)
    b2, _ = policy.predict(obs, deterministic=False)
    assert not np.array_equal(b1, b2)
    single, _ = policy.predict(obs[0], deterministic=True)
    assert single.shape == (4,)


def test_cem_maximises_the_critic_score():
    policy = make("q2r", cem_iterations=3)
    obs = th.zeros(3, 3)
    actions, scores = policy.select_actions(policy.critic, obs)
    rand = th.rand(3, 256, 4) * 2 - 1
    rand[..., 3] = th.where(rand[..., 3] > 0, 1.0, -1.0)
    emb = policy.critic.embed_state(obs)
    with th.no_grad():
        random_scores = policy.selector.psi(policy.critic.quantiles(emb, rand))
    # 3 × 16 CEM samples beat the median of 256 uniform ones in every state
    assert bool((scores >= random_scores.median(dim=1).values).all())
    with th.no_grad():
        again = policy.selector.psi(policy.critic.quantiles(emb, actions.unsqueeze(1)))[:, 0]
    th.testing.assert_close(again, scores)


def test_actions_are_unscaled_to_the_box_bounds():
    act = spaces.Box(np.array([0, 10, -2, 0], np.float32), np.array([1, 20, 2, 5], np.float32))
    policy = make("qtopt", act=act)
    a, _ = policy.predict(np.zeros((6, 3), np.float32), deterministic=True)
    assert np.all(a >= act.low) and np.all(a <= act.high)
    assert set(np.unique(a[:, 3])) <= {0.0, 5.0}  # binary dim at its bounds


def test_risk_sets_distortion_or_weights():
    q2f = make("q2f", risk="wang(-0.75)")
    assert q2f.selector.distortion.spec == "wang(-0.75)"
    assert make("q2f", risk="neutral").selector.distortion is None
    q2r = make("q2r", n_quantiles=10, risk="cvar(0.5)")
    th.testing.assert_close(q2r.selector.weights, th.tensor([2.0] * 5 + [0.0] * 5))
    explicit = make("q2r", n_quantiles=3, risk=[0.0, 1.0, 2.0])
    th.testing.assert_close(explicit.selector.weights, th.tensor([0.0, 1.0, 2.0]))
    with pytest.raises(ValueError, match="risk"):
        make("qtopt", risk="cvar(0.5)")


def test_default_trunks_by_image_size():
    small = spaces.Box(0, 255, (3, 64, 64), np.uint8)
    large = spaces.Box(0, 255, (3, 472, 472), np.uint8)
    assert isinstance(AutoCNN(small).trunk, NatureCNN) and AutoCNN(small).features_dim == 512
    big = AutoCNN(large)
    assert isinstance(big.trunk, QTOptCNN) and big.features_dim == 256
    assert big(th.zeros(1, 3, 472, 472)).shape == (1, 256)
    with pytest.raises(ValueError, match="too small"):
        AutoCNN(spaces.Box(0, 255, (3, 20, 20), np.uint8))
    policy = make("q2f", obs=small, cls=CnnPolicy)
    assert isinstance(policy.critic.features_extractor, AutoCNN)
    both = spaces.Dict(image=small, state=spaces.Box(-1, 1, (3,), np.float32))
    mi = make("q2f", obs=both, cls=MultiInputPolicy)
    assert mi.critic.features_dim == 512 + 3


def test_targets_start_equal_and_frozen():
    policy = make("q2f")
    for target in (policy.critic_target1, policy.critic_target2):
        for p, q in zip(policy.critic.parameters(), target.parameters(), strict=True):
            th.testing.assert_close(p, q)
            assert not q.requires_grad
    ids = {id(p) for g in policy.optimizer.param_groups for p in g["params"]}
    assert ids == {id(p) for p in policy.critic.parameters()}


def test_bad_policy_arguments():
    with pytest.raises(ValueError, match="variant"):
        make("iqn")
    with pytest.raises(ValueError, match="norm"):
        make("q2f", norm="batch")
    with pytest.raises(ValueError, match="Box"):
        MlpPolicy(OBS, spaces.Discrete(3), lr)
    with pytest.raises(ValueError, match="elites"):
        make("q2f", cem_elites=100)
    with pytest.raises(ValueError, match="unknown action_merge 'concat'; expected 'add' or 'film'"):
        make("q2f", action_merge="concat")


@pytest.mark.parametrize("variant", ["qtopt", "q2r", "q2f"])
def test_film_merge_matches_its_formula(variant):
    """x = ReLU(z ⊙ (1 + Γ φ(a)) + B φ(a)), φ(a) = [a, sin(2^k π a), cos(2^k π a)], k < 3."""
    critic = make(variant, action_merge="film").critic
    assert critic.net_args["action_merge"] == "film"
    z = critic.embed_state(th.rand(2, 3))
    actions = th.rand(2, 5, 4) * 2 - 1
    a = actions[1, 3]
    freqs = [math.pi * 2**k for k in range(3)]
    phi = th.cat(
        [a]
        + [th.tensor([math.sin(f * v) for v in a.tolist() for f in freqs])]
        + [th.tensor([math.cos(f * v) for v in a.tolist() for f in freqs])]
    )
    x = th.relu(z[1] * (1 + critic.action_scale(phi)) + critic.action_proj(phi))
    h = critic.mlp(x)
    taus = th.rand(2, 6) if variant == "q2f" else None
    if variant == "q2f":
        expected = critic.out(critic.last(h * critic.tau_embedding(taus)[1])).squeeze(-1)
    else:
        expected = critic.out(critic.last(h))
    th.testing.assert_close(critic.quantiles(z, actions, taus)[1, 3], expected)
    # the additive critic has no scale layer and keeps its saved parameters as they were
    plain = make(variant).critic
    assert not hasattr(plain, "action_scale") and "action_merge" not in plain.net_args


def test_box_scaler_maps_bounds_to_unit_interval():
    from sb3_q2opt.policies import BoxScaler

    space = spaces.Box(
        low=np.array([0.0, 0.0, 0.0, -np.inf, 2.0], np.float32),
        high=np.array([1.0, 0.3, 20.0, np.inf, 2.0], np.float32),
    )
    scaler = BoxScaler(space)
    x = th.tensor([[0.0, 0.0, 0.0, 5.0, 2.0], [1.0, 0.3, 20.0, -7.0, 2.0], [0.5, 0.15, 10.0, 0, 2]])
    y = scaler(x)
    expected = th.tensor(
        [[-1.0, -1.0, -1.0, 5.0, 2.0], [1.0, 1.0, 1.0, -7.0, 2.0], [0.0, 0.0, 0.0, 0.0, 2.0]]
    )
    assert th.allclose(y, expected, atol=1e-6)


def test_multi_input_extractor_scales_the_state_key():
    from sb3_q2opt.policies import BoxScaler, Q2OptCombinedExtractor

    space = spaces.Dict(
        image=spaces.Box(0, 255, (3, 64, 64), np.uint8),
        state=spaces.Box(np.zeros(3, np.float32), np.array([1.0, 0.3, 20.0], np.float32)),
    )
    ext = Q2OptCombinedExtractor(space)
    assert isinstance(ext.extractors["state"], BoxScaler)
    obs = {"image": th.zeros(2, 3, 64, 64), "state": th.tensor([[0, 0, 0], [1, 0.3, 20.0]])}
    out = ext(obs)
    assert out.shape == (2, ext.features_dim)
    assert th.allclose(out[:, -3:], th.tensor([[-1.0, -1, -1], [1, 1, 1]]), atol=1e-6)


@pytest.mark.parametrize("variant", ["qtopt", "q2r", "q2f"])
def test_score_actions_gives_the_score_cem_found(variant):
    policy = make(variant, risk=None if variant == "qtopt" else "cvar(0.5)")
    obs = np.random.default_rng(1).uniform(-1, 1, (5, 3)).astype(np.float32)
    best, _ = policy.predict(obs, deterministic=True)
    _, cem_scores = policy.select_actions(
        policy.critic, th.as_tensor(obs), policy._deterministic_generator(th.as_tensor(obs))
    )
    scores = policy.score_actions(obs, best[:, None, :])
    assert scores.shape == (5, 1)
    np.testing.assert_allclose(scores[:, 0], cem_scores.numpy(), rtol=0, atol=1e-6)
    # the same S actions for every state, one state, one action
    some = np.random.default_rng(2).uniform(-1, 1, (7, 4)).astype(np.float32)
    assert policy.score_actions(obs, some).shape == (5, 7)
    one = policy.score_actions(obs[0], some)
    assert one.shape == (7,)
    np.testing.assert_allclose(one, policy.score_actions(obs[:1], some)[0], atol=1e-6)
    assert policy.score_actions(obs, some[0]).shape == (5, 1)
    # a binary dimension counts as on above the middle of its bounds, as in the env
    on, half = some.copy(), some.copy()
    on[:, 3], half[:, 3] = 1.0, 0.3
    np.testing.assert_array_equal(policy.score_actions(obs, on), policy.score_actions(obs, half))


def test_score_actions_bad_input():
    policy = make("q2f")
    obs = np.zeros((2, 3), np.float32)
    with pytest.raises(ValueError, match="A = 4"):
        policy.score_actions(obs, np.zeros((3, 5)))
    with pytest.raises(ValueError, match="3 action sets for 2 observations"):
        policy.score_actions(obs, np.zeros((3, 1, 4)))
    with pytest.raises(ValueError, match="finite"):
        policy.score_actions(obs, np.full(4, np.nan))


@pytest.mark.parametrize("seeding", ["observation", "fixed"])
def test_deterministic_seeding(seeding):
    from sb3_q2opt.selector import CEMConfig

    policy = make("q2f", cem=CEMConfig(deterministic_seeding=seeding))
    obs = np.random.default_rng(3).uniform(-1, 1, (2, 3)).astype(np.float32)
    a, _ = policy.predict(obs, deterministic=True)
    np.testing.assert_array_equal(a, policy.predict(obs, deterministic=True)[0])  # reproducible
    g1 = policy._deterministic_generator(th.as_tensor(obs[:1]))
    g2 = policy._deterministic_generator(th.as_tensor(obs[1:]))
    same_start = th.equal(th.rand(4, generator=g1), th.rand(4, generator=g2))
    assert same_start == (seeding == "fixed")  # observation seeding: other states, other draws
    with pytest.raises(ValueError, match="deterministic_seeding"):
        CEMConfig(deterministic_seeding="clock")


def test_the_image_trunk_can_be_chosen_by_name():
    from sb3_q2opt.torch_layers import AutoCNN, Q2OptCombinedExtractor, QTOptCNN

    image = spaces.Box(0, 255, (3, 64, 64), np.uint8)
    assert isinstance(AutoCNN(image, trunk="qtopt").trunk, QTOptCNN)
    both = spaces.Dict(image=image, state=spaces.Box(-1, 1, (4,), np.float32))
    extractor = Q2OptCombinedExtractor(both, trunk="qtopt")
    out = extractor({"image": th.zeros(2, 3, 64, 64), "state": th.zeros(2, 4)})
    assert out.shape == (2, 256 + 4)
    with pytest.raises(ValueError, match="unknown image trunk 'resnet'"):
        AutoCNN(image, trunk="resnet")


def test_the_policy_acts_with_the_critic_acting_critic_names():
    from sb3_q2opt.selector import CEMConfig

    obs = np.random.default_rng(4).uniform(-1, 1, (3, 3)).astype(np.float32)
    actions = np.random.default_rng(5).uniform(-1, 1, (6, 4)).astype(np.float32)
    results = {}
    for acting in ("online", "average"):
        policy = make("qtopt", cem=CEMConfig(acting_critic=acting))
        with th.no_grad():  # θ̄1 drifts away from θ, as after training
            for p in policy.critic_target1.parameters():
                p.add_(0.5 * th.randn_like(p))
        chosen = policy.critic_target1 if acting == "average" else policy.critic
        assert policy.acting_critic is chosen
        a, _ = policy.predict(obs, deterministic=True)
        generator = policy._deterministic_generator(th.as_tensor(obs))
        expected, _ = policy.select_actions(chosen, th.as_tensor(obs), generator)
        np.testing.assert_array_equal(a, policy.unscale_action(expected.numpy()))
        results[acting] = (a, policy.score_actions(obs, actions))
        other = policy.critic_target2  # set_acting_critic replaces only the network acted with
        untouched = policy.critic if acting == "average" else policy.critic_target1
        policy.set_acting_critic(other)
        assert policy.acting_critic is other
        assert (policy.critic if acting == "average" else policy.critic_target1) is untouched
        assert "acting_critic" not in dict(policy.named_children())
    # the same initial θ, another θ̄1: the two settings act and score differently
    assert not np.array_equal(results["online"][1], results["average"][1])
    with pytest.raises(ValueError, match="acting_critic"):
        CEMConfig(acting_critic="target2")
