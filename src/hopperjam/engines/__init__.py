"""Engines behind one interface (:class:`~hopperjam.engines.base.EngineInterface`).

* ``"cpu"``: :class:`hopperjam.engines.cpu.Engine` (numba, this package's own);
* ``"lammps"``: :class:`hopperjam.engines.lammps.LammpsEngine` (LAMMPS in-process,
  ``pip install hopperjam[lammps]``; runs under ``mpirun -np N``).

:func:`make_engine` builds either from a State; :func:`convert_engine` turns an
engine (e.g. a fill checkpoint's numba engine) into the chosen kind.
"""
from __future__ import annotations

from .base import EngineInterface

ENGINE_KINDS = ("cpu", "lammps")


def _check_kind(kind):
    if kind not in ENGINE_KINDS:
        raise ValueError(f"engine kind {kind!r}: must be one of {ENGINE_KINDS}")


def make_engine(kind, state, params=None, threads=None):
    """An engine of ``kind`` ("cpu" or "lammps") on ``state`` with ``params``
    (:class:`~hopperjam.engines.cpu.ContactParams`, default: the paper's)."""
    from .cpu import ContactParams, Engine

    _check_kind(kind)
    params = ContactParams() if params is None else params
    if kind == "cpu":
        return Engine(state, params, threads=threads)
    from .lammps import LammpsEngine

    return LammpsEngine(state, params, threads=threads or 1)


def convert_engine(engine, kind, threads=None):
    """``engine`` itself if it is of ``kind``, else a new engine of ``kind`` on a copy of
    its state (the contact history does not carry over between engines)."""
    _check_kind(kind)
    if getattr(engine, "kind", "cpu") == kind:
        return engine
    return make_engine(kind, engine.state.copy(), engine.params,
                       engine.threads if threads is None else threads)


__all__ = ["EngineInterface", "ENGINE_KINDS", "make_engine", "convert_engine"]
