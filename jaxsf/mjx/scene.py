"""MuJoCo / MJX scene of the UR10 generated from the DH table, plus surface meshes.

The MJCF is built from the same :class:`~jaxsf.config.RobotConfig` DH table
as :mod:`jaxsf.robot.kinematics`, so C MuJoCo, MJX and the JAX forward kinematics
agree to rounding.  With T_i = Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i):

* body ``link{i}`` (i = 1..6) sits at DH frame i-1 (``link1`` at the world
  = base frame) and carries hinge ``joint{i}`` about its local z axis through
  its origin, so its frame *after* the joint is Frame_{i-1} Rz(q_i);
* its child (``link{i+1}``, or the joint-less ``flange`` body after link 6)
  is offset by Tz(d_i) Tx(a_i) Rx(alpha_i): pos = (a_i, 0, d_i),
  quat = (cos(alpha_i/2), sin(alpha_i/2), 0, 0).

Hence the ``flange`` body frame is the DH flange (``ee``) frame, and
``qpos[i] = q_i`` exactly (no offsets).  Sites, in this order (so their
indices are :data:`SITE_IDS`): ``ee`` (flange origin), ``task`` (flange
translated by ``tool.task_offset`` along z) and ``laser`` (task coordinates
(0, beam_y, beam_z): the centre of the beam line, as
:func:`jaxsf.robot.kinematics.laser_pose`); all with the flange orientation.

Link ``i`` carries the UR mass ``robot.masses[i]`` as a solid cylinder along
the segment from its origin to its child's origin (capsule geom of the same
segment); a motor per joint with ``ctrlrange`` = +-``robot.torque_limits``.
Every geom has a material (``mjx.ray`` fails without one) and contype =
conaffinity = 0 (contactless task: no collisions).  Robot geoms are in group
:data:`ROBOT_GROUP`, surface meshes in :data:`SURFACE_GROUP`, so rays can be
cast against the surfaces only (:func:`surface_geomgroup`).

Surfaces (eq. 10): :func:`bspline_mesh` triangulates z = s(x, y) in
surface-frame coordinates; :func:`add_surface_mesh` adds it as a static
mesh geom of the world body with pos/quat = the :class:`SurfaceFrame`
(p_world = R p_surface + t).  Several surfaces can live in one scene (each
its own name); mesh vertices are static model data, so they cannot vary
across a vmapped batch, and MuJoCo stores them in float32 (vertex error
~1e-8 m, far below the chord error of a 1 cm mesh, ~1e-5..1e-4 m).
"""
from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from jaxsf.config import RobotConfig, ToolConfig
from jaxsf.surface.spline import BSpline, SurfaceFrame, bspline_height


def mjx_module():
    """``mujoco.mjx``, imported on first use (it costs seconds and is not
    needed for the C MuJoCo side)."""
    from mujoco import mjx

    return mjx


SITE_NAMES = ("ee", "task", "laser")
SITE_IDS = {name: i for i, name in enumerate(SITE_NAMES)}
ROBOT_GROUP = 1
SURFACE_GROUP = 2
LINK_RADIUS = 0.045  # m, capsule radius and inertia cylinder radius of every link


class SurfaceMesh(NamedTuple):
    """A triangle mesh of a surface and where it sits in the world.

    vertices: (nv, 3) float64, surface-frame coordinates [m].
    faces: (nf, 3) int32 vertex indices, counter-clockwise seen from +z.
    frame: the surface frame, p_world = R p_surface + t (eq. 10).
    name: mesh/geom name, unique in a scene.
    """

    vertices: np.ndarray
    faces: np.ndarray
    frame: SurfaceFrame
    name: str = "surface"


def _fmt(values) -> str:
    return " ".join(repr(float(v)) for v in np.ravel(values))


def rotation_to_quat(R) -> np.ndarray:
    """MuJoCo quaternion (w, x, y, z), (4,), of a 3x3 rotation matrix."""
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.asarray(R, dtype=np.float64).reshape(9))
    return quat


