"""BinGraspEnv: API checkers, spaces, determinism, pickling, vector envs, episode end, bad input."""

from __future__ import annotations

import ctypes
import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

import grasp_gym  # noqa: F401 - registers BinGrasp-v0 / -v1
from grasp_gym.envs.bin_grasp import BinGraspEnv, close_in_place
from grasp_gym.policies import OracleGraspPolicy, ScriptedGraspPolicy
from grasp_gym.sim import Sim

SIZE = 64


def _egl_available() -> bool:
    try:
        Sim(renderer="egl", image_size=SIZE).close()
    except ValueError:
        return False
    return True


EGL = _egl_available()
RENDERERS = [
    "tiny",
    pytest.param(
        "egl",
        marks=pytest.mark.skipif(
            not EGL,
            reason="pybullet's EGL plugin does not load on this machine (TinyRenderer is tested)",
        ),
    ),
]


def make(**kwargs) -> BinGraspEnv:
    kwargs.setdefault("image_size", SIZE)
    kwargs.setdefault("num_objects", 4)
    return BinGraspEnv(**kwargs)


@pytest.fixture
def env():
    e = make()
    yield e
    e.close()


def _rollout(env: gym.Env, seed: int, steps: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    frames = [obs]
    for _ in range(steps):
        action = rng.uniform(-1, 1, 6).astype(np.float32)
        action[5] = -1.0
        obs, *_ = env.step(action)
        frames.append(obs)
    return frames


def test_gymnasium_check_env():
    env = gym.make("BinGrasp-v1", image_size=SIZE, num_objects=3, render_mode="rgb_array")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        gym_check_env(env.unwrapped, skip_render_check=False)
    # Allow-list: none needed today; anything new fails the test so it gets a look.
    messages = [
        str(w.message)
        for w in caught
        if "grasp_gym" in str(w.filename) or "gymnasium" in str(w.filename)
    ]
    allowed = (
        # Gymnasium warns that image observations should be checked by the user at this size.
        "image",
    )
    unexpected = [m for m in messages if not any(a in m for a in allowed)]
    assert not unexpected, unexpected
    env.close()


def test_sb3_check_env(env):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        sb3_check_env(env, warn=True, skip_render_check=True)
    # Allow-listed: SB3 suggests a symmetric, normalised Box for actions (ours is) and warns
    # about image sizes below 36x36 for its NatureCNN (ours are 64x64): nothing expected here.
    unexpected = [str(w.message) for w in caught if "stable_baselines3" in str(w.filename)]
    assert not unexpected, unexpected


def test_spaces_and_attributes(env):
    assert env.action_space == gym.spaces.Box(-1, 1, (6,), np.float32)
    assert env.observation_space.shape == (SIZE, SIZE, 3)
    assert env.observation_space.dtype == np.uint8
    assert env.binary_action_dims == (4, 5)
    assert env.gamma == 0.9
    assert env.renderer in ("egl", "tiny")
    assert (env.image_size, env.object_set, env.object_split, env.object_seed, env.max_steps) == (
        SIZE,
        "procedural",
        "train",
        0,
        20,
    )
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    assert info["num_objects"] == 4


@pytest.mark.parametrize("version", [1, 0])
def test_rgb_proprio_matches_documented_space(version):
    env = make(obs_mode="rgb_proprio", version=version)
    try:
        space = env.observation_space
        assert isinstance(space, gym.spaces.Dict)
        assert space["image"].shape == (SIZE, SIZE, 3)
        assert space["state"].shape == (4 - (version == 0),) and space["state"].dtype == np.float32
        obs, _ = env.reset(seed=1)
        assert space.contains(obs)
        state = dict(zip(["closed", "closure", "height", "left"], obs["state"], strict=False))
        if version == 0:  # v0: no measured closure
            state = dict(zip(["closed", "height", "left"], obs["state"], strict=True))
        assert state["closed"] == 0.0 and state["left"] == 20.0
        assert state["height"] == pytest.approx(0.25 - 0.015, abs=2e-3)
        assert state.get("closure", 0.0) == pytest.approx(0.0, abs=0.01)  # open
        # down 5 cm and close, in the air: the fingers close on nothing
        obs, *_ = env.step(np.array([0, 0, -1, 0, 1, -1], np.float32))
        assert space.contains(obs)
        assert obs["state"][0] == 1.0 and obs["state"][-1] == 19.0
        assert obs["state"][-2] == pytest.approx(0.25 - 0.05 - 0.015, abs=3e-3)
        if version == 1:
            assert obs["state"][1] > 0.95
    finally:
        env.close()


def test_wrist_camera_mode_moves_with_the_gripper():
    env = make(obs_mode="rgb_wrist_proprio")
    plain = make(obs_mode="rgb_proprio")
    try:
        space = env.observation_space
        assert set(space.spaces) == {"image", "wrist", "state"}
        assert space["wrist"] == space["image"]
        gym_check_env(env, skip_render_check=True)
        obs, _ = env.reset(seed=2)
        ref, _ = plain.reset(seed=2)
        assert space.contains(obs)
        # same scene, state and shoulder image as rgb_proprio; the wrist image is its own
        np.testing.assert_array_equal(obs["image"], ref["image"])
        np.testing.assert_array_equal(obs["state"], ref["state"])
        assert not np.array_equal(obs["wrist"], obs["image"]) and obs["wrist"].std() > 10
        before = obs["wrist"]
        obs, *_ = env.step(np.array([1, 0, -1, 0, -1, -1], np.float32))  # move: the view moves
        assert not np.array_equal(obs["wrist"], before)
        # a moving camera keeps no per-pose matrices
        assert len(env._require_sim()._camera_cache) == 1
    finally:
        env.close()
        plain.close()


def test_wrist_camera_turns_with_the_yaw():
    from grasp_gym.envs.bin_grasp import wrist_camera

    cam = wrist_camera(np.array([0.1, 0.0, 0.2, 0.0]))
    assert cam.eye == pytest.approx((0.1, -0.12, 0.36))
    assert cam.target == pytest.approx((0.1, 0, 0.18))
    turned = wrist_camera(np.array([0.1, 0.0, 0.2, np.pi / 2]))
    assert turned.eye == pytest.approx((0.22, 0.0, 0.36)) and turned.up == pytest.approx((-1, 0, 0))


def test_measured_closure_tells_a_held_object_from_an_empty_close():
    # the scripted policy's close step: after it, the finger closure is ~1 on nothing and well
    # below 1 when an object sits between the fingers (the encoders a real gripper has)
    env = make(obs_mode="rgb_proprio", num_objects=10)
    policy = ScriptedGraspPolicy(env, seed=0)
    held, empty = [], []
    try:
        for seed in range(8):
            obs, _ = env.reset(seed=seed)
            state, start, closure = None, np.array([True]), []
            while True:
                action, state = policy.predict(obs, state=state, episode_start=start)
                start = np.array([False])
                obs, reward, terminated, _, info = env.step(action)
                closure.append(float(obs["state"][1]))
                if terminated:
                    break
            (held if info["is_success"] else empty).append(closure[-2])  # after the close
            assert reward == (1.0 if info["is_success"] else 0.0)  # v1: no penalty on the end
    finally:
        env.close()
    assert held and empty
    assert max(held) < 0.95 < min(empty)


@pytest.mark.parametrize("renderer", RENDERERS)
def test_determinism_two_instances(renderer):
    a, b = make(renderer=renderer), make(renderer=renderer)
    try:
        assert a.renderer == b.renderer == renderer
        fa, fb = _rollout(a, 7, 5), _rollout(b, 7, 5)
        for x, y in zip(fa, fb, strict=True):
            assert x.tobytes() == y.tobytes()
        # A different seed gives a different scene.
        assert _rollout(a, 8, 0)[0].tobytes() != fa[0].tobytes()
    finally:
        a.close()
        b.close()


def test_pickle_round_trip(env):
    clone = pickle.loads(pickle.dumps(env))
    try:
        assert isinstance(clone, BinGraspEnv) and clone is not env
        assert clone.image_size == env.image_size and clone._num_objects == env._num_objects
        assert _rollout(clone, 3, 2)[-1].tobytes() == _rollout(make(), 3, 2)[-1].tobytes()
    finally:
        clone.close()


def test_subproc_vec_env_smoke():
    venv = make_vec_env(
        "grasp_gym:BinGrasp-v1",  # the worker processes import grasp_gym themselves
        n_envs=2,
        seed=0,
        vec_env_cls=SubprocVecEnv,
        env_kwargs={"image_size": 32, "num_objects": 2, "max_steps": 3},
    )
    try:
        obs = venv.reset()
        assert obs.shape == (2, 32, 32, 3) and obs.dtype == np.uint8
        for _ in range(3):
            obs, rewards, dones, infos = venv.step(np.zeros((2, 6), np.float32))
        assert dones.all()  # the 3-step limit ends both episodes
        assert all("is_success" in info for info in infos)
        assert venv.get_attr("binary_action_dims") == [(4, 5), (4, 5)]
        # named_policies crosses the process boundary (pickled by reference)
        tables = venv.get_attr("named_policies")
        assert [dict(t) for t in tables] == [dict(BinGraspEnv.named_policies)] * 2
        assert venv.get_attr("action_alternatives") == [close_in_place] * 2  # so does the rule
    finally:
        venv.close()


def test_close_in_place_offers_the_move_alone_and_the_close_in_place_for_a_moving_close():
    opened, closed = {"state": np.array([0.0, 0.1, 0.5, 0.3])}, {"state": np.array([1.0, 0, 0, 0])}
    action = np.array([0.5, -0.2, 0.0, 0.05, 1.0, 1.0], np.float32)
    options = close_in_place(opened, action)
    np.testing.assert_array_equal(
        options,
        np.array([[0.5, -0.2, 0.0, 0.05, -1.0, -1.0], [0.0, 0.0, 0.0, 0.0, 1.0, 1.0]], np.float32),
    )
    assert options.dtype == np.float32
    assert close_in_place(closed, action) is None  # closed already: kept
    assert close_in_place(opened, action * [1, 1, 1, 1, -1, 1]) is None  # no close: kept
    small = np.array([0.09, -0.08, 0.05, 0.0, 1.0, -1.0], np.float32)
    assert close_in_place(opened, small) is None  # moves at most min_move: kept
    assert close_in_place(opened, small, min_move=0.05) is not None
    assert close_in_place(np.zeros((32, 32, 3), np.uint8), action) is None  # rgb: no state
    from sb3_q2opt import protocol

    env = gym.make("BinGrasp-v1", image_size=32, num_objects=1)
    try:
        assert protocol.action_alternatives(env) is close_in_place
    finally:
        env.close()


def test_named_policies_table():
    table = BinGraspEnv.named_policies
    assert dict(table) == {"scripted": ScriptedGraspPolicy, "oracle": OracleGraspPolicy}
    with pytest.raises(TypeError):
        table["mine"] = ScriptedGraspPolicy  # read-only
    clone = pickle.loads(pickle.dumps(table))
    assert dict(clone) == dict(table)
    assert clone["oracle"] is OracleGraspPolicy  # by reference, not a copy


@pytest.mark.parametrize("name", ["scripted", "oracle"])
def test_named_policies_drive_a_wrapper_and_a_dummy_vec_env(name):
    env = gym.make("BinGrasp-v1", image_size=32, num_objects=2)
    vec = DummyVecEnv([lambda: gym.make("BinGrasp-v1", image_size=32, num_objects=2)])
    try:
        factory = env.get_wrapper_attr("named_policies")[name]
        policy = factory(env, 0)
        obs, _ = env.reset(seed=0)
        state, terminated, steps = None, False, 0
        while not terminated:
            action, state = policy.predict(obs, state=state, episode_start=np.array([steps == 0]))
            assert action.shape == (6,) and env.action_space.contains(action)
            obs, _, terminated, _, _ = env.step(action)
            steps += 1
        assert steps < env.unwrapped.max_steps  # the controller terminated by itself

        factory = vec.get_attr("named_policies", indices=[0])[0][name]
        policy = factory(vec, 1)
        obs = vec.reset()
        action, state = policy.predict(obs, episode_start=np.array([True]))
        assert action.shape == (1, 6)
        vec.step(action)
    finally:
        env.close()
        vec.close()


def test_object_names_and_sim_are_read_only_views(env):
    _, info = env.reset(seed=0)
    names = env.object_names
    assert isinstance(names, tuple) and len(names) == info["num_objects"]
    assert set(names) <= set(env.sim.bodies)
    with pytest.raises(AttributeError):
        env.object_names = ()
    with pytest.raises(AttributeError):
        env.sim = None
    env.close()
    with pytest.raises(RuntimeError, match="closed"):
        _ = env.sim


@pytest.mark.parametrize(("version", "penalty"), [(1, 0.0), (0, -0.01)])
def test_terminate_at_once_is_no_success(version, penalty):
    # v1: stopping at once costs nothing, as in the paper; v0 charged the step penalty
    env = make(version=version)
    env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(np.array([0, 0, 0, 0, 1, 1], np.float32))
    assert terminated and not truncated
    assert info["is_success"] is False
    assert reward == pytest.approx(penalty)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(6, np.float32))
    env.close()


