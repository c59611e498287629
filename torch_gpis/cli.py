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
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``torch-gpis`` console script."""
    argv = list(sys.argv[1:] if argv is None else argv)
    chosen = next((a for a in argv if a in COMMANDS), None)
    parser = build_parser(chosen)
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    return int(_load(args.command).run(args) or 0)


if __name__ == "__main__":
    raise SystemExit(main())
