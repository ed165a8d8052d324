"""The generated MuJoCo scene: surface meshes, frames, several surfaces, ray groups."""
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from jaxsf.mjx import scene as mjx_scene
from jaxsf.surface import spline as S


def rot_z(a):
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])


def test_bspline_mesh_grid_and_orientation():
    sp = S.make_bspline(2)
    v, f = mjx_scene.bspline_mesh(sp, (0.5, 0.8), (-0.2, 0.0), 0.01)
    assert v.shape == (31 * 21, 3) and f.shape == (2 * 30 * 20, 3) and f.dtype == np.int32
    assert f.min() == 0 and f.max() == len(v) - 1
    np.testing.assert_allclose(v[:, 2], [float(S.bspline_height(sp, x, y)) for x, y in v[:, :2]], rtol=0, atol=1e-15)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    n = np.cross(b - a, c - a)
    assert np.all(n[:, 2] > 0)  # counter-clockwise seen from +z
    np.testing.assert_allclose(0.5 * np.abs(n[:, 2]).sum(), 0.3 * 0.2, rtol=1e-12)  # covers the rectangle once
    v2, _ = mjx_scene.bspline_mesh(sp, (0.5, 0.8), (-0.2, 0.0), 0.007)  # spacing <= resolution
    assert np.max(np.diff(np.unique(v2[:, 0]))) <= 0.007 + 1e-12
    with pytest.raises(ValueError, match="x_range"):
        mjx_scene.bspline_mesh(sp, (0.8, 0.5), (-0.2, 0.0))


def test_mesh_honours_frame_and_several_surfaces():
    sp0, sp1 = S.make_bspline(0), S.make_bspline(1)
    f0 = S.SurfaceFrame(jnp.asarray(rot_z(0.4)), jnp.asarray([0.1, -0.2, 0.3]))
    f1 = S.SurfaceFrame(jnp.eye(3), jnp.asarray([0.0, 0.0, -0.2]))
    meshes = [mjx_scene.SurfaceMesh(*mjx_scene.bspline_mesh(sp0, (0.5, 0.7), (-0.1, 0.1), 0.02), f0, "a"),
              mjx_scene.SurfaceMesh(*mjx_scene.bspline_mesh(sp1, (0.5, 0.7), (-0.1, 0.1), 0.02), f1, "b")]
    m = mjx_scene.load_model(mjx_scene.scene_mjcf(meshes=meshes))
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    for k, mesh in enumerate(meshes):
        g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, mesh.name)
        assert m.geom_group[g] == mjx_scene.SURFACE_GROUP and m.geom_matid[g] >= 0
        adr, nv = m.mesh_vertadr[k], m.mesh_vertnum[k]
        world = m.mesh_vert[adr:adr + nv] @ d.geom_xmat[g].reshape(3, 3).T + d.geom_xpos[g]
        expected = mesh.vertices @ np.asarray(mesh.frame.R).T + np.asarray(mesh.frame.t)
        assert world.shape == expected.shape
        # MuJoCo recentres the mesh in its own frame; the world vertices are unchanged (as a
        # set) up to MuJoCo's float32 storage of mesh vertices (~6e-8 relative, < 1e-6 m here).
        dist = np.linalg.norm(world[:, None, :] - expected[None, :, :], axis=-1).min(axis=1)
        assert dist.max() < 1e-6
    # A downward ray at the surface-a point (0.6, 0) hits a first (it is above b), at the mesh height.
    p_a = np.asarray(f0.R) @ np.array([0.6, 0.0, float(S.bspline_height(sp0, 0.6, 0.0))]) + np.asarray(f0.t)
    o = p_a + np.array([0.0, 0.0, 0.5])
    geomid = np.zeros(1, np.int32)
    group = np.asarray(mjx_scene.surface_geomgroup(), np.uint8)
    dist = mujoco.mj_ray(m, d, o, np.array([0.0, 0.0, -1.0]), group, 1, -1, geomid)
    assert geomid[0] == mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "a")
    assert abs(dist - 0.5) < 1e-3  # chord error of a 2 cm mesh


def test_surface_group_excludes_robot():
    m = mjx_scene.load_model(mjx_scene.robot_mjcf())
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    o = d.xpos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "link2")] + np.array([0.0, 0.0, 1.0])
    down = np.array([0.0, 0.0, -1.0])
    assert mjx_scene.ray_c(m, d, [o], down, geomgroup=(1, 1, 1, 1, 1, 1))[0] > 0  # the arm is there
    assert mjx_scene.ray_c(m, d, [o], down)[0] == -1.0  # but surfaces-only rays ignore it
