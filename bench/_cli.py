"""Argument checks shared by the bench commands: a bad value is one `usage` line and exit status 2, before any work."""

from __future__ import annotations

import argparse
import math


def at_least(parser: argparse.ArgumentParser, args: argparse.Namespace, **minimum: float) -> None:
    """`parser.error` unless every value of each named option (one value or a list; None: not given) is finite and
    >= its minimum, e.g. ``at_least(p, a, runs=1, pause=0)`` checks --runs >= 1 and --pause >= 0."""
    for name, low in minimum.items():
        value = getattr(args, name)
        values = [] if value is None else value if isinstance(value, list | tuple) else [value]
        if any(not math.isfinite(v) or v < low for v in values):
            parser.error(f"--{name.replace('_', '-')}: expected >= {low:g}, got {value}")
