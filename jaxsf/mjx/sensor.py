"""The line laser by ``mjx.ray`` against triangle meshes of the surfaces.

An alternative to the exact B-spline sensor (:mod:`jaxsf.sensing.laser`) with the
same output (:class:`~jaxsf.sensing.laser.Scan`).  The beams (origins and the task
+z direction) come from the JAX kinematics, which MJX's site kinematics
matches to rounding; only the intersection is MuJoCo's.

Batches of different surfaces: mesh vertices are static model data, so one
scene (:func:`ray_scene`) holds a mesh geom per surface of the batch, all
meshed on the same grid in surface coordinates.  ``mjx.ray`` reads only the
geom poses (``geom_xpos``, ``geom_xmat``) from the Data, so each run builds
its own Data: its own surface posed by the run's :class:`SurfaceFrame`
(eq. 10, traced), every other surface lifted :data:`FAR` m along world z,
far out of the 0.40 m beam range.  The run names its surface by its index
in the scene (``RunParams.sensor``).

Cost: MJX tests every triangle of every mesh for every beam (no culling),
so a scan costs n_beams x n_surfaces x n_triangles triangle tests, whatever
the pose; the lifted meshes cost as much as the run's own.

Accuracy: the mesh is the piecewise-linear interpolant of s on a grid of
spacing ``resolution``; the vertical chord error is at most M r^2 / 4 (M the
largest Hessian norm, :func:`jaxsf.mjx.scene.bspline_mesh`), stored in
float32 by MuJoCo (~1e-8 m).  A beam that hits nothing within range, or
hits outside the meshed rectangle, returns no point.

A scene is used through its name (a ``LoopStatic.sensor``): :func:`register_scene`
derives the name from the content, so a name always means the same meshes.
"""
from __future__ import annotations

import hashlib
from typing import Dict, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from jaxsf.config import RobotConfig, ToolConfig
from jaxsf.mjx import scene as mjx_scene
from jaxsf.robot import kinematics
from jaxsf.sensing.laser import Scan
from jaxsf.surface.spline import BSpline, SurfaceFrame

FAR = 1.0e3  # m, how far the other runs' surfaces are lifted
# Default meshed rectangle (surface frame): the path x = 0.7 from y = -0.75 for
# 6 s at 0.25 m/s, the +-5 cm beam line 5 cm ahead, with margin for tilt.
X_RANGE = (0.6, 0.8)
Y_RANGE = (-0.8, 0.9)
RESOLUTION = 0.01  # m


class RayScene(NamedTuple):
    """A scene of surface meshes for :func:`scan`.

    mjx_model: the MJX model; data: an ``mjx.Data`` after kinematics;
    geom_ids: (n_surfaces,) geom index of each surface mesh; xpos0 (n, 3),
    xmat0 (n, 3, 3): their poses for the identity surface frame (MuJoCo
    recentres meshes, so these are not zero); n_triangles: per surface.
    """

    mjx_model: object
    data: object
    geom_ids: np.ndarray
    xpos0: np.ndarray
    xmat0: np.ndarray
    n_triangles: int
    name: str


_SCENES: Dict[str, RayScene] = {}


