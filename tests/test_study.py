"""The design-space study: its configurations (docs/scenario.md, "The
design-space study"), the feasibility checks, the heuristic's fit, and
``python -m sims.study --quick`` end to end: every output, the deliberately
infeasible configuration reported, not raised, a rerun that computes
nothing, bad options refused before any work."""
import csv
import dataclasses
import json
import math
import os
import subprocess
import sys

import pytest

from jaxsf.config import ExperimentConfig, SurfaceConfig, SweepConfig
from jaxsf.report import heuristic as H
from jaxsf.report.study import needed_horizon
from jaxsf.sweep.plan import plan
from jaxsf.sweep import study as st

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


# ----------------------------------------------------------------------------- configurations

@pytest.mark.parametrize("a", st.AMPLITUDES)
@pytest.mark.parametrize("h", st.SPACINGS)
def test_grid_follows_the_scenarios_formula(a, h):
    s = st.default_study().experiment(st.default_study().case(f"a{a:g}_h{h:g}")).surface
    assert (s.amplitude, s.h, s.nx, s.ny) == (a, h, round(1.0 / h) + 3, round(2.0 / h) + 3)
    assert math.isclose(s.x0, 0.3 - h, abs_tol=1e-12) and math.isclose(s.y0, -1.0 - h, abs_tol=1e-12)
    # the support covers x in [0.3, 1.3], y in [-1, 1]
    assert math.isclose(s.x0 + h, 0.3, abs_tol=1e-12) and s.x0 + (s.nx - 2) * h >= 1.3 - 1e-9
    assert s.y0 + (s.ny - 2) * h >= 1.0 - 1e-9


def test_default_case_is_the_default_sweep_and_the_thirteen_configurations():
    study = st.default_study()
    assert study.experiment(study.case("a0.05_h0.2")) == ExperimentConfig()
    assert st.surface_grid(0.05, 0.2) == SurfaceConfig()
    assert len(study.cases) == 13 and study.sweep == SweepConfig()
    assert [c.name for c in study.cases if c.panel != "surface"] == ["u0.5", "u2", "v0.125", "v0.375"]
    by = {c.name: study.experiment(c) for c in study.cases}
    assert [by[n].robot.u_max for n in ("u0.5", "u2")] == [0.5, 2.0]
    assert [(by[n].task.v_ref, by[n].sim.duration, by[n].sim.follow_start) for n in ("v0.125", "v0.375")] == [
        (0.125, 12.0, 2.0), (0.375, 4.0, 2.0)]
    assert len(study.validate) >= 3 and study.validation_seeds == tuple(range(1000, 1010))


@pytest.mark.parametrize("kw, field", [(dict(name="a b"), "name"), (dict(name="x", amplitude=0.0), "amplitude"),
                                       (dict(name="x", h=-1.0), "h"), (dict(name="x", u_max=float("nan")), "u_max"),
                                       (dict(name="x", v_ref=0), "v_ref"), (dict(name="x", panel="other"), "panel")])
def test_bad_case_is_refused_naming_the_field(kw, field):
    with pytest.raises(ValueError, match=f"^{field}"):
        st.StudyCase(**kw)


def test_bad_study_is_refused_naming_the_field():
    with pytest.raises(ValueError, match="^validate"):
        st.StudyConfig(validate=("nope",))
    with pytest.raises(ValueError, match="^configs.*'nope'"):
        st.default_study().select(["a0.05_h0.2", "nope"])
    with pytest.raises(ValueError, match="follow_start"):  # 2 s is beyond a 1 s run
        st.StudyConfig(duration=1.0)
    with pytest.raises(ValueError, match="distinct names"):
        st.StudyConfig(cases=(st.StudyCase("x"), st.StudyCase("x")))


