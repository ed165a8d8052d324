"""How far two computations of one closed loop may drift apart.

Two programs of the same loop (batched and alone, one jit and three, one
device and two) round differently, and the loop amplifies the difference as
it amplifies any perturbation of its start.  A replica (start q_0 + d_r,
|d_r| ~ 1e-9 rad; docs/scenario.md, "Sensitivity of a run to round-off")
is such a perturbation, six orders larger than round-off, so
while the loop is still linear in its perturbations (the replicas within
SATURATED of the run) the other program must stay at least as close to the
run as the farthest replica.  Once the replicas have drifted by SATURATED
the perturbation is no longer small and the trajectories are different
draws: nothing is asserted from there on.
"""
import numpy as np

SATURATED = 1e-6


def within_replicas(other, ref, replicas, min_steps: int = 10):
    """(ok, steps): ``other``, ``ref`` (n, d) and each of ``replicas`` (n, d)
    per-step trajectories of one loop; ``steps`` is the leading steps in which
    every replica is within SATURATED of ``ref`` (at least ``min_steps`` for
    a check to mean anything) and ``ok`` whether ``other`` stays, step by
    step, within the farthest replica's distance there."""
    d_rep = np.max([np.max(np.abs(np.asarray(r) - ref), axis=1) for r in replicas], axis=0)
    d_other = np.max(np.abs(np.asarray(other) - ref), axis=1)
    steps = int(np.argmax(d_rep > SATURATED)) if np.any(d_rep > SATURATED) else len(d_rep)
    ok = steps >= min_steps and bool(np.all(d_other[:steps] <= d_rep[:steps]))
    return ok, steps
