"""The ``arthrosplat`` command line.

Each stage contributes its sub-commands from a ``cli`` module with a ``register(subparsers)``
function; that module imports only ``argparse`` at the top (heavy imports happen inside the
command) so that ``arthrosplat --help`` stays instant. A command is a function
``run(args) -> int | None``, stored with ``parser.set_defaults(func=run)``.

Errors: wrong usage, an ``ArthrosplatError`` or an operating-system error (a read-only or full
disk, a missing permission) prints one line on stderr and exits 2 — an OS error names its path,
or the run folder when the system did not say which file; any other exception is reported as an
internal error (exit 1). ``--debug`` shows the traceback.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import signal
import sys
from collections.abc import Sequence

from arthrosplat import __version__
from arthrosplat.errors import ArthrosplatError
from arthrosplat.extras import missing_extra

# Order is the order of ``arthrosplat --help``.
_COMMAND_MODULES = (
    "arthrosplat.pipeline",
    "arthrosplat.phantom.cli",
    "arthrosplat.intrinsics.cli",
    "arthrosplat.ingest.cli",
    "arthrosplat.slam.cli",
    "arthrosplat.depth.cli",
    "arthrosplat.splat.cli",
    "arthrosplat.ar.cli",
    "arthrosplat.viewer.cli",
    "arthrosplat.track.cli",
    "arthrosplat.evaluate.cli",
    "arthrosplat.evaluate.command",
    "arthrosplat.export.cli",
    "arthrosplat.batch.cli",
)


class OneLineErrorParser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose usage errors are a single line on stderr, exit code 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see `{self.prog} --help`)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineErrorParser(
        prog="arthrosplat",
        description=(
            "Monocular arthroscopy video -> dense 3D Gaussian model of the knee, with AR measurement "
            "and annotation. Run `arthrosplat COMMAND --help` for each command's options."
        ),
    )
    parser.add_argument("--version", action="version", version=f"arthrosplat {__version__}")
    parser.add_argument("--debug", action="store_true", help="show full tracebacks and debug logging")
    parser.add_argument("-q", "--quiet", action="store_true", help="only warnings and errors; no progress bars")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=OneLineErrorParser)
    for module_name in _COMMAND_MODULES:
        importlib.import_module(module_name).register(subparsers)
    return parser


#: Exit status when the reader of stdout went away (``measure | head``): 128 + SIGPIPE, what a shell
#: reports for a writer that a closed pipe stopped.
EXIT_CLOSED_PIPE = 128 + 13


def main(argv: Sequence[str] | None = None) -> int:
    """Run one command; a closed stdout (the reader of a pipe exited) ends it quietly with 141."""
    try:
        try:
            return _main(argv)
        finally:
            # Flushed here, not at interpreter exit, where a closed pipe would print a trace.
            sys.stdout.flush()
    except BrokenPipeError:
        # Nothing more can be said on stdout: point it at /dev/null so the exit's flush is silent.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
        return EXIT_CLOSED_PIPE


def _main(argv: Sequence[str] | None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if _global_flag(argv, "-q", "--quiet"):
        # Before any stage module (and tqdm with it) is imported: tqdm reads this once.
        os.environ["TQDM_DISABLE"] = "1"
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    level = logging.DEBUG if args.debug else (logging.WARNING if args.quiet else logging.INFO)
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s", datefmt="%H:%M:%S")
    _terminate_as_an_exception()
    try:
        result = args.func(args)
    except ArthrosplatError as exc:
        if args.debug:
            raise
        print(f"arthrosplat {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        raise  # the reader of stdout stopped: not an error (see main)
    except (KeyboardInterrupt, Terminated) as exc:
        what = "terminated" if isinstance(exc, Terminated) else "interrupted"
        print(f"arthrosplat {args.command}: {what}; finished artefacts are kept, rerun to resume", file=sys.stderr)
        return 128 + signal.SIGTERM if isinstance(exc, Terminated) else 130
    except Exception as exc:  # noqa: BLE001 - the last line of defence for users
        if args.debug:
            raise
        # An optional dependency imported outside an `optional_imports` block: still name the extra.
        extra = missing_extra(exc) if isinstance(exc, ModuleNotFoundError) else None
        if extra is not None:
            print(f"arthrosplat {args.command}: error: {extra}", file=sys.stderr)
            return 2
        if isinstance(exc, OSError) and exc.errno is not None:
            # The environment, not a bug: a read-only or full disk, a missing permission.
            print(f"arthrosplat {args.command}: error: {_os_error_line(exc, args)}", file=sys.stderr)
            return 2
        print(
            f"arthrosplat {args.command}: internal error: {type(exc).__name__}: {exc} "
            f"(rerun with --debug for the traceback)",
            file=sys.stderr,
        )
        return 1
    return int(result or 0)


class Terminated(BaseException):
    """SIGTERM, raised where the process is, so that a stage unwinds (its records are put back,
    ``arthrosplat.run.restore_records``) and the command ends with one line and status 143."""


def _terminate_as_an_exception() -> None:
    """Turn SIGTERM into :class:`Terminated`. pycolmap is imported first: its import installs glog's
    failure handler on SIGTERM natively (a stack dump, then death by the signal), which would
    silently replace a Python handler set before it."""
    import pycolmap  # noqa: F401 - imported for its side effect on the signal handlers

    def terminate(_signum: int, _frame: object) -> None:
        raise Terminated

    signal.signal(signal.SIGTERM, terminate)


def _os_error_line(exc: OSError, args: argparse.Namespace) -> str:
    """``PATH: reason`` for an OS error; without a file name (a failed ``write``), the command's folder."""
    assert exc.errno is not None  # main() sends only the system's errors here
    reason = exc.strerror or os.strerror(exc.errno)
    if exc.filename is not None:
        target = f" -> {exc.filename2}" if exc.filename2 is not None else ""
        return f"{exc.filename}{target}: {reason}"
    folder = getattr(args, "out", None) or getattr(args, "run", None)
    return f"{folder}: {reason}" if folder else reason


def _global_flag(argv: list[str], *names: str) -> bool:
    """Whether a global flag stands before the sub-command name."""
    for token in argv:
        if token in names:
            return True
        if not token.startswith("-"):
            return False
    return False


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