def test_configurations_of_one_shape_share_their_programs():
    """Amplitude and run length are data: the plans' statics are equal;
    spacing changes only the coefficient shape; limits and speed are static."""
    study, sweep = st.default_study(), SweepConfig(seeds=(0,), horizons=(1, 5))
    statics = {c.name: [g.static for g in plan(sweep, study.experiment(c), True)] for c in study.cases}
    assert statics["a0.025_h0.2"] == statics["a0.1_h0.2"] == statics["a0.05_h0.2"]
    assert statics["a0.05_h0.1"] == statics["a0.05_h0.5"]  # the static; the shapes (13x23, 5x7) differ
    assert statics["u0.5"] != statics["a0.05_h0.2"] and statics["v0.375"] != statics["a0.05_h0.2"]
    quick = st.quick_study()
    short = dataclasses.replace(study.experiment(study.case("a0.05_h0.2")), sim=quick.experiment(quick.cases[0]).sim)
    assert plan(sweep, short, True)[0].static == statics["a0.05_h0.2"][0]


# ----------------------------------------------------------------------------- feasibility

def test_start_problem_names_the_surfaces_without_a_start_pose():
    ok = {"seed": 0, "ik_residual": 1e-16, "laser_points": 5}
    assert st.start_problem([ok, dict(ok, seed=1)]) is None
    why = st.start_problem([ok, dict(ok, seed=1, ik_residual=0.02), dict(ok, seed=2, laser_points=0)])
    assert "no start pose on surface 1 of 3" in why and "laser out of range at the start on surface 2" in why
    assert "no start pose" in st.start_problem([dict(ok, ik_residual=float("nan"))])


def _rec(**kw):
    r = {"J": 1.0, "J_follow": 0.5, "fallbacks": 0, "status_counts": [100, 0, 0, 0], "max_abs_u": 1.0,
         "max_abs_qd": 0.5, "blind_steps": 0}
    r.update(kw)
    return r


def test_run_failures_and_infeasibility():
    robot = ExperimentConfig().robot
    assert st.run_failures(_rec(), robot) == [] and st.infeasibility([_rec()], robot) is None
    assert st.run_failures(_rec(blind_steps=3), robot) == ["laser_lost"]
    assert st.run_failures(_rec(fallbacks=1, status_counts=[99, 1, 0, 0]), robot) == ["fallback", "not_converged"]
    assert st.run_failures(_rec(max_abs_u=1.0 + 1e-6), robot) == ["limits"]
    assert st.run_failures(_rec(J=float("nan")), robot) == ["nonfinite"]
    why = st.infeasibility([_rec(), _rec(blind_steps=1)], robot)
    assert why == "the laser lost the surface in 1 of 2 runs"
    # At most MAX_FAILED_FRACTION of the runs failing is counted, not a verdict.
    assert st.infeasibility([_rec(blind_steps=1)] + [_rec()] * 9, robot) is None
    assert st.infeasibility([_rec(blind_steps=1)] * 2 + [_rec()] * 9, robot) is not None
    assert st.infeasibility([_rec(fallbacks=2)], robot) is None  # counted per row, not a verdict


def test_run_extras_count_the_blind_steps():
    from types import SimpleNamespace

    import numpy as np

    from jaxsf.sweep.execute import run_extras

    log = SimpleNamespace(n_valid=np.array([5, 0, 0, 3, 5]))
    assert run_extras(log, np.float64(2e-3)) == {"blind_steps": 2, "ik_residual": 2e-3}


# ----------------------------------------------------------------------------- needed horizon, heuristic

def test_needed_horizon():
    assert needed_horizon({1: 5.0, 10: 1.2, 20: 1.05, 50: 1.0}) == 20
    assert needed_horizon({1: 5.0, 10: 1.1, 50: 1.0}) == 10  # within 10 % counts
    assert needed_horizon({1: 1.0, 5: 2.0}) == 1  # the longest run is the reference without N = 50
    assert needed_horizon({1: 1.0, 50: float("nan")}) is None


def _case(name, a, h, v=0.25, k=0.5, ratio_verdict=None, horizons=(1, 2, 5, 10, 15, 20, 30, 40, 50)):
    """A synthetic case whose needed horizon is the horizon rule's with ``k``."""
    c = {"name": name, "amplitude": a, "h": h, "v_ref": v, "feasible": True}
    need = H.predict_horizon(c, k, horizons)
    c["needed_horizon"] = {"quadratic": need, "rbfn": need}
    c["ratios"] = [{"N": n, "J_follow": {"verdict": ratio_verdict(c, n)}} for n in horizons] if ratio_verdict else []
    return c


