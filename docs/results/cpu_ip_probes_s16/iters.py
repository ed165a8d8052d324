"""Interior-point iteration counts of a finished sweep: python iters.py SWEEP_DIR.

Reads SWEEP_DIR/runs/*.npz (the per-run traces sims.sweep writes) and prints
the mean count per solve and the GPU's cost proxy: the sum over the steps of
the largest count among the runs (a vmapped while loop runs until its last
lane converges)."""
import glob
import sys

import numpy as np


def load(d, field="mpc_iterations"):
    """(runs, steps) array of one StepLog field from d/runs/*.npz, runs in file-name order."""
    return np.array([np.load(f)[field] for f in sorted(glob.glob(d + '/runs/*.npz'))])


if __name__ == "__main__":
    d = sys.argv[1]
    I, E = load(d), load(d, "est_iterations")
    print(I.shape, 'mean', I.mean(), 'sum max/step', I.max(0).sum(), 'sum mean/step', I.mean(0).sum(),
          'ratio', I.max(0).sum() / I.mean(0).sum())
    print('per-step max percentiles', np.percentile(I.max(0), [10, 50, 90, 99]))
    print('est: mean', E.mean(), 'max/step mean', E.max(0).mean())
    # how far the largest count stands above the next ones
    s = np.sort(I, 0)
    print('mean(max - 2nd max)', (s[-1] - s[-2]).mean(), 'mean(max - 99th pct lane)', (s[-1] - s[-3]).mean())
    h = np.bincount(I.ravel())
    print('hist', list(enumerate(h)))
