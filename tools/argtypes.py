"""argparse ``type=`` checks for the numbers dnctl's commands take: a bad value is a usage error naming
the option (exit 2), never a traceback or a run on a meaningless value (a NaN length, a negative count).
Also the file names they write (png_path) and their comma-separated lists (comma_names)."""
from __future__ import annotations

import argparse
import math
from typing import Callable


def _checked(kind: type, accept: Callable[[float], bool], wanted: str) -> Callable[[str], float]:
    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            value = math.nan
        if not (math.isfinite(value) and accept(value)):
            raise argparse.ArgumentTypeError(f"expected {wanted}, got {text!r}")
        return value
    parse.__name__ = wanted  # argparse names the type in some messages
    return parse


positive_float = _checked(float, lambda v: v > 0, "a number > 0")
nonnegative_float = _checked(float, lambda v: v >= 0, "a number >= 0")
positive_int = _checked(int, lambda v: v >= 1, "an integer >= 1")
nonnegative_int = _checked(int, lambda v: v >= 0, "an integer >= 0")
SEED_LIMIT = 2 ** 32  # numpy's and torch's seeds: every value below it
seed = _checked(int, lambda v: 0 <= v < SEED_LIMIT, f"a seed in 0..{SEED_LIMIT - 1}")
horizon = _checked(int, lambda v: 1 <= v <= 120, "an integer in 1..120")  # TrainConfig.horizon's range
batch_size = _checked(int, lambda v: v >= 2, "an integer >= 2")  # batch norm needs two samples
fraction = _checked(float, lambda v: 0 < v < 1, "a number in (0, 1)")


def comma_names(text: str) -> tuple[str, ...]:
    """A comma-separated list option (--scenes, --methods, --models...): 'rod, string,' -> ('rod', 'string')."""
    return tuple(part.strip() for part in text.split(",") if part.strip())


def png_path(text: str) -> str:
    """A file name ending in .png: OpenCV picks the format by the extension and fails on any other."""
    if not text.lower().endswith(".png") or text.endswith(("/", "\\")):
        raise argparse.ArgumentTypeError(f"expected a file name ending in .png, got {text!r}")
    return text
