"""Every command's bad-argument and bad-file cases, run in one process through ``cli.main(argv)``: each must
exit with status 2 and print exactly one stderr line (no usage dump, no traceback, no library noise)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mg_factor import cli

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def _fixtures(tmp: Path) -> dict:
    from mg_factor.fuse import FusedCloud
    from mg_factor.io.outputs import write_cloud_npz

    n = 30
    rng = np.random.default_rng(0)
    cloud = FusedCloud(rng.normal(size=(n, 3)) * 0.01, np.zeros((n, 3), np.uint8), np.full(n, 0.001),
                       np.zeros(n, np.int32), np.zeros((n, 2), np.int32), view_names=("a",))
    write_cloud_npz(tmp / "fused.npz", cloud)
    g = np.zeros((2, 17))
    g[:, 1:4] = [0.05, 0.02, 0.02]
    g[:, 4:13] = np.eye(3).reshape(-1)
    for name, col, value in (("negdepth", 3, -0.01), ("fracid", 16, 1.5), ("nan", 13, np.nan), ("wide", 1, 0.3)):
        bad = g.copy()
        bad[0, col] = value
        np.save(tmp / f"{name}.npy", bad)
    rot = g.copy()
    rot[0, 4:13] = (np.eye(3) * 1.1).reshape(-1)
    np.save(tmp / "rot.npy", rot)
    np.save(tmp / "good.npy", g)
    np.save(tmp / "pickled.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    (tmp / "text.npz").write_text("not an archive\n")
    np.savez(tmp / "objcloud.npz", points=np.array([None] * 3, dtype=object), colors=np.zeros((3, 3), np.uint8),
             sigma=np.zeros(3), view=np.zeros(3, np.int32), pixel=np.zeros((3, 2), np.int32))
    (tmp / "isdir.npy").mkdir()
    (tmp / "afile").write_text("x")
    seq = tmp / "seq"
    seq.mkdir()
    import cv2
    (seq / "intrinsics.K.txt").write_text("20 0 15.5\n0 20 11.5\n0 0 1\n")
    for k in range(3):
        cv2.imwrite(str(seq / f"frame-{k:06d}.color.png"), rng.integers(0, 255, (24, 32, 3), dtype=np.uint8))
        T = np.eye(4)
        T[0, 3] = 0.05 * k
        np.savetxt(seq / f"frame-{k:06d}.pose.txt", T)
    return {"t": tmp, "seq": seq}


def _cases(f: dict) -> list[list[str]]:
    t, seq = f["t"], f["seq"]
    o = str(t / "out")
    cloud, good = str(t / "fused.npz"), str(t / "good.npy")
    fg = ["filter-grasps", "--cloud", cloud, "--grasps", good, "--out", str(t / "kept.npy")]
    rc = ["reconstruct", str(seq), "--out", o, "--quiet"]
    cases = [
        [], ["nothing"], ["demo", "--bogus"],
        ["demo", "--seed", "-1"], ["demo", "--seed", "x"], ["demo", "--views", "1"], ["demo", "--views", "40"],
        ["demo", "--preset", "bogus"], ["demo", "--pose-sigma", "nan", "1"], ["demo", "--pose-sigma", "0.5", "-1"],
        ["bench", "--out", o, "--reps", "0"], ["bench"],
        fg + ["--contact-band-mm", "nan"], fg + ["--contact-band-mm", "-1"], fg + ["--max-contact-sigma-mm", "inf"],
        fg + ["--max-contact-sigma-mm", "0"], fg + ["--min-points", "-3"], fg + ["--min-points", "2.5"],
        ["filter-grasps", "--cloud", str(t / "missing.npz"), "--grasps", good, "--out", str(t / "k.npy")],
        ["filter-grasps", "--cloud", str(t / "text.npz"), "--grasps", good, "--out", str(t / "k.npy")],
        ["filter-grasps", "--cloud", str(t / "objcloud.npz"), "--grasps", good, "--out", str(t / "k.npy")],
        *[["filter-grasps", "--cloud", cloud, "--grasps", str(t / f"{n}.npy"), "--out", str(t / "k.npy")]
          for n in ("negdepth", "fracid", "nan", "wide", "rot", "pickled")],
        ["filter-grasps", "--cloud", cloud, "--grasps", good, "--out", str(t / "isdir.npy")],
        ["filter-grasps", "--cloud", cloud, "--grasps", good, "--out", str(t / "afile" / "k.npy")],
        ["filter-grasps", "--cloud", cloud, "--grasps", good, "--out", str(t / "kept.txt")],
        rc + ["--seed", "-1"], rc + ["--view-ids", "a,b"], rc + ["--view-ids", ","], rc + ["--view-ids", "1,1"],
        rc + ["--long-side", "0"], rc + ["--long-side", "-5"], rc + ["--long-side", "40000"],
        rc + ["--views", "100000"], rc + ["--view-ids", "0,7"], rc + ["--max-view-angle", "nan"],
        rc + ["--match-stride", "0"], rc + ["--max-matches-per-pair", "-1"],
        ["reconstruct", str(t / "nowhere"), "--out", o], ["reconstruct", str(t / "afile"), "--out", o],
        ["reconstruct", str(seq), "--out", str(t / "afile")],
        ["evaluate", "--out", o, "--views", "1"], ["evaluate", "--out", o, "--width", "10"],
        ["evaluate", "--out", o, "--seeds", "-1"], ["evaluate", "--out", o, "--sweep-min", "1"],
        ["compare-colmap", str(seq), "--out", o, "--long-side", "0"],
        ["compare-colmap", str(seq), "--out", o, "--view-ids", "1,x"], ["compare-colmap", str(seq), "--out", o,
                                                                       "--views", "0"],
        ["mast3r-infer", str(seq), "--checkpoint", "c", "--out", str(t / "p.npz"), "--batch-size", "0"],
        ["mast3r-infer", str(seq), "--checkpoint", "c", "--out", str(t / "p.npz"), "--long-edge", "5"],
        ["mast3r-infer", str(seq), "--checkpoint", "c", "--out", str(t / "p.npz"), "--seed", "-1"],
        ["mast3r-infer", str(seq), "--out", str(t / "p.npz")],
    ]
    if (DATA / "tabletop_box").is_dir():
        real = ["reconstruct", str(DATA / "tabletop_box"), "--out", o, "--quiet"]
        cases += [real + ["--views", "100000"], real + ["--views", "30"], real + ["--view-ids", "25,99"]]
    if (DATA / "graspnet").is_dir():
        cases += [["reconstruct", str(DATA / "graspnet"), "--out", o, "--quiet"]]
    return cases


def test_every_bad_argument_is_one_line_with_status_2(tmp_path, capsys):
    f = _fixtures(tmp_path)
    failures = []
    for argv in _cases(f):
        try:
            code = cli.main(argv)
        except SystemExit as e:  # --help-style exits would show here
            code = e.code
        err = capsys.readouterr().err
        lines = [ln for ln in err.splitlines() if ln.strip() and not ln.startswith("WARNING ")]
        if code != 2 or len(lines) != 1 or "Traceback" in err:
            failures.append((argv, code, err[-400:]))
    assert not failures, "\n".join(f"{a}: exit {c}: {e!r}" for a, c, e in failures)


def test_views_above_the_capture_is_refused_but_the_default_fits(tmp_path, capsys):
    """--views more than the capture has is an error; without --views a 3-frame capture uses its 3 frames."""
    f = _fixtures(tmp_path)
    assert cli.main(["reconstruct", str(f["seq"]), "--out", str(tmp_path / "o"), "--views", "4"]) == 2
    assert "has 3 views" in capsys.readouterr().err
    args = cli.build_parser().parse_args(["reconstruct", str(f["seq"]), "--out", str(tmp_path / "o")])
    cli._precheck_capture(args)
    assert args.views == 3


def test_demo_work_estimate_uses_the_synthetic_view_size():
    from mg_factor.cli_checks import DEMO_HW
    from mg_factor.datasets.synthetic import SyntheticSceneConfig

    assert DEMO_HW == (SyntheticSceneConfig().height, SyntheticSceneConfig().width)
