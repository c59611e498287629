"""Argument types and checks shared by the commands: bad values fail at parse time.

A type function raises :class:`argparse.ArgumentTypeError`, which argparse turns into
``torch-gpis <command>: error: argument --option: ...`` and exit code 2; checks that involve
several options call ``parser.error`` the same way, before any work starts.
"""

from __future__ import annotations

import argparse
import math

import torch

from torch_gpis._validation import check_device
from torch_gpis.errors import InputDataError


def finite(text: str) -> float:
    """A finite float."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return v


def positive(text: str) -> float:
    """A finite float > 0."""
    v = finite(text)
    if not v > 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be > 0")
    return v


def nonnegative(text: str) -> float:
    """A finite float >= 0."""
    v = finite(text)
    if not v >= 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be >= 0")
    return v


def integer(text: str, low: int) -> int:
    """An int >= ``low``."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if v < low:
        raise argparse.ArgumentTypeError(f"{text!r} must be >= {low}")
    return v


def positive_int(text: str) -> int:
    """An int >= 1."""
    return integer(text, 1)


def nonnegative_int(text: str) -> int:
    """An int >= 0."""
    return integer(text, 0)


def device(text: str) -> torch.device:
    """A torch device that exists on this machine (``cpu``, ``cuda``, ``cuda:1``, ``mps``)."""
    try:
        return check_device("--device", text)
    except InputDataError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_device(parser: argparse.ArgumentParser, what: str = "tensors") -> None:
    """The ``--device`` option every command takes (default ``cpu``)."""
    parser.add_argument(
        "--device", type=device, default=torch.device("cpu"),
        help=f"torch device of the {what} (default cpu; e.g. cuda, cuda:1)",
    )  # fmt: skip


def check_in(
    parser: argparse.ArgumentParser,
    option: str,
    value: float,
    interval: tuple[float, float],
    unit: str = "m",
) -> None:
    """``parser.error`` unless ``interval[0] <= value <= interval[1]``."""
    lo, hi = interval
    if not lo <= value <= hi:
        parser.error(f"argument {option}: {value:g} is outside [{lo:g}, {hi:g}] {unit}")


def check_out(parser: argparse.ArgumentParser, option: str, path) -> None:
    """``parser.error`` if an output folder path is an existing file."""
    if path.exists() and not path.is_dir():
        parser.error(f"argument {option}: {str(path)!r} is a file, not a folder")


def scorer(text: str) -> str:
    """A grasp scorer checkpoint that loads; its absolute path (workers may run elsewhere)."""
    from pathlib import Path

    from torch_gpis.control.grasp_scorer import load_grasp_scorer

    try:
        load_grasp_scorer(text)
    except InputDataError as exc:
        raise argparse.ArgumentTypeError(str(exc).removeprefix("`scorer`: ")) from None
    return str(Path(text).resolve())
