"""The only module of grasp_gym that imports pybullet.

:class:`Sim` owns one pybullet physics client (``pybullet.DIRECT``, never the global client),
so that several environments can live in one process. It chooses the renderer (the EGL plugin
when it loads, else TinyRenderer), steps the physics with a fixed time step, keeps bodies by
name, builds procedural objects from their convex parts and caches their collision and visual
shapes for the life of the client (pybullet leaks memory when shapes are recreated, so bodies
that persist across episodes are loaded once and only objects are removed and re-added).
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import pkgutil
import shutil
import sys
import tempfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from grasp_gym.objects import convex_hull

RENDERERS = ("auto", "egl", "tiny")

# Below this image size TinyRenderer is faster than EGL on llvmpipe (measured on a 2-core CPU:
# 64x64 TinyRenderer ~3 ms vs EGL ~10 ms for this scene; 472x472 TinyRenderer ~60 ms vs EGL ~25 ms).
AUTO_EGL_MIN_SIZE = 160


def _c_library() -> ctypes.CDLL | None:
    """The C library of this process (for ``fflush``), or None where it cannot be opened."""
    try:
        return ctypes.CDLL(None)
    except (OSError, TypeError):  # TypeError: Windows has no "this process" handle
        return None


_LIBC = _c_library()


@contextlib.contextmanager
def _silenced_c_output() -> Iterator[None]:
    """Send the process's C-level stdout and stderr (fds 1 and 2) to /dev/null for the block.

    pybullet prints its build time when imported and a bare ``argv[0]=`` line from C when a
    client connects; its EGL plugin
    prints its device choice when it loads, the GL vendor at its first images and a goodbye when
    it unloads. Python's ``sys.stdout`` redirection cannot catch those. C's stdio buffers are
    flushed before the descriptors are restored, so nothing buffered leaks out afterwards.
    """
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):  # a closed or replaced stream: nothing to flush
            stream.flush()
    devnull = os.open(os.devnull, os.O_WRONLY)
    saved: list[tuple[int, int]] = []
    try:
        for fd in (1, 2):
            try:
                saved.append((fd, os.dup(fd)))
            except OSError:  # not open in this process
                continue
            os.dup2(devnull, fd)
        yield
    finally:
        if _LIBC is not None:
            _LIBC.fflush(None)
        for fd, copy in saved:
            os.dup2(copy, fd)
            os.close(copy)
        os.close(devnull)


# pybullet prints "pybullet build time: ..." from C when it is imported: keep it off the screen
with _silenced_c_output():
    import pybullet  # noqa: E402
    import pybullet_data  # noqa: E402
    from pybullet_utils import bullet_client  # noqa: E402


@dataclass(frozen=True)
class Camera:
    """A fixed pinhole camera.

    :param eye: camera position (m).
    :param target: point the camera looks at (m).
    :param up: up vector.
    :param fov: vertical field of view (degrees).
    :param near: near clipping plane (m).
    :param far: far clipping plane (m).
    """

    eye: tuple[float, float, float]
    target: tuple[float, float, float]
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    fov: float = 50.0
    near: float = 0.05
    far: float = 3.0


@dataclass(frozen=True)
class Contact:
    """One contact point reported by the physics engine."""

    body_a: int
    body_b: int
    link_a: int
    link_b: int
    normal_force: float


class Sim:
    """One pybullet client with a fixed time step, named bodies and a renderer.

    :param renderer: ``"auto"`` (EGL for images of at least :data:`AUTO_EGL_MIN_SIZE` pixels when
        the plugin loads, else TinyRenderer), ``"egl"`` (error if the plugin cannot load) or
        ``"tiny"``. Several EGL Sims may live in one process; as pybullet's plugin shares one
        display among them, a closed one is emptied at once and disconnected with the last.
    :param image_size: the side of the square images :meth:`render` will mostly produce; only used
        by ``renderer="auto"`` to pick the faster renderer.
    :param time_step: physics time step (s).
    :param solver_iterations: constraint-solver iterations per time step.
    :param gravity: gravitational acceleration along z (m/s^2).
    :raises ValueError: unknown renderer, or ``"egl"`` requested where the plugin does not load.
    """

    _egl_users = 0  # live Sims of this process that loaded the EGL plugin
    _egl_parked: list = []  # closed EGL clients, disconnected when the last EGL Sim closes

    def __init__(
        self,
        renderer: str = "auto",
        image_size: int = 472,
        time_step: float = 1.0 / 240.0,
        solver_iterations: int = 20,
        gravity: float = -9.81,
    ) -> None:
        if renderer not in RENDERERS:
            raise ValueError(f"renderer must be one of {RENDERERS}, got {renderer!r}")
        if not time_step > 0:
            raise ValueError(f"time_step must be positive, got {time_step!r}")
        if int(solver_iterations) < 1:
            raise ValueError(f"solver_iterations must be >= 1, got {solver_iterations!r}")
        self.time_step = float(time_step)
        self.bodies: dict[str, int] = {}
        self._shape_cache: dict[str, _ObjectShapes] = {}
        self._mesh_dir: str | None = None
        self._mesh_count = 0
        self._body_vertices: dict[str, np.ndarray] = {}  # hull vertices of procedural bodies
        self._camera_cache: dict[tuple[Camera, int], tuple[list[float], list[float]]] = {}
        with _silenced_c_output():  # connect prints "argv[0]=" (the options it parses)
            self.client: bullet_client.BulletClient | None = bullet_client.BulletClient(
                connection_mode=pybullet.DIRECT
            )
        self._egl_plugin = -1
        want_egl = renderer == "egl" or (renderer == "auto" and image_size >= AUTO_EGL_MIN_SIZE)
        if want_egl:
            self._egl_plugin = self._load_egl()
            if self._egl_plugin >= 0:
                Sim._egl_users += 1
            if self._egl_plugin < 0 and renderer == "egl":
                self.close()
                raise ValueError(
                    "renderer='egl' was requested but pybullet's EGL renderer plugin did not load "
                    "(needs libEGL, e.g. Mesa's libegl1 + libgl1-mesa-dri); use renderer='tiny' "
                    "or 'auto'"
                )
        self.renderer = "egl" if self._egl_plugin >= 0 else "tiny"
        # The EGL plugin sets up a render target at each of its first two images (pybullet
        # 3.2.x), and each prints "ven = <GL vendor>".
        self._quiet_renders = 2 if self.renderer == "egl" else 0
        c = self.client
        c.setAdditionalSearchPath(pybullet_data.getDataPath())
        c.setGravity(0.0, 0.0, float(gravity))
        c.setTimeStep(self.time_step)
        # enableFileCaching=0: pybullet otherwise keeps every mesh file it parsed for the life of
        # the process (about 7 kB per object file; measured by benchmarks/env_memory.py).
        c.setPhysicsEngineParameter(
            numSolverIterations=int(solver_iterations),
            deterministicOverlappingPairs=1,
            enableFileCaching=0,
        )

    # ------------------------------------------------------------------ client
    def _load_egl(self) -> int:
        loader = pkgutil.get_loader("eglRenderer")
        if loader is None:
            return -1
        try:
            with _silenced_c_output():
                plugin = self.client.loadPlugin(loader.get_filename(), "_eglRendererPlugin")
        except Exception:  # noqa: BLE001 - any failure means "not available"
            return -1
        return int(plugin)

    @property
    def connected(self) -> bool:
        """Whether the client is still open."""
        return self.client is not None

    def _c(self) -> bullet_client.BulletClient:
        if self.client is None:
            raise RuntimeError("the simulation has been closed")
        return self.client

    def close(self) -> None:
        """Disconnect the client (safe to call more than once)."""
        if self.client is None:
            return
        client, self.client = self.client, None
        try:
            if self._egl_plugin >= 0:
                Sim._egl_users -= 1
                if Sim._egl_users > 0:
                    # pybullet's EGL plugin holds one display per process: disconnecting this
                    # client would destroy the other live clients' too (their next image is a
                    # segfault). Empty it now; disconnect it with the last EGL client.
                    client.resetSimulation()
                    Sim._egl_parked.append((client, self._egl_plugin))
                else:
                    for parked, plugin in [*Sim._egl_parked, (client, self._egl_plugin)]:
                        with _silenced_c_output():
                            parked.unloadPlugin(plugin)
                        parked.disconnect()
                    Sim._egl_parked.clear()
            else:
                client.disconnect()
        except pybullet.error:
            pass
        self._egl_plugin = -1
        self.bodies.clear()
        self._shape_cache.clear()
        if self._mesh_dir is not None:
            shutil.rmtree(self._mesh_dir, ignore_errors=True)
            self._mesh_dir = None

    def __del__(self) -> None:
        with contextlib.suppress(Exception):
            self.close()

    # ------------------------------------------------------------------ physics
    def step(self, n: int = 1) -> None:
        """Advance the physics by ``n`` fixed time steps."""
        c = self._c()
        for _ in range(int(n)):
            c.stepSimulation()

    def set_time_step(self, time_step: float) -> None:
        """Change the physics time step (s)."""
        self.time_step = float(time_step)
        self._c().setTimeStep(self.time_step)

    def save_state(self) -> int:
        """Snapshot the physics state in memory; returns its id for :meth:`restore_state`."""
        return int(self._c().saveState())

    def restore_state(self, state_id: int) -> None:
        """Restore a snapshot made by :meth:`save_state`."""
        self._c().restoreState(stateId=int(state_id))

    def remove_state(self, state_id: int) -> None:
        """Free a snapshot made by :meth:`save_state`."""
        self._c().removeState(int(state_id))

    # ------------------------------------------------------------------ bodies
    def _register(self, name: str, body: int) -> int:
        if name in self.bodies:
            raise ValueError(f"a body named {name!r} already exists")
        self.bodies[name] = body
        return body

    def load_urdf(
        self,
        name: str,
        path: str,
        position: Sequence[float] = (0.0, 0.0, 0.0),
        orientation: Sequence[float] = (0.0, 0.0, 0.0, 1.0),
        fixed_base: bool = False,
        scale: float = 1.0,
    ) -> int:
        """Load a URDF (absolute, or relative to ``pybullet_data``) as body ``name``."""
        body = self._c().loadURDF(
            path,
            basePosition=list(position),
            baseOrientation=list(orientation),
            useFixedBase=bool(fixed_base),
            globalScaling=float(scale),
        )
        return self._register(name, body)

    def create_box(
        self,
        name: str,
        half_extents: Sequence[float],
        position: Sequence[float],
        rgba: Sequence[float] = (0.6, 0.6, 0.6, 1.0),
        mass: float = 0.0,
    ) -> int:
        """Create a box body (static when ``mass == 0``)."""
        c = self._c()
        col = c.createCollisionShape(pybullet.GEOM_BOX, halfExtents=list(half_extents))
        vis = c.createVisualShape(pybullet.GEOM_BOX, halfExtents=list(half_extents), rgbaColor=rgba)
        body = c.createMultiBody(
            baseMass=float(mass),
            baseCollisionShapeIndex=col,
            baseVisualShapeIndex=vis,
            basePosition=list(position),
        )
        return self._register(name, body)

    def _object_shapes(self, spec: Any) -> _ObjectShapes:
        """One compound collision shape and one visual shape for a procedural object; cached.

        All convex parts go into one OBJ file, one ``o`` group per part: pybullet turns such a
        file into a compound of convex hulls (one per group) for collision and draws all groups
        as the visual. Built once per ``spec.name`` and reused for the life of the client.
        """
        cached = self._shape_cache.get(spec.name)
        if cached is not None:
            return cached
        c = self._c()
        hulls = []
        for i, raw in enumerate(spec.parts):
            part = np.asarray(raw, dtype=np.float64)
            if part.ndim != 2 or part.shape[1] != 3 or len(part) < 4:
                raise ValueError(
                    f"object {spec.name!r}: part {i} must be a (V>=4, 3) vertex array, "
                    f"got shape {part.shape}"
                )
            faces = spec.faces[i] if len(spec.faces) == len(spec.parts) else None
            if faces is None:  # not a hull given with its faces: take the points' convex hull
                part, faces = convex_hull(part)[:2]
            hulls.append((part, np.asarray(faces, dtype=np.int64)))
        moments, axes = np.linalg.eigh(_compound_inertia(hulls))
        if np.linalg.det(axes) < 0:
            axes[:, 0] = -axes[:, 0]
        # EGL draws only meshes from files (not vertex lists); TinyRenderer draws both. The
        # collision file lists each hull vertex once (see _write_obj): pybullet adds a hull point
        # per triangle corner and never gives the unused capacity back.
        col_path = self._write_obj(hulls, points_only=True)
        col = c.createCollisionShape(pybullet.GEOM_MESH, fileName=col_path)
        os.remove(col_path)  # parsed; only the visual's file is read again (EGL)
        path = self._write_obj(hulls)
        vis = c.createVisualShape(
            pybullet.GEOM_MESH,
            fileName=path,
            rgbaColor=list(spec.rgba),
            specularColor=[0.1, 0.1, 0.1],
        )
        if col < 0 or vis < 0:
            raise RuntimeError(f"pybullet could not build the shapes of object {spec.name!r}")
        verts = np.concatenate([h[0] for h in hulls])
        shapes = _ObjectShapes(
            collision=col,
            visual=vis,
            axes=_quaternion(axes),
            moments_per_kg=np.maximum(moments, 1e-12),
            # hull vertices in the inertial frame (pybullet reports a base's pose in that frame)
            vertices=verts @ axes,
        )
        self._shape_cache[spec.name] = shapes
        return shapes

    def _write_obj(
        self, hulls: list[tuple[np.ndarray, np.ndarray]], points_only: bool = False
    ) -> str:
        """The parts' hulls as one OBJ file, one ``o`` group per part.

        For the visual (default): the hulls' triangles, flat-shaded. For collision
        (``points_only``): each hull's vertices referenced once, three to a (possibly degenerate)
        triangle. pybullet's OBJ loader turns each group into the convex hull of the points its
        faces reference, so both files give the same hulls; but it adds one point per triangle
        corner (about 6 per vertex for a closed hull) and keeps that capacity for the life of the
        process: 9.5 kB per hull with the triangles against 3.5 kB with the points only (measured
        with the train objects; see docs/env.md, "Memory").
        """
        if self._mesh_dir is None:
            self._mesh_dir = tempfile.mkdtemp(prefix="grasp_gym_meshes_")
        kind = "collision" if points_only else "visual"
        path = os.path.join(self._mesh_dir, f"object{self._mesh_count}_{kind}.obj")
        self._mesh_count += 1
        lines: list[str] = []
        v_off = n_off = 0
        for k, (verts, tris) in enumerate(hulls):
            lines.append(f"o part{k}")
            lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in verts]
            if points_only:
                idx = np.arange(len(verts))
                idx = np.concatenate([idx, np.full(-len(idx) % 3, idx[-1])]).reshape(-1, 3)
                lines += [f"f {a + 1 + v_off} {b + 1 + v_off} {d + 1 + v_off}" for a, b, d in idx]
                v_off += len(verts)
                continue
            a, b, cc = verts[tris[:, 0]], verts[tris[:, 1]], verts[tris[:, 2]]
            normals = np.cross(b - a, cc - a)
            normals /= np.linalg.norm(normals, axis=1, keepdims=True)
            lines += [f"vn {x:.6f} {y:.6f} {z:.6f}" for x, y, z in normals]
            lines += [
                f"f {t[0] + 1 + v_off}//{j + 1 + n_off} {t[1] + 1 + v_off}//{j + 1 + n_off} "
                f"{t[2] + 1 + v_off}//{j + 1 + n_off}"
                for j, t in enumerate(tris)
            ]
            v_off += len(verts)
            n_off += len(tris)
        with open(path, "w") as fh:
            fh.write("\n".join(lines) + "\n")
        return path

    def load_object(
        self,
        name: str,
        spec: Any,
        position: Sequence[float],
        orientation: Sequence[float] = (0.0, 0.0, 0.0, 1.0),
    ) -> int:
        """Add an object (an ``ObjectSpec``) as body ``name``.

        A procedural object (``spec.parts``) becomes one rigid body with no links: a compound
        collision shape of its convex parts, the inertial frame at the object-frame origin (the
        centre of mass, by the ``ObjectSpec`` contract) along the principal axes of the parts'
        hulls at uniform density. ``position`` and ``orientation`` place the object frame;
        :meth:`base_pose` reports the inertial frame (same origin, rotated to the principal
        axes), as pybullet does. Shapes are cached per ``spec.name`` for the life of the client.
        ``random_urdfs`` objects are loaded from ``spec.urdf`` (relative to ``pybullet_data``).
        """
        c = self._c()
        if spec.parts:
            shapes = self._object_shapes(spec)
            body = c.createMultiBody(
                baseMass=float(spec.mass),
                baseCollisionShapeIndex=shapes.collision,
                baseVisualShapeIndex=shapes.visual,
                basePosition=list(position),
                baseOrientation=list(orientation),
                baseInertialFramePosition=[0.0, 0.0, 0.0],  # the COM (ObjectSpec contract)
                baseInertialFrameOrientation=list(shapes.axes),
            )
            if body >= 0:
                c.changeDynamics(
                    body, -1, localInertiaDiagonal=(shapes.moments_per_kg * spec.mass).tolist()
                )
            links = range(-1, 0)
            self._body_vertices[name] = shapes.vertices
        elif spec.urdf:
            body = c.loadURDF(
                spec.urdf, basePosition=list(position), baseOrientation=list(orientation)
            )
            c.changeDynamics(body, -1, mass=float(spec.mass))
            links = range(-1, c.getNumJoints(body))
        else:
            raise ValueError(f"object {spec.name!r} has neither parts nor a urdf")
        if body < 0:
            raise RuntimeError(f"pybullet could not create object {spec.name!r}")
        for link in links:
            c.changeDynamics(
                body,
                link,
                lateralFriction=float(spec.lateral_friction),
                spinningFriction=float(getattr(spec, "spinning_friction", 0.001)),
                rollingFriction=float(getattr(spec, "rolling_friction", 0.0001)),
            )
        return self._register(name, body)

    def remove_body(self, name: str) -> None:
        """Remove body ``name`` (its cached shapes stay for reuse)."""
        body = self.bodies.pop(name)
        self._body_vertices.pop(name, None)
        self._c().removeBody(body)

    def body(self, name: str) -> int:
        """The pybullet id of body ``name``."""
        try:
            return self.bodies[name]
        except KeyError:
            raise KeyError(f"no body named {name!r}; bodies: {sorted(self.bodies)}") from None

    def set_dynamics(self, name: str, link: int = -1, **kwargs: Any) -> None:
        """``changeDynamics`` on body ``name`` (e.g. lateralFriction=1.0)."""
        self._c().changeDynamics(self.body(name), link, **kwargs)

    def base_pose(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """Position (3,) and quaternion (4,, xyzw) of the base of body ``name``."""
        pos, orn = self._c().getBasePositionAndOrientation(self.body(name))
        return np.asarray(pos), np.asarray(orn)

    def set_base_pose(
        self, name: str, position: Sequence[float], orientation: Sequence[float]
    ) -> None:
        """Teleport the base of body ``name`` (used only while setting a scene up)."""
        self._c().resetBasePositionAndOrientation(
            self.body(name), list(position), list(orientation)
        )

    def base_velocity(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """Linear and angular velocity (3,), (3,) of the base of body ``name``."""
        lin, ang = self._c().getBaseVelocity(self.body(name))
        return np.asarray(lin), np.asarray(ang)

    def num_links(self, name: str) -> int:
        """Number of links (joints) of body ``name``, not counting the base."""
        return int(self._c().getNumJoints(self.body(name)))

    def total_mass(self, name: str) -> float:
        """Sum of the masses of all links of body ``name`` (kg)."""
        c = self._c()
        b = self.body(name)
        return float(sum(c.getDynamicsInfo(b, j)[0] for j in range(-1, c.getNumJoints(b))))

    def bounds(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """Tight world-frame bounds (min, max) of body ``name``.

        Exact from the hull vertices for procedural objects; for other bodies the union of the
        links' AABBs (pybullet pads mesh AABBs by their collision margin, a few mm).
        """
        hull = self._world_hull(name)
        if hull is not None:
            return hull.min(axis=0), hull.max(axis=0)
        lo, hi = self.aabb(name)
        for link in range(self.num_links(name)):
            llo, lhi = self.aabb(name, link)
            lo, hi = np.minimum(lo, llo), np.maximum(hi, lhi)
        return lo, hi

    def body_vertices(self, name: str) -> np.ndarray:
        """World-frame points that span body ``name``: an ``(N, 3)`` float64 array.

        For procedural objects the vertices of their convex parts' hulls (exact), for other
        bodies (URDFs, boxes) the 8 corners of :meth:`bounds`.
        """
        hull = self._world_hull(name)
        if hull is not None:
            return hull
        lo, hi = self.bounds(name)
        upper = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], dtype=bool)
        return np.where(upper, hi, lo)

    def _world_hull(self, name: str) -> np.ndarray | None:
        """Hull vertices of a procedural body in the world frame; None for other bodies."""
        verts = self._body_vertices.get(name)
        if verts is None:
            return None
        pos, orn = self._c().getBasePositionAndOrientation(self.body(name))
        rot = np.asarray(self._c().getMatrixFromQuaternion(orn)).reshape(3, 3)
        return verts @ rot.T + np.asarray(pos)

    def aabb(self, name: str, link: int = -1) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned bounding box (min, max) of a link of body ``name``."""
        lo, hi = self._c().getAABB(self.body(name), link)
        return np.asarray(lo), np.asarray(hi)

    # ------------------------------------------------------------------ joints
    def joint_names(self, name: str) -> list[str]:
        """Joint names of body ``name`` in index order."""
        c = self._c()
        b = self.body(name)
        return [c.getJointInfo(b, j)[1].decode() for j in range(c.getNumJoints(b))]

    def joint_positions(self, name: str, joints: Sequence[int]) -> np.ndarray:
        """Positions of the given joints of body ``name``."""
        states = self._c().getJointStates(self.body(name), list(joints))
        return np.array([s[0] for s in states])

    def joint_velocities(self, name: str, joints: Sequence[int]) -> np.ndarray:
        """Velocities of the given joints of body ``name``."""
        states = self._c().getJointStates(self.body(name), list(joints))
        return np.array([s[1] for s in states])

    def reset_joints(self, name: str, joints: Sequence[int], positions: Sequence[float]) -> None:
        """Teleport joints (zero velocity); used only at reset."""
        c = self._c()
        b = self.body(name)
        for j, q in zip(joints, positions, strict=True):
            c.resetJointState(b, int(j), float(q), 0.0)

    def set_joint_targets(
        self,
        name: str,
        joints: Sequence[int],
        positions: Sequence[float],
        forces: Sequence[float],
        max_velocities: Sequence[float],
        position_gain: float = 0.3,
    ) -> None:
        """Position-control the given joints (each with its force and velocity cap)."""
        c = self._c()
        b = self.body(name)
        for j, q, f, v in zip(joints, positions, forces, max_velocities, strict=True):
            c.setJointMotorControl2(
                b,
                int(j),
                pybullet.POSITION_CONTROL,
                targetPosition=float(q),
                force=float(f),
                maxVelocity=float(v),
                positionGain=float(position_gain),
            )

    def couple_joints(
        self, name: str, joint_a: int, joint_b: int, ratio: float = -1.0, max_force: float = 100.0
    ) -> int:
        """Gear-couple two joints of body ``name`` (e.g. the fingers of a parallel gripper)."""
        c = self._c()
        b = self.body(name)
        constraint = c.createConstraint(
            b,
            int(joint_a),
            b,
            int(joint_b),
            jointType=pybullet.JOINT_GEAR,
            jointAxis=[1, 0, 0],
            parentFramePosition=[0, 0, 0],
            childFramePosition=[0, 0, 0],
        )
        c.changeConstraint(constraint, gearRatio=float(ratio), erp=0.2, maxForce=float(max_force))
        return int(constraint)

    def disable_joint_damping(self, name: str) -> None:
        """Zero linear/angular damping on every link of body ``name``."""
        self.set_damping(name, 0.0, 0.0)

    def set_damping(self, name: str, linear: float, angular: float) -> None:
        """Velocity damping of every link of body ``name`` (pybullet's default is 0.04, 0.04)."""
        c = self._c()
        b = self.body(name)
        for j in range(-1, c.getNumJoints(b)):
            c.changeDynamics(b, j, linearDamping=float(linear), angularDamping=float(angular))

    # ------------------------------------------------------------------ contacts
    def contacts(self, name: str, other: str | None = None) -> list[Contact]:
        """Contact points of body ``name`` (optionally only with body ``other``)."""
        c = self._c()
        if other is None:
            pts = c.getContactPoints(bodyA=self.body(name))
        else:
            pts = c.getContactPoints(bodyA=self.body(name), bodyB=self.body(other))
        return [Contact(p[1], p[2], p[3], p[4], float(p[9])) for p in pts]

    # ------------------------------------------------------------------ rendering
    def render(self, camera: Camera, size: int, cache: bool = True) -> np.ndarray:
        """Render an RGB uint8 image (size, size, 3) from ``camera``; ``cache=False`` for a
        camera that moves (its matrices are not kept)."""
        c = self._c()
        key = (camera, int(size))
        mats = self._camera_cache.get(key)
        if mats is None:
            view = c.computeViewMatrix(list(camera.eye), list(camera.target), list(camera.up))
            proj = c.computeProjectionMatrixFOV(camera.fov, 1.0, camera.near, camera.far)
            mats = (view, proj)
            if cache:
                self._camera_cache[key] = mats
        egl = self.renderer == "egl"
        quiet = self._quiet_renders > 0
        self._quiet_renders -= int(quiet)
        with _silenced_c_output() if quiet else contextlib.nullcontext():
            _, _, rgba, _, _ = c.getCameraImage(
                int(size),
                int(size),
                viewMatrix=mats[0],
                projectionMatrix=mats[1],
                shadow=0,
                lightDirection=[0.4, -0.6, 1.0],
                renderer=pybullet.ER_BULLET_HARDWARE_OPENGL if egl else pybullet.ER_TINY_RENDERER,
                flags=pybullet.ER_NO_SEGMENTATION_MASK,
            )
        img = np.asarray(rgba, dtype=np.uint8).reshape(int(size), int(size), 4)
        return np.ascontiguousarray(img[:, :, :3])


