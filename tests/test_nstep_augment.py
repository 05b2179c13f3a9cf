"""n-step returns for Dict observations and DrQ's random shift: exact values, agreement with SB3's
Box n-step buffer, and the Q2Opt switches."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from conftest import FAST, ReachEnv
from gymnasium import spaces
from stable_baselines3.common.buffers import DictReplayBuffer, NStepReplayBuffer

from sb3_q2opt import Q2Opt
from sb3_q2opt.augment import random_shift, shift_observations
from sb3_q2opt.nstep import NStepBoxReplayBuffer, NStepDictReplayBuffer, nstep_window


def _fill(buffers, steps, n_envs, seed, dones_p=0.3, timeouts_p=0.1):
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        x = rng.normal(size=(n_envs, 2)).astype(np.float32)
        nx = x + 1.0
        a = rng.uniform(-1, 1, (n_envs, 1)).astype(np.float32)
        r = rng.normal(size=n_envs).astype(np.float32)
        d = rng.random(n_envs) < dones_p
        trunc = d & (rng.random(n_envs) < timeouts_p / dones_p)
        infos = [{"TimeLimit.truncated": bool(v)} for v in trunc]
        for buf in buffers:
            if isinstance(buf, NStepDictReplayBuffer | DictReplayBuffer):
                buf.add({"x": x}, {"x": nx}, a, r, d, infos)
            else:
                buf.add(x, nx, a, r, d, infos)


@pytest.mark.parametrize("steps", [3, 7, 23])  # not full / wrapped once / many times
def test_dict_nstep_buffer_agrees_with_sb3s_box_nstep_buffer(steps):
    box = spaces.Box(-10, 10, (2,), np.float32)
    act = spaces.Box(-1, 1, (1,), np.float32)
    kw = dict(n_envs=2, n_steps=3, gamma=0.9, handle_timeout_termination=True)
    ours = NStepDictReplayBuffer(10, spaces.Dict(x=box), act, **kw)
    theirs = NStepReplayBuffer(10, box, act, **kw)
    _fill([ours, theirs], steps, 2, seed=steps)
    inds = np.arange(ours.buffer_size if ours.full else ours.pos)  # 10 // n_envs rows
    np.random.seed(1)
    a = ours._get_samples(inds)
    np.random.seed(1)
    b = theirs._get_samples(inds)
    for name in ("rewards", "dones", "discounts", "actions"):
        np.testing.assert_allclose(getattr(a, name).numpy(), getattr(b, name).numpy(), rtol=1e-6)
    np.testing.assert_allclose(a.next_observations["x"].numpy(), b.next_observations.numpy())
    np.testing.assert_allclose(a.observations["x"].numpy(), b.observations.numpy())


def test_nstep_window_exact_values():
    # one env, rows 0..5: an episode of 3 steps (rewards 0, 0, 1, ends at row 2), then 3 more
    rewards = np.array([[0.0], [0.0], [1.0], [0.5], [0.25], [0.0]], np.float32)
    ends = np.array([[False], [False], [True], [False], [False], [False]])
    start = np.array([0, 1, 2, 3, 4])
    env = np.zeros(5, dtype=int)
    returns, last, disc = nstep_window(rewards, ends, start, env, 2, 0.9, newest=4, size=6)
    np.testing.assert_allclose(returns, [0.0, 0.9, 1.0, 0.5 + 0.9 * 0.25, 0.25], rtol=1e-6)
    np.testing.assert_array_equal(last, [1, 2, 2, 4, 4])  # stops at the end and at the newest
    np.testing.assert_allclose(disc, [0.81, 0.81, 0.9, 0.81, 0.9], rtol=1e-6)


def test_nstep_window_per_sample_lengths():
    # the rows of test_nstep_window_exact_values; n = 1 for some samples: their one-step transition
    rewards = np.array([[0.0], [0.0], [1.0], [0.5], [0.25], [0.0]], np.float32)
    ends = np.array([[False], [False], [True], [False], [False], [False]])
    start = np.array([0, 1, 2, 3, 3])
    env = np.zeros(5, dtype=int)
    n = np.array([3, 1, 3, 3, 1])
    returns, last, disc = nstep_window(rewards, ends, start, env, n, 0.9, newest=5, size=6)
    np.testing.assert_allclose(returns, [0.81, 0.0, 1.0, 0.5 + 0.9 * 0.25, 0.5], rtol=1e-6)
    np.testing.assert_array_equal(last, [2, 1, 2, 5, 3])
    np.testing.assert_allclose(disc, [0.729, 0.9, 0.9, 0.729, 0.9], rtol=1e-6)


def _x_space(dict_obs: bool, size: int, bound: float) -> tuple[spaces.Space, type]:
    """An observation space of one Box ``x`` (bare or in a Dict) and the n-step buffer for it."""
    x = spaces.Box(-bound, bound, (size,), np.float32)
    return (spaces.Dict(x=x), NStepDictReplayBuffer) if dict_obs else (x, NStepBoxReplayBuffer)


def _obs_pair(dict_obs: bool, x: np.ndarray) -> tuple:
    """(observation, next observation) of ``x`` in :func:`_x_space`'s layout."""
    return ({"x": x}, {"x": x + 1}) if dict_obs else (x, x + 1)


