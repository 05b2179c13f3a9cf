"""Object sets for BinGrasp: procedural convex compounds and PyBullet's ``random_urdfs``.

This module is pure data (numpy, scipy's Qhull and trimesh; no pybullet). The env turns an
:class:`ObjectSpec` into simulator bodies in ``grasp_gym/sim.py``.

## Procedural objects

Each object is a compound of 1 to :data:`MAX_PARTS` convex parts. A part is one of
:data:`PART_KINDS`:

| kind        | points hulled                                                        |
|-------------|----------------------------------------------------------------------|
| `box`       | the 8 corners of a random cuboid                                     |
| `cylinder`  | two rings of 8-16 points (a prism that approximates a cylinder)      |
| `capsule`   | a cylinder with two hemispherical caps (3 latitude rings + a pole)   |
| `ellipsoid` | 24-40 Fibonacci-sphere points scaled by three random radii           |
| `hull`      | the convex hull of 8-24 random points in a random cuboid             |

Parts get a random rotation; the first sits at the origin and every further part is centred on
the surface region of an earlier one, so parts overlap and the compound is one rigid piece. The
compound is then scaled so that its axis-aligned extents (object frame) satisfy:

- smallest extent (the width the gripper can close on) in :data:`GRASP_WIDTH_RANGE`,
  2-6 cm; the Kuka WSG-50 gripper of ``kuka_iiwa/kuka_with_gripper2.sdf`` opens to ~10 cm
  between its finger tips at the finger angle 0.3 rad that pybullet's ``kuka.py`` uses and
  closes to 0;
- largest extent at most :data:`MAX_EXTENT` (8 cm).

Every part is a convex hull with at most :data:`MAX_PART_VERTICES` vertices (collision and
render cost). Vertices are in metres in the object frame, with the compound's centre of mass at
the origin (uniform density; part overlaps counted once, see :func:`procedural_object`).

Physical properties, each drawn uniformly from its range:

| property           | range                                                            |
|--------------------|------------------------------------------------------------------|
| mass               | :data:`MASS_RANGE` = 0.05-0.2 kg (random_urdfs: 0.1 kg each)     |
| lateral friction   | :data:`LATERAL_FRICTION_RANGE` = 0.5-1.0                         |
| spinning friction  | :data:`SPINNING_FRICTION` = 0.001 (fixed)                        |
| rolling friction   | :data:`ROLLING_FRICTION` = 0.0001 (fixed)                        |
| colour             | HSV: hue 0-1, saturation :data:`SATURATION_RANGE`, value         |
|                    | :data:`VALUE_RANGE`; alpha 1                                     |

Determinism: object ``i`` of a set with seed ``s`` is a function of ``(s, global index,
GENERATOR_VERSION)`` only, through ``np.random.default_rng([s, global_index,
GENERATOR_VERSION])`` (PCG64 is platform independent). The procedural set has
:data:`PROCEDURAL_SIZE` = 1000 global indices: ``train`` is 0-899 and ``test`` 900-999.

## random_urdfs

The 1000 objects in ``pybullet_data/random_urdfs/NNN/NNN.urdf``, in sorted order. The split is
that of PyBullet's ``KukaDiverseObjectEnv._get_random_object``
(``pybullet_envs/bullet/kuka_diverse_object_gym_env.py``): test = the directories whose name ends
in ``0`` (glob ``random_urdfs/*0/*.urdf``, 100 objects), train = the rest (``*[1-9]``, 900). Mass,
lateral friction and colour are read from each URDF (they are 0.1 kg and 1.0 in pybullet 3.2.7).
"""

from __future__ import annotations

import colorsys
import functools
import os
import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field

import numpy as np
import pybullet_data  # data files only: it does not import pybullet
import trimesh
from scipy.spatial import ConvexHull, QhullError

__all__ = [
    "OBJECT_SETS",
    "OBJECT_SPLITS",
    "ObjectSpec",
    "ObjectSet",
    "convex_hull",
    "procedural_object",
    "random_urdf_paths",
    "GRASP_WIDTH_RANGE",
    "MAX_EXTENT",
    "MAX_PARTS",
    "MAX_PART_VERTICES",
    "MASS_RANGE",
    "LATERAL_FRICTION_RANGE",
    "SPINNING_FRICTION",
    "ROLLING_FRICTION",
    "PART_KINDS",
    "PROCEDURAL_SIZE",
    "PROCEDURAL_TEST_SIZE",
    "GENERATOR_VERSION",
]