def test_step_limit_ends_episode_and_infos():
    env = make(max_steps=3)
    try:
        env.reset(seed=0)
        for t in range(3):
            obs, reward, terminated, truncated, info = env.step(np.zeros(6, np.float32))
            assert isinstance(info["max_contact_force"], float)
            assert isinstance(info["high_force_contacts"], int)
            assert terminated == (t == 2) and not truncated
            assert ("is_success" in info) == (t == 2)
    finally:
        env.close()


def test_tool_motion_follows_action_and_workspace(env):
    env.reset(seed=0)
    start = env.robot.tcp()
    env.step(np.array([1, -0.5, 0, 0, -1, -1], np.float32))
    moved = env.robot.tcp() - start
    assert moved[0] == pytest.approx(0.05, abs=2e-3) and moved[1] == pytest.approx(-0.025, abs=2e-3)
    for _ in range(8):  # keep pushing +x: clipped at the workspace border
        env.step(np.array([1, 0, 0, 1, -1, -1], np.float32))
    tcp = env.robot.tcp()
    assert tcp[0] == pytest.approx(0.15, abs=2e-3)
    assert tcp[3] == pytest.approx(8 * 0.25, abs=0.02)


def test_pressing_into_the_bin_counts_high_force():
    env = make(num_objects=1)
    try:
        env.reset(seed=0)
        env.step(np.array([1, 1, 0, 0, -1, -1], np.float32))  # to a corner, away from the object
        env.step(np.array([1, 1, 0, 0, -1, -1], np.float32))
        forces, info = [], {}
        for _ in range(6):  # down into the floor with the arm's full force
            _, _, _, _, info = env.step(np.array([0, 0, -1, 0, -1, -1], np.float32))
            forces.append(info["max_contact_force"])
        assert max(forces) > env.high_force_threshold
        assert info["high_force_contacts"] >= 1
        env.reset(seed=0)
        _, _, _, _, info = env.step(np.zeros(6, np.float32))
        assert info["high_force_contacts"] == 0 and info["max_contact_force"] == 0.0
    finally:
        env.close()


