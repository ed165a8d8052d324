"""tables.plant_comparison: matching of runs, ratios, peak torques; the CLI end to end."""
import json

import numpy as np
import pytest

from jaxsf.report import tables
from sims import compare_plants

LIMITS = (330.0, 330.0, 150.0, 56.0, 56.0, 56.0)


def _rec(model, n, seed, J, tau=None):
    return dict(model=model, horizon=n, seed=seed, J=J, peak_torque=tau if tau is not None else [None] * 6)


def _runs(rng):
    ideal, dyn, ref = [], [], []
    for m in ("rbfn", "quadratic"):
        for n in (1, 20):
            for s in range(3):
                J = float(rng.uniform(1e-3, 1e-1))
                ideal.append(_rec(m, n, s, J))
                dyn.append(_rec(m, n, s, J * (1.0 + 0.1 * s), list(rng.uniform(0, 1, 6) * LIMITS)))
                ref.append(_rec(m, n, s, J / (2.0 + s)))
    return ideal, dyn, ref


def test_ratios_and_peaks_against_a_direct_computation():
    rng = np.random.default_rng(0)
    ideal, dyn, ref = _runs(rng)
    rows = tables.plant_comparison(ideal[::-1], dyn, LIMITS, ref)  # order of records must not matter
    assert [(r["model"], r["horizon"]) for r in rows] == [("quadratic", 1), ("quadratic", 20), ("rbfn", 1), ("rbfn", 20)]
    for r in rows:
        d = [x for x in dyn if (x["model"], x["horizon"]) == (r["model"], r["horizon"])]
        assert r["n_runs"] == 3
        np.testing.assert_allclose(r["dyn_over_ideal_median"], 1.1, rtol=1e-12)
        np.testing.assert_allclose([r["dyn_over_ideal_min"], r["dyn_over_ideal_max"]], [1.0, 1.2], rtol=1e-12)
        np.testing.assert_allclose([r["ideal_over_reference_min"], r["ideal_over_reference_median"],
                                    r["ideal_over_reference_max"]], [2.0, 3.0, 4.0], rtol=1e-12)
        peak = np.max([x["peak_torque"] for x in d], axis=0)
        np.testing.assert_array_equal(r["peak_torque"], peak)
        assert r["peak_torque_fraction"] == pytest.approx(np.max(peak / np.asarray(LIMITS)), rel=1e-12)
    assert "dyn/ideal" in tables.plant_comparison_table(rows)


def test_unmatched_runs_are_left_out_and_missing_torques_are_nan_safe():
    ideal = [_rec("rbfn", 5, 0, 1.0), _rec("rbfn", 5, 1, 2.0), _rec("rbfn", 10, 0, 1.0)]
    dyn = [_rec("rbfn", 5, 0, 3.0, [1.0, None, 2.0, 0.0, 0.0, 0.0])]
    (row,) = tables.plant_comparison(ideal, dyn, LIMITS)
    assert row["n_runs"] == 1 and row["dyn_over_ideal_median"] == 3.0
    assert np.isnan(row["peak_torque"][1]) and row["peak_torque"][2] == 2.0
    assert "J_reference_median" not in row


def test_cli_writes_json_and_png(tmp_path, capsys):
    rng = np.random.default_rng(1)
    ideal, dyn, ref = _runs(rng)
    paths = {}
    for name, runs in (("i", ideal), ("d", dyn), ("r", ref)):
        paths[name] = tmp_path / f"{name}.json"
        paths[name].write_text(json.dumps({"meta": {}, "runs": runs}))
    out = tmp_path / "out"
    assert compare_plants.main([str(paths["i"]), str(paths["d"]), "--reference", str(paths["r"]),
                                "--out", str(out)]) == 0
    assert "peak |tau|" in capsys.readouterr().out
    data = json.loads((out / "plants.json").read_text())
    assert len(data["rows"]) == 4 and (out / "plants.png").stat().st_size > 1000
    bad = tmp_path / "bad.json"
    bad.write_text("[1, 2]")
    with pytest.raises(ValueError, match="runs"):
        compare_plants.main([str(bad), str(paths["d"])])
