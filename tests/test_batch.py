"""``mg-factor batch``: sources, isolation of a corrupted scene, resume as a no-op, config change reruns,
summaries; the synchronous scheduler here, a 2-worker LocalCluster in the slow test."""
from __future__ import annotations

import csv
import json
import time
from dataclasses import replace

import pytest

from mg_factor.apps.batch import BatchConfig, ExecutorConfig, SceneTask, parse_source, run_batch
from mg_factor.errors import InputError

TINY = BatchConfig(n_views=3, synthetic_size=(128, 72))
SYNC = ExecutorConfig(scheduler="synchronous", progress=False)


def _corrupted_sequence(folder):
    """A real RGB-D sequence of a tiny synthetic scene, with one colour image truncated."""
    from mg_factor.datasets.rgbd_sequence import write_rgbd_sequence
    from mg_factor.datasets.synthetic import SyntheticSceneConfig, make_tabletop_scene

    scene = make_tabletop_scene(7, SyntheticSceneConfig(n_views=3, width=128, height=72)).scene
    write_rgbd_sequence(scene, folder)
    png = folder / "frame-000001.color.png"
    png.write_bytes(png.read_bytes()[:60])
    return png


def _list_file(tmp_path, seeds, corrupted=True):
    lines = [f"synthetic:{s}" for s in seeds]
    if corrupted:
        _corrupted_sequence(tmp_path / "captures" / "broken_seq")
        lines.append("captures/broken_seq   # truncated frame-000001.color.png")
    p = tmp_path / "scenes.txt"
    p.write_text("\n".join(lines) + "\n")
    return p


def test_parse_source_kinds(tmp_path):
    assert [t.seed for t in parse_source("synthetic:3")] == [0, 1, 2]
    assert [t.key for t in parse_source("synthetic:8-9")] == ["synthetic_0008", "synthetic_0009"]
    root = tmp_path / "graspnet"
    for i in (0, 1, 130):
        (root / "scenes" / f"scene_{i:04d}" / "realsense").mkdir(parents=True)
    tasks = parse_source(str(root), cameras=("realsense", "kinect"))
    assert [t.key for t in tasks] == ["scene_0000_realsense", "scene_0000_kinect", "scene_0001_realsense",
                                      "scene_0001_kinect", "scene_0130_realsense", "scene_0130_kinect"]
    assert len(parse_source(str(root), split="test_similar")) == 30  # requested scenes not on disk fail later
    assert [t.key for t in parse_source(str(root), scene_ids=(1,))] == ["scene_0001_realsense"]
    seqs = tmp_path / "seqs"
    for name in ("kitchen", "desk"):
        (seqs / name).mkdir(parents=True)
    assert [t.key for t in parse_source(str(seqs))] == ["desk", "kitchen"]
    for bad, msg in (("synthetic:0", "empty"), ("synthetic:x", "synthetic:N"), (str(tmp_path / "nope"), "neither")):
        with pytest.raises(InputError, match=msg):
            parse_source(bad)
    with pytest.raises(InputError, match="need a GraspNet"):
        parse_source(str(seqs), split="train")
    listing = tmp_path / "list.txt"
    listing.write_text("synthetic:3\nseqs/desk\nroot:x:0:0:root:/root:/bin/bash\n")
    with pytest.raises(InputError, match="line 3: .* is not a folder"):
        parse_source(str(listing))


def test_config_hash_tracks_what_decides_the_outputs():
    syn, cap = SceneTask("a", "synthetic", seed=1), SceneTask("b", "capture", path="/data/x")
    base = BatchConfig()
    assert base.task_hash(syn) == BatchConfig().task_hash(syn)
    assert base.task_hash(syn) != base.task_hash(replace(syn, seed=2))
    assert base.task_hash(syn) != replace(base, n_views=4).task_hash(syn)
    assert base.task_hash(syn) != replace(base, preset="pixel_noise").task_hash(syn)
    assert base.task_hash(syn) == replace(base, long_side_px=640).task_hash(syn)  # capture-only setting
    assert base.task_hash(cap) == replace(base, preset="pixel_noise").task_hash(cap)  # synthetic-only setting
    assert base.task_hash(cap) != replace(base, long_side_px=640).task_hash(cap)


