"""``online-lmn``: command-line interface. One module per subcommand, each with ``add_subparser``.

Errors print as ``error: ...`` and exit 2 (bad input) or 1; ``--debug`` shows the traceback. The package's warnings
(:class:`~online_lmn.exceptions.LMNWarning`) print as ``warning: ...`` and the command goes on.
"""

from __future__ import annotations

import argparse
import os
import select
import sys
import warnings

from ..exceptions import LMNError, LMNWarning

__all__ = ["main"]


def _subcommands():
    from . import convert, demo, evaluate, fit, fleet, serve, simulate
    return [simulate, fit, evaluate, convert, serve, fleet, demo]


def build_parser() -> argparse.ArgumentParser:
    from .. import __version__
    parser = argparse.ArgumentParser(prog="online-lmn", description="Local model networks for vehicle dynamics.")
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for module in _subcommands():
        module.add_subparser(subparsers)
    for sub in subparsers.choices.values():  # --debug before or after the subcommand
        sub.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                         help="show tracebacks on errors")
    return parser


def _shown(show):
    """``warnings.showwarning`` with the package's own warnings printed as a command's are: ``warning: ...``."""
    def showwarning(message, category, filename, lineno, file=None, line=None):
        if issubclass(category, LMNWarning):
            print(f"warning: {message}", file=sys.stderr if file is None else file)
        else:
            show(message, category, filename, lineno, file, line)
    return showwarning


def _stdout_closed() -> bool:
    """Whether our standard output is a pipe whose reader has gone (poll reports an error on its end; where poll
    cannot tell, taken as so); if so it is pointed at the null device, so that Python's flush at exit does not fail
    on it again."""
    try:
        fd = sys.stdout.fileno()
        poller = select.poll()
        poller.register(fd, select.POLLOUT)
        gone = any(ev & select.POLLERR for _, ev in poller.poll(0))
    except (AttributeError, OSError, ValueError):
        gone, fd = True, None
    if gone and fd is not None:
        os.dup2(os.open(os.devnull, os.O_WRONLY), fd)
    return gone


def _as_option(err: Exception, argv) -> str:
    """The error's message, a hyperparameter's name in it (``max_leaves must be ...``) replaced by the option the
    command line gave it with (``--max-leaves must be ...``)."""
    text, name = str(err), getattr(err, "parameter", None)
    if name and text.startswith(name):
        flag = "--" + name.replace("_", "-")
        if any(a == flag or a.startswith(flag + "=") for a in map(str, argv)):
            return flag + text[len(name):]
    return text


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        with warnings.catch_warnings():
            warnings.showwarning = _shown(warnings.showwarning)
            rc = args.func(args)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError as err:
        if not _stdout_closed():  # another pipe (a socket, a child's): an error like any other
            print(f"error: {err}", file=sys.stderr)
            return 2
        return 141  # what a shell reports for a program its pipe's reader left (`| head`): 128 + SIGPIPE
    except (LMNError, OSError) as err:
        if args.debug:
            raise
        print(f"error: {_as_option(err, sys.argv[1:] if argv is None else argv)}", file=sys.stderr)
        return 2
    return int(rc or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
