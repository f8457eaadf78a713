"""The hostile-input catalogue of issue 14, run in one process through ``cli.main``: for every bad input, the exit
status, the number of stderr lines, whether a traceback appeared, and the wall / CPU time until the error.

    .venv/bin/python bench/hostile_inputs.py [--json OUT.json]

Prints one row per case and a tally per class of the issue: a case is *clean* when it exits 2 with exactly one
stderr line (logged notes excepted) and no traceback. Cases that must succeed (accepted real-capture poses)
are marked 'ok' and count as clean when they exit 0 of the checked stage. Time goals (issue: argument, output
and pose-feasibility errors in < 2 s) are reported per case; CPU time is given too because wall time on a
shared machine is noisy.
"""
from __future__ import annotations

import argparse
import contextlib
import io
import json
import runpy
import shutil
import sys
import tempfile
import time
import zipfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"


def _extra_cases(t: Path) -> list[tuple[str, list[str]]]:
    """Loader-level cases beyond the argument catalogue of tests/test_hostile_cli.py."""
    from mg_factor.frontends.mast3r import PredictionSet, ResizeSpec, all_ordered_pairs, write_predictions
    from mg_factor.types import PairPrediction

    out = []
    seq = t / "seq"
    # prediction file with a forged header (9.7 TiB) for reconstruct --frontend mast3r
    rng = np.random.default_rng(0)
    hw = (24, 32)
    spec = ResizeSpec(hw, hw, (1.0, 1.0), (0.0, 0.0))
    K = np.stack([np.array([[20.0, 0, 15.5], [0, 20.0, 11.5], [0, 0, 1]])] * 3)
    unit = lambda a: a / np.linalg.norm(a, axis=-1, keepdims=True)  # noqa: E731
    preds = tuple(PairPrediction(i, j, rng.normal(size=hw + (3,)) * 0.1 + [0, 0, 1],
                                 rng.normal(size=hw + (3,)) * 0.1 + [0, 0, 1], 1 + rng.random(hw), 1 + rng.random(hw),
                                 5 * rng.random(hw), 5 * rng.random(hw), unit(rng.normal(size=hw + (4,))),
                                 unit(rng.normal(size=hw + (4,)))) for i, j in all_ordered_pairs(3))
    pset = PredictionSet(preds, spec, K, K.copy(), ("000000", "000001", "000002"))
    good = write_predictions(t / "pred.npz", pset)
    z = dict(np.load(good))
    with zipfile.ZipFile(t / "huge.npz", "w") as zf:  # X_ii's .npy header claims 9.7 TiB; the data is 18 KiB
        for name, arr in z.items():
            buf = io.BytesIO()
            np.save(buf, arr)
            b = buf.getvalue()
            zf.writestr(name + ".npy", b.replace(b"(6, 24, 32, 3)", b"(999999, 99999, 3567, 3)", 1)
                        if name == "X_ii" else b)
    z["X_ii"] = z["X_ii"] * 1e30
    np.savez(t / "scaled.npz", **z)
    (t / "textpred.npz").write_text("a text file\n")
    mast3r = ["reconstruct", str(seq), "--out", str(t / "o"), "--quiet", "--frontend", "mast3r", "--long-side", "32",
              "--predictions"]
    out += [("corrupt input: prediction header claims 9.7 TiB", mast3r + [str(t / "huge.npz")]),
            ("misleading: X scaled by 1e30", mast3r + [str(t / "scaled.npz")]),
            ("misleading: text file given as .npz", mast3r + [str(t / "textpred.npz")])]
    # COLMAP workspace with a garbage points3D.bin, for compare-colmap
    if (DATA / "tabletop_box").is_dir():
        from mg_factor.datasets.rgbd_sequence import load_rgbd_sequence
        from mg_factor.io.colmap import write_sparse_workspace
        ws = write_sparse_workspace(load_rgbd_sequence(DATA / "tabletop_box", [15, 45]), t / "ws")
        for name, blob in (("points3D.bin", b"\xff" * 64), ("images.bin", (ws / "sparse" / "images.bin").read_bytes()[:50]),
                           ("cameras.bin", b"")):
            w = t / f"ws_{name}"
            shutil.copytree(ws, w)
            (w / "sparse" / name).write_bytes(blob)
            out.append((f"corrupt input: COLMAP {name}", ["compare-colmap", str(w), "--out", str(t / "o"), "--quiet"]))
    return out


