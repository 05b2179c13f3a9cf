"""grasp_gym.sim without gym: client, renderers, bodies by name, objects, shape cache."""

from __future__ import annotations

import numpy as np
import pytest

from grasp_gym.objects import ObjectSet, ObjectSpec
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
    assert sim.num_links("obj") == 0  # one rigid body, a compound of its convex parts


def _multi_part(split_size: int = 40) -> object:
    objs = ObjectSet("procedural", "train", 0)
    return next(objs[i] for i in range(split_size) if len(objs[i].parts) >= 3)


def test_compound_object_has_every_part_for_collision(sim):
    spec = _multi_part()
    sim.load_object("obj", spec, (0.0, 0.0, 0.2))
    shapes = sim.client.getCollisionShapeData(sim.body("obj"), -1)
    assert len(shapes) == len(spec.parts)


def test_bounds_are_the_hull_vertices_in_the_world(sim):
    # The base pose pybullet reports is the inertial frame, not the object frame: the stored
    # vertices must be in the inertial frame for bounds (and the oracle) to be right.
    spec = _multi_part()
    orn = (0.3, -0.2, 0.5, 0.787)
    orn = tuple(np.asarray(orn) / np.linalg.norm(orn))
    pos = np.array([0.05, -0.02, 0.3])
    sim.load_object("obj", spec, pos, orn)
    rot = np.asarray(sim.client.getMatrixFromQuaternion(orn)).reshape(3, 3)
    world = np.concatenate(spec.parts) @ rot.T + pos
    lo, hi = sim.bounds("obj")
    np.testing.assert_allclose(lo, world.min(axis=0), atol=1e-6)
    np.testing.assert_allclose(hi, world.max(axis=0), atol=1e-6)
    alo, ahi = sim.aabb("obj")  # pybullet's (padded, loose) AABB contains the tight bounds
    assert np.all(alo <= lo + 1e-6) and np.all(ahi >= hi - 1e-6)
    # body_vertices: the same hull vertices (the parts' hulls, each vertex of a part once)
    verts = sim.body_vertices("obj")
    assert verts.shape == (sum(len(part) for part in spec.parts), 3)
    np.testing.assert_allclose(np.sort(verts, axis=0), np.sort(world, axis=0), atol=1e-6)


def test_body_vertices_of_other_bodies_are_their_bounds_corners(sim):
    lo, hi = sim.bounds("floor")
    corners = sim.body_vertices("floor")
    assert corners.shape == (8, 3)
    np.testing.assert_allclose(corners.min(axis=0), lo)
    np.testing.assert_allclose(corners.max(axis=0), hi)
    assert len({tuple(c) for c in corners}) == 8
    with pytest.raises(KeyError, match="no body named"):
        sim.body_vertices("nothing")


def test_collision_hulls_are_the_spec_parts(sim):
    # Each child of the compound collision shape has exactly its part's hull vertices (pybullet
    # builds the collision hulls from a points-only file, the visual from the triangles).
    objs = ObjectSet("procedural", "train", 0)
    for index in range(12):
        spec = objs[index]
        sim.load_object("obj", spec, (0.0, 0.0, 0.5))
        body = sim.body("obj")
        # the mesh data is in the inertial frame, the parts in the object frame: rotate them
        rot = np.asarray(sim.client.getMatrixFromQuaternion(sim.base_pose("obj")[1])).reshape(3, 3)
        for k, part in enumerate(spec.parts):
            count, verts = sim.client.getMeshData(body, -1, collisionShapeIndex=k)
            got = np.asarray(verts) @ rot.T  # back to the object frame
            want = np.asarray(part)
            assert count == len(want), f"object {index}, part {k}: {count} vs {len(want)} vertices"
            dist = np.linalg.norm(got[:, None, :] - want[None, :, :], axis=2)
            # same point sets: every vertex has a partner within 20 µm, both ways (the file has
            # 6 digits, pybullet's transforms are float32; parts are centimetres across)
            assert dist.min(axis=0).max() < 2e-5 and dist.min(axis=1).max() < 2e-5
        sim.remove_body("obj")


def test_inertia_of_a_box_part_is_exact(sim):
    half = np.array([0.03, 0.02, 0.01])
    corners = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)]) * half
    spec = ObjectSpec(
        name="box",
        parts=(corners,),
        urdf=None,
        mass=0.2,
        lateral_friction=0.8,
        rgba=(1.0, 0.0, 0.0, 1.0),
    )
    sim.load_object("box", spec, (0.0, 0.0, 0.3))
    info = sim.client.getDynamicsInfo(sim.body("box"), -1)
    side = 2 * half
    expected = (
        0.2
        / 12.0
        * np.array(
            [side[1] ** 2 + side[2] ** 2, side[0] ** 2 + side[2] ** 2, side[0] ** 2 + side[1] ** 2]
        )
    )
    np.testing.assert_allclose(sorted(info[2]), sorted(expected), rtol=1e-6)
    np.testing.assert_allclose(info[3], 0.0, atol=1e-9)  # the COM is the object-frame origin
    np.testing.assert_allclose(sim.base_pose("box")[0], [0.0, 0.0, 0.3], atol=1e-9)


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


def test_closing_one_egl_sim_leaves_the_others_rendering():
    # pybullet's EGL plugin holds one display per process: disconnecting a second EGL client
    # used to destroy the first one's, whose next image was a segfault
    first = Sim(renderer="auto", image_size=200)
    if first.renderer != "egl":
        first.close()
        pytest.skip("pybullet's EGL plugin does not load here")
    camera = Camera(eye=(0.0, -1.0, 1.0), target=(0.0, 0.0, 0.0))
    second = Sim(renderer="egl", image_size=200)
    assert second.renderer == "egl"
    expected = second.render(camera, 32)
    second.close()
    assert np.array_equal(first.render(camera, 32), expected)  # still alive, same image
    third = Sim(renderer="auto", image_size=200)
    first.close()
    assert third.render(camera, 32).shape == (32, 32, 3)
    third.close()
    assert not Sim._egl_parked and Sim._egl_users == 0