@dataclass(frozen=True)
class _ObjectShapes:
    """pybullet shapes and mass properties of one procedural object (per unit mass)."""

    collision: int
    visual: int
    axes: tuple[float, float, float, float]  # principal axes (quaternion x, y, z, w)
    moments_per_kg: np.ndarray  # principal moments of inertia for a mass of 1 kg
    vertices: np.ndarray  # hull vertices in the inertial frame


def _compound_inertia(hulls: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """Inertia tensor about the object-frame origin, per kg, of convex parts of uniform density.

    The origin is the centre of mass by the ``ObjectSpec`` contract (:mod:`grasp_gym.objects`
    computes it with overlaps counted once); here overlapping volume counts once per part, a
    small error in the moments only. Each part's tensor is trimesh's exact closed-surface
    integral about that point.
    """
    inertia, volume = np.zeros((3, 3)), 0.0
    for verts, tris in hulls:
        props = trimesh.triangles.mass_properties(verts[tris], density=1.0, center_mass=np.zeros(3))
        inertia += props.inertia
        volume += float(props.volume)
    return inertia / volume


def _quaternion(rot: np.ndarray) -> tuple[float, float, float, float]:
    """Quaternion (x, y, z, w) of a rotation matrix."""
    x, y, z, w = Rotation.from_matrix(rot).as_quat()
    return float(x), float(y), float(z), float(w)


__all__ = ["AUTO_EGL_MIN_SIZE", "Camera", "Contact", "RENDERERS", "Sim"]