OBJECT_SETS: tuple[str, ...] = ("procedural", "random_urdfs")
OBJECT_SPLITS: tuple[str, ...] = ("train", "test")

#: Bumped whenever the generator's output changes; part of every object's random stream.
GENERATOR_VERSION = 1
#: Number of global indices in the procedural set; the last PROCEDURAL_TEST_SIZE are the test set.
PROCEDURAL_SIZE = 1000
PROCEDURAL_TEST_SIZE = 100

#: Smallest axis-aligned extent of a procedural object (m): the width the gripper closes on.
GRASP_WIDTH_RANGE: tuple[float, float] = (0.02, 0.06)
#: Largest axis-aligned extent of a procedural object (m).
MAX_EXTENT = 0.08
#: Number of convex parts per procedural object: 1 to MAX_PARTS, with PART_COUNT_PROBS.
MAX_PARTS = 4
PART_COUNT_PROBS: tuple[float, ...] = (0.35, 0.3, 0.2, 0.15)
#: Upper bound on the vertices of one convex part.
MAX_PART_VERTICES = 64
PART_KINDS: tuple[str, ...] = ("box", "cylinder", "capsule", "ellipsoid", "hull")

#: Mass (kg); pybullet_data's random_urdfs objects all weigh 0.1 kg.
MASS_RANGE: tuple[float, float] = (0.05, 0.2)
LATERAL_FRICTION_RANGE: tuple[float, float] = (0.5, 1.0)
SPINNING_FRICTION = 0.001
ROLLING_FRICTION = 0.0001
#: HSV saturation and value ranges of the colour (hue is uniform in [0, 1)).
SATURATION_RANGE: tuple[float, float] = (0.4, 1.0)
VALUE_RANGE: tuple[float, float] = (0.4, 1.0)

#: Grid points per axis used to count part overlaps once in the compound's mass properties.
_OVERLAP_GRID = 16
#: Generation retries before giving up (a draw is rejected when its aspect ratio cannot fit).
_MAX_TRIES = 32

_URDF_DIR = "random_urdfs"
_URDF_NAME = re.compile(r"^\d{3}$")


@dataclass(frozen=True, eq=False)
class ObjectSpec:
    """One object, as data: the env builds a pybullet body from it.

    :param name: ``"procedural/<seed>/<split>/<index>"`` or ``"random_urdfs/<NNN>"``.
    :param parts: Convex parts, each a read-only ``(V, 3)`` float64 array of vertices in metres, in
        the object frame with the centre of mass at the origin; ``()`` for URDF objects.
    :param urdf: For ``random_urdfs``: the URDF path relative to ``pybullet_data.getDataPath()``.
    :param mass: Mass in kg.
    :param lateral_friction: Coulomb friction coefficient.
    :param rgba: Colour, components in [0, 1].
    :param faces: Triangles of each part's hull, ``(F, 3)`` int32 indices into the part's vertices,
        counter-clockwise seen from outside (for visual meshes); ``()`` for URDF objects.
    :param spinning_friction: Torsional friction coefficient.
    :param rolling_friction: Rolling friction coefficient.
    :param extents: Axis-aligned extents ``(3,)`` in metres of the object frame (for URDF objects:
        of the collision mesh, scaled; its origin is the URDF's, not necessarily the COM).
    :param volume: Volume in m^3 (procedural objects; ``0.0`` for URDF objects).
    """

    name: str
    parts: tuple[np.ndarray, ...]
    urdf: str | None
    mass: float
    lateral_friction: float
    rgba: tuple[float, float, float, float]
    faces: tuple[np.ndarray, ...] = ()
    spinning_friction: float = SPINNING_FRICTION
    rolling_friction: float = ROLLING_FRICTION
    extents: np.ndarray = field(default_factory=lambda: np.zeros(3))
    volume: float = 0.0


