"""Compare sweeps on different plants: ``python -m sims.compare_plants IDEAL DYNAMIC [--reference DI] [--out DIR]``.

IDEAL, DYNAMIC and DI are results.json files of ``python -m sims.sweep
--plant mjx-ideal``, ``--plant mjx-dynamic`` and the default double
integrator.  Prints, per model and horizon, J of the dynamic plant against
the ideal one (and the ideal one against the double integrator), and the
peak joint torques against the UR10 limits; writes DIR/plants.json and
DIR/plants.png.
"""
from __future__ import annotations

import argparse
import json
import os
import sys


def _runs(path):
    with open(path) as f:
        data = json.load(f)
    if not isinstance(data, dict) or not isinstance(data.get("runs"), list):
        raise ValueError(f"{path}: not a results.json of sims.sweep (no 'runs' list)")
    return data["runs"]


def main(argv=None):
    from jaxsf.config import RobotConfig
    from jaxsf.report import figures, tables

    p = argparse.ArgumentParser(prog="python -m sims.compare_plants", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("ideal")
    p.add_argument("dynamic")
    p.add_argument("--reference", default=None, help="results.json of the double-integrator sweep")
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    limits = RobotConfig().torque_limits
    rows = tables.plant_comparison(_runs(a.ideal), _runs(a.dynamic), limits,
                                   _runs(a.reference) if a.reference else None)
    print(f"torque limits [N m]: {list(limits)}")
    print(tables.plant_comparison_table(rows))
    if a.out:
        os.makedirs(a.out, exist_ok=True)
        with open(os.path.join(a.out, "plants.json"), "w") as f:
            json.dump(dict(torque_limits=list(limits), rows=rows), f, indent=1)
        figures.fig_plants(rows, limits, os.path.join(a.out, "plants.png"))
        print(f"wrote {a.out}/plants.json, plants.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
