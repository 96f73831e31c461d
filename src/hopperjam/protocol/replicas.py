"""The discharge protocol on many replicas stepped together by the GPU engine.

Each replica r has its own :class:`~hopperjam.protocol.run.DischargeRun` built on
``engine.view(r)`` (its own seed, store rows, checkpoints); :func:`run_replicas`
advances all unfinished replicas together in the replica engine's kernels up to the
next step at which some operation is due, then lets every replica's due operations
act in order, exactly as :meth:`Simulation.run` does for one engine. A replica whose
run has stopped (its avalanches recorded, its time or wall budget used) is no longer
stepped, so it costs no work. The protocol's decisions (exits, reinsertion, jams, arch
breaking) are taken on the host, but a check needs no replica's state: the device
answers its question for all replicas at once
(:meth:`~hopperjam.engines.cuda.ReplicaEngine.discharge_scan`: the grains below the exit
line, how many are to be put back, the largest speed above each opening), a few numbers
per replica. Only a replica that puts grains back or ends an avalanche downloads its
state (its slices of the arrays; uploaded again before the next steps), and its contact
counts for the surface (counted on the device).
"""
from __future__ import annotations

from ..stopsignals import DeferredStop


def run_replicas(engine, runs, max_steps=None, replicas=None):
    """Run ``runs`` (one DischargeRun per replica, ``runs[r].engine`` a view of replica
    r of ``engine``) until each has stopped, or ``max_steps`` more steps. ``replicas``:
    the indices to run (default all; the others are neither stepped nor acted on, e.g.
    runs that are done while others get more avalanches). Returns the runs.

    The replicas may be at different steps (fills that settled at different times, runs
    resumed from their checkpoints): every kernel launch advances all active replicas
    by the same number of steps, so each keeps its offset, and each replica's operations
    act at its own steps, as in its run alone. Replicas whose steps agree modulo the
    operations' periods (fills and checkpoints end on check steps) share their host
    checks; others add checks of their own.

    A SIGINT or SIGTERM stops every active replica at its next check, where each commits
    its results and a checkpoint (as :meth:`DischargeRun.run` does for one run); then
    KeyboardInterrupt is raised (:class:`~hopperjam.stopsignals.DeferredStop`)."""
    for r, run in enumerate(runs):
        if getattr(run.engine, "engine", None) is not engine or run.engine.r != r:
            raise ValueError(f"runs[{r}] is not on view {r} of this engine")
    active = list(range(len(runs))) if replicas is None else sorted({int(r) for r in replicas})
    with DeferredStop() as req:
        for r in active:
            runs[r].interrupted = False
            runs[r].stop_request = req
        try:
            _step_replicas(engine, runs, active, max_steps)
        finally:
            for r in active:
                runs[r].stop_request = None
        interrupted = any(runs[r].interrupted for r in active)
    if interrupted:
        raise KeyboardInterrupt
    for r in active:  # a replica whose surface left its bounds (committed, then stopped)
        runs[r].raise_failure()
    return runs


def _step_replicas(engine, runs, active, max_steps):
    sims = [run.sim for run in runs]
    for r in active:
        sims[r]._stop = False
    base = [sim.step for sim in sims]  # replica r is at step base[r] + a
    a = 0
    while active:
        nxt = min(op.trigger.next_after(base[r] + a) - base[r]
                  for r in active for op in sims[r].operations)
        if max_steps is not None:
            nxt = min(nxt, int(max_steps))
        engine.run(nxt - a, replicas=active)
        a = nxt
        for r in active:
            for op in sims[r].operations:
                if op.trigger(base[r] + a):
                    op.act(sims[r])
        active = [r for r in active if not sims[r]._stop]
        if max_steps is not None and a >= int(max_steps):
            break
