"""The `dvcpipe` command: a thin shell over the Python API.

Each subcommand lives in its own module with ``add_parser(subparsers)`` and ``run(args) -> int``;
`COMMANDS` names them with the line ``dvcpipe --help`` shows for each. Only the module of the
subcommand given is imported, so that ``dvcpipe --help`` does not wait for what the
subcommands run on (numba, lmfit, matplotlib, zarr).

Bad input (`InputError`) and a failed file operation (`OSError`: a full disk, a read-only
directory) print one line on stderr, naming the file and what to do, and exit with status 2.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import sys
import warnings
from collections.abc import Iterator

from dvcpipe import __version__
from dvcpipe.atomic import os_error_advice, os_error_reason
from dvcpipe.errors import InputError

__all__ = ["COMMANDS", "main"]

#: The subcommands (module ``dvcpipe.cli.<name>``), in the order ``dvcpipe --help`` lists
#: them, each with its line there.
COMMANDS = {
    "correlate": "3D displacement fields between a reference stack and each later stack (DVC)",
    "decay": "fit u = A r^-n, the reference power and A r^-n + B r^n to each cell's u(r)",
    "run": "run a pipeline file (kind = decay, experiment, simulate, ...)",
    "demo": "synthetic contracting cell in a fibrous gel: correlate → sample → decay, truth "
            "vs fit",
    "simulate": "run a fibre-network model sweep (e.g. pipelines/fig3_circle.toml)",
    "view": "show a correlate store (.zarr or .npz) in napari: reference volume, vectors, "
            "quality",
}


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser of ``dvcpipe``, with the full parser of subcommand `command` only.

    The other subcommands get a placeholder that carries their `COMMANDS` line, so that
    ``dvcpipe --help`` lists them all without importing their modules.
    """
    parser = argparse.ArgumentParser(
        prog="dvcpipe",
        description="Displacement fields around cells in fibrous gels: digital volume "
        "correlation, decay fits, and fibre-network models.",
    )
    parser.add_argument("--version", action="version", version=f"dvcpipe {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, line in COMMANDS.items():
        if name == command:
            module = importlib.import_module(f"dvcpipe.cli.{name}")
            module.add_parser(sub).set_defaults(_run=module.run)
        else:
            sub.add_parser(name, help=line)
    return parser


def _command(argv: list[str]) -> str | None:
    """The subcommand `argv` names, else None.

    It is the first word that is not an option: ``dvcpipe``'s own options (``--help``,
    ``--version``) take no value.
    """
    word = next((a for a in argv if not a.startswith("-")), None)
    return word if word in COMMANDS else None


def main(argv: list[str] | None = None) -> int:
    """Entry point of the `dvcpipe` console script; returns the exit status."""
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(_command(argv))
    args = parser.parse_args(argv)
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    try:
        with _one_line_warnings(args.command):
            return int(args._run(args) or 0)
    except InputError as exc:
        print(f"dvcpipe {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"dvcpipe {args.command}: error: {_os_error_line(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"dvcpipe {args.command}: interrupted; finished results are kept",
              file=sys.stderr)
        return 130


@contextlib.contextmanager
def _one_line_warnings(command: str) -> Iterator[None]:
    """Show each warning as one line, ``dvcpipe <command>: warning: ...``, on stderr.

    Python's default adds the file, line and source of the ``warn`` call: noise to a
    user, who needs the message (which names the file and what was done about it).
    """
    def show(message, category, filename, lineno, file=None, line=None) -> None:
        print(f"dvcpipe {command}: warning: {message}", file=file or sys.stderr)

    with warnings.catch_warnings():
        warnings.showwarning = show
        yield


def _os_error_line(exc: OSError) -> str:
    """One line for a failed file operation: the file, the reason, what to do."""
    where = exc.filename if exc.filename is not None else "a file"
    return f"{where}: {os_error_reason(exc)}; {os_error_advice(exc)}"


if __name__ == "__main__":
    sys.exit(main())
