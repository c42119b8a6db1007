"""The ``cststereo`` command line: a thin layer over the library.

Each subcommand lives in ``cststereo.commands.<name>`` and defines ``HELP`` (one line),
``DESCRIPTION`` (the ``--help`` text), ``add_arguments(parser)`` and ``run(args) -> int``.
Errors derived from :class:`cststereo.errors.CSTStereoError` (and file errors) are printed as
one line on stderr with a non-zero exit code; ``--debug`` shows the traceback instead.
"""
from __future__ import annotations

import argparse
import importlib
import sys

from cststereo import __version__
from cststereo.errors import CSTStereoError

# Order shown in --help. A command module that is absent is simply not offered.
COMMANDS = ("adapt", "demo", "synth", "train", "selftrain", "evaluate", "predict", "confidence", "metrics", "export")


def _load_commands():
    mods = []
    for name in COMMANDS:
        try:
            mods.append((name, importlib.import_module(f"cststereo.commands.{name}")))
        except ModuleNotFoundError as exc:
            if exc.name != f"cststereo.commands.{name}":
                raise
    return mods


def build_parser() -> argparse.ArgumentParser:
    # allow_abbrev=False everywhere: an abbreviation such as --conf or --thr is an error instead of
    # silently taken for --confidence / --threshold (or for another option sharing its prefix).
    parser = argparse.ArgumentParser(
        prog="cststereo", allow_abbrev=False,
        description="Consistency-aware self-training (CST-Stereo) for iterative stereo networks: "
        "self-train a pretrained model on unlabelled rectified stereo pairs, evaluate it, and "
        "predict disparity with a per-pixel confidence.",
    )
    parser.add_argument("--version", action="version", version=f"cststereo {__version__}")
    parser.add_argument("--debug", action="store_true", help="show full tracebacks on errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, mod in _load_commands():
        p = sub.add_parser(name, help=mod.HELP, description=getattr(mod, "DESCRIPTION", mod.HELP),
                           formatter_class=argparse.RawDescriptionHelpFormatter, allow_abbrev=False)
        p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                       help="show full tracebacks on errors")
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def _subparser(parser: argparse.ArgumentParser, name: str) -> argparse.ArgumentParser:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction) and name in action.choices:
            return action.choices[name]
    return parser  # pragma: no cover


def _one_line(msg: str) -> str:
    """A message on one line: the lines of a multi-line one (e.g. a dataset layout) joined."""
    lines = [x.strip() for x in msg.splitlines() if x.strip()] or [""]
    return lines[0] + "".join((" " if a.endswith(":") else "; ") + b for a, b in zip(lines, lines[1:]))


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    if not getattr(args, "command", None):
        if extra:
            parser.error(f"unrecognized arguments: {' '.join(extra)}")
        parser.print_help()
        return 2
    if extra:  # the subcommand's usage, not the top-level one
        _subparser(parser, args.command).error(f"unrecognized arguments: {' '.join(extra)}")
    try:
        return int(args._run(args) or 0)
    except KeyboardInterrupt:
        print("cststereo: interrupted", file=sys.stderr)
        return 130
    except (CSTStereoError, FileNotFoundError, IsADirectoryError, NotADirectoryError, FileExistsError,
            PermissionError) as exc:
        if getattr(args, "debug", False):
            raise
        msg = str(exc) if not isinstance(exc, OSError) or not exc.filename else f"{exc.strerror}: {exc.filename}"
        msg = _one_line(msg)
        print(f"cststereo {args.command}: error: {msg}", file=sys.stderr)
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
