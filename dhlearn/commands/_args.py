"""Argument types shared by the verbs: checked by argparse, so a bad value is a one-line usage
error (exit 2) before the command does anything."""

from __future__ import annotations

import argparse
import math

__all__ = ["finite_float"]


def finite_float(text: str) -> float:
    """A float that is finite: ``nan``, ``inf`` and non-numbers are refused."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"must be finite, got {text!r}")
    return v