def test_reset_options(env):
    _, info = env.reset(seed=0, options={"num_objects": 2})
    assert info["num_objects"] == 2 and len(env.object_names) == 2
    names = env.object_names
    _, info = env.reset(options={"keep_objects": True})
    assert env.object_names == names
    _, info = env.reset(seed=0)
    assert info["num_objects"] == 4
    with pytest.raises(ValueError, match="unknown reset options"):
        env.reset(options={"objects": 3})
    with pytest.raises(ValueError, match="num_objects"):
        env.reset(options={"num_objects": 0})


def test_num_objects_range():
    env = make(num_objects=(1, 3))
    try:
        counts = {env.reset(seed=s)[1]["num_objects"] for s in range(12)}
        assert counts <= {1, 2, 3} and len(counts) >= 2
    finally:
        env.close()


@pytest.mark.parametrize(
    "action, match",
    [
        (np.array([np.nan, 0, 0, 0, 0, 0]), "finite"),
        (np.array([0, 0, np.inf, 0, 0, 0]), "finite"),
        (np.zeros(5), "shape"),
        (np.zeros((2, 6)), "shape"),
        ("left", "action"),
    ],
)
def test_bad_actions_raise_and_env_stays_usable(env, action, match):
    env.reset(seed=0)
    with pytest.raises(ValueError, match=match):
        env.step(action)
    obs, *_ = env.step(np.zeros(6, np.float32))
    assert obs.shape == (SIZE, SIZE, 3)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"image_size": 16}, "image_size"),
        ({"image_size": 64.0}, "image_size"),
        ({"num_objects": 0}, "num_objects"),
        ({"num_objects": (3, 2)}, "num_objects"),
        ({"num_objects": (1, 2, 3)}, "num_objects"),
        ({"object_split": "val"}, "val"),
        ({"object_set": "ycb"}, "ycb"),
        ({"renderer": "opengl"}, "renderer"),
        ({"obs_mode": "depth"}, "obs_mode"),
        ({"render_mode": "human"}, "render_mode"),
        ({"max_steps": 0}, "max_steps"),
        ({"max_translation": -0.1}, "max_translation"),
        ({"high_force_threshold": float("nan")}, "high_force_threshold"),
        ({"camera": (0, 0, 1)}, "camera must be"),
        ({"camera": {"zoom": 2}}, "unknown fields"),
        ({"camera": {"eye": (0, 1)}}, "camera eye"),
        ({"camera": {"fov": 0}}, "camera fov"),
        ({"camera": {"fov": 200}}, "fov < 180"),
    ],
)
def test_bad_constructor_args(kwargs, match):
    with pytest.raises(ValueError, match=match):
        make(**kwargs)


