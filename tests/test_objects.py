"""Tests for grasp_gym.objects: determinism, golden values, splits, ranges, geometry."""

from __future__ import annotations

import dataclasses
import fnmatch
import hashlib
import os

import numpy as np
import pybullet_data
import pytest
import trimesh
from scipy.spatial import ConvexHull, Delaunay

from grasp_gym import objects as O
from grasp_gym.objects import OBJECT_SETS, OBJECT_SPLITS, ObjectSet, ObjectSpec


def shape_digest(spec: ObjectSpec) -> str:
    """sha256 of the vertices rounded to 1 µm, plus mass, friction and colour rounded."""
    h = hashlib.sha256()
    for part in spec.parts:
        h.update(np.round(part * 1e6).astype("<i8").tobytes())
        h.update(b"|")
    scalars = [spec.mass, spec.lateral_friction, *spec.rgba]
    h.update(np.round(np.asarray(scalars) * 1e6).astype("<i8").tobytes())
    return h.hexdigest()[:16]


@pytest.fixture(scope="module")
def train() -> list[ObjectSpec]:
    return list(ObjectSet("procedural", "train", seed=0))


@pytest.fixture(scope="module")
def test_split() -> list[ObjectSpec]:
    return list(ObjectSet("procedural", "test", seed=0))


# -- determinism ------------------------------------------------------------------------------


def test_same_seed_and_index_give_identical_arrays():
    a = ObjectSet("procedural", "train", seed=3)[5]
    O._procedural.cache_clear()  # regenerate from scratch, not from the cache
    b = ObjectSet("procedural", "train", seed=3)[5]
    assert a is not b
    assert len(a.parts) == len(b.parts)
    for pa, pb, fa, fb in zip(a.parts, b.parts, a.faces, b.faces, strict=True):
        np.testing.assert_array_equal(pa, pb)
        np.testing.assert_array_equal(fa, fb)
    for attr in ("name", "mass", "lateral_friction", "rgba", "volume"):
        assert getattr(a, attr) == getattr(b, attr)


def test_cache_returns_the_same_arrays():
    s = ObjectSet("procedural", "train", seed=0)
    assert s[7].parts[0] is s[7].parts[0]


def test_different_seed_gives_different_objects():
    a = [shape_digest(ObjectSet("procedural", "train", seed=0)[i]) for i in range(20)]
    b = [shape_digest(ObjectSet("procedural", "train", seed=1)[i]) for i in range(20)]
    assert not set(a) & set(b)
    assert len(set(a)) == 20  # different indices differ too


# Golden values: a change in the generator, numpy's PCG64 stream or Qhull shows up here. If the
# generator is changed on purpose, bump GENERATOR_VERSION and update these.
GOLDEN = {
    ("train", 0): "6427e93b85bebdf8",
    ("train", 1): "aa5cf2fa04e0cade",
    ("train", 42): "0a4170a1d64d7431",
    ("test", 0): "6a1d6cfb099455bf",
}
GOLDEN_PART_SIZES = [8, 28]
GOLDEN_MASS = 0.08784420714509691


def test_golden_checksums():
    got = {k: shape_digest(ObjectSet("procedural", k[0], seed=0)[k[1]]) for k in GOLDEN}
    assert got == GOLDEN


def test_golden_values_of_object_zero():
    spec = ObjectSet("procedural", "train", seed=0)[0]
    assert spec.name == "procedural/0/train/0"
    assert [len(p) for p in spec.parts] == GOLDEN_PART_SIZES
    assert spec.mass == pytest.approx(GOLDEN_MASS, abs=1e-9)


# -- splits -----------------------------------------------------------------------------------


def test_split_sizes():
    assert len(ObjectSet("procedural", "train")) == 900
    assert len(ObjectSet("procedural", "test")) == 100
    assert len(ObjectSet("random_urdfs", "train")) == 900
    assert len(ObjectSet("random_urdfs", "test")) == 100


def test_train_and_test_are_disjoint(train, test_split):
    assert not {s.name for s in train} & {s.name for s in test_split}
    train_shapes = {shape_digest(s) for s in train}
    test_shapes = {shape_digest(s) for s in test_split}
    assert len(train_shapes) == 900 and len(test_shapes) == 100
    assert not train_shapes & test_shapes


