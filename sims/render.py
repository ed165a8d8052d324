"""A rendered UR10 following the surface: ``python -m sims.render --out DIR``.

    python -m sims.render --out DIR [--seed S] [--model M] [--horizon N]
                          [--duration T] [--fps F] [--width W] [--height H]
                          [--traj FILE.npz]

Runs one closed loop (surface ``S``, model ``M``, horizon ``N``, ``T``
seconds; default rbfn, N = 10, 2 s), builds the MuJoCo scene of the UR10 and
the surface mesh (:mod:`jaxsf.mjx.scene`), sets ``qpos`` from the trajectory
for every ``1 / (F dt)``-th control step, renders each frame offscreen with
``mujoco.Renderer`` and writes

* ``DIR/render.gif``: the animation, in real time (frame duration = the
  control steps between frames x dt);
* ``DIR/render_frame.png``: its middle frame, to look at.

Drawn on top of the model: the tool (flange to the laser emitter), the five
laser beams to their hits on the true surface, and the task frame's path so
far.  ``--traj`` renders a saved trajectory instead of running the loop: an
NPZ with ``q`` (K, 6) joint angles at the control steps and ``seed`` (the
surface), e.g. written by the notebook from its own closed loop, so no loop
is compiled twice.

GL backend: ``MUJOCO_GL`` as set by the user, else EGL, else OSMesa, each
probed in a subprocess (a broken GL stack can crash the process that tries
it).  When none works the script prints one line starting with
``render skipped:`` and the reason, and exits with status 0, so CI without
GL passes with a clear message.  Nothing is computed before the probe.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time

import numpy as np

GL_BACKENDS = ("egl", "osmesa")
SKIP_PREFIX = "render skipped:"

# A model of one lit sphere: the probe renders it and checks the image is not
# blank (a context that opens but draws nothing is no backend).
_PROBE = r"""
import mujoco
m = mujoco.MjModel.from_xml_string(
    '<mujoco><worldbody><light pos="0 0 3"/><geom type="sphere" size="0.2"/></worldbody></mujoco>')
