"""The ``nric`` command: ``nric [-v | -q] COMMAND ...``.

Subcommands mirror the pipeline. Each lives in a module named in :data:`COMMAND_MODULES` that exposes
``add_parsers(subparsers)``, which registers its commands through :func:`add_command` (a handler taking the
parsed ``argparse.Namespace`` and returning an exit code or ``None``). A listed module that does not exist
yet is skipped, so a new command only needs its module. Modules import nothing heavy at import time: numpy,
torch, trimesh and polyscope are imported inside the handlers, which keeps ``nric --help`` instant.

Exit codes: 0 success; 1 the command ran but a solver reported ``success=False`` (its result is written);
2 a user error (missing file, invalid mesh, mismatched meshes, bad arguments), reported as one line
``nric: error: ...`` on stderr without a traceback (``-vv`` logs the traceback at debug level); 3 an internal
error (a bug), also one line. Library warnings (slivers, extreme bending ratios) are logged as
``nric: warning: ...`` lines.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import logging
import os
import re
import sys

__all__ = [
    "COMMAND_MODULES",
    "LOGGING_FLAGS",
    "UserError",
    "ArgumentParser",
    "add_command",
    "add_degenerate_tol_argument",
    "add_energy_arguments",
    "log_warnings",
    "build_parser",
    "configure_torch_threads",
    "is_user_error",
    "main",
    "run",
    "version",
]

PROG = "nric"
COMMAND_MODULES = ("commands_core", "commands_interpolate", "commands_extrapolate", "commands_mean",
                   "commands_transfer", "commands_batch", "view", "plot")
THREADS_ENV = "NRIC_NUM_THREADS"

log = logging.getLogger("nric.cli")


class UserError(Exception):
    """A mistake the CLI reports in one line with exit code 2 (bad arguments, bad environment, missing extra)."""


class ArgumentParser(argparse.ArgumentParser):
    """argparse that raises :class:`UserError` instead of printing usage and exiting."""

    def error(self, message):
        raise UserError(f"{message} (see '{self.prog} --help')")


class _VersionAction(argparse.Action):
    """``--version``, computed only when asked for (reading package metadata is not free)."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS,
                 help="show the version and exit"):
        super().__init__(option_strings, dest=dest, default=default, nargs=0, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        print(f"{parser.prog} {version()}")
        parser.exit()


def version() -> str:
    from importlib.metadata import PackageNotFoundError, version as dist_version

    try:
        return dist_version("nric")
    except PackageNotFoundError:
        return "(not installed: running from a checkout)"


def _logging_flags() -> argparse.ArgumentParser:
    parent = argparse.ArgumentParser(add_help=False)
    group = parent.add_mutually_exclusive_group()
    group.add_argument("-v", "--verbose", action="count", default=argparse.SUPPRESS,
                       help="more messages (-vv: debug, with tracebacks of errors)")
    group.add_argument("-q", "--quiet", action="count", default=argparse.SUPPRESS,
                       help="fewer messages (-qq: errors only)")
    return parent


LOGGING_FLAGS = _logging_flags()  # parent parser with -v/-q, for every command's own parser


def log_warnings(caught) -> None:
    """Log the warnings recorded around a library call, except ConvergenceWarnings: a command reports a solver's
    failure itself, in its closing line."""
    from nric.errors import ConvergenceWarning

    for w in caught:
        if not issubclass(w.category, ConvergenceWarning):
            log.warning("%s", w.message)


def add_energy_arguments(p, *, size_of: str, ratio_of: str, weight_note: str = "", ratio_note: str = "") -> None:
    """``--bending-weight`` | ``--bending-ratio``, ``--mu``, ``--lambda``: the shell energy, as every command that
    solves takes it (``size_of``, ``ratio_of``: the shapes the default weight and the ratio are taken from)."""
    weight = p.add_mutually_exclusive_group()
    weight.add_argument("--bending-weight", type=float, default=None,
                        help=f"weight of the bending energy (default: the paper's 1e-3 for meshes of about unit "
                             f"size, {size_of} 0.25 to 8; scaled with the squared size otherwise{weight_note})")
    weight.add_argument("--bending-ratio", type=float, default=None,
                        help=f"the bending weight in scale-free form: bending weight / {ratio_of}^2{ratio_note}")
    p.add_argument("--mu", type=float, default=1.0, help="membrane shear modulus mu (1)")
    p.add_argument("--lambda", dest="lam", type=float, default=1.0, help="membrane bulk modulus lambda (1)")


def add_degenerate_tol_argument(p) -> None:
    """``--degenerate-tol``, the threshold of :func:`nric.io.load_mesh` for degenerate faces."""
    p.add_argument("--degenerate-tol", type=float, default=None,
                   help="refuse faces whose smallest height is at most this times the magnitude of their "
                        "coordinates (default: 4 units in the last place of the file's precision; 0: only "
                        "exactly collinear faces)")


def add_command(subparsers, name: str, handler, *, help: str, description: str | None = None,
                epilog: str | None = None) -> argparse.ArgumentParser:
    """Register subcommand ``name`` running ``handler(args)``; returns its parser for the arguments."""
    parser = subparsers.add_parser(
        name, help=help, description=description or help, epilog=epilog, parents=[LOGGING_FLAGS],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.set_defaults(handler=handler)
    return parser


def command_modules():
    """The command modules that exist, in :data:`COMMAND_MODULES` order."""
    package = __package__ or "nric_cli"
    for name in COMMAND_MODULES:
        full = f"{package}.{name}"
        try:
            yield importlib.import_module(full)
        except ModuleNotFoundError as exc:
            if exc.name != full:  # the module exists but one of its imports is missing: a real error
                raise


def build_parser() -> ArgumentParser:
    parser = ArgumentParser(
        prog=PROG,
        description="Shape interpolation of triangle meshes in nonlinear rotation-invariant coordinates "
                    "(edge lengths and dihedral angles).",
        epilog="exit codes: 0 success, 1 a solver did not converge (result still written), 2 user error, "
               "3 internal error (a bug).\n"
               f"{THREADS_ENV}: torch threads for the computation (default 1).",
        parents=[LOGGING_FLAGS],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action=_VersionAction)
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", title="commands")
    subparsers.required = True
    for module in command_modules():
        module.add_parsers(subparsers)
    return parser


def configure_torch_threads() -> int:
    """Set torch's intra-op threads, and the BLAS threads of libraries not loaded yet, from ``$NRIC_NUM_THREADS``
    (default 1) and return the number.

    Small tensor operations run faster single-threaded on small machines; call this at the start of every
    handler that computes with torch.
    """
    from nric.errors import NRICError
    from nric.parallel import env_thread_count

    try:
        n_threads = env_thread_count(default=1)
    except NRICError as exc:
        raise UserError(str(exc)) from None
    # The BLAS that CHOLMOD calls (cvxopt's OpenBLAS, loaded at the first factorisation, after this) reads these
    # when it loads; a variable the user set is kept. Two BLAS threads did not pay (finger K = 8: 25.0 s against
    # 25.3 s with one) and cost at K = 4 (7.1 s against 6.8 s).
    for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(name, str(n_threads))
    import torch

    torch.set_num_threads(n_threads)
    return n_threads


def is_user_error(exc: BaseException) -> bool:
    """Whether ``exc`` is the user's mistake (exit code 2) rather than an internal failure (exit code 3).

    The user's: :class:`UserError` (arguments, environment, a missing extra), ``OSError`` (the files named),
    :class:`nric.errors.NRICError` (input the library refused: meshes, NRIC, parameters). Everything else is
    internal, :class:`nric.errors.NRICInternalError` (an invariant a computation relies on broke) among it.
    """
    errors = sys.modules.get("nric.errors")  # not imported before a handler ran: then it cannot be one
    if errors is not None and isinstance(exc, getattr(errors, "NRICInternalError", ())):
        return False
    if isinstance(exc, (UserError, OSError)):
        return True
    return errors is not None and isinstance(exc, errors.NRICError)


def one_line(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.filename is not None and exc.strerror:
        message = f"{exc.filename}: {exc.strerror}"
    else:
        message = str(exc) or type(exc).__name__
    return " ".join(message.split())


class _Formatter(logging.Formatter):
    def __init__(self, prog: str, debug: bool):
        super().__init__()
        self.prog = prog
        self.debug = debug

    def format(self, record):
        text = record.getMessage()
        if record.name == "py.warnings" and not self.debug:
            text = _warning_text(text)
        if record.levelno >= logging.WARNING:
            text = f"{record.levelname.lower()}: {text}"
        if self.debug:
            text = f"[{record.name}] {text}"
        if record.exc_info:
            text = f"{text}\n{self.formatException(record.exc_info)}"
        return f"{self.prog}: {text}"


_WARNING_PREFIX = re.compile(r"^.*?:\d+: \w+: ")


def _warning_text(formatted: str) -> str:
    """The message of a warning as :func:`warnings.formatwarning` wrote it (``file:line: Category: message``
    and the source line below): the message alone, for the one-line display (``-vv`` keeps it all)."""
    first = formatted.split("\n", 1)[0]
    match = _WARNING_PREFIX.match(first)
    return first[match.end():] if match else first


@contextlib.contextmanager
def _logging_to_stderr(verbosity: int, prog: str):
    """Send the ``nric`` loggers and the warnings raised during one command to this run's stderr, then
    restore what was there before.

    Warnings (slivers, regimes, fallbacks) go through :func:`logging.captureWarnings` to the ``py.warnings``
    logger, shown as one ``nric: warning: ...`` line each. The library itself never touches the warning
    machinery: this is the command's own process.
    """
    level = {-2: logging.ERROR, -1: logging.WARNING, 0: logging.INFO}.get(max(verbosity, -2), logging.DEBUG)
    # Whether warnings were captured already (an embedding program's choice, kept): logging has no public
    # query for it.
    capturing = getattr(logging, "_warnings_showwarning", None) is not None
    handler = logging.StreamHandler(sys.stderr)  # the stderr of this run (tests swap it per run)
    handler.setFormatter(_Formatter(prog, debug=level <= logging.DEBUG))
    loggers = [logging.getLogger("nric"), logging.getLogger("py.warnings")]
    previous = [(lg.level, lg.propagate) for lg in loggers]
    for lg in loggers:
        lg.addHandler(handler)
        lg.setLevel(level)
    loggers[1].propagate = False  # shown once, by this handler
    logging.captureWarnings(True)
    try:
        yield
    finally:
        if not capturing:  # leave warnings as found: captured only if they were before
            logging.captureWarnings(False)
        for lg, (lvl, prop) in zip(loggers, previous):
            lg.removeHandler(handler)
            lg.setLevel(lvl)
            lg.propagate = prop


def run(parser: argparse.ArgumentParser, argv=None) -> int:
    """Parse ``argv``, run the chosen handler, and turn user errors into one stderr line and exit code 2."""
    prog = parser.prog
    try:
        args = parser.parse_args(argv)
    except UserError as exc:
        print(f"{prog}: error: {one_line(exc)}", file=sys.stderr)
        return 2
    except SystemExit as exc:  # --help and --version
        return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 2)
    verbosity = getattr(args, "verbose", 0) - getattr(args, "quiet", 0)
    with _logging_to_stderr(verbosity, prog):
        try:
            code = args.handler(args)
        except KeyboardInterrupt:
            print(f"{prog}: interrupted", file=sys.stderr)
            return 130
        except BrokenPipeError:  # stdout closed early (``nric info x | head``): stop quietly, as cat does
            with contextlib.suppress(OSError):
                os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
            return 141
        except Exception as exc:
            log.debug("traceback of the error below", exc_info=True)
            if not is_user_error(exc):
                # A bug, not the user's mistake: still one line (the traceback is there with -vv).
                print(f"{prog}: error: internal error {type(exc).__name__}: {one_line(exc)} (a bug in nric; "
                      "run with -vv for the traceback and please report it)", file=sys.stderr)
                return 3
            print(f"{prog}: error: {one_line(exc)}", file=sys.stderr)
            return 2
    return 0 if code is None else int(code)


def main(argv=None) -> int:
    """Entry point of ``nric``; returns the exit code (``argv`` defaults to ``sys.argv[1:]``)."""
    return run(build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())