def test_heuristic_recovers_a_rule_it_can_express():
    hs = (1, 2, 5, 10, 15, 20, 30, 40, 50)

    def verdict(c, n):  # the RBFN wins where the preview exceeds 0.2 spacings on steep surfaces
        return "holds" if H.preview(c, n) >= 0.2 and c["amplitude"] / c["h"] >= 0.4 else "reversed"

    grid = [(a, h) for a in (0.025, 0.05, 0.1) for h in (0.1, 0.2, 0.5)]
    fit = [_case(f"a{a}_h{h}", a, h, ratio_verdict=verdict) for a, h in grid]
    check = [_case(f"c{a}_h{h}", a, h, v=0.375, ratio_verdict=verdict) for a, h in grid[:4]]
    res = H.heuristic(fit, check, hs)
    assert res["check"]["horizon_hit_rate"] == 1.0 and res["check"]["horizon_cases"] == 8
    assert res["check"]["fixed_hit_rate"] < 1.0  # the spacing matters: no fixed N does as well
    assert res["check"]["model_hit_rate"] == 1.0
    # thresholds anywhere between the fitted cases' values split them alike
    assert 0.15 < res["rules"]["model"]["p"] <= 0.25 and 0.25 < res["rules"]["model"]["t"] <= 0.5
    assert "Horizon: choose N" in res["text"] and "Model: use the RBFN" in res["text"]
    json.dumps(res, allow_nan=False)


def test_horizon_hit_is_the_needed_horizon_or_the_next_longer():
    hs = (1, 2, 5, 10)
    assert H.horizon_hit(5, 5, hs) and H.horizon_hit(10, 5, hs) and not H.horizon_hit(2, 5, hs)
    assert H.horizon_hit(10, 10, hs) and not H.horizon_hit(10, 2, hs)


# ----------------------------------------------------------------------------- the command

def _study(out, *extra, timeout=1500):
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAXSF_WORKER_CPUS")}
    env.update(JAX_PLATFORMS="cpu", JAXSF_JAX_CACHE_DIR="")
    return subprocess.run([sys.executable, "-m", "sims.study", "--out", str(out), "--no-progress", *extra], cwd=REPO,
                          env=env, capture_output=True, text=True, timeout=timeout)


def _strict(text):
    def refuse(c):
        raise ValueError(f"not JSON: {c}")

    return json.loads(text, parse_constant=refuse)


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("study")
    p = _study(out, "--quick")
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    return out, p.stdout


