"""Imported first by the geometry pool's forkserver (``coupling.breakage.geometry_pool.PRELOAD``): drops
the MPI launcher's variables from its environment, and so from every worker it forks.

A worker that imports the program's ``__main__`` (multiprocessing does) and with it mpi4py
would otherwise initialise MPI as a rank of the job: with MPICH's Hydra it wrote PMI commands
to the inherited ``PMI_FD`` number (in the worker, some other descriptor) and aborted. Without
these variables any MPI it starts is a one-process world of its own. Only the forkserver
(started as ``python -c 'from multiprocessing.forkserver import main; ...'``) is changed: the
module does nothing in any other process that imports it.
"""

from __future__ import annotations

import os
import sys

#: names, or prefixes (ending in "_"), of the launcher's variables: PMI-1/PMI-2 (MPICH's Hydra,
#: Intel MPI, Slurm), PMIx (Open MPI 5, Slurm), Open MPI's own, Hydra's node-local counts
LAUNCHER_VARIABLES = ("PMI_", "PMIX_", "OMPI_", "MPI_LOCALNRANKS", "MPI_LOCALRANKID")


def launcher_variables(environ=os.environ) -> list[str]:
    """Names in ``environ`` that :data:`LAUNCHER_VARIABLES` matches."""
    return sorted(k for k in environ if any(k.startswith(p) if p.endswith("_") else k == p for p in LAUNCHER_VARIABLES))


def _in_forkserver() -> bool:
    """True while ``multiprocessing.forkserver.main`` imports this module (its preload), i.e. in
    the forkserver process only. (``sys.argv == ["-c"]`` is no test: pytest-xdist's workers run
    as ``python -c`` too, and import multiprocessing.forkserver when a test starts a pool.)"""
    frame = sys._getframe()
    while frame is not None:
        code = frame.f_code
        if code.co_name == "main" and code.co_filename.endswith(os.path.join("multiprocessing", "forkserver.py")):
            return True
        frame = frame.f_back
    return False


if _in_forkserver():
    for _k in launcher_variables():
        del os.environ[_k]
