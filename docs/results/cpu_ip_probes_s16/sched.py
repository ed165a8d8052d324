"""Lock-step against "persistent lanes" on a sweep's iteration traces: python sched.py SWEEP_DIR.

Costs in interior-point iterations: a tick is one batched iteration; the
per-step work (scan, estimator, plant) costs A ticks and runs for every lane
whenever any lane is released (waiting share >= f, or none active)."""
import sys

import numpy as np

from iters import load

I = load(sys.argv[1])  # (270, 600)
L, T = I.shape
def baseline(A, chunk=50):
    return I.max(0).sum() + A * T
def persistent(f, A, chunk=50):
    cost = 0.0
    for c0 in range(0, T, chunk):
        seg = I[:, c0:c0 + chunk]
        step = np.zeros(L, int); rem = seg[:, 0].copy(); done = np.zeros(L, bool)
        n = seg.shape[1]
        while True:
            active = (~done) & (rem > 0)
            waiting = (~done) & (rem == 0)
            if not active.any() and not waiting.any():
                break
            if waiting.any() and (waiting.sum() >= f * (~done).sum() or not active.any()):
                cost += A
                step[waiting] += 1
                fin = waiting & (step >= n)
                done |= fin
                w2 = waiting & ~fin
                rem[w2] = seg[w2, step[w2]]
                continue
            cost += 1
            rem[active] -= 1
    return cost
for A in (1.0, 2.0, 4.0):
    b = baseline(A)
    print(f"A={A}: baseline {b:.0f}", " ".join(f"f={f}: {persistent(f, A)/b:.3f}" for f in (0.05, 0.1, 0.2, 0.3, 0.5)))
