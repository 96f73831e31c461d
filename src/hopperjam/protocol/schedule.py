"""Operations on a step schedule (after HOOMD-blue's Updater / Writer / Trigger).

A :class:`Simulation` advances its engine to the next step at which some
operation's trigger fires, then lets every due operation act, in the order
they were added. Triggers depend on the step number only, so a run split
into pieces (or resumed from a checkpoint) acts at exactly the same steps as
an uninterrupted one.
"""
from __future__ import annotations


class Periodic:
    """Fires at every step that is a multiple of ``period`` (plus ``phase``)."""

    def __init__(self, period: int, phase: int = 0):
        if int(period) < 1:
            raise ValueError(f"period = {period}: must be >= 1")
        self.period = int(period)
        self.phase = int(phase) % self.period

    def __call__(self, step: int) -> bool:
        return (step - self.phase) % self.period == 0

    def next_after(self, step: int) -> int:
        """The first step > ``step`` at which this trigger fires."""
        k = (step - self.phase) // self.period + 1
        return self.phase + k * self.period


def engine_step(engine) -> int:
    """The engine's step: an engine that keeps its state elsewhere (a GPU replica) tells
    it without handing its state over (``engine.step``), the others from their state."""
    return engine.step if hasattr(type(engine), "step") else engine.state.step


class Operation:
    """Something done to a simulation at the steps its trigger selects."""

    trigger: Periodic

    def act(self, sim: "Simulation") -> None:  # pragma: no cover - interface
        raise NotImplementedError


class Simulation:
    """An engine plus operations. ``stop()`` from an operation ends ``run``."""

    def __init__(self, engine, operations=()):
        self.engine = engine
        self.operations = list(operations)
        self._stop = False

    @property
    def step(self):
        return engine_step(self.engine)

    @property
    def time(self):
        e = self.engine
        return e.time if hasattr(type(e), "time") else e.state.time

    def stop(self):
        self._stop = True

    def run(self, max_steps=None):
        """Run until an operation calls :meth:`stop` (or ``max_steps`` more steps)."""
        self._stop = False
        end = None if max_steps is None else self.step + int(max_steps)
        while not self._stop:
            nxt = min(op.trigger.next_after(self.step) for op in self.operations)
            if end is not None:
                nxt = min(nxt, end)
            self.engine.run(nxt - self.step)
            # every due operation acts, even after one asked to stop, so that a step's
            # work is never half done (a checkpoint taken now resumes cleanly)
            for op in self.operations:
                if op.trigger(self.step):
                    op.act(self)
            if end is not None and self.step >= end:
                break
        return self