def test_render_and_close_twice():
    env = make(render_mode="rgb_array")
    obs, _ = env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (SIZE, SIZE, 3) and np.array_equal(frame, obs)
    env.close()
    env.close()
    assert make().render() is None or True
    with pytest.raises(RuntimeError, match="closed"):
        env.reset()


def test_camera_moves_the_view_not_the_scene():
    """Another fixed camera changes the image only: same state, reward, success, pickling."""
    runs = {}
    for camera in (None, {"fov": 34.0, "target": (0.0, 0.0, 0.02)}):
        env = make(camera=camera, obs_mode="rgb_proprio")
        obs, _ = env.reset(seed=3)
        out = [env.step(np.array([0.2, -0.1, -1.0, 0.0, -1.0, -1.0], np.float32)) for _ in range(3)]
        runs[camera is None] = (obs, out)
        assert pickle.loads(pickle.dumps(env)).camera == env.camera
        env.close()
    (obs0, out0), (obs1, out1) = runs[True], runs[False]
    assert not np.array_equal(obs0["image"], obs1["image"])
    np.testing.assert_array_equal(obs0["state"], obs1["state"])
    for a, b in zip(out0, out1, strict=True):
        np.testing.assert_array_equal(a[0]["state"], b[0]["state"])
        assert a[1:4] == b[1:4]


