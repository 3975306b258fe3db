"""The ``jointfree`` command line: one entry point, one module per command group.

Each module in :data:`COMMAND_MODULES` exposes ``register(subparsers)``; it adds its commands with
``set_defaults(func=…)`` where ``func(args) -> int`` is the exit code. Modules are imported lazily so
that a broken optional part (e.g. a missing camera backend) only breaks its own command.

Every :class:`jointfree.errors.JointfreeError` becomes one clear line on stderr and exit code 2 —
never a traceback. Exit 1 means the command ran but its outcome was negative (a servo that did not
converge, a safety stop); 130 means interrupted.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from jointfree.errors import JointfreeError

COMMAND_MODULES = (
    "jointfree.cli.kin",
    "jointfree.cli.sim",
    "jointfree.cli.bus",
    "jointfree.cli.drive",
    "jointfree.cli.camera",
    "jointfree.cli.servo",
    "jointfree.cli.report",
    "jointfree.cli.calibrate",
    "jointfree.cli.diagnose",
    "jointfree.cli.bench",
)


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # type: ignore[override]
        # argparse's own exit code 2 is kept; the message names the bad option.
        self.print_usage(sys.stderr)
        print(f"{self.prog}: error: {message}", file=sys.stderr)
        raise SystemExit(2)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="jointfree", description="Joint-free visual servoing of parallel robots.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name:
                continue  # a command group not built yet
            raise
        module.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except JointfreeError as exc:
        print(f"jointfree {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"jointfree {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0


if __name__ == "__main__":
    sys.exit(main())