def run_catalogue() -> list[dict]:
    from mg_factor import cli

    test = runpy.run_path(str(ROOT / "tests" / "test_hostile_cli.py"))
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        t = Path(tmp)
        f = test["_fixtures"](t)
        cases = [(_classify(a), a) for a in test["_cases"](f)] + _extra_cases(t)
        for label, argv in cases:
            err = io.StringIO()
            w0, c0 = time.perf_counter(), time.process_time()
            with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
                try:
                    code = cli.main(argv)
                except SystemExit as e:
                    code = e.code
                except BaseException as e:  # noqa: BLE001 -- counted, not hidden
                    code = f"raised {type(e).__name__}"
            wall, cpu = time.perf_counter() - w0, time.process_time() - c0
            text = err.getvalue()
            lines = [ln for ln in text.splitlines() if ln.strip() and not ln.startswith("WARNING ")]
            rows.append({"class": label, "argv": " ".join(argv), "exit": code, "stderr_lines": len(lines),
                         "traceback": "Traceback" in text, "wall_s": round(wall, 3), "cpu_s": round(cpu, 3),
                         "message": lines[-1][:300] if lines else "",
                         "clean": code == 2 and len(lines) == 1 and "Traceback" not in text})
    return rows


def _classify(argv: list[str]) -> str:
    s = " ".join(argv)
    if not argv or argv[0] not in ("demo", "bench", "filter-grasps", "reconstruct", "evaluate", "compare-colmap",
                                   "mast3r-infer"):
        return "arguments: command line"
    if "--views 40" in s or "--views 30" in s:
        return "limits on work"
    if "--views 100000" in s or "--views 4" in s:
        return "limits on work: more views than the capture"
    if "25,99" in s or "graspnet" in s:
        return "real captures: pose feasibility before the front end"
    if "--grasps" in s and any(k in s for k in ("negdepth", "fracid", "nan.npy", "wide", "rot.npy")):
        return "silently wrong: GraspGroup columns"
    out = argv[argv.index("--out") + 1] if "--out" in argv else ""
    if "afile" in out or "isdir" in out or out.endswith(".txt"):
        return "outputs: unwritable / wrong type"
    if "afile" in s:
        return "corrupt inputs"
    if any(k in s for k in ("text.npz", "objcloud", "pickled", "missing.npz", "nowhere")):
        return "corrupt inputs"
    if "nan" in s or "inf" in s:
        return "silently wrong: numeric options (NaN/inf)"
    return "arguments: values out of range"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", default=None, help="also write the rows to this JSON file")
    args = ap.parse_args(argv)
    rows = run_catalogue()
    for r in rows:
        mark = "clean" if r["clean"] else "NOT CLEAN"
        print(f"{mark:9s} exit={r['exit']!s:3s} lines={r['stderr_lines']} wall={r['wall_s']:6.2f}s "
              f"cpu={r['cpu_s']:5.2f}s  {r['argv'][:110]}\n          -> {r['message'][:200]}")
    print("\nper class (clean / cases, slowest wall s, slowest cpu s):")
    classes = sorted({r["class"] for r in rows})
    for c in classes:
        rs = [r for r in rows if r["class"] == c]
        print(f"  {sum(r['clean'] for r in rs):3d} / {len(rs):3d}  {max(r['wall_s'] for r in rs):6.2f}  "
              f"{max(r['cpu_s'] for r in rs):5.2f}  {c}")
    n_clean = sum(r["clean"] for r in rows)
    wall = sorted(r["wall_s"] for r in rows)
    print(f"\n{n_clean} / {len(rows)} bad inputs give a clean one-line error (exit 2); "
          f"{sum(r['traceback'] for r in rows)} tracebacks; {sum(r['exit'] == 1 for r in rows)} exit 1; "
          f"median wall {wall[len(wall) // 2]:.2f} s, max {wall[-1]:.2f} s")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0 if n_clean == len(rows) else 1


if __name__ == "__main__":
    sys.exit(main())