def cylinder_inertia(mass: float, start, end, radius: float = LINK_RADIUS):
    """Centre of mass (3,) and full inertia (3, 3) about it [kg m^2] of a solid
    cylinder of the given mass, radius and axis segment start -> end:
    I = m (3 r^2 + L^2)/12 (I3 - u u^T) + m r^2/2 u u^T, u the unit axis."""
    start, end = np.asarray(start, float), np.asarray(end, float)
    axis = end - start
    length = float(np.linalg.norm(axis))
    u = axis / length if length > 0 else np.array([0.0, 0.0, 1.0])
    uu = np.outer(u, u)
    i_perp = mass * (3 * radius**2 + length**2) / 12.0
    i_axis = mass * radius**2 / 2.0
    return 0.5 * (start + end), i_perp * (np.eye(3) - uu) + i_axis * uu


def robot_mjcf(robot: RobotConfig = RobotConfig(), tool: ToolConfig = ToolConfig(), *,
               timestep: float = 0.002, actuators: bool = True, gravity: bool = True,
               name: str = "ur10") -> str:
    """MJCF string of the UR10 of ``robot`` (DH table, masses, torque limits)
    with the ``ee``, ``task`` and ``laser`` sites of ``tool`` (module docstring).

    ``timestep`` [s] is the MuJoCo integration step; ``actuators`` adds one
    torque motor per joint (ctrl [N m], clamped to the torque limits);
    ``gravity`` False zeroes gravity.  Joint ranges are [q_min, q_max].
    """
    root = ET.Element("mujoco", model=name)
    ET.SubElement(root, "compiler", angle="radian", autolimits="true")
    ET.SubElement(root, "option", timestep=repr(float(timestep)),
                  gravity="0 0 -9.81" if gravity else "0 0 0")
    asset = ET.SubElement(root, "asset")
    ET.SubElement(asset, "material", name="robot", rgba="0.6 0.6 0.65 1")
    ET.SubElement(asset, "material", name="surface", rgba="0.3 0.5 0.8 1")
    world = ET.SubElement(root, "worldbody")
    ET.SubElement(world, "light", pos="0 0 3", dir="0 0 -1")

    parent = world
    pos, quat = np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0])
    for i in range(6):
        body = ET.SubElement(parent, "body", name=f"link{i + 1}", pos=_fmt(pos), quat=_fmt(quat))
        child = np.array([robot.a[i], 0.0, robot.d[i]])
        com, inertia = cylinder_inertia(robot.masses[i], np.zeros(3), child)
        ET.SubElement(body, "inertial", pos=_fmt(com), mass=repr(float(robot.masses[i])),
                      fullinertia=_fmt(inertia[[0, 1, 2, 0, 0, 1], [0, 1, 2, 1, 2, 2]]))
        ET.SubElement(body, "joint", name=f"joint{i + 1}", type="hinge", axis="0 0 1", pos="0 0 0",
                      range=f"{robot.q_min!r} {robot.q_max!r}")
        ET.SubElement(body, "geom", name=f"link{i + 1}_geom", type="capsule", fromto=_fmt([0, 0, 0, *child]),
                      size=repr(LINK_RADIUS), material="robot", group=str(ROBOT_GROUP),
                      contype="0", conaffinity="0", mass="0")
        parent = body
        pos = child
        quat = np.array([math.cos(robot.alpha[i] / 2), math.sin(robot.alpha[i] / 2), 0.0, 0.0])

    flange = ET.SubElement(parent, "body", name="flange", pos=_fmt(pos), quat=_fmt(quat))
    site_pos = {"ee": (0.0, 0.0, 0.0), "task": (0.0, 0.0, tool.task_offset),
                "laser": (0.0, tool.beam_y, tool.task_offset + tool.beam_z)}
    for site in SITE_NAMES:
        ET.SubElement(flange, "site", name=site, pos=_fmt(site_pos[site]), size="0.01")

    if actuators:
        act = ET.SubElement(root, "actuator")
        for i in range(6):
            tau = float(robot.torque_limits[i])
            ET.SubElement(act, "motor", name=f"motor{i + 1}", joint=f"joint{i + 1}", gear="1",
                          ctrlrange=f"{-tau!r} {tau!r}")
    return ET.tostring(root, encoding="unicode")