def test_test_split_is_the_last_global_indices():
    # test index i is global index 900 + i: the same arrays as the cache entry for that index.
    spec = ObjectSet("procedural", "test", seed=0)[3]
    np.testing.assert_array_equal(spec.parts[0], O._procedural(0, 903)[0][0])


# -- ranges and geometry ----------------------------------------------------------------------


def test_sizes_mass_friction_colour_in_documented_ranges(train):
    for spec in train[:300]:
        assert spec.urdf is None
        assert 1 <= len(spec.parts) <= O.MAX_PARTS
        assert len(spec.faces) == len(spec.parts)
        allv = np.vstack(spec.parts)
        ext = allv.max(axis=0) - allv.min(axis=0)
        np.testing.assert_allclose(ext, spec.extents)
        lo, hi = O.GRASP_WIDTH_RANGE
        assert lo - 1e-9 <= ext.min() <= hi + 1e-9, spec.name
        assert ext.max() <= O.MAX_EXTENT + 1e-9, spec.name
        assert O.MASS_RANGE[0] <= spec.mass <= O.MASS_RANGE[1]
        assert O.LATERAL_FRICTION_RANGE[0] <= spec.lateral_friction <= O.LATERAL_FRICTION_RANGE[1]
        assert spec.spinning_friction == O.SPINNING_FRICTION
        assert spec.rolling_friction == O.ROLLING_FRICTION
        assert len(spec.rgba) == 4 and spec.rgba[3] == 1.0
        assert all(0.0 <= c <= 1.0 for c in spec.rgba)
        assert max(spec.rgba[:3]) >= O.VALUE_RANGE[0] - 1e-9
        for part in spec.parts:
            assert part.dtype == np.float64 and part.ndim == 2 and part.shape[1] == 3
            assert 4 <= len(part) <= O.MAX_PART_VERTICES


def test_every_part_kind_and_count_occurs(train):
    counts = np.bincount([len(s.parts) for s in train], minlength=O.MAX_PARTS + 1)
    assert counts[0] == 0 and np.all(counts[1:] > 50)
    # vertex counts that only one kind produces: 8 (box or hull), 62 (capsule with 10 segments)
    sizes = {len(p) for s in train for p in s.parts}
    assert {8, 62} <= sizes


def test_parts_are_convex_with_outward_faces(train):
    for spec in train[:100]:
        for verts, faces in zip(spec.parts, spec.faces, strict=True):
            hull = ConvexHull(verts)
            assert sorted(hull.vertices) == list(range(len(verts)))  # every vertex is extreme
            mesh = trimesh.Trimesh(vertices=verts, faces=faces, process=False)
            assert mesh.is_watertight and mesh.is_winding_consistent
            assert mesh.volume > 0  # outward winding gives a positive signed volume
            assert mesh.volume == pytest.approx(hull.volume, rel=1e-9)


def test_volume_is_the_union_volume_and_com_is_at_origin():
    rng = np.random.default_rng(123)
    s = ObjectSet("procedural", "train", seed=0)
    multi = [s[i] for i in range(40) if len(s[i].parts) >= 3][:3]
    single = [s[i] for i in range(40) if len(s[i].parts) == 1][:3]
    assert multi and single
    for spec in single:  # exact for a single convex part
        mesh = trimesh.Trimesh(vertices=spec.parts[0], faces=spec.faces[0], process=False)
        np.testing.assert_allclose(mesh.center_mass, 0.0, atol=1e-12)
        assert spec.volume == pytest.approx(mesh.volume, rel=1e-12)
    for spec in multi:  # Monte Carlo over the union of overlapping parts
        allv = np.vstack(spec.parts)
        lo, hi = allv.min(axis=0), allv.max(axis=0)
        pts = rng.uniform(lo, hi, size=(200_000, 3))
        inside = np.zeros(len(pts), dtype=bool)
        for part in spec.parts:
            inside |= Delaunay(part).find_simplex(pts) >= 0
        np.testing.assert_allclose(pts[inside].mean(axis=0), 0.0, atol=4e-4)
        assert spec.volume == pytest.approx(inside.mean() * np.prod(hi - lo), rel=0.02)
        # overlaps are counted once: the union is smaller than the sum of the parts
        assert spec.volume < sum(ConvexHull(p).volume for p in spec.parts)


def test_arrays_are_read_only_and_spec_frozen():
    spec = ObjectSet("procedural", "train", seed=0)[0]
    with pytest.raises(ValueError):
        spec.parts[0][0, 0] = 1.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        spec.mass = 2.0  # type: ignore[misc]


