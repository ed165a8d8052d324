"""Temporary main job (issue 2): the start pose, one laser scan and the task errors
on ground-truth surface ``seed`` (default 0), plus a C MuJoCo cross-check of the
task-frame pose.  ``python -m sims.demo [--seed N]``; runs in a few seconds.
"""
from __future__ import annotations

import argparse
import time

import jax
import numpy as np

import jaxsf  # noqa: F401  (x64)
from jaxsf import kinematics, mjx_scene, sensor, surfaces, tasks
from jaxsf.config import default_config


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seed", type=int, default=0, help="ground-truth surface seed (SPEC 'Surfaces')")
    args = parser.parse_args(argv)
    t0 = time.perf_counter()
    cfg = default_config()
    spline = surfaces.make_bspline(args.seed, cfg.surface)
    frame = surfaces.surface_frame(cfg.surface)
    np.set_printoptions(precision=6, suppress=True)

    x0, residual = jax.jit(lambda sp, fr: tasks.start_state(sp, fr, cfg))(spline, frame)
    q0 = x0[:6]
    T = kinematics.task_pose(q0, cfg.robot, cfg.tool)
    print(f"surface seed {args.seed}: start at surface-frame xy = {cfg.sim.start_xy}")
    print(f"  q0 [rad]           = {np.asarray(q0)}   (IK residual {float(residual):.1e})")
    print(f"  task origin [m]    = {np.asarray(T[:3, 3])}")
    print(f"  task z axis        = {np.asarray(T[:3, 2])}")
    smin = float(np.linalg.svd(np.asarray(kinematics.pose_jacobian(q0, cfg.robot, cfg.tool)), compute_uv=False)[-1])
    print(f"  smallest singular value of the pose Jacobian = {smin:.3f}")

    sc = jax.jit(lambda q, sp, fr: sensor.scan(q, "ground_truth", sp, fr, cfg.robot, cfg.tool))(q0, spline, frame)
    print("laser scan (surface frame):")
    for i, (p, v, r) in enumerate(zip(np.asarray(sc.points), np.asarray(sc.valid), np.asarray(sc.ranges))):
        print(f"  beam {i}: valid={bool(v)!s:5}  range={r:.6f} m  point={p}")

    e = tasks.task_errors(x0, "ground_truth", spline, frame, tasks.task_params(cfg.task), cfg.robot, cfg.tool)
    print("task errors e_1..e_5 at x0:", np.asarray(e))

    model = mjx_scene.load_model(mjx_scene.robot_mjcf(cfg.robot, cfg.tool))
    poses = mjx_scene.site_poses_c(model, np.asarray(q0))
    dev = float(np.max(np.abs(poses[mjx_scene.SITE_IDS["task"]] - np.asarray(T))))
    print(f"C MuJoCo task-site pose vs JAX FK: max |difference| = {dev:.1e}")
    print(f"done in {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