def bspline_mesh(spline: BSpline, x_range: Sequence[float], y_range: Sequence[float],
                 resolution: float = 0.01):
    """Triangle mesh of z = s(x, y) over a rectangle, in surface coordinates.

    x_range, y_range: (lo, hi) [m]; the grid has n = ceil((hi - lo)/resolution)
    + 1 evenly spaced nodes per axis (spacing <= resolution [m]), vertex
    (i, j) = (x_i, y_j, s(x_i, y_j)) at index i * ny + j, and each grid cell
    is split along its (i, j)-(i+1, j+1) diagonal into two triangles,
    counter-clockwise seen from +z.  Returns vertices (nx*ny, 3) float64 and
    faces (2 (nx-1)(ny-1), 3) int32.

    Chord error: on a right triangle with legs h_x, h_y the linear
    interpolant differs from s by at most M R^2 / 2, R = sqrt(h_x^2 + h_y^2)/2
    the circumradius and M the largest Hessian spectral norm on the triangle
    (for h_x = h_y = h: M h^2 / 4).
    """
    if not resolution > 0:
        raise ValueError(f"resolution must be > 0, got {resolution!r}")
    axes = []
    for label, (lo, hi) in (("x_range", x_range), ("y_range", y_range)):
        if not hi > lo:
            raise ValueError(f"{label} must have lo < hi, got {(lo, hi)!r}")
        axes.append(np.linspace(lo, hi, int(math.ceil((hi - lo) / resolution - 1e-9)) + 1))
    xs, ys = axes
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    Z = jax.jit(jax.vmap(lambda x, y: bspline_height(spline, x, y)))(jnp.asarray(X.ravel()), jnp.asarray(Y.ravel()))
    vertices = np.stack([X.ravel(), Y.ravel(), np.asarray(Z)], axis=-1)
    nx, ny = len(xs), len(ys)
    idx = np.arange(nx * ny).reshape(nx, ny)
    v00, v10, v01, v11 = idx[:-1, :-1], idx[1:, :-1], idx[:-1, 1:], idx[1:, 1:]
    faces = np.concatenate([np.stack([v00, v10, v11], -1).reshape(-1, 3),
                            np.stack([v00, v11, v01], -1).reshape(-1, 3)]).astype(np.int32)
    return vertices, faces


def add_surface_mesh(xml: str, mesh: SurfaceMesh) -> str:
    """``xml`` with ``mesh`` added: a mesh asset ``{name}`` and a static,
    non-colliding mesh geom ``{name}`` (group :data:`SURFACE_GROUP`, material
    ``surface``) of the world body at pos = frame.t, quat = quat(frame.R)."""
    root = ET.fromstring(xml)
    asset = root.find("asset")
    if asset is None:
        asset = ET.SubElement(root, "asset")
    if asset.find("material[@name='surface']") is None:
        ET.SubElement(asset, "material", name="surface", rgba="0.3 0.5 0.8 1")
    ET.SubElement(asset, "mesh", name=mesh.name, vertex=_fmt(mesh.vertices),
                  face=" ".join(str(int(f)) for f in np.ravel(mesh.faces)), inertia="shell")
    world = root.find("worldbody")
    ET.SubElement(world, "geom", name=mesh.name, type="mesh", mesh=mesh.name,
                  pos=_fmt(np.asarray(mesh.frame.t)), quat=_fmt(rotation_to_quat(np.asarray(mesh.frame.R))),
                  material="surface", group=str(SURFACE_GROUP), contype="0", conaffinity="0")
    return ET.tostring(root, encoding="unicode")


