"""The render script: ``python -m sims.render`` produces a real
animation of a closed-loop run, or skips with a clear message where no GL
backend exists.

The end-to-end test compiles a (small) closed loop in a subprocess, about a
minute on a quiet CPU; the others are quick.
"""
from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from sims import render

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_no_backend_skips_cleanly(monkeypatch, tmp_path, capsys):
    # main() probes GL before any computation: with no backend it says why and exits 0
    monkeypatch.setattr(render, "select_backend", lambda candidates=None: (None, ["egl: no display", "osmesa: none"]))
    assert render.main(["--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert out.startswith(render.SKIP_PREFIX) and "egl: no display" in out
    assert not os.listdir(tmp_path)


def test_probe_rejects_an_invalid_backend():
    ok, msg = render.probe_backend("no-such-backend")
    assert not ok and msg.startswith("no-such-backend:")


def test_render_closed_loop_gif(tmp_path):
    from PIL import Image

    out = tmp_path / "render"
    # ground truth, N = 2: the cheapest closed loop to compile; 0.2 s at 50 fps = 11 frames
    p = subprocess.run([sys.executable, "-m", "sims.render", "--out", str(out), "--model", "ground_truth",
                        "--horizon", "2", "--duration", "0.2", "--fps", "50", "--width", "160", "--height", "120"],
                       cwd=REPO, capture_output=True, text=True, timeout=1200)
    assert p.returncode == 0, p.stdout + p.stderr
    if render.SKIP_PREFIX in p.stdout:
        pytest.skip(p.stdout.strip())
    gif, png = out / "render.gif", out / "render_frame.png"
    assert gif.exists() and png.exists(), p.stdout
    with Image.open(gif) as im:
        assert 1 < im.n_frames <= 11  # Pillow merges identical consecutive frames
        frames = []
        for i in range(im.n_frames):
            im.seek(i)
            frames.append(np.asarray(im.convert("RGB"), np.float64))
    assert frames[0].shape == (120, 160, 3)
    for f in frames:
        assert f.std() > 10.0  # not blank: sky, floor, surface and robot differ by far more
    # the robot moves: the last frame differs from the first
    assert np.mean(np.abs(frames[-1] - frames[0])) > 0.05
    still = np.asarray(Image.open(png).convert("RGB"), np.float64)
    assert still.std() > 10.0
