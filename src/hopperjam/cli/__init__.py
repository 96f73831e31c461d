"""The ``hopperjam`` command line.

Subcommands:

* ``hopperjam fill CONFIG.toml --out DIR [--threads K]``: fill the configured hopper
  by sedimentation; writes ``DIR/fill.ckpt.npz``, ``DIR/fill.data``, ``DIR/fill.gsd``,
  ``DIR/config.toml`` and prints a summary.
* ``hopperjam bench --data PATH --steps N [--threads K] [--json] [--vs lammps]``:
  time the engine on a LAMMPS data file (plug particles deleted).
* ``hopperjam run CONFIG.toml --out DIR [--threads K] [--engine cpu|lammps|cuda] [--resume]``
  and ``hopperjam run --resume DIR``: a discharge run (fill, or start from
  ``run.fill_checkpoint``; open; avalanches until ``run.n_avalanches``), results and
  checkpoints in ``DIR/results.sqlite``; ``--resume`` continues from the last checkpoint.
  With the LAMMPS engine also under ``mpirun -np N`` (rank 0 writes; see
  :func:`cmd_run`).
* ``hopperjam show DIR | FILE [--run N]``: the avalanche table of a run folder, or the
  runs of a results database.
* ``hopperjam profile CONFIG.toml --out DIR``: flow profiles v, u, T above a single
  orifice (:func:`hopperjam.measure.profile.run_profile`); DIR/profile.csv, .png, .pdf.
* ``hopperjam render DIR [--times ...] [--movie OUT.mp4|OUT.gif]``: pictures of a run.
* ``hopperjam validate [--against lammps] | --beverloo | --avalanches | --profiles DIR ...``:
  checks against analytic results, LAMMPS and the paper (:mod:`hopperjam.cli.validate`).
* ``hopperjam study ...``, ``analyze``, ``figures``, ``reproduce``: studies
  (:mod:`hopperjam.cli.study`).
* ``hopperjam config-docs [--out FILE]``: the configuration reference (Markdown).

User errors (bad config, geometry, missing or bad files, a failed simulation) are
one line on stderr, ``hopperjam: error: ...``, and exit status 2.

The package holds one module per command (or group of commands): :mod:`.fill`,
:mod:`.run`, :mod:`.show`, :mod:`.bench`, :mod:`.profile`, :mod:`.render`,
:mod:`.config_docs`, :mod:`.validate`, :mod:`.study`; each adds its parser
(``add_parser``), parses, calls the library and prints. :mod:`.common` holds what they
share, the mapping of exceptions to exit statuses among it. Nothing outside this
package imports it.
"""
from __future__ import annotations

import os
import sys

from . import bench, config_docs, fill, profile, render, run, show, study, validate
from .common import (_INTERRUPTED_AGAIN, _INTERRUPTED_EARLY, EXIT_USER_ERROR, _MADE_DIRS,  # noqa: F401
                     UserError, _dispatch, _drop_empty_made, _err, _interrupted_again,
                     _Parser)


def build_parser():
    """The ``hopperjam`` argument parser: each command's module adds its subcommand."""
    from .. import __version__

    p = _Parser(
        prog="hopperjam",
        description="2D DEM of granular flow through multi-orifice hoppers. "
                    "Units: d (mean grain diameter), m (mean grain mass), tau = sqrt(d/g).")
    p.add_argument("--version", action="version", version=f"hopperjam {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    for m in (fill, bench, run, show, validate, profile, render, config_docs):
        m.add_parser(sub)
    study.add_parsers(sub)  # study run / profiles, analyze, figures, reproduce
    return p


def main(argv=None) -> int:
    """The ``hopperjam`` command; returns its exit status (0; 2 for a user error, one
    line on stderr; 130 after SIGINT and 143 after SIGTERM, each of which stops the
    command as Ctrl-C does, :mod:`hopperjam.stopsignals`)."""
    from .. import stopsignals

    # first: a SIGTERM from here on is a Ctrl-C, and one while the command starts up
    # (its imports: numba's take a second) is one line, not a traceback
    previous = stopsignals.install_sigterm()
    _figures_to_files()
    try:
        try:
            args = build_parser().parse_args(argv)
            from ..engines.mpi import launcher_rank, launcher_size

            ranks = launcher_size(slurm=False)
        except KeyboardInterrupt:
            print(_INTERRUPTED_EARLY, file=sys.stderr)
            rc = 130
        else:
            if ranks > 1 and args.command != "run":
                # every rank would run the same command on the same folder: one line, rank 0
                if launcher_rank() == 0:
                    _err(UserError(f"mpirun with {ranks} ranks: only 'hopperjam run' (engine "
                                   f"lammps) runs on several ranks; run 'hopperjam "
                                   f"{args.command}' without mpirun"))
                return EXIT_USER_ERROR
            rc = _run_command(args)
    except KeyboardInterrupt:
        # a second Ctrl-C while the command stopped after the first (in its clean-up or
        # its message): one line and status 130, not a traceback and death by SIGINT
        _interrupted_again()
        rc = 130
    finally:
        stopsignals.restore_sigterm(previous)
    if rc == 130 and stopsignals.terminated():
        return stopsignals.EXIT_TERMINATED
    return rc


def _figures_to_files():
    """The command line draws its figures to files only: matplotlib's Agg backend, for
    this process and the study workers it starts (the library itself picks none). In a
    Python session that already uses pyplot (``main`` called from it), pyplot keeps its
    backend (switching would close its figures)."""
    os.environ["MPLBACKEND"] = "Agg"
    if "matplotlib" in sys.modules and "matplotlib.pyplot" not in sys.modules:
        import matplotlib

        matplotlib.use("Agg")


def _run_command(args) -> int:
    _MADE_DIRS.clear()  # (main called again in one process: this command's folders only)
    rc = _dispatch(args)
    if rc != 0:
        _drop_empty_made()
    return rc