def test_quick_study_writes_every_output(quick):
    out, stdout = quick
    with open(out / "study.json") as f:
        doc = _strict(f.read())
    fit, val = doc["configurations"], doc["validation"]
    assert [c["name"] for c in fit] == ["a0.05_h0.2", "a0.1_h0.2", "a1_h0.2"]
    assert [c["name"] for c in val] == ["a0.05_h0.2", "a0.1_h0.2"] and all(c["seeds"] == [1000, 1001] for c in val)
    for c in fit[:2] + val:
        assert c["feasible"] and c["status"] == "done" and c["reason"] is None and c["wall_s"] > 0
        assert [(r["model"], r["horizon"]) for r in c["rows"]] == [
            (m, n) for m in ("quadratic", "rbfn", "ground_truth") for n in (1, 5)]
        for r in c["rows"]:
            assert r["runs"] == 2 and r["failures"] == 0 and 0 < r["J_follow"]["median"] < r["J"]["median"]
            assert r["J"]["lo"] <= r["J"]["median"] <= r["J"]["hi"]
            assert r["u_margin"] >= -1e-9 and r["qd_margin"] >= -1e-9 and r["q_margin"] > 0
        assert [e["N"] for e in c["ratios"]] == [1, 5]
        assert all(e["J_follow"]["verdict"] in ("holds", "reversed", "undecided") for e in c["ratios"])
        assert set(c["needed_horizon"]) == {"quadratic", "rbfn", "ground_truth"} and c["ref_horizon"] == 5
    # the amplitude is data: the programs are shared, the results are not
    assert fit[0]["rows"][0]["J"]["median"] != fit[1]["rows"][0]["J"]["median"]
    heur = doc["heuristic"]
    assert heur["check"]["horizon_cases"] == 6 and 0.0 <= heur["check"]["horizon_hit_rate"] <= 1.0
    assert set(heur["rules"]["horizon"]) == {"quadratic", "rbfn", "ground_truth"} and heur["text"]
    with open(out / "study.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 2 * 6 + 1 + 2 * 6
    with open(out / "study.md") as f:
        md = f.read()
    assert "| a1_h0.2 |" in md and "## The heuristic" in md and heur["text"] in md
    for name in ("heatmaps.png", "needed_horizon.png", "limits_speed.png"):
        with open(out / name, "rb") as f:
            assert f.read(8) == b"\x89PNG\r\n\x1a\n"
    rec = _strict((out / "configs" / "a0.05_h0.2" / "runs" / "rbfn_N05_s1.json").read_text())
    assert rec["blind_steps"] == 0 and rec["ik_residual"] < 1e-12
    assert (out / "configs" / "a0.1_h0.2-validation" / "results.csv").exists()
    assert "time per configuration [s]: a0.05_h0.2 " in stdout


def test_infeasible_configuration_is_reported_not_raised(quick):
    out, stdout = quick
    doc = _strict((out / "study.json").read_text())
    probe = doc["configurations"][2]
    assert probe["feasible"] is False and probe["status"] == "infeasible"
    assert probe["reason"].startswith("no start pose on surface 0 of 2")
    assert probe["start_check"][0]["ik_residual"] > st.IK_TOL and "rows" not in probe
    assert not (out / "configs" / "a1_h0.2" / "runs").exists()  # nothing ran
    assert "a1_h0.2: infeasible: no start pose on surface 0" in stdout
    with open(out / "study.csv") as f:
        row = [r for r in csv.DictReader(f) if r["config"] == "a1_h0.2"]
    assert len(row) == 1 and row[0]["feasible"] == "False" and "no start pose" in row[0]["reason"]


def test_configurations_of_one_shape_compile_once(quick):
    """The second configuration (same shapes, another amplitude) reuses the
    first one's compiled programs: its first call is a fraction of the first's."""
    _, stdout = quick
    firsts = [float(line.split("first call incl. compilation ")[1].split(" s")[0])
              for line in stdout.splitlines() if "first call incl. compilation" in line]
    assert len(firsts) == 4 and max(firsts[1:]) < 0.5 * firsts[0]


def test_rerun_computes_nothing_and_reports_the_same(quick):
    out, _ = quick
    before = _strict((out / "study.json").read_text())
    p = _study(out, "--quick")
    assert p.returncode == 0, p.stderr[-3000:]
    assert p.stdout.count("0 runs computed") == 5 and "computed 0 runs" in p.stdout
    after = _strict((out / "study.json").read_text())
    for a, b in zip(before["configurations"] + before["validation"], after["configurations"] + after["validation"]):
        assert a.get("rows") == b.get("rows") and a["reason"] == b["reason"]
        assert b["compute_s"] == a["compute_s"]  # the time it took to compute is kept
    assert after["heuristic"] == before["heuristic"]


@pytest.mark.parametrize("argv, field", [(["--configs", "a0.05_h0.2", "nope"], "configs"),
                                         (["--chunk", "0"], "--chunk"), (["--workers", "0"], "--workers")])
def test_bad_options_are_refused_before_any_work(tmp_path, argv, field):
    p = _study(tmp_path / "out", *argv, timeout=300)
    assert p.returncode == 2, p.stdout[-2000:] + p.stderr[-2000:]
    assert field in p.stderr and "Traceback" not in p.stderr
    assert not (tmp_path / "out").exists()
