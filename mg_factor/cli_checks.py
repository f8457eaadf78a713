"""Argument checking for the command line: argparse value types, one-line usage errors, and up-front work limits.

Every numeric option goes through one of the value types below, so NaN, inf, negative or out-of-range values
are refused by argparse itself (one line, exit status 2) before any file is read. ``work_limit_check`` estimates
a run's memory and time from its view count before any work, and refuses above :data:`WORK_LIMITS` unless
``--force`` is given.
"""
from __future__ import annotations

import argparse
import math
import os
from dataclasses import dataclass
from typing import Optional

from mg_factor.errors import InputError


class UsageError(Exception):
    """A command-line usage error; ``prog`` names the (sub)command."""

    def __init__(self, prog: str, message: str):
        super().__init__(message)
        self.prog = prog


class OneLineParser(argparse.ArgumentParser):
    """ArgumentParser whose errors raise :class:`UsageError` (printed by ``cli.main`` as one line, exit 2)
    instead of printing the usage text and exiting."""

    def error(self, message: str):
        raise UsageError(self.prog, " ".join(message.split()))


# --------------------------------------------------------------------------- value types
def int_in(lo: Optional[int] = None, hi: Optional[int] = None):
    """argparse type: an integer in [lo, hi] (either bound optional)."""
    def parse(text: str) -> int:
        try:
            v = int(text, 10)
        except (TypeError, ValueError):
            raise argparse.ArgumentTypeError(f"'{text}' is not an integer") from None
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            raise argparse.ArgumentTypeError(f"{v} is out of range, expected {_range_text(lo, hi)}")
        return v
    parse.__name__ = "integer"
    return parse


def float_in(lo: Optional[float] = None, hi: Optional[float] = None, lo_open: bool = False):
    """argparse type: a finite float in [lo, hi] ((lo, hi] with ``lo_open``); NaN and inf are refused."""
    def parse(text: str) -> float:
        try:
            v = float(text)
        except (TypeError, ValueError):
            raise argparse.ArgumentTypeError(f"'{text}' is not a number") from None
        if not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"'{text}' is not a finite number")
        if (lo is not None and (v <= lo if lo_open else v < lo)) or (hi is not None and v > hi):
            raise argparse.ArgumentTypeError(f"{text} is out of range, expected "
                                             f"{_range_text(lo, hi, lo_open)}")
        return v
    parse.__name__ = "number"
    return parse


def _range_text(lo, hi, lo_open: bool = False) -> str:
    def num(x):
        return str(x) if isinstance(x, int) else f"{x:g}"
    if lo is not None and hi is not None:
        return f"{'>' if lo_open else '>='} {num(lo)} and <= {num(hi)}"
    if lo is not None:
        return f"{'>' if lo_open else '>='} {num(lo)}"
    return f"<= {num(hi)}"


SEED_MAX = 2 ** 32 - 1
"""Seeds are unsigned 32-bit (numpy's legacy generators refuse more)."""
seed_type = int_in(0, SEED_MAX)

LONG_SIDE_PX = (32, 4096)
"""Accepted ``--long-side`` range, pixels: below 32 px no stereo window fits; above 4096 px (3.2 x the 1280 px
captures) upsampling invents detail and a 5-view run needs tens of GB."""
long_side_type = int_in(*LONG_SIDE_PX)


def view_ids_type(text: str) -> str:
    """argparse type for ``--view-ids``: comma-separated non-negative integer ids, at least one, no repeats.
    Returns the ids normalised as 'a,b,c' (the commands split it)."""
    parts = [p.strip() for p in text.split(",")]
    if not any(parts):
        raise argparse.ArgumentTypeError("expected comma-separated view ids, e.g. 16,135")
    ids = []
    for p in parts:
        if not p:
            continue
        if not p.isdigit():
            raise argparse.ArgumentTypeError(f"'{p}' is not a view id (non-negative integer); expected e.g. 16,135")
        ids.append(int(p))
    dup = sorted({i for i in ids if ids.count(i) > 1})
    if dup:
        raise argparse.ArgumentTypeError(f"view id(s) {', '.join(map(str, dup))} given more than once")
    return ",".join(map(str, ids))


