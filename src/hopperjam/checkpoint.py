"""Full-state checkpoint / restart of an :class:`~hopperjam.engine.Engine`.

A checkpoint is one ``.npz`` file (written atomically: a temporary file in the
same directory, then ``os.replace``) holding every per-particle array of the
state (``state.PER_PARTICLE``), box, step, time and meta; the neighbour list
with its shear history (the whole buffers, capacity included, plus npairs,
x0, z0, builds); the contact parameters; the engine's thread count; optionally
a numpy random generator's bit-generator state and an ``extra`` dict. The
non-array parts are stored as JSON strings, so the file loads with
``allow_pickle=False``.

A restart (:func:`load_checkpoint`) rebuilds nothing: the engine gets the saved
neighbour list and the saved forces of the last step, so the continued run is
**bit-identical** to the uninterrupted one -- provided the engine uses the same
thread count as the saved one. The thread count fixes how the pair loop is cut
into per-thread chunks and so the order of the floating-point force sums; it
does not have to match the machine's actual number of cores. Loading with a
different ``threads`` is allowed but warns that the run will diverge (at
round-off level, then chaotically).
"""
from __future__ import annotations

import json
import os
import tempfile
import warnings

import numpy as np

from .engines.cpu import ContactParams, Engine
from .state import PER_PARTICLE, Contacts, State

FORMAT = "hopperjam-checkpoint"
VERSION = 1

_CONTACT_ARRAYS = ("pi", "pj", "sx", "sz", "x0", "z0")
_INTKEYS = "__intkeys__"