@pytest.mark.parametrize("dict_obs", [False, True])
def test_teacher_nstep_returns_only_on_marked_rows(dict_obs):
    # one env, two 4-step episodes: the first added as the teacher's, the second as the agent's
    space, cls = _x_space(dict_obs, 2, 10)
    act = spaces.Box(-1, 1, (1,), np.float32)
    buf = cls(16, space, act, n_steps=3, gamma=0.5, n_steps_on="teacher")
    rewards = [1.0, 2.0, 4.0, 8.0]
    for episode, teacher in ((0, True), (1, False)):
        for t, r in enumerate(rewards):
            x = np.full((1, 2), 10 * episode + t, np.float32)
            obs, nxt = _obs_pair(dict_obs, x)
            info = {"teacher": True} if teacher else {}
            buf.add(
                obs, nxt, np.zeros((1, 1), np.float32), np.array([r]), np.array([t == 3]), [info]
            )
    np.testing.assert_array_equal(buf.teacher[:8, 0], [1, 1, 1, 1, 0, 0, 0, 0])
    batch = buf._get_samples(np.arange(8))
    got = batch.rewards.numpy().ravel()
    # teacher rows: up to 3 rewards, stopping at the episode's end; agent rows: their own
    np.testing.assert_allclose(got, [1 + 1 + 1, 2 + 2 + 2, 4 + 4, 8, 1, 2, 4, 8])
    np.testing.assert_allclose(
        batch.discounts.numpy().ravel(), [0.125, 0.125, 0.25, 0.5] + [0.5] * 4
    )
    nxt = batch.next_observations["x"] if dict_obs else batch.next_observations
    np.testing.assert_allclose(nxt.numpy()[:, 0], [3, 4, 4, 4, 11, 12, 13, 14])
    np.testing.assert_allclose(batch.dones.numpy().ravel(), [0, 1, 1, 1, 0, 0, 0, 1])


def test_box_nstep_buffer_with_all_agrees_with_sb3s():
    box = spaces.Box(-10, 10, (2,), np.float32)
    act = spaces.Box(-1, 1, (1,), np.float32)
    kw = dict(n_envs=2, n_steps=3, gamma=0.9, handle_timeout_termination=True)
    ours, theirs = NStepBoxReplayBuffer(10, box, act, **kw), NStepReplayBuffer(10, box, act, **kw)
    _fill([ours, theirs], 23, 2, seed=5)
    inds = np.arange(ours.buffer_size)
    np.random.seed(2)
    a = ours._get_samples(inds)
    np.random.seed(2)
    b = theirs._get_samples(inds)
    for name in ("observations", "next_observations", "rewards", "dones", "discounts"):
        np.testing.assert_allclose(getattr(a, name).numpy(), getattr(b, name).numpy(), rtol=1e-6)


@pytest.mark.parametrize("dict_obs", [False, True])
def test_q2opt_marks_the_exploration_policys_steps_as_the_teachers(dict_obs, tmp_path):
    env = ReachEnv(max_steps=3, image=40, dict_obs=dict_obs)
    policy = "MultiInputPolicy" if dict_obs else "CnnPolicy"
    settings = {**FAST, "exploration_steps": 12, "learning_starts": 12}
    model = Q2Opt(policy, env, n_steps=3, n_steps_on="teacher", **settings)
    assert type(model.replay_buffer) is (
        NStepDictReplayBuffer if dict_obs else NStepBoxReplayBuffer
    )
    model.learn(30)
    marks = model.replay_buffer.teacher[: model.replay_buffer.pos, 0]
    assert marks[:12].all() and not marks[12:].any()  # the hand-over ends the teacher's steps
    model.save(tmp_path / "m")
    loaded = Q2Opt.load(tmp_path / "m", env=env)
    assert loaded.n_steps_on == "teacher" and loaded.replay_buffer.n_steps_on == "teacher"
    model.save_replay_buffer(tmp_path / "replay")  # compact: the marks are rows as well
    loaded.load_replay_buffer(tmp_path / "replay.pkl")
    np.testing.assert_array_equal(loaded.replay_buffer.teacher, model.replay_buffer.teacher)
    # with a mix, the exploration policy's episodes after the hand-over are the teacher's too

    class Still:  # a teacher that holds still
        def predict(self, obs, state=None, episode_start=None, deterministic=False):
            return np.zeros((len(episode_start), *env.action_space.shape), np.float32), state

    settings["exploration_policy"] = Still()
    mixed = Q2Opt(policy, env, n_steps=3, n_steps_on="teacher", exploration_mix=1.0, **settings)
    mixed.learn(30)
    assert mixed.replay_buffer.teacher[: mixed.replay_buffer.pos, 0].all()