# -- sample() ---------------------------------------------------------------------------------


@pytest.mark.parametrize("object_set", OBJECT_SETS)
def test_sample_uses_only_the_given_rng(object_set):
    s = ObjectSet(object_set, "train", seed=0)
    np.random.seed(7)
    global_state = np.random.get_state()[1].copy()
    a = [x.name for x in s.sample(np.random.default_rng(11), 10)]
    b = [x.name for x in s.sample(np.random.default_rng(11), 10)]
    c = [x.name for x in s.sample(np.random.default_rng(12), 10)]
    assert a == b and a != c
    assert len(set(a)) == 10  # without replacement when k <= len
    np.testing.assert_array_equal(np.random.get_state()[1], global_state)
    rng1, rng2 = np.random.default_rng(5), np.random.default_rng(5)
    s.sample(rng1, 3)
    rng2.choice(len(s), size=3, replace=False)
    assert rng1.random() == rng2.random()  # consumed exactly what one choice() consumes


def test_sample_edge_cases_and_bad_input():
    s = ObjectSet("procedural", "test", seed=0)
    assert s.sample(np.random.default_rng(0), 0) == []
    assert len(s.sample(np.random.default_rng(0), 150)) == 150  # with replacement past len
    with pytest.raises(ValueError, match="k"):
        s.sample(np.random.default_rng(0), -1)
    with pytest.raises(ValueError, match="Generator"):
        s.sample(np.random.RandomState(0), 2)  # type: ignore[arg-type]


# -- bad input --------------------------------------------------------------------------------


def test_unknown_set_or_split_raises_value_error_naming_it():
    with pytest.raises(ValueError, match=r"'ycb'.*procedural.*random_urdfs"):
        ObjectSet("ycb")
    with pytest.raises(ValueError, match=r"'val'.*train.*test"):
        ObjectSet("procedural", "val")
    with pytest.raises(ValueError, match=r"'val'.*train.*test"):
        ObjectSet("random_urdfs", "val")
    with pytest.raises(ValueError, match="seed"):
        ObjectSet("procedural", "train", seed=-1)
    assert OBJECT_SPLITS == ("train", "test")


def test_index_checks():
    s = ObjectSet("procedural", "test", seed=0)
    assert s[-1].name == "procedural/0/test/99"
    with pytest.raises(IndexError):
        s[100]
    with pytest.raises(TypeError):
        s[1.5]  # type: ignore[index]


# -- random_urdfs -----------------------------------------------------------------------------


def test_random_urdfs_paths_exist_sorted_and_follow_kuka_diverse_split():
    root = pybullet_data.getDataPath()
    train_paths = O.random_urdf_paths("train")
    test_paths = O.random_urdf_paths("test")
    assert list(train_paths) == sorted(train_paths)
    assert list(test_paths) == sorted(test_paths)
    assert not set(train_paths) & set(test_paths)
    assert len(set(train_paths) | set(test_paths)) == 1000
    # KukaDiverseObjectEnv._get_random_object: test = random_urdfs/*0/*.urdf, train = *[1-9]
    assert all(fnmatch.fnmatch(p, "random_urdfs/*0/*.urdf") for p in test_paths)
    assert all(fnmatch.fnmatch(p, "random_urdfs/*[1-9]/*.urdf") for p in train_paths)
    for p in train_paths + test_paths:
        assert not os.path.isabs(p)
        assert os.path.isfile(os.path.join(root, p))
    assert test_paths[0] == "random_urdfs/000/000.urdf"
    assert train_paths[0] == "random_urdfs/001/001.urdf"


def test_random_urdfs_specs_read_from_the_urdf():
    spec = ObjectSet("random_urdfs", "train")[15]
    assert spec.name == "random_urdfs/017" and spec.urdf == "random_urdfs/017/017.urdf"
    assert spec.parts == () and spec.faces == ()
    assert spec.mass == 0.1 and spec.lateral_friction == 1.0
    assert spec.rgba == (0.21, 0.38, 0.59, 1.0)
    assert np.all(spec.extents > 0.01) and np.all(spec.extents < 0.3)
    # the seed does not matter for the URDF set
    assert ObjectSet("random_urdfs", "train", seed=5)[15].urdf == spec.urdf