def test_batch_isolates_failure_resumes_and_reruns_changed_config(tmp_path, capsys):
    from mg_factor.cli import main

    src = _list_file(tmp_path, seeds=(0, 1))
    out = tmp_path / "batch"
    s = run_batch(parse_source(str(src)), out, TINY, SYNC)
    assert (s["n_ok"], s["n_failed"], s["n_skipped"]) == (2, 1, 0)
    rows = {r["key"]: r for r in s["scenes"]}
    bad = rows["broken_seq"]
    assert bad["status"] == "failed" and bad["exit_class"] == "input"
    assert "frame-000001.color.png" in bad["error"] and "\n" not in bad["error"]
    for k in ("synthetic_0000", "synthetic_0001"):
        r = rows[k]
        assert r["status"] == "ok" and r["n_views"] == 3
        assert r["scale_rel_error_max"] < 0.02          # measured against the exact synthetic depth
        assert r["depth_median_abs_mm"] < 10
        rep = json.loads((out / "scenes" / k / "report.json").read_text())
        assert rep["batch"]["config_hash"] == r["config_hash"] and rep["timings_s"]["write"] > 0
    assert not (out / "scenes" / "broken_seq").exists()  # a failed scene leaves no half folder
    with open(out / "summary.csv") as f:
        assert [r["key"] for r in csv.DictReader(f)] == ["synthetic_0000", "synthetic_0001", "broken_seq"]
    assert "2 ok, 0 skipped, 1 failed" in (out / "summary.md").read_text()
    assert json.loads((out / "summary.json").read_text())["n_failed"] == 1

    # Rerun: the complete scenes are skipped without running anything; the failed one is tried again.
    mtimes = {k: (out / "scenes" / k / "report.json").stat().st_mtime_ns for k in ("synthetic_0000", "synthetic_0001")}
    t = time.perf_counter()
    assert main(["batch", str(src), "--out", str(out), "--views", "3", "--synthetic-size", "128x72",
                 "--scheduler", "synchronous", "--quiet"]) == 3  # exit status: a scene failed
    assert time.perf_counter() - t < 5.0
    s = json.loads((out / "summary.json").read_text())
    assert (s["n_ok"], s["n_skipped"], s["n_failed"]) == (0, 2, 1)
    assert {k: (out / "scenes" / k / "report.json").stat().st_mtime_ns for k in mtimes} == mtimes
    err = capsys.readouterr().err
    assert "broken_seq failed (input)" in err

    # A changed configuration reruns the scene.
    s = run_batch(parse_source("synthetic:1-1"), out, replace(TINY, preset="pixel_noise"), SYNC)
    assert (s["n_ok"], s["n_skipped"]) == (1, 0)
    assert json.loads((out / "scenes" / "synthetic_0001" / "report.json").read_text())["demo"]["preset"] == "pixel_noise"


def test_batch_output_root_is_validated(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(InputError, match="is a file"):
        run_batch(parse_source("synthetic:1"), f, TINY, SYNC)
    (tmp_path / "photos").mkdir()
    (tmp_path / "photos" / "a.jpg").write_text("x")
    with pytest.raises(InputError, match="holds no mg-factor result"):
        run_batch(parse_source("synthetic:1"), tmp_path / "photos", TINY, SYNC)


@pytest.mark.slow
def test_six_scene_batch_on_two_worker_local_cluster(tmp_path):
    src = _list_file(tmp_path, seeds=range(5))
    out = tmp_path / "batch"
    ex = ExecutorConfig(n_workers=2, dashboard_address=":0", progress=False)
    s = run_batch(parse_source(str(src)), out, TINY, ex)
    assert (s["n_scenes"], s["n_ok"], s["n_failed"]) == (6, 5, 1)
    assert s["n_workers"] == 2 and s["dashboard"]
    assert {r["key"] for r in s["scenes"] if r["status"] == "failed"} == {"broken_seq"}
    assert len({r["worker_pid"] for r in s["scenes"] if r["status"] == "ok"}) == 2  # both workers took scenes
    assert all(r["scale_rel_error_max"] < 0.02 for r in s["scenes"] if r["status"] == "ok")
    # The 6-scene synthetic batch: only the new scene runs; then a rerun is a no-op that starts no cluster.
    s = run_batch(parse_source("synthetic:6"), out, TINY, ex)
    assert (s["n_ok"], s["n_skipped"], s["n_failed"]) == (1, 5, 0)
    t = time.perf_counter()
    s = run_batch(parse_source("synthetic:6"), out, TINY, ex)
    assert time.perf_counter() - t < 5.0
    assert (s["n_skipped"], s["n_workers"]) == (6, 0)


def test_batch_cli_passes_family_matcher_and_pose_sigma(tmp_path, monkeypatch):
    import math

    import mg_factor.apps.batch as batch
    from mg_factor.cli import main

    seen = {}

    def fake_run_batch(tasks, out, cfg, ex):
        seen["cfg"] = cfg
        return {"n_scenes": 0, "n_ok": 0, "n_skipped": 0, "n_failed": 0, "wall_s": 0.0, "scenes_per_hour": 0.0,
                "scenes": []}

    monkeypatch.setattr(batch, "run_batch", fake_run_batch)
    assert main(["batch", "synthetic:1", "--out", str(tmp_path / "b"), "--family", "warp_bias", "--matcher",
                 "ground_truth", "--frontend-matcher", "disparity", "--pose-sigma", "0.5", "5", "--quiet"]) == 0
    cfg = seen["cfg"]
    assert (cfg.family, cfg.matcher, cfg.frontend_matcher) == ("warp_bias", "ground_truth", "disparity")
    assert cfg.pose_sigma == pytest.approx((math.radians(0.5), 0.005))
    # the hash follows the new settings: a batch with another family reruns its synthetic scenes
    task = SceneTask("a", "synthetic", seed=0)
    assert cfg.task_hash(task) != replace(cfg, family=None).task_hash(task)
    assert main(["batch", "synthetic:1", "--out", str(tmp_path / "b"), "--pose-sigma", "0", "5"]) == 2