@pytest.mark.parametrize("dict_obs", [False, True])
def test_switch_sampling_marks_switches_and_draws_their_share(dict_obs):
    space, cls = _x_space(dict_obs, 1, 100)
    act = spaces.Box(-1, 1, (3,), np.float32)
    buf = cls(64, space, act, n_steps=1, gamma=0.9, switch_dims=(1,), switch_share=0.5)
    # dimension 1 per step, episodes of 5: closes at t=2, re-opens at t=4 / on from the start
    episodes = [[-1, -1, 1, 1, -1], [1, 1, 1, 1, 1], [-1, -1, -1, -1, -1]]
    row = 0
    for ep in episodes:
        for t, bit in enumerate(ep):
            x = np.array([[row]], np.float32)
            obs, nxt = _obs_pair(dict_obs, x)
            a = np.array([[0.3, bit, 1.0]], np.float32)  # dimension 2 is not watched
            buf.add(obs, nxt, a, np.array([0.0]), np.array([t == 4]), [{}])
            row += 1
    want = [2, 4, 5]  # the close, the re-open, and the next episode's first step (from off)
    np.testing.assert_array_equal(np.flatnonzero(buf.switch[:row, 0]), want)
    np.random.seed(0)
    batch = buf.sample(20_000)
    x = (batch.observations["x"] if dict_obs else batch.observations).numpy().ravel()
    share = np.isin(x, want).mean()
    assert abs(share - (0.5 + 0.5 * len(want) / row)) < 0.015  # 0.6 expected; sd 0.0035
    off = cls(64, space, act, n_steps=1, gamma=0.9)  # no share: uniform, as SB3's
    assert off.switch_share == 0.0 and off.switch_dims == ()


@pytest.mark.parametrize("dict_obs", [False, True])
def test_q2opt_switch_share_picks_a_switch_buffer_and_survives_save_load(dict_obs, tmp_path):
    env = ReachEnv(max_steps=3, image=40, dict_obs=dict_obs)
    policy = "MultiInputPolicy" if dict_obs else "CnnPolicy"
    model = Q2Opt(policy, env, switch_share=0.4, **FAST)
    assert model.switch_dims == (2,)  # ReachEnv's binary dimension (terminate)
    assert type(model.replay_buffer) is (
        NStepDictReplayBuffer if dict_obs else NStepBoxReplayBuffer
    )
    assert model.replay_buffer.switch_share == 0.4 and model.replay_buffer.n_steps == 1
    model.learn(30)
    assert model.replay_buffer.switch[: model.replay_buffer.pos].any()
    model.save(tmp_path / "m")
    loaded = Q2Opt.load(tmp_path / "m", env=env)
    assert loaded.switch_share == 0.4 and tuple(loaded.switch_dims) == (2,)
    assert loaded.replay_buffer.switch_share == 0.4
    # without the setting the replay is SB3's, as before
    assert type(Q2Opt(policy, env, **FAST).replay_buffer).__module__.startswith("stable_baselines3")


