"""The command line, a layer of its own: it parses, validates and calls the library, and
nothing in the library imports it.

``main`` (the ``lscem`` entry point) and ``build_parser`` are in :mod:`lscem.cli.main`;
the commands in :mod:`~lscem.cli.render` (devices, params, render, build, emit),
:mod:`~lscem.cli.acquire`, :mod:`~lscem.cli.bench` and :mod:`~lscem.cli.mpi` (the
``--mpi`` forms); shared argument handling in :mod:`~lscem.cli.common`.
"""

from .common import CliError
from .main import build_parser, main

__all__ = ["main", "build_parser", "CliError"]