# --------------------------------------------------------------------------------------------
# Procedural generation
# --------------------------------------------------------------------------------------------


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    """Uniform random rotation matrix from a unit quaternion (Shoemake's method)."""
    u1, u2, u3 = rng.random(3)
    a, b = np.sqrt(1.0 - u1), np.sqrt(u1)
    x, y = a * np.sin(2 * np.pi * u2), a * np.cos(2 * np.pi * u2)
    z, w = b * np.sin(2 * np.pi * u3), b * np.cos(2 * np.pi * u3)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _ring(radius: float, n: int, z: float, phase: float) -> np.ndarray:
    ang = phase + 2 * np.pi * np.arange(n) / n
    return np.column_stack([radius * np.cos(ang), radius * np.sin(ang), np.full(n, z)])


def _part_points(kind: str, rng: np.random.Generator) -> np.ndarray:
    """Points whose convex hull is one part, at unit scale (roughly 0.2-1.4 across)."""
    if kind == "box":
        h = rng.uniform(0.2, 0.6, size=3)
        corners = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], float)
        return corners * h
    if kind == "cylinder":
        r, hh, n = rng.uniform(0.2, 0.5), rng.uniform(0.2, 0.7), int(rng.integers(8, 17))
        return np.vstack([_ring(r, n, -hh, 0.0), _ring(r, n, hh, 0.0)])
    if kind == "capsule":
        r, hh, n = rng.uniform(0.15, 0.4), rng.uniform(0.1, 0.5), int(rng.integers(8, 11))
        pts = []
        for sign in (-1.0, 1.0):
            for lat in (0.0, np.pi / 6, np.pi / 3):
                pts.append(_ring(r * np.cos(lat), n, sign * (hh + r * np.sin(lat)), lat))
            pts.append(np.array([[0.0, 0.0, sign * (hh + r)]]))
        return np.vstack(pts)
    if kind == "ellipsoid":
        radii, m = rng.uniform(0.2, 0.55, size=3), int(rng.integers(24, 41))
        k = np.arange(m) + 0.5
        zs = 1.0 - 2.0 * k / m
        phi = np.pi * (3.0 - np.sqrt(5.0)) * k
        rs = np.sqrt(1.0 - zs * zs)
        return np.column_stack([rs * np.cos(phi), rs * np.sin(phi), zs]) * radii
    if kind == "hull":
        h, m = rng.uniform(0.25, 0.6, size=3), int(rng.integers(8, 25))
        return rng.uniform(-1.0, 1.0, size=(m, 3)) * h
    raise ValueError(f"unknown part kind {kind!r}; expected one of {PART_KINDS}")