def test_nstep_buffer_rejects_bad_settings():
    box = spaces.Dict(x=spaces.Box(-1, 1, (2,), np.float32))
    act = spaces.Box(-1, 1, (1,), np.float32)
    with pytest.raises(ValueError, match="n_steps must be an int >= 1"):
        NStepDictReplayBuffer(10, box, act, n_steps=0)
    with pytest.raises(ValueError, match="gamma must be in"):
        NStepDictReplayBuffer(10, box, act, gamma=1.5)
    with pytest.raises(ValueError, match="n_steps must be an int >= 1"):
        Q2Opt("MlpPolicy", ReachEnv(), n_steps=0, **FAST)
    with pytest.raises(ValueError, match="n_steps_on must be one of 'all', 'teacher'"):
        NStepDictReplayBuffer(10, box, act, n_steps_on="expert")
    with pytest.raises(ValueError, match="n_steps_on must be one of"):
        Q2Opt("MlpPolicy", ReachEnv(), n_steps=3, n_steps_on="demos", **FAST)
    with pytest.raises(ValueError, match="n_steps_on='teacher' needs n_steps > 1"):
        Q2Opt("MlpPolicy", ReachEnv(), n_steps_on="teacher", **FAST)
    with pytest.raises(ValueError, match="optimize_memory_usage=False"):
        NStepBoxReplayBuffer(10, box["x"], act, optimize_memory_usage=True)
    for share in (1.0, -0.1, True, "0.5"):
        with pytest.raises(ValueError, match="switch_share must be a number in"):
            Q2Opt("MlpPolicy", ReachEnv(), switch_share=share, **FAST)
    with pytest.raises(ValueError, match="outside the action's 3 dimensions"):
        Q2Opt("MlpPolicy", ReachEnv(), switch_share=0.5, switch_dims=(3,), **FAST)
    with pytest.raises(ValueError, match="switch_share > 0 needs switch_dims"):
        Q2Opt("MlpPolicy", ReachEnv(), switch_share=0.5, switch_dims=(), **FAST)
    with pytest.raises(ValueError, match="switch_dims must be action indices"):
        NStepDictReplayBuffer(10, box, act, switch_dims=4, switch_share=0.5)
    with pytest.raises(ValueError, match="image_shift must be an int >= 0"):
        Q2Opt("MlpPolicy", ReachEnv(), image_shift=-1, **FAST)


@pytest.mark.parametrize("dict_obs", [False, True])
def test_q2opt_n_steps_picks_an_nstep_buffer_and_survives_save_load(dict_obs, tmp_path):
    env = ReachEnv(max_steps=3, image=40, dict_obs=dict_obs)
    policy = "MultiInputPolicy" if dict_obs else "CnnPolicy"
    model = Q2Opt(policy, env, variant="q2f", n_steps=3, image_shift=2, **FAST)
    cls = NStepDictReplayBuffer if dict_obs else NStepReplayBuffer
    assert type(model.replay_buffer) is cls
    model.learn(40)
    batch = model.replay_buffer.sample(16)
    assert batch.discounts is not None
    # every discount is γ^k for a window of k = 1..3 steps
    k = np.log(batch.discounts.numpy().ravel()) / np.log(model.gamma)
    np.testing.assert_allclose(k, np.round(k), atol=1e-4)
    assert set(np.round(k).astype(int)) <= {1, 2, 3}
    model.save(tmp_path / "m")
    loaded = Q2Opt.load(tmp_path / "m", env=env)
    assert loaded.n_steps == 3 and loaded.image_shift == 2
    assert type(loaded.replay_buffer) is cls


def test_random_shift_is_a_crop_of_the_edge_padded_image():
    x = th.arange(2 * 3 * 6 * 6, dtype=th.float32).reshape(2, 3, 6, 6)
    assert random_shift(x, 0) is x
    g = th.Generator().manual_seed(0)
    y = random_shift(x.to(th.uint8), 2, g)
    assert y.dtype == th.uint8 and y.shape == x.shape
    padded = th.nn.functional.pad(x, (2, 2, 2, 2), mode="replicate").to(th.uint8)
    for i in range(2):
        # the output is some 6×6 window of the padded image
        hits = [
            (dy, dx)
            for dy in range(5)
            for dx in range(5)
            if th.equal(padded[i, :, dy : dy + 6, dx : dx + 6], y[i])
        ]
        assert hits
    again = random_shift(x.to(th.uint8), 2, th.Generator().manual_seed(0))
    assert th.equal(again, y)  # reproducible from the generator


def test_shift_observations_touches_images_only():
    space = spaces.Dict(
        rgb=spaces.Box(0, 255, (3, 8, 8), np.uint8), state=spaces.Box(-1, 1, (4,), np.float32)
    )
    obs = {"rgb": th.randint(0, 255, (5, 3, 8, 8), dtype=th.uint8), "state": th.rand(5, 4)}
    out = shift_observations(obs, space, 2, th.Generator().manual_seed(3))
    assert out["state"] is obs["state"]
    assert out["rgb"].shape == obs["rgb"].shape and not th.equal(out["rgb"], obs["rgb"])