def scene_mjcf(robot: RobotConfig = RobotConfig(), tool: ToolConfig = ToolConfig(),
               meshes: Sequence[SurfaceMesh] = (), **robot_kw) -> str:
    """MJCF of the robot (:func:`robot_mjcf`) with every surface mesh added."""
    xml = robot_mjcf(robot, tool, **robot_kw)
    for mesh in meshes:
        xml = add_surface_mesh(xml, mesh)
    return xml


def load_model(xml: str) -> mujoco.MjModel:
    """C MuJoCo model of an MJCF string (``MjModel.from_xml_string``)."""
    return mujoco.MjModel.from_xml_string(xml)


def load_mjx(xml: str):
    """(MjModel, mjx.Model) of an MJCF string; the MJX model via ``mjx.put_model``."""
    m = load_model(xml)
    return m, mjx_module().put_model(m)


def surface_geomgroup() -> tuple:
    """6-flag geom-group mask selecting the surface meshes only (for rays)."""
    return tuple(int(g == SURFACE_GROUP) for g in range(6))


def _poses(xpos, xmat):
    """(n, 4, 4) homogeneous poses from positions (n, 3) and rotations (n, 3, 3)."""
    n = xpos.shape[0]
    bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], xpos.dtype), (n, 1, 4))
    return jnp.concatenate([jnp.concatenate([xmat, xpos[:, :, None]], axis=2), bottom], axis=1)


def mjx_kinematics(mjx_model, q):
    """MJX ``Data`` after ``mjx.kinematics`` at joint angles ``q`` (6,) (qvel 0)."""
    mjx = mjx_module()
    d = mjx.make_data(mjx_model)
    return mjx.kinematics(mjx_model, d.replace(qpos=jnp.asarray(q, dtype=d.qpos.dtype)))


def site_poses_mjx(mjx_model, q):
    """World poses (n_sites, 4, 4) of every site by MJX kinematics at ``q`` (6,);
    rows follow the site order of the model (:data:`SITE_IDS` for ee, task,
    laser).  Pure and vmappable over ``q``."""
    d = mjx_kinematics(mjx_model, q)
    return _poses(d.site_xpos, d.site_xmat.reshape(-1, 3, 3))


def site_poses_c(model: mujoco.MjModel, q, data: mujoco.MjData | None = None) -> np.ndarray:
    """World poses (n_sites, 4, 4) of every site by C ``mj_kinematics`` at ``q``."""
    data = mujoco.MjData(model) if data is None else data
    data.qpos[:] = np.asarray(q, dtype=np.float64)
    mujoco.mj_kinematics(model, data)
    poses = np.tile(np.eye(4), (model.nsite, 1, 1))
    poses[:, :3, :3] = data.site_xmat.reshape(-1, 3, 3)
    poses[:, :3, 3] = data.site_xpos
    return poses


def ray_mjx(mjx_model, mjx_data, origins, direction, geomgroup: Sequence[int] | None = None):
    """Distances (n,) along ``direction`` (3,) (unit) from world ``origins``
    (n, 3) to the nearest surface mesh (``mjx.ray``, surfaces only by default);
    -1 where nothing is hit.  ``mjx_data`` must hold kinematics (geom poses)."""
    group = surface_geomgroup() if geomgroup is None else tuple(geomgroup)
    ray = mjx_module().ray
    dist, _ = jax.vmap(lambda o: ray(mjx_model, mjx_data, o, direction, geomgroup=group))(origins)
    return dist


def ray_c(model: mujoco.MjModel, data: mujoco.MjData, origins, direction,
          geomgroup: Sequence[int] | None = None) -> np.ndarray:
    """C ``mj_ray`` counterpart of :func:`ray_mjx`, (n,) distances, -1 for no hit."""
    group = np.asarray(surface_geomgroup() if geomgroup is None else geomgroup, dtype=np.uint8)
    geomid = np.zeros(1, dtype=np.int32)
    d = np.asarray(direction, dtype=np.float64)
    return np.array([mujoco.mj_ray(model, data, np.asarray(o, dtype=np.float64), d, group, 1, -1, geomid)
                     for o in np.asarray(origins)])
