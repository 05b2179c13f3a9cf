"""grasp_gym.sim without gym: client, renderers, bodies by name, objects, shape cache."""

from __future__ import annotations

import numpy as np
import pytest

from grasp_gym.objects import ObjectSet
from grasp_gym.sim import Camera, Sim

CAM = Camera(eye=(0.0, -0.5, 0.6), target=(0.0, 0.0, 0.0))


def _egl_available() -> bool:
    try:
        sim = Sim(renderer="egl", image_size=64)
    except ValueError:
        return False
    sim.close()
    return True


EGL = _egl_available()


@pytest.fixture
def sim():
    s = Sim(renderer="tiny")
    s.create_box("floor", (0.5, 0.5, 0.01), (0.0, 0.0, -0.01))
    yield s
    s.close()


def test_bad_renderer():
    with pytest.raises(ValueError, match="renderer"):
        Sim(renderer="opengl")


@pytest.mark.parametrize(
    "renderer",
    [
        "tiny",
        pytest.param(
            "egl",
            marks=pytest.mark.skipif(
                not EGL, reason="pybullet's EGL plugin does not load on this machine"
            ),
        ),
    ],
)
def test_render_shape_and_content(renderer):
    s = Sim(renderer=renderer, image_size=48)
    try:
        assert s.renderer == renderer
        empty = s.render(CAM, 48)
        s.create_box("box", (0.1, 0.1, 0.1), (0.0, 0.0, 0.1), rgba=(1.0, 0.0, 0.0, 1.0))
        img = s.render(CAM, 48)
        assert img.shape == (48, 48, 3) and img.dtype == np.uint8
        # The red box fills the image centre.
        r, g, b = img[24, 24].astype(int)
        assert r > 100 and r > 2 * g and r > 2 * b
        assert not np.array_equal(img, empty)
    finally:
        s.close()


def test_auto_renderer_picks_by_size():
    small = Sim(renderer="auto", image_size=64)
    assert small.renderer == "tiny"
    small.close()
    big = Sim(renderer="auto", image_size=472)
    assert big.renderer == ("egl" if EGL else "tiny")
    big.close()


def test_bodies_by_name(sim):
    assert "floor" in sim.bodies
    with pytest.raises(ValueError, match="already exists"):
        sim.create_box("floor", (0.1, 0.1, 0.1), (0.0, 0.0, 0.0))
    with pytest.raises(KeyError, match="no body named"):
        sim.body("nope")


def test_two_clients_are_independent():
    a, b = Sim(renderer="tiny"), Sim(renderer="tiny")
    try:
        a.create_box("box", (0.05, 0.05, 0.05), (0.0, 0.0, 1.0), mass=1.0)
        b.create_box("box", (0.05, 0.05, 0.05), (0.0, 0.0, 1.0), mass=1.0)
        a.step(60)
        assert a.base_pose("box")[0][2] < 0.9
        assert b.base_pose("box")[0][2] == pytest.approx(1.0)
    finally:
        a.close()
        b.close()


def test_procedural_object_falls_onto_the_floor(sim):
    spec = ObjectSet("procedural", "train", 0)[3]
    sim.load_object("obj", spec, (0.0, 0.0, 0.1))
    sim.step(240)
    pos, _ = sim.base_pose("obj")
    lo, hi = sim.bounds("obj")
    assert lo[2] == pytest.approx(0.0, abs=0.005)  # resting on the floor, not through it
    assert hi[2] - lo[2] <= float(np.max(spec.extents)) + 1e-6
    assert abs(sim.base_velocity("obj")[0][2]) < 0.02  # no longer falling (it may roll)
    assert sim.total_mass("obj") == pytest.approx(spec.mass)
    assert sim.num_links("obj") == len(spec.parts) - 1


def test_shapes_cached_across_reloads(sim):
    spec = ObjectSet("procedural", "train", 0)[5]
    sim.load_object("a", spec, (0.0, 0.0, 0.1))
    shapes = sim._shape_cache[spec.name]
    sim.remove_body("a")
    assert "a" not in sim.bodies
    sim.load_object("a", spec, (0.0, 0.0, 0.1))
    assert sim._shape_cache[spec.name] is shapes
    assert len(sim._shape_cache) == 1


def test_random_urdf_object(sim):
    spec = ObjectSet("random_urdfs", "train", 0)[0]
    sim.load_object("u", spec, (0.0, 0.0, 0.1))
    sim.step(120)
    assert sim.base_pose("u")[0][2] < 0.1
    assert sim.total_mass("u") == pytest.approx(spec.mass)


def test_save_restore_state(sim):
    sim.create_box("box", (0.02, 0.02, 0.02), (0.0, 0.0, 0.5), mass=0.1)
    state = sim.save_state()
    sim.step(50)
    moved = sim.base_pose("box")[0]
    sim.restore_state(state)
    assert sim.base_pose("box")[0][2] == pytest.approx(0.5)
    sim.step(50)
    np.testing.assert_array_equal(sim.base_pose("box")[0], moved)
    sim.remove_state(state)


def test_close_twice_and_use_after_close():
    s = Sim(renderer="tiny")
    s.close()
    s.close()
    assert not s.connected
    with pytest.raises(RuntimeError, match="closed"):
        s.step()