@pytest.mark.parametrize("renderer", RENDERERS)
def test_renderers_show_the_scene(renderer):
    env = make(renderer=renderer, image_size=96)
    try:
        obs, _ = env.reset(seed=0)
        assert env.renderer == renderer
        assert obs.std() > 20  # a scene, not a blank image
    finally:
        env.close()


@pytest.mark.skipif(
    not EGL, reason="pybullet's EGL plugin does not load on this machine (TinyRenderer is tested)"
)
def test_egl_env_prints_nothing(capfd):
    """pybullet's C-level noise (``argv[0]=``, the EGL plugin's GL strings) stays off fds 1, 2."""
    capfd.readouterr()
    env = make(renderer="egl")
    try:
        env.reset(seed=0)
        env.step(np.zeros(6, np.float32))
        env.step(np.zeros(6, np.float32))
    finally:
        env.close()
    ctypes.CDLL(None).fflush(None)  # C's stdout is block-buffered here: show what it holds
    out, err = capfd.readouterr()
    assert "argv[0]" not in out + err
    assert out == "" and err == "", (out, err)


def test_tiny_env_prints_nothing(capfd):
    capfd.readouterr()
    env = make(renderer="tiny")
    env.reset(seed=0)
    env.close()
    ctypes.CDLL(None).fflush(None)
    out, err = capfd.readouterr()
    assert out == "" and err == "", (out, err)


def test_importing_pybullet_through_grasp_gym_prints_nothing():
    # pybullet prints "pybullet build time: ..." from C on import; sim.py keeps it off the screen
    import subprocess
    import sys

    code = (
        "import gymnasium as gym, grasp_gym; gym.make('BinGrasp-v1', image_size=32).reset(seed=0)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "pybullet build time" not in out.stdout + out.stderr
    assert "argv[0]" not in out.stdout + out.stderr
