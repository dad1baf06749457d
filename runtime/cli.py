"""The ``rigvid`` command line.

Each command group lives in its own module with a ``register(subparsers)``
function that adds its parsers and sets ``func`` (args -> exit code). Those
modules import heavy libraries (MuJoCo, pinocchio) inside their handlers, so
``rigvid --help`` stays fast.
Expected failures raise :class:`RigvidError` and end as one line on stderr with
exit code 1; argparse reports bad arguments with exit code 2.
"""
from __future__ import annotations

import argparse
import importlib
import importlib.metadata
import sys

from rigvid.drivers.errors import RigvidError

#: Modules that contribute commands, in the order they appear in ``--help``.
COMMAND_MODULES = (
    "rigvid.runtime.commands.robots",
    "rigvid.runtime.commands.motion",
    "rigvid.runtime.commands.plan",
    "rigvid.runtime.commands.safety",
    "rigvid.runtime.commands.log",
    "rigvid.runtime.commands.bench",
    "rigvid.runtime.commands.sim",
    "rigvid.runtime.commands.imitate",
    "rigvid.runtime.commands.tasks",
    "rigvid.runtime.commands.pendant",
    "rigvid.calibration.cli",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rigvid",
        description="Robot skills by imitating generated videos: simulation, real drivers, calibration, planning.",
    )
    parser.add_argument("--version", action="version", version=f"rigvid {importlib.metadata.version('rigvid')}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name:  # an optional command group that is not part of this install
                continue
            raise
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except RigvidError as exc:
        print(f"rigvid: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("rigvid: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # the reader went away (e.g. `| head`): not an error of ours
        sys.stderr.close()
        return 0


if __name__ == "__main__":
    sys.exit(main())