d = mujoco.MjData(m)
mujoco.mj_forward(m, d)
r = mujoco.Renderer(m, 48, 64)
r.update_scene(d)
img = r.render()
r.close()  # explicitly: OSMesa's renderer raises in __del__ at interpreter exit
assert img.std() > 1.0, "blank image"
print("ok")
"""


def gl_env(backend: str) -> dict:
    """Environment variables that select ``backend`` for MuJoCo (and PyOpenGL, which it uses)."""
    return {"MUJOCO_GL": backend, "PYOPENGL_PLATFORM": backend}


def probe_backend(backend: str, timeout: float = 120.0):
    """(ok, message): whether a subprocess with ``backend`` renders a non-blank image."""
    env = {**os.environ, **gl_env(backend)}
    try:
        p = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True,
                           timeout=timeout)
    except subprocess.TimeoutExpired:
        return False, f"{backend}: probe timed out after {timeout:.0f} s"
    if p.returncode == 0 and p.stdout.strip().endswith("ok"):
        return True, f"{backend}: ok"
    tail = (p.stderr.strip().splitlines() or ["exit status %d" % p.returncode])[-1]
    return False, f"{backend}: {tail}"


def select_backend(candidates=None):
    """(backend or None, messages): the first working GL backend, tried in
    order (default: ``$MUJOCO_GL`` if set, then EGL, then OSMesa), and it set
    in ``os.environ``.  Call before anything imports ``mujoco``: MuJoCo fixes
    its backend at import."""
    if candidates is None:
        user = os.environ.get("MUJOCO_GL", "").strip().lower()
        candidates = ([user] if user else []) + [b for b in GL_BACKENDS if b != user]
    messages = []
    for b in candidates:
        ok, msg = probe_backend(b)
        messages.append(msg)
        if ok:
            os.environ.update(gl_env(b))
            return b, messages
    return None, messages


# ---------------------------------------------------------------- closed loop


def simulate(seed: int = 0, model: str = "rbfn", horizon: int = 10, duration: float = 2.0, cfg=None):
    """One closed loop; returns (cfg, q (K + 1, 6) joint angles at t = 0, dt,
    ..., K dt including the start pose, the StepLog)."""
    import dataclasses

    import jax

    import jaxsf
    from jaxsf.loop import closed_loop as sim
    from jaxsf.mpc import tasks
    from jaxsf.surface import spline as surfaces

    cfg = jaxsf.default_config() if cfg is None else cfg
    cfg = cfg.replace(sim=dataclasses.replace(cfg.sim, duration=duration,
                                                  follow_start=min(cfg.sim.follow_start, duration / 2)))
    spline = surfaces.make_bspline(seed, cfg.surface)
    frame = surfaces.surface_frame(cfg.surface)
    static = sim.LoopStatic(model, horizon, cfg)
    run = sim.make_run(spline, frame, cfg, horizon)
    _, log = jax.jit(lambda r: sim.closed_loop(static, r))(run)
    x0, _ = tasks.start_state(spline, frame, cfg)
    q = np.concatenate([np.asarray(x0)[None, :6], np.asarray(log.x)[:, :6]])
    return cfg, q, jax.tree.map(np.asarray, log)


# ---------------------------------------------------------------- scene and frames


def scene_xml(spline, frame, cfg, resolution: float = 0.02) -> str:
    """MJCF of the UR10 (no actuators) with the true surface as a mesh over
    its support plus a margin, a floor 0.15 m below it and a sky."""
    import xml.etree.ElementTree as ET

    from jaxsf.mjx import scene as mjx_scene

    v, f = mjx_scene.bspline_mesh(spline, (0.2, 1.4), (-1.1, 1.1), resolution)
    mesh = mjx_scene.SurfaceMesh(v, f, frame, "surface")
    root = ET.fromstring(mjx_scene.scene_mjcf(cfg.robot, cfg.tool, [mesh], actuators=False))
    asset = root.find("asset")
    ET.SubElement(asset, "texture", name="sky", type="skybox", builtin="gradient", rgb1="0.85 0.9 0.95",
                  rgb2="0.45 0.55 0.7", width="256", height="256")
    ET.SubElement(asset, "texture", name="grid", type="2d", builtin="checker", rgb1="0.9 0.9 0.88",
                  rgb2="0.8 0.8 0.78", width="256", height="256")
    ET.SubElement(asset, "material", name="floor", texture="grid", texrepeat="8 8", reflectance="0.05")
    world = root.find("worldbody")
    # group 0: scenery, kept out of the robot and surface groups that rays select on
    ET.SubElement(world, "geom", name="floor", type="plane", size="2.5 2.5 0.1", pos="0.3 0 -0.15",
                  material="floor", contype="0", conaffinity="0", group="0")
    ET.SubElement(world, "light", pos="1.5 -1.5 2.5", dir="-0.5 0.5 -1", diffuse="0.5 0.5 0.5")
    vis = ET.SubElement(root, "visual")
    ET.SubElement(vis, "quality", shadowsize="2048")
    ET.SubElement(vis, "headlight", ambient="0.35 0.35 0.35", diffuse="0.4 0.4 0.4")
    return ET.tostring(root, encoding="unicode")


def overlays(q, spline, frame, cfg):
    """Per-frame overlay geometry, world coordinates: tool (K, 2, 3) flange ->
    emitter, beams (K, n_beams, 2, 3) origin -> hit (or full range when no
    hit), hit (K, n_beams) bool, task (K, 3) task-frame origins."""
    import jax
    import jax.numpy as jnp

    from jaxsf.robot import kinematics
    from jaxsf.sensing import laser as sensor

    def one(qk):
        o, d = kinematics.laser_beams(qk, cfg.robot, cfg.tool)
        sc = sensor.scan(qk, "ground_truth", spline, frame, cfg.robot, cfg.tool)
        end = o + sc.ranges[:, None] * d[None, :]
        T_ee = kinematics.ee_pose(qk, cfg.robot)
        emitter = T_ee[:3, 3] + (cfg.tool.task_offset + cfg.tool.beam_z) * T_ee[:3, 2]
        return (jnp.stack([T_ee[:3, 3], emitter]), jnp.stack([o, end], axis=1), sc.valid,
                kinematics.task_position(qk, cfg.robot, cfg.tool))

    return tuple(np.asarray(a) for a in jax.jit(jax.vmap(one))(jnp.asarray(q)))


def _add_connector(scene, kind, width, a, b, rgba):
    import mujoco

    if scene.ngeom >= scene.maxgeom:
        return
    g = scene.geoms[scene.ngeom]
    mujoco.mjv_initGeom(g, mujoco.mjtGeom.mjGEOM_SPHERE, np.zeros(3), np.zeros(3), np.zeros(9),
                        np.asarray(rgba, np.float32))
    mujoco.mjv_connector(g, kind, width, np.asarray(a, np.float64), np.asarray(b, np.float64))
    scene.ngeom += 1


def default_camera():
    """A free camera looking at the robot and the start of the path from the
    side the robot reaches from (the -x, -y quadrant, above)."""
    import mujoco

    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.lookat[:] = (0.5, -0.45, 0.25)
    cam.distance = 1.9
    cam.azimuth = 30.0
    cam.elevation = -25.0
    return cam


def render_frames(q, spline, frame, cfg, width: int = 480, height: int = 360, camera=None):
    """RGB frames (len(q), height, width, 3) uint8 of the robot at each q
    (rows of (K, 6)), with the overlays of :func:`overlays`.  Needs a working
    GL backend (:func:`select_backend` before ``mujoco`` is imported)."""
    import mujoco

    from jaxsf.mjx import scene as mjx_scene

    model = mjx_scene.load_model(scene_xml(spline, frame, cfg))
    model.vis.global_.offwidth = max(model.vis.global_.offwidth, width)
    model.vis.global_.offheight = max(model.vis.global_.offheight, height)
    data = mujoco.MjData(model)
    tool, beams, hit, task = overlays(q, spline, frame, cfg)
    cam = default_camera() if camera is None else camera
    renderer = mujoco.Renderer(model, height, width)
    out = np.empty((len(q), height, width, 3), np.uint8)
    try:
        for k, qk in enumerate(np.asarray(q)):
            data.qpos[:] = qk
            mujoco.mj_kinematics(model, data)
            renderer.update_scene(data, camera=cam)
            scn = renderer.scene
            _add_connector(scn, mujoco.mjtGeom.mjGEOM_CAPSULE, 0.025, tool[k, 0], tool[k, 1], (0.2, 0.2, 0.22, 1))
            for b in range(beams.shape[1]):
                rgba = (1.0, 0.1, 0.1, 1.0) if hit[k, b] else (1.0, 0.6, 0.6, 0.5)
                _add_connector(scn, mujoco.mjtGeom.mjGEOM_CAPSULE, 0.004, beams[k, b, 0], beams[k, b, 1], rgba)
            for j in range(max(0, k - 400), k):  # the path so far (capped: the scene holds maxgeom geoms)
                _add_connector(scn, mujoco.mjtGeom.mjGEOM_CAPSULE, 0.006, task[j], task[j + 1], (0.1, 0.8, 0.2, 1))
            out[k] = renderer.render()
    finally:
        renderer.close()  # explicitly: OSMesa's renderer raises in __del__ at interpreter exit
    return out


def save_gif(frames, path: str, frame_ms: float) -> None:
    """Animated GIF of ``frames`` (n, h, w, 3) uint8, ``frame_ms`` per frame, looping (Pillow)."""
    from PIL import Image

    imgs = [Image.fromarray(f) for f in frames]
    imgs[0].save(path, save_all=True, append_images=imgs[1:], duration=int(round(frame_ms)), loop=0,
                 optimize=False)


def render_trajectory(q, seed: int, out: str, fps: float = 25.0, cfg=None, width: int = 480,
                      height: int = 360):
    """Render joint angles ``q`` (K, 6) at the control steps over surface
    ``seed`` into ``out``/render.gif and ``out``/render_frame.png; returns
    (gif path, png path, number of frames).  Every ``round(1 / (fps dt))``-th
    step becomes a frame, the last always included."""
    import jaxsf
    from jaxsf.surface import spline as surfaces
    from PIL import Image

    cfg = jaxsf.default_config() if cfg is None else cfg
    spline = surfaces.make_bspline(seed, cfg.surface)
    frame = surfaces.surface_frame(cfg.surface)
    stride = max(1, int(round(1.0 / (fps * cfg.sim.dt))))
    idx = np.arange(0, len(q), stride)
    if idx[-1] != len(q) - 1:
        idx = np.append(idx, len(q) - 1)
    frames = render_frames(np.asarray(q)[idx], spline, frame, cfg, width, height)
    os.makedirs(out, exist_ok=True)
    gif, png = os.path.join(out, "render.gif"), os.path.join(out, "render_frame.png")
    save_gif(frames, gif, 1000.0 * stride * cfg.sim.dt)
    Image.fromarray(frames[len(frames) // 2]).save(png)
    return gif, png, len(frames)


def _parse(argv):
    from jaxsf.config import MODEL_KINDS

    p = argparse.ArgumentParser(prog="python -m sims.render", description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, help="output folder (render.gif, render_frame.png)")
    p.add_argument("--seed", type=int, default=0, help="surface seed (default 0)")
    p.add_argument("--model", default="rbfn", choices=MODEL_KINDS, help="surface model of the MPC (default rbfn)")
    p.add_argument("--horizon", type=int, default=10, help="MPC horizon N (default 10)")
    p.add_argument("--duration", type=float, default=2.0, help="seconds of closed loop (default 2.0)")
    p.add_argument("--fps", type=float, default=25.0, help="frames per second of the GIF (default 25)")
    p.add_argument("--width", type=int, default=480)
    p.add_argument("--height", type=int, default=360)
    p.add_argument("--traj", default=None, help="NPZ with q (K, 6) and seed: render it, run no loop")
    return p.parse_args(argv)


def main(argv=None) -> int:
    from jaxsf import runtime

    runtime.setup()
    args = _parse(argv)
    if args.fps <= 0 or args.width < 16 or args.height < 16:
        raise SystemExit("--fps must be > 0 and --width/--height >= 16")
    backend, messages = select_backend()
    if backend is None:
        print(f"{SKIP_PREFIX} no working MuJoCo GL backend ({'; '.join(messages)}). "
              "Install Mesa's EGL (apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0) or OSMesa "
              "(apt-get install libosmesa6), or set MUJOCO_GL to a backend that works here.", flush=True)
        return 0
    print(f"GL backend: {backend}", flush=True)
    t0 = time.perf_counter()
    if args.traj:
        with np.load(args.traj, allow_pickle=False) as z:
            q, seed = np.asarray(z["q"], np.float64), int(z["seed"])
        if q.ndim != 2 or q.shape[1] != 6 or len(q) < 1 or not np.all(np.isfinite(q)):
            raise SystemExit(f"{args.traj}: q must be a finite (K, 6) array, got shape {q.shape}")
        cfg = None
    else:
        cfg, q, log = simulate(args.seed, args.model, args.horizon, args.duration)
        seed = args.seed
        print(f"closed loop {args.model} N={args.horizon} surface {seed}: {len(q) - 1} steps in "
              f"{time.perf_counter() - t0:.1f} s (compilation included), J = {float(np.sum(log.cost)):.4g}",
              flush=True)
    t1 = time.perf_counter()
    gif, png, n = render_trajectory(q, seed, args.out, args.fps, cfg, args.width, args.height)
    print(f"rendered {n} frames in {time.perf_counter() - t1:.1f} s: {gif}, {png}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