def ray_scene(splines: Sequence[BSpline], resolution: float = RESOLUTION,
              x_range: Sequence[float] = X_RANGE, y_range: Sequence[float] = Y_RANGE,
              robot: RobotConfig = RobotConfig(), tool: ToolConfig = ToolConfig()) -> RayScene:
    """Build (not register) the scene of one mesh per spline, in that order
    (the index a run passes), each over x_range x y_range at ``resolution`` [m]."""
    identity = SurfaceFrame(jnp.eye(3), jnp.zeros(3))
    meshes, digest = [], hashlib.sha1(repr((float(resolution), tuple(x_range), tuple(y_range))).encode())
    for i, sp in enumerate(splines):
        v, f = mjx_scene.bspline_mesh(sp, x_range, y_range, resolution)
        meshes.append(mjx_scene.SurfaceMesh(v, f, identity, f"surface{i}"))
        for leaf in sp:
            digest.update(np.ascontiguousarray(np.asarray(leaf, dtype=np.float64)).tobytes())
    if not meshes:
        raise ValueError("ray_scene needs at least one spline")
    m, mx = mjx_scene.load_mjx(mjx_scene.scene_mjcf(robot, tool, meshes, actuators=False))
    # Geom poses by C MuJoCo (static meshes: no need for an MJX pass); the
    # MJX Data only carries them to mjx.ray.
    dc = mujoco.MjData(m)
    mujoco.mj_kinematics(m, dc)
    with jax.ensure_compile_time_eval():
        d = mjx_scene.mjx_module().make_data(mx)
        d = d.replace(geom_xpos=jnp.asarray(dc.geom_xpos), geom_xmat=jnp.asarray(dc.geom_xmat).reshape(d.geom_xmat.shape))
    ids = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, s.name) for s in meshes])
    return RayScene(mx, d, ids, dc.geom_xpos[ids].copy(), dc.geom_xmat.reshape(-1, 3, 3)[ids].copy(),
                    int(len(meshes[0].faces)), "mjx_ray:" + digest.hexdigest()[:12])


def register_scene(scene: RayScene) -> str:
    """Make ``scene`` usable as ``LoopStatic(sensor=name)``; returns its name."""
    _SCENES[scene.name] = scene
    return scene.name


def get_scene(name: str) -> RayScene:
    if name not in _SCENES:
        raise ValueError(f"unknown sensor {name!r}: build it with ray_scene and register_scene")
    return _SCENES[name]


def posed_data(scene: RayScene, index, frame: SurfaceFrame):
    """The scene's Data with surface ``index`` (traced int) posed by ``frame``
    and every other surface lifted by :data:`FAR` m."""
    xpos = jnp.asarray(scene.xpos0) @ frame.R.T + frame.t
    xmat = jnp.einsum("ij,njk->nik", frame.R, jnp.asarray(scene.xmat0))
    lift = jnp.where(jnp.arange(len(scene.geom_ids)) == index, 0.0, FAR)
    xpos = xpos.at[:, 2].add(lift)
    d = scene.data
    ids = jnp.asarray(scene.geom_ids)
    gxmat = d.geom_xmat.reshape(-1, 3, 3).at[ids].set(xmat).reshape(d.geom_xmat.shape)
    return d.replace(geom_xpos=d.geom_xpos.at[ids].set(xpos), geom_xmat=gxmat)


def scan(name: str, index, q, frame: SurfaceFrame, robot: RobotConfig = RobotConfig(),
         tool: ToolConfig = ToolConfig(), key=None) -> Scan:
    """One laser scan at joint angles ``q`` (6,) against surface ``index`` of
    the registered scene ``name``, posed by ``frame``; as :func:`jaxsf.sensing.laser.scan`
    (points in surface coordinates, Gaussian range noise with ``key`` and
    ``tool.noise_sigma > 0``)."""
    scene = get_scene(name)
    d = posed_data(scene, jnp.asarray(0 if index is None else index), frame)
    o_w, d_w = kinematics.laser_beams(q, robot, tool)
    dist = mjx_scene.ray_mjx(scene.mjx_model, d, o_w, d_w)
    valid = (dist >= 0.0) & (dist <= tool.laser_range)
    t = jnp.where(valid, dist, tool.laser_range)
    if key is not None and tool.noise_sigma > 0.0:
        t = jnp.where(valid, t + tool.noise_sigma * jax.random.normal(key, t.shape), t)
    o_s = jax.vmap(frame.to_surface_point)(o_w)
    pts = o_s + t[:, None] * frame.to_surface_vector(d_w)[None, :]
    pts = jnp.where(valid[:, None], pts, 0.0)
    return Scan(pts, valid, jnp.where(valid, t, tool.laser_range))
