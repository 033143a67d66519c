"""argparse value types that refuse what no command can use (NaN, inf, negatives, zero budgets), so a bad flag
is argparse's one-line usage error naming the flag and the value instead of a traceback later."""

from __future__ import annotations

import argparse
import math


def finite_float(text: str) -> float:
    """A finite number: 'nan', 'inf' and '1e999' are refused."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return value


def positive_float(text: str) -> float:
    """A finite number > 0 (durations, budgets, speeds)."""
    value = finite_float(text)
    if value <= 0.0:
        raise argparse.ArgumentTypeError(f"{text!r} is not above 0")
    return value


def positive_int(text: str) -> int:
    """An integer >= 1 (counts, batch budgets)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text!r} is not 1 or more")
    return value


def open_fraction(text: str) -> float:
    """A share strictly between 0 and 1."""
    value = finite_float(text)
    if not 0.0 < value < 1.0:
        raise argparse.ArgumentTypeError(f"{text!r} is not between 0 and 1 (both excluded)")
    return value
