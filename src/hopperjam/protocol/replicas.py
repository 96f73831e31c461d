"""The discharge protocol on many replicas stepped together by the GPU engine.

Each replica r has its own :class:`~hopperjam.protocol.run.DischargeRun` built on
``engine.view(r)`` (its own seed, store rows, checkpoints); :func:`run_replicas`
advances all unfinished replicas together in the replica engine's kernels up to the
next step at which some operation is due, then lets every replica's due operations
act in order, exactly as :meth:`Simulation.run` does for one engine. A replica whose
run has stopped (its avalanches recorded, its time or wall budget used) is no longer
stepped, so it costs no work. The protocol itself (exits, reinsertion, jams, arch
breaking) runs on the host, on each replica's state (downloaded in one copy per array
for all replicas at each check, uploaded again before the next steps); the device
counts exits per replica between checks (``engine.exits``).
"""
from __future__ import annotations


def run_replicas(engine, runs, max_steps=None):
    """Run ``runs`` (one DischargeRun per replica, ``runs[r].engine`` a view of replica
    r of ``engine``) until each has stopped, or ``max_steps`` more steps. Returns the
    runs. All replicas must be at the same step (e.g. copies of one fill)."""
    sims = [run.sim for run in runs]
    for r, run in enumerate(runs):
        if getattr(run.engine, "engine", None) is not engine or run.engine.r != r:
            raise ValueError(f"runs[{r}] is not on view {r} of this engine")
        run.sim._stop = False
    steps = {sim.step for sim in sims}
    if len(steps) != 1:
        raise ValueError(f"the replicas are at different steps {sorted(steps)}")
    step = steps.pop()
    end = None if max_steps is None else step + int(max_steps)
    active = list(range(len(runs)))
    while active:
        nxt = min(op.trigger.next_after(step) for r in active for op in sims[r].operations)
        if end is not None:
            nxt = min(nxt, end)
        engine.run(nxt - step, replicas=active)
        step = nxt
        for r in active:
            for op in sims[r].operations:
                if op.trigger(step):
                    op.act(sims[r])
        active = [r for r in active if not sims[r]._stop]
        if end is not None and step >= end:
            break
    return runs