@pytest.mark.parametrize("dict_obs", [False, True])
def test_switch_rows_last_on_marks_each_episodes_last_close_when_it_ends(dict_obs):
    space, cls = _x_space(dict_obs, 1, 100)
    act = spaces.Box(-1, 1, (3,), np.float32)
    buf = cls(
        64, space, act, n_steps=1, gamma=0.9, switch_dims=(1,), switch_share=0.5,
        switch_rows="last_on",
    )  # fmt: skip
    # closes at 1, re-opens, closes again at 3 / on from the start / never on / closes at 2 (open)
    episodes = [[-1, 1, -1, 1, 1], [1, 1, 1, 1, 1], [-1, -1, -1, -1, -1], [-1, -1, 1, 1, 1]]
    row = 0
    for i, ep in enumerate(episodes):
        for t, bit in enumerate(ep):
            x = np.array([[row]], np.float32)
            obs, nxt = _obs_pair(dict_obs, x)
            a = np.array([[0.3, bit, 1.0]], np.float32)
            done = t == 4 and i < 3  # the last episode has not ended yet: nothing marked
            buf.add(obs, nxt, a, np.array([0.0]), np.array([done]), [{}])
            row += 1
    np.testing.assert_array_equal(np.flatnonzero(buf.switch[:row, 0]), [3, 5])
    with pytest.raises(ValueError, match="switch_rows must be one of"):
        cls(64, space, act, n_steps=1, switch_dims=(1,), switch_share=0.5, switch_rows="first")


@pytest.mark.parametrize("dict_obs", [False, True])
def test_switch_rows_before_end_marks_each_episodes_second_to_last_step(dict_obs):
    space, cls = _x_space(dict_obs, 1, 100)
    act = spaces.Box(-1, 1, (3,), np.float32)
    # no binary dimension watched: the rows depend on the episode ends only
    # 16 transitions over 2 envs: 8 rows
    buf = cls(16, space, act, n_steps=1, switch_share=0.5, switch_rows="before_end", n_envs=2)

    def add(row, done):
        x = (2 * row + np.arange(2, dtype=np.float32)).reshape(2, 1)  # row and env in x
        obs, nxt = _obs_pair(dict_obs, x)
        buf.add(obs, nxt, np.zeros((2, 3), np.float32), np.zeros(2), np.array(done), [{}, {}])

    # env 0: episodes of 3, 1 (no second-to-last step) and 4 steps; env 1: 2 and 6
    ends = [[False, False], [False, True], [True, False], [True, False], [False, False],
            [False, False], [False, False]]  # fmt: skip
    for row, done in enumerate(ends):
        add(row, done)
    np.testing.assert_array_equal(np.argwhere(buf.switch[:7]), [[0, 1], [1, 0]])
    add(7, [True, True])
    np.testing.assert_array_equal(np.argwhere(buf.switch), [[0, 1], [1, 0], [6, 0], [6, 1]])
    # the ring wraps: row 0 loses its old mark (env 1's new 1-step episode has none)
    add(8, [False, True])
    np.testing.assert_array_equal(np.argwhere(buf.switch), [[1, 0], [6, 0], [6, 1]])
    np.random.seed(0)
    got = buf.sample(2000)
    x = (got.observations["x"] if dict_obs else got.observations).numpy().ravel()
    assert 0.54 < np.isin(x, [2, 12, 13]).mean() < 0.65  # 0.5 + 0.5 * 3/16 marked


def test_before_end_needs_no_binary_dimension():
    env = ReachEnv(max_steps=3)
    with pytest.raises(ValueError, match="switch_share > 0 needs switch_dims"):
        Q2Opt("MlpPolicy", env, switch_share=0.5, switch_dims=(), **FAST)
    model = Q2Opt(
        "MlpPolicy", env, switch_share=0.5, switch_dims=(), switch_rows="before_end", **FAST
    )
    model.learn(12)
    buf = model.replay_buffer
    assert type(buf) is NStepBoxReplayBuffer and buf.switch_dims == ()
    # the step before each episode end (episodes of one step have none)
    ends = np.flatnonzero(buf.dones[: buf.pos, 0])
    starts = np.r_[0, ends[:-1] + 1]
    want = (ends - 1)[ends > starts]
    assert len(want) >= 2
    np.testing.assert_array_equal(np.flatnonzero(buf.switch[: buf.pos, 0]), want)


def test_q2opt_switch_rows_reaches_the_buffer_and_survives_save_load(tmp_path):
    env = ReachEnv(max_steps=3, image=40, dict_obs=True)
    model = Q2Opt("MultiInputPolicy", env, switch_share=0.4, switch_rows="last_on", **FAST)
    assert model.replay_buffer.switch_rows == "last_on"
    model.save(tmp_path / "m")
    loaded = Q2Opt.load(tmp_path / "m", env=env)
    assert loaded.switch_rows == "last_on" and loaded.replay_buffer.switch_rows == "last_on"
    with pytest.raises(ValueError, match="switch_rows must be one of"):
        Q2Opt("MultiInputPolicy", env, switch_share=0.4, switch_rows="every", **FAST)
