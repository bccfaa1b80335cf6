"""argparse types of the CLI: counts and durations validated by the parser (exit 2 with the rule)."""

from __future__ import annotations

import argparse
import math


def count(minimum: int):
    """argparse type: an integer >= minimum (counts, budgets, seeds)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an integer >= {minimum}, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be an integer >= {minimum}, got {value}")
        return value

    return parse


def positive(unit: str):
    """argparse type: a finite number > 0 (a duration in `unit`)."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be a number of {unit} > 0, got {text!r}") from None
        if not math.isfinite(value) or value <= 0:
            raise argparse.ArgumentTypeError(f"must be a finite number of {unit} > 0, got {text}")
        return value

    return parse


COUNT, NON_NEGATIVE = count(1), count(0)  # counts and budgets; seeds and optional counts