# --------------------------------------------------------------------------- work limits
@dataclass(frozen=True)
class WorkLimits:
    """Largest run started without ``--force``."""

    max_memory_fraction: float = 0.75
    """Estimated peak memory at most this fraction of the machine's physical memory (default 0.75)."""
    max_minutes: float = 30.0
    """Estimated wall time at most this many minutes (default 30)."""


WORK_LIMITS = WorkLimits()


@dataclass(frozen=True)
class WorkEstimate:
    """Rough up-front cost of a run (measured on 2 cores at 512x288; scales with pixels and pairs)."""

    what: str
    """What is held or computed, e.g. '1560 ordered pairs of 512x288 predictions'."""
    memory_bytes: float
    """Estimated peak resident memory, bytes."""
    seconds: float
    """Estimated wall time, seconds."""


# Fitted on `mg-factor demo --views 3 / 5` (2 cores, 512x288): 52 s / 0.95 GB and 82 s / 1.55 GB, i.e.
# about 2.2 s and 45 MB per ordered pair over a 40 s / 0.7 GB base; per-pair costs scale with the pixel count.
_DEMO_BASE = (40.0, 0.7e9)
_DEMO_PER_PAIR_PX = (2.2 / (512 * 288), 45e6 / (512 * 288))
# `mg-factor reconstruct` on the 5-view tabletop capture (512x384, 2 cores): the stereo stage takes 43-100 s for
# its 10 pairs and the whole run 2-4 min, i.e. about 7 s and 30 MB per unordered pair over a 60 s / 0.8 GB base.
_STEREO_BASE = (60.0, 0.8e9)
_STEREO_PER_PAIR_PX = (7.0 / (512 * 384), 30e6 / (512 * 384))


DEMO_HW = (288, 512)
"""(H, W) of the demo's synthetic views (``SyntheticSceneConfig`` height / width), kept here so the work check
runs before the scene generator (and open3d) is imported; tests/test_hostile_cli.py asserts they agree."""


def estimate_pairs_work(n_views: int, hw: tuple[int, int], kind: str) -> WorkEstimate:
    """Cost of a run over all N(N-1) ordered pairs (``kind`` 'demo': simulated predictions held in memory;
    'stereo': the rectified-stereo front end, N(N-1)/2 unordered pairs computed)."""
    px = int(hw[0]) * int(hw[1])
    if kind == "demo":
        pairs = n_views * (n_views - 1)
        base, per = _DEMO_BASE, _DEMO_PER_PAIR_PX
        what = f"{pairs} ordered pairs of {hw[1]}x{hw[0]} simulated predictions"
    else:
        pairs = n_views * (n_views - 1) // 2
        base, per = _STEREO_BASE, _STEREO_PER_PAIR_PX
        what = f"{pairs} stereo pairs at {hw[1]}x{hw[0]}"
    return WorkEstimate(what, base[1] + per[1] * px * pairs, base[0] + per[0] * px * pairs)


def physical_memory_bytes() -> Optional[int]:
    try:
        return int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return None


def work_limit_check(est: WorkEstimate, command: str, force: bool, hint: str,
                     limits: WorkLimits = WORK_LIMITS) -> None:
    """Raise InputError (before any work) when ``est`` exceeds ``limits`` and ``force`` is not set."""
    if force:
        return
    ram = physical_memory_bytes()
    over = []
    if ram and est.memory_bytes > limits.max_memory_fraction * ram:
        over.append(f"about {est.memory_bytes / 1e9:.1f} GB of memory (limit {limits.max_memory_fraction:.0%} of "
                    f"this machine's {ram / 1e9:.1f} GB)")
    if est.seconds > 60 * limits.max_minutes:
        over.append(f"about {est.seconds / 60:.0f} min (limit {limits.max_minutes:g} min)")
    if over:
        raise InputError(f"{command}: {est.what} would need {' and '.join(over)}; {hint}, or pass --force to run "
                         "anyway")