def convex_hull(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Convex hull of points, in a canonical order.

    :param points: ``(N, 3)`` points, at least 4 not coplanar
    :return: the hull's vertices ``(V, 3)`` sorted lexicographically, its triangles ``(F, 3)``
        int32 wound counter-clockwise seen from outside, and its facet planes ``(P, 4)``
        (Qhull's ``n·x + d <= 0`` inside, one per facet)
    """
    hull = ConvexHull(points)
    idx = hull.vertices
    # A canonical vertex order so the arrays do not depend on Qhull's output order.
    order = np.lexsort((points[idx, 2], points[idx, 1], points[idx, 0]))
    verts = points[idx[order]]
    remap = np.empty(len(points), dtype=np.int64)
    remap[idx[order]] = np.arange(len(idx))
    faces = remap[hull.simplices]
    # Wind every triangle counter-clockwise seen from outside (normal along Qhull's outward one).
    tri = verts[faces]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    flip = np.einsum("ij,ij->i", normal, hull.equations[:, :3]) < 0
    faces[flip] = faces[flip][:, ::-1]
    # Qhull triangulates flat facets: keep one plane per facet for the inside tests.
    planes = np.unique(np.round(hull.equations, 12), axis=0)
    return verts, faces.astype(np.int32), planes


def _compound(rng: np.random.Generator) -> list[np.ndarray]:
    """Points of 1..MAX_PARTS overlapping, randomly rotated parts (unit scale)."""
    n_parts = int(rng.choice(MAX_PARTS, p=PART_COUNT_PROBS)) + 1
    parts: list[np.ndarray] = []
    centres: list[np.ndarray] = []
    for i in range(n_parts):
        kind = PART_KINDS[int(rng.integers(len(PART_KINDS)))]
        pts = _part_points(kind, rng) @ _random_rotation(rng).T
        if i == 0:
            centre = np.zeros(3)
        else:
            parent = int(rng.integers(i))
            u = rng.normal(size=3)
            u /= np.linalg.norm(u)
            # Centre the new part between 60% and 100% of the way to the parent's surface along u.
            support = float(np.max((parts[parent] - centres[parent]) @ u))
            centre = centres[parent] + u * support * rng.uniform(0.6, 1.0)
        parts.append(pts + centre)
        centres.append(centre)
    return parts


def _mass_properties(
    verts: list[np.ndarray], faces: list[np.ndarray], eqs: list[np.ndarray]
) -> tuple[float, np.ndarray]:
    """Volume and centroid of the union of convex parts.

    Each part's volume and centroid are exact (trimesh's divergence-theorem integrals). Where parts
    overlap, the union counts the overlap once: the excess is estimated on a regular
    ``_OVERLAP_GRID``^3 grid over the region where two parts' bounding boxes intersect
    (cell-centred points inside k > 1 parts count k - 1 times), so single parts and disjoint parts
    are exact.
    """
    vols, cents = [], []
    for v, f in zip(verts, faces, strict=True):
        # trimesh's closed-surface integrals, without building (and caching in) a Trimesh.
        props = trimesh.triangles.mass_properties(v[f], skip_inertia=True)
        vols.append(props.volume)
        cents.append(props.center_mass)
    vol = float(np.sum(vols))
    moment = np.sum(np.asarray(cents) * np.asarray(vols)[:, None], axis=0)
    # Overlaps can only lie where two parts' bounding boxes intersect: grid that region only.
    boxes = [(v.min(axis=0), v.max(axis=0)) for v in verts]
    pair_lo, pair_hi = [], []
    for i in range(len(boxes)):
        for j in range(i + 1, len(boxes)):
            lo, hi = np.maximum(boxes[i][0], boxes[j][0]), np.minimum(boxes[i][1], boxes[j][1])
            if np.all(hi > lo):
                pair_lo.append(lo)
                pair_hi.append(hi)
    if pair_lo:
        lo, hi = np.min(pair_lo, axis=0), np.max(pair_hi, axis=0)
        cell = (hi - lo) / _OVERLAP_GRID
        axes = [lo[d] + cell[d] * (np.arange(_OVERLAP_GRID) + 0.5) for d in range(3)]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        in_box = [np.all((grid >= b[0]) & (grid <= b[1]), axis=1) for b in boxes]
        cand = np.flatnonzero(np.sum(in_box, axis=0) >= 2)
        pts = grid[cand]
        count = np.zeros(len(cand), dtype=np.int64)
        for eq, box in zip(eqs, in_box, strict=True):
            sel = np.flatnonzero(box[cand])
            for plane in eq:  # plane by plane, dropping points outside (small temporaries)
                sel = sel[pts[sel] @ plane[:3] + plane[3] <= 0.0]
            count[sel] += 1
        excess = np.maximum(count - 1, 0).astype(np.float64)
        dv = float(np.prod(cell))
        vol -= dv * float(excess.sum())
        moment -= dv * (excess @ pts)
    return vol, moment / vol


@functools.lru_cache(maxsize=4096)
def _procedural(seed: int, global_index: int) -> tuple:
    rng = np.random.default_rng([seed, global_index, GENERATOR_VERSION])
    for _ in range(_MAX_TRIES):
        parts = _compound(rng)
        allv = np.vstack(parts)
        ext = allv.max(axis=0) - allv.min(axis=0)
        # Reject shapes too elongated to meet both the grasp-width and the max-extent bounds.
        if ext.max() / ext.min() > MAX_EXTENT / GRASP_WIDTH_RANGE[0]:
            continue
        width = rng.uniform(*GRASP_WIDTH_RANGE)
        scale = min(width / ext.min(), MAX_EXTENT / ext.max())
        try:
            hulls = [convex_hull(p * scale) for p in parts]
        except QhullError:
            continue
        break
    else:  # pragma: no cover - never reached for the shipped ranges (checked by the tests)
        raise RuntimeError(f"could not generate procedural object {global_index} (seed {seed})")
    verts = [h[0] for h in hulls]
    faces = [h[1] for h in hulls]
    vol, com = _mass_properties(verts, faces, [h[2] for h in hulls])
    verts = [v - com for v in verts]
    for arr in (*verts, *faces):
        arr.setflags(write=False)
    allv = np.vstack(verts)
    extents = allv.max(axis=0) - allv.min(axis=0)
    extents.setflags(write=False)
    mass = float(rng.uniform(*MASS_RANGE))
    friction = float(rng.uniform(*LATERAL_FRICTION_RANGE))
    hue = rng.random()
    sat, val = rng.uniform(*SATURATION_RANGE), rng.uniform(*VALUE_RANGE)
    rgb = colorsys.hsv_to_rgb(hue, sat, val)
    rgba = (float(rgb[0]), float(rgb[1]), float(rgb[2]), 1.0)
    return tuple(verts), tuple(faces), mass, friction, rgba, extents, vol


def procedural_object(seed: int, index: int, split: str = "train") -> ObjectSpec:
    """Procedural object ``index`` of ``split`` in the set with ``seed`` (cached).

    :param seed: The set's seed, an int >= 0.
    :param index: Index within the split: 0-899 for ``"train"``, 0-99 for ``"test"``.
    :param split: ``"train"`` or ``"test"``.
    :return: The object's :class:`ObjectSpec`.
    """
    size = _split_size("procedural", split)
    seed = _check_seed(seed)
    index = _check_index(index, size)
    offset = 0 if split == "train" else PROCEDURAL_SIZE - PROCEDURAL_TEST_SIZE
    verts, faces, mass, friction, rgba, extents, vol = _procedural(seed, offset + index)
    return ObjectSpec(
        name=f"procedural/{seed}/{split}/{index}",
        parts=verts,
        urdf=None,
        mass=mass,
        lateral_friction=friction,
        rgba=rgba,
        faces=faces,
        extents=extents,
        volume=vol,
    )


# --------------------------------------------------------------------------------------------
# random_urdfs
# --------------------------------------------------------------------------------------------


@functools.lru_cache(maxsize=2)
def random_urdf_paths(split: str) -> tuple[str, ...]:
    """Sorted URDF paths (relative to ``pybullet_data.getDataPath()``) of a random_urdfs split.

    Follows ``KukaDiverseObjectEnv._get_random_object``: test = directories ending in ``0``.
    """
    _split_size("random_urdfs", split)
    root = os.path.join(pybullet_data.getDataPath(), _URDF_DIR)
    if not os.path.isdir(root):
        raise FileNotFoundError(f"pybullet_data has no {_URDF_DIR!r} directory at {root!r}")
    names = sorted(n for n in os.listdir(root) if _URDF_NAME.match(n))
    want_test = split == "test"
    paths = tuple(
        f"{_URDF_DIR}/{n}/{n}.urdf"
        for n in names
        if (n.endswith("0") == want_test) and os.path.isfile(os.path.join(root, n, f"{n}.urdf"))
    )
    expected = 100 if want_test else 900
    if len(paths) != expected:
        raise FileNotFoundError(
            f"expected {expected} random_urdfs {split} objects under {root!r}, found {len(paths)}"
        )
    return paths


def _obj_extents(path: str, scale: np.ndarray) -> np.ndarray:
    verts = []
    with open(path, encoding="utf-8", errors="replace") as fh:
        for line in fh:
            if line.startswith("v "):
                verts.append([float(x) for x in line.split()[1:4]])
    if not verts:
        return np.zeros(3)
    v = np.asarray(verts) * scale
    return v.max(axis=0) - v.min(axis=0)


@functools.lru_cache(maxsize=1024)
def _urdf_spec(rel_path: str) -> ObjectSpec:
    full = os.path.join(pybullet_data.getDataPath(), rel_path)
    link = ET.parse(full).getroot().find("link")
    if link is None:
        raise ValueError(f"URDF {rel_path!r} has no <link>")

    def value(xpath: str, attr: str, default: str) -> str:
        node = link.find(xpath)
        return node.get(attr, default) if node is not None else default

    mass = float(value("inertial/mass", "value", "1.0"))
    friction = float(value("contact/lateral_friction", "value", "0.5"))
    rolling = float(value("contact/rolling_friction", "value", "0.0"))
    spinning = float(value("contact/spinning_friction", "value", "0.0"))
    rgba_s = value("visual/material/color", "rgba", "1 1 1 1").split()
    r, g, b, a = (float(x) for x in rgba_s)
    mesh = link.find("collision/geometry/mesh")
    extents = np.zeros(3)
    if mesh is not None and mesh.get("filename"):
        scale = np.array([float(x) for x in mesh.get("scale", "1 1 1").split()])
        extents = _obj_extents(os.path.join(os.path.dirname(full), mesh.get("filename")), scale)
    extents.setflags(write=False)
    name = f"{_URDF_DIR}/{os.path.basename(os.path.dirname(rel_path))}"
    return ObjectSpec(
        name=name,
        parts=(),
        urdf=rel_path,
        mass=mass,
        lateral_friction=friction,
        rgba=(r, g, b, a),
        spinning_friction=spinning,
        rolling_friction=rolling,
        extents=extents,
    )


# --------------------------------------------------------------------------------------------
# ObjectSet
# --------------------------------------------------------------------------------------------


def _split_size(object_set: str, split: str) -> int:
    if object_set not in OBJECT_SETS:
        raise ValueError(f"unknown object_set {object_set!r}; expected one of {OBJECT_SETS}")
    if split not in OBJECT_SPLITS:
        raise ValueError(f"unknown object split {split!r}; expected one of {OBJECT_SPLITS}")
    if object_set == "procedural":
        return PROCEDURAL_TEST_SIZE if split == "test" else PROCEDURAL_SIZE - PROCEDURAL_TEST_SIZE
    return 100 if split == "test" else 900


def _check_seed(seed: int) -> int:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"object seed must be an int >= 0, got {seed!r}")
    return int(seed)


def _check_index(index: int, size: int) -> int:
    if isinstance(index, bool) or not isinstance(index, (int, np.integer)):
        raise TypeError(f"object index must be an int, got {type(index).__name__}")
    i = int(index)
    if i < 0:
        i += size
    if not 0 <= i < size:
        raise IndexError(f"object index {index} out of range for a split of {size} objects")
    return i


class ObjectSet:
    """A train or test split of an object set, indexable and deterministic.

    :param object_set: ``"procedural"`` (trimesh convex compounds, 900 train / 100 test) or
        ``"random_urdfs"`` (pybullet_data's 1000 URDF objects, KukaDiverseObjectEnv's split).
    :param split: ``"train"`` or ``"test"``; the two are disjoint.
    :param seed: Seed of the procedural set (an int >= 0); the random_urdfs set ignores it.
    :raises ValueError: Unknown ``object_set`` or ``split``, or a negative seed.
    """

    def __init__(self, object_set: str = "procedural", split: str = "train", seed: int = 0):
        self._size = _split_size(object_set, split)
        self.object_set = object_set
        self.split = split
        self.seed = _check_seed(seed)
        self._paths = random_urdf_paths(split) if object_set == "random_urdfs" else ()

    def __len__(self) -> int:
        return self._size

    def __getitem__(self, i: int) -> ObjectSpec:
        i = _check_index(i, self._size)
        if self.object_set == "procedural":
            return procedural_object(self.seed, i, self.split)
        return _urdf_spec(self._paths[i])

    def __iter__(self):
        return (self[i] for i in range(self._size))

    def sample(self, rng: np.random.Generator, k: int) -> list[ObjectSpec]:
        """``k`` objects drawn uniformly, using only ``rng`` (without replacement when possible).

        :param rng: The caller's generator (the env passes its ``np_random``).
        :param k: Number of objects, >= 0.
        """
        if not isinstance(rng, np.random.Generator):
            raise ValueError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 0:
            raise ValueError(f"number of objects k must be an int >= 0, got {k!r}")
        idx = rng.choice(self._size, size=int(k), replace=int(k) > self._size)
        return [self[int(i)] for i in idx]

    def __repr__(self) -> str:
        return f"ObjectSet({self.object_set!r}, split={self.split!r}, seed={self.seed})"
