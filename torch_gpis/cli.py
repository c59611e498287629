"""The ``torch-gpis`` command line: one subcommand per experiment module.

Each entry of :data:`COMMANDS` names a module under ``torch_gpis.experiments`` that defines
``add_arguments(parser: argparse.ArgumentParser) -> None`` and ``run(args) -> int``. Modules are
imported only when their subcommand is chosen, so ``--help`` stays fast and optional extras
(PyBullet, Ray) are needed only by the commands that use them.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from torch_gpis._optional import MissingExtraError
from torch_gpis.errors import InputDataError

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": (
        "torch_gpis.experiments.demo",
        "headless main demo: estimate the paper's objects, write results and pictures",
    ),
    "evaluate": (
        "torch_gpis.experiments.evaluate",
        "many grasp episodes, batched and resumable, on local workers or Ray",
    ),
    "estimate": ("torch_gpis.experiments.estimate", "the paper's shape-estimation experiment"),
    "reach": ("torch_gpis.experiments.reach", "kinematic reach-and-grasp rollout on one object"),
    "grasp": ("torch_gpis.experiments.grasp", "PyBullet grasp-and-lift episodes (camera, touch)"),
}


def _load(name: str):
    module, _ = COMMANDS[name]
    return importlib.import_module(module)


def build_parser(chosen: str | None = None) -> argparse.ArgumentParser:
    """The full parser; only the chosen subcommand's module is imported."""
    parser = argparse.ArgumentParser(prog="torch-gpis", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if name == chosen:
            _load(name).add_arguments(p)
            parser.set_defaults(_subparser=p)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``torch-gpis`` console script.

    Every option is checked before any work starts: the types at parse time, then the
    command's ``validate(parser, args)`` (if it has one) for what involves several options. A
    bad value ends in one ``torch-gpis <command>: error: ...`` line and exit code 2; a missing
    optional extra in one line naming the extra, exit code 1.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    chosen = next((a for a in argv if a in COMMANDS), None)
    try:
        parser = build_parser(chosen)
    except MissingExtraError as exc:
        print(f"torch-gpis {chosen}: error: {exc}", file=sys.stderr)
        return 1
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    sub = args._subparser
    del args._subparser
    module = _load(args.command)
    try:
        if hasattr(module, "validate"):
            module.validate(sub, args)
        return int(module.run(args) or 0)
    except MissingExtraError as exc:
        print(f"{sub.prog}: error: {exc}", file=sys.stderr)
        return 1
    except InputDataError as exc:  # an input the option checks could not see in advance
        sub.error(str(exc))


if __name__ == "__main__":
    raise SystemExit(main())
