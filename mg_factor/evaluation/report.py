"""Tables of evaluation results: means over scenes, CSV files, JSON without NaN, number formatting.

Pure helpers shared by the application commands (``mg_factor.apps.evaluate``, ``mg_factor.apps.compare``);
this module, like all of ``mg_factor.evaluation``, never imports the pipeline.
"""
from __future__ import annotations

import csv
import io
import math
from pathlib import Path
from typing import Sequence

import numpy as np

from mg_factor.io.atomic import atomic_write

METRIC_KEYS = ("chamfer_mm", "fscore_5mm", "completeness_5mm", "completeness_1cm", "fscore_1cm", "accuracy_mm",
               "median_accuracy_mm", "precision_5mm", "n_points")
"""Cloud metrics (``cloud_metrics``) that the tables carry."""


def mean_of(rows: Sequence[dict], key: str) -> float:
    """Mean of ``row[key]`` over the rows where it is a finite number (NaN when none is)."""
    vals = [r[key] for r in rows if isinstance(r.get(key), (int, float)) and math.isfinite(r[key])]
    return float(np.mean(vals)) if vals else float("nan")


def mean_metrics(rows: Sequence[dict], keys: Sequence[str] = ()) -> dict:
    """Per-key means of the cloud metrics (consistency_mm, runtime_s and ``keys``) over scenes; skipped rows
    left out."""
    rows = [r for r in rows if r and "skipped" not in r]
    out = {k: mean_of(rows, k) for k in METRIC_KEYS + ("consistency_mm", "runtime_s") + tuple(keys)
           if any(k in r for r in rows)}
    out["n_scenes"] = len(rows)
    return out


def write_csv(path: Path, rows: list[dict]) -> None:
    """Rows (dicts; the union of their keys is the header) to ``path`` atomically; nothing when empty."""
    if not rows:
        return
    keys = list(dict.fromkeys(k for r in rows for k in r))
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=keys)
    w.writeheader()
    for r in rows:
        w.writerow({k: r.get(k, "") for k in keys})
    with atomic_write(path, "w") as f:
        f.write(buf.getvalue())


def fmt(x, nd=2) -> str:
    """A table cell: ``nd`` decimals for floats, 'n/a' for NaN / inf, yes / no for booleans."""
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    if isinstance(x, (float, np.floating)):
        return "n/a" if not math.isfinite(x) else f"{x:.{nd}f}"
    return str(x)


def finite(o):
    """JSON has no inf/NaN: map them to None (documented as 'not available')."""
    if isinstance(o, dict):
        return {str(k): finite(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [finite(v) for v in o]
    if isinstance(o, (float, np.floating)):
        return float(o) if math.isfinite(o) else None
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, np.bool_):
        return bool(o)
    return o