def _to_json(obj):
    """JSON-able copy of ``obj``: numpy scalars/arrays to Python, tuples to lists,
    dicts with int keys tagged so that they come back with int keys."""
    if isinstance(obj, dict):
        if obj and all(isinstance(k, (int, np.integer)) and not isinstance(k, bool) for k in obj):
            return {_INTKEYS: [[int(k), _to_json(v)] for k, v in obj.items()]}
        return {str(k): _to_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_to_json(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _to_json(obj.tolist())
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating):
        return float(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


def _from_json(obj):
    if isinstance(obj, dict):
        if set(obj) == {_INTKEYS}:
            return {int(k): _from_json(v) for k, v in obj[_INTKEYS]}
        return {k: _from_json(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_from_json(v) for v in obj]
    return obj


def _dumps(obj):
    return np.array(json.dumps(_to_json(obj), allow_nan=True))


def _loads(a):
    return _from_json(json.loads(str(a[()])))


def save_checkpoint(path, engine: Engine, rng: np.random.Generator | None = None,
                    extra: dict | None = None) -> None:
    """Write the engine's full state to ``path`` (an .npz file), atomically."""
    st = engine.state
    kind = getattr(engine, "kind", "cpu")
    lammps_data = None
    if kind == "lammps":  # collective under MPI: every rank calls this
        lammps_data = {"lammps.needs_setup": np.bool_(engine.needs_setup),
                       "lammps.restart": np.frombuffer(engine.restart_bytes(), np.uint8)}
    data = {f"state.{k}": np.ascontiguousarray(getattr(st, k)) for k in PER_PARTICLE}
    data["box"] = np.asarray(st.box, np.float64)
    data["step"] = np.int64(st.step)
    data["time"] = np.float64(st.time)
    data["meta"] = _dumps(st.meta)
    data["engine_kind"] = np.array(kind)
    data["params"] = _dumps(engine.params.as_dict())
    data["threads"] = np.int64(engine.threads)
    if lammps_data is not None:
        data.update(lammps_data)
    else:
        c = engine.contacts
        for k in _CONTACT_ARRAYS:
            data[f"contacts.{k}"] = np.ascontiguousarray(getattr(c, k))
        data["contacts.npairs"] = np.int64(c.npairs)
        data["contacts.builds"] = np.int64(c.builds)
        data["rebuilds"] = np.int64(engine.rebuilds)
        # after state_changed() the saved forces are stale and the next run starts
        # with a setup force call; the restarted engine must do the same
        data["needs_setup"] = np.bool_(getattr(engine, "_needs_setup", False))
    data["rng"] = _dumps(None if rng is None else rng.bit_generator.state)
    data["extra"] = _dumps({} if extra is None else extra)
    data["format"] = np.array(FORMAT)
    data["version"] = np.int64(VERSION)

    from .outpaths import naming

    path = os.fspath(path)
    d = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".npz", dir=d)
    try:
        with naming(path):  # (a full disk: "PATH: No space left on device")
            with os.fdopen(fd, "wb") as f:
                np.savez(f, **data)
                f.flush()
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def load_checkpoint(path, threads=None) -> tuple[Engine, np.random.Generator | None, dict]:
    """Restore ``(engine, rng, extra)`` from a checkpoint written by
    :func:`save_checkpoint`. ``threads``: None (the saved thread count, needed
    for a bit-identical continuation) or another count (warns)."""
    with np.load(os.fspath(path), allow_pickle=False) as f:
        if "format" not in f or str(f["format"][()]) != FORMAT:
            raise ValueError(f"{path}: not a hopperjam checkpoint")
        version = int(f["version"])
        if version > VERSION:
            raise ValueError(f"{path}: checkpoint version {version} is newer than {VERSION}")
        arrays = {k: f[f"state.{k}"].astype(dt, copy=False) for k, dt in PER_PARTICLE.items()}
        st = State(**{k: np.ascontiguousarray(v) for k, v in arrays.items()},
                   box=tuple(float(b) for b in f["box"]), step=int(f["step"]),
                   time=float(f["time"]), meta=_loads(f["meta"]))
        kind = str(f["engine_kind"][()]) if "engine_kind" in f else "cpu"
        if kind == "lammps":
            from .engines.lammps import LammpsEngine

            params = ContactParams(**_loads(f["params"]))
            eng = LammpsEngine.from_restart(
                st, params, int(f["threads"]) if threads is None else int(threads),
                f["lammps.restart"].tobytes(), needs_setup=bool(f["lammps.needs_setup"]))
            return eng, _rng_from(_loads(f["rng"])), _loads(f["extra"])
        c = Contacts(**{k: np.ascontiguousarray(f[f"contacts.{k}"]) for k in _CONTACT_ARRAYS},
                     npairs=int(f["contacts.npairs"]), builds=int(f["contacts.builds"]))
        params = ContactParams(**_loads(f["params"]))
        saved_threads = int(f["threads"])
        rebuilds = int(f["rebuilds"])
        needs_setup = bool(f["needs_setup"]) if "needs_setup" in f else False
        rng_state = _loads(f["rng"])
        extra = _loads(f["extra"])
    if threads is None:
        threads = saved_threads
    elif int(threads) != saved_threads:
        warnings.warn(f"load_checkpoint: threads = {threads} differs from the saved "
                      f"{saved_threads}; the continued run will not be bit-identical",
                      RuntimeWarning, stacklevel=2)
    eng = Engine(st, params, threads=threads, contacts=c)
    eng.rebuilds = rebuilds
    if needs_setup:
        eng._needs_setup = True
    return eng, _rng_from(rng_state), extra


def _rng_from(rng_state):
    if rng_state is None:
        return None
    bg = getattr(np.random, rng_state["bit_generator"])()
    bg.state = rng_state
    return np.random.Generator(bg)


def blob_engine_kind(blob: bytes) -> str:
    """The engine kind of a checkpoint held as bytes (e.g. in results.sqlite)."""
    import io

    return checkpoint_engine_kind(io.BytesIO(blob))


def checkpoint_engine_kind(path) -> str:
    """The engine kind ("cpu" or "lammps") of a checkpoint file, without loading it."""
    src = path if hasattr(path, "read") else os.fspath(path)
    with np.load(src, allow_pickle=False) as f:
        return str(f["engine_kind"][()]) if "engine_kind" in f else "cpu"


def blob_summary(blob: bytes) -> dict:
    """What a checkpoint held as bytes says without building its engine: dict(step,
    time [tau], kind (n,) int8: the particles' kinds, ``state.GRAIN`` etc., extra)."""
    import io

    with np.load(io.BytesIO(blob), allow_pickle=False) as f:
        return dict(step=int(f["step"]), time=float(f["time"]),
                    kind=f["state.kind"].astype(PER_PARTICLE["kind"]), extra=_loads(f["extra"]))
