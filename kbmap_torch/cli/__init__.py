"""The ``kbmap`` command: learn, evaluate and invert KB-Maps from a shell.

Subcommands (``kbmap <command> --help`` for the options of each)::

    kbmap robots                                 list the shipped arms
    kbmap fit  --robot panda --pose -o m.pt      learn a model from samples (or --data FILE)
    kbmap eval --model m.pt                      interpolation / extrapolation errors (mm)
    kbmap ik   --model m.pt --target X Y Z ...   solve IK on the learned model
    kbmap calibrate --robot panda --data F --measure pose -o cal.pt
                                                 calibrate a real robot from measurements
    kbmap demo [--out DIR] [--quick]             the README's end-to-end demonstration

Also ``python -m kbmap_torch.cli``. Bad input (a missing or malformed URDF, an unknown link, a
malformed data file, a model file for another robot ...) ends with one line
``kbmap: error: ...`` on stderr and exit status 1; warnings (e.g. an underdetermined fit) are
printed as ``kbmap: warning: ...`` and the command goes on.

This module parses arguments and prints; the library functions behind ``fit``/``eval``/``ik``
(regions, error statistics, evaluation on a robot or a data file, robot loading and model-file
metadata) live in :mod:`kbmap_torch.evaluation`, shared with :mod:`kbmap_torch.demo`. Heavy
imports (torch, pytorch-kinematics) happen inside the commands, so ``--help`` is fast.
"""

from __future__ import annotations

import argparse
import os
import sys
import warnings
from collections.abc import Callable, Sequence
from typing import Any

from ._shared import _DESCRIPTION, PROG
from .calibrate import add_calibrate_parser, add_plan_parser
from .evaluate import add_demo_parser, add_eval_parser, add_ik_parser
from .fit import add_fit_parser, add_robots_parser

__all__ = ["build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    """The ``kbmap`` argument parser (subcommands robots, fit, eval, ik, demo)."""
    parser = argparse.ArgumentParser(
        prog=PROG, description=_DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    from_version = "unknown"
    try:
        from importlib.metadata import version

        from_version = version("kbmap_torch")
    except Exception:  # pragma: no cover - not installed as a distribution
        pass
    parser.add_argument("--version", action="version", version=f"%(prog)s {from_version}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for add in (
        add_robots_parser,
        add_fit_parser,
        add_calibrate_parser,
        add_eval_parser,
        add_plan_parser,
        add_ik_parser,
        add_demo_parser,
    ):
        add(sub)
    return parser


# =============================================================================== entry point
TRACEBACK_ENV = "KBMAP_TRACEBACK"


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    if isinstance(exc, KeyError):  # pragma: no cover - str(KeyError) is the quoted key
        text = f"missing key {text}"
    return text or type(exc).__name__


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``kbmap`` with ``argv`` (default ``sys.argv[1:]``); returns the exit status.

    0 on success, 1 for any error (one line ``kbmap: error: ...`` on stderr, no traceback;
    an unexpected exception type is named in it, and ``KBMAP_TRACEBACK=1`` re-raises it),
    2 for command-line usage errors (argparse), 130 when interrupted.
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "func", None) is None:
        parser.print_help()
        return 2

    def show(message: Warning | str, category: type[Warning], *rest: Any, **kw: Any) -> None:
        print(f"{PROG}: warning: {' '.join(str(message).split())}", file=sys.stderr, flush=True)

    func: Callable[[argparse.Namespace], int] = args.func
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            warnings.simplefilter("default")
            warnings.filterwarnings("ignore", category=DeprecationWarning)
            warnings.showwarning = show
            return func(args)
    except BrokenPipeError:  # e.g. `kbmap robots | head`: stop quietly (Python docs' recipe)
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 141
    except (ValueError, TypeError, OSError) as exc:
        print(f"{PROG}: error: {_one_line(exc)}", file=sys.stderr, flush=True)
        return 1
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # anything else is still one line, never a traceback
        if os.environ.get(TRACEBACK_ENV):
            raise
        print(
            f"{PROG}: error: {type(exc).__name__}: {_one_line(exc)} (set {TRACEBACK_ENV}=1 "
            "for the traceback)",
            file=sys.stderr,
            flush=True,
        )
        return 1
