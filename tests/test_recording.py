"""The ``--rerun`` recording, read back with Rerun's own reader: entity paths and counts against the run."""
from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("rerun")
from rerun.chunk import RrdReader  # noqa: E402

from mg_factor.datasets.synthetic import SyntheticSceneConfig  # noqa: E402
from mg_factor.demo import DemoConfig, run_demo  # noqa: E402
from mg_factor.io.recording import MATCHES_PER_PAIR, sigma_colors, write_folder_recording, write_recording  # noqa: E402


def read_entities(path) -> dict:
    """entity path -> {column name: number of instances in its (single, static) row}."""
    out = {}
    for chunk in RrdReader(path).stream():
        rb = chunk.to_record_batch()
        cols = {}
        for name in rb.schema.names:
            if ":" in name:
                cell = rb.column(name)[0].as_py()
                cols[name] = len(cell) if isinstance(cell, list) else 1
        out.setdefault(chunk.entity_path, {}).update(cols)
    return out


def view_names(path) -> list:
    """Names of the views of the file's blueprint (one blueprint store)."""
    reader = RrdReader(path)
    (bp,) = reader.blueprints()
    names = []
    for chunk in reader.stream(store=bp):
        rb = chunk.to_record_batch()
        for col in rb.schema.names:
            if col.endswith("ViewBlueprint:display_name"):
                names += [str(x) for x in rb.column(col)[0].as_py()]
    return names


@pytest.fixture(scope="module")
def tiny_run():
    return run_demo(DemoConfig(seed=1, n_views=3, scene=SyntheticSceneConfig(width=128, height=72)))


def _grasps(cloud, n=4):
    """n GraspGroup rows at cloud points (identity rotation), the first half kept."""
    g = np.zeros((n, 17))
    g[:, 0], g[:, 1], g[:, 2], g[:, 3] = 1.0, 0.05, 0.02, 0.02
    g[:, 4:13] = np.eye(3).ravel()
    g[:, 13:16] = cloud.points[np.linspace(0, len(cloud.points) - 1, n).astype(int)]
    return g, np.arange(n) < n // 2


def test_recording_holds_every_stage_and_count(tiny_run, tmp_path):
    res = tiny_run
    grasps, keep = _grasps(res.cloud)
    path = write_recording(res, tmp_path / "run.rrd", grasps=grasps, grasp_keep=keep)
    ent = read_entities(path)
    names = [v.name for v in res.scene.views]
    for n in names:
        cam = ent[f"/world/cameras/{n}"]
        assert cam["Pinhole:image_from_camera"] == 1 and cam["Transform3D:translation"] == 1
        for layer in ("rgb", "segmentation", "confidence", "sigma"):
            assert f"/world/cameras/{n}/{layer}" in ent
        for stage in ("aggregated", "scaled", "stage1", "refined", "reference"):
            assert "DepthImage:buffer" in ent[f"/world/cameras/{n}/depth/{stage}"]
    # Matches: one entity per ordered pair, a subsample of each.
    for m in res.matches:
        got = ent[f"/world/cameras/{names[m.i]}/matches/{names[m.j]}"]["Points2D:positions"]
        assert got == min(len(m), MATCHES_PER_PAIR)
    # Scale points: exactly the gated triangulated points of every scale pair.
    tri = res.scale_result.tri_depth
    assert sum(ent[f"/world/scale_points/{i}_{j}"]["Points3D:positions"] for i, j in tri) == \
        sum(len(z) for _, _, z, _ in tri.values()) > 0
    assert ent["/world/cloud"]["Points3D:positions"] == len(res.cloud.points)
    assert ent["/world/cloud"]["Points3D:colors"] == len(res.cloud.points)
    assert ent["/world/reference_cloud"]["Points3D:positions"] > 1000
    # 3 boxes per gripper, 4 strips per box.
    assert ent["/world/grasps/kept"]["LineStrips3D:strips"] == 12 * keep.sum()
    assert ent["/world/grasps/rejected"]["LineStrips3D:strips"] == 12 * (~keep).sum()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # atomic: no temporary left
    # The default blueprint travels in the file: the 3D scene, cloud vs reference, per camera RGB + depth.
    assert sorted(view_names(path)) == sorted(["cloud by sigma, cameras, grasps", "cloud vs reference", "summary",
                                               *(f"{n}: rgb + matches" for n in names),
                                               *(f"{n}: refined depth" for n in names)])


def test_folder_recording_and_run_files(tiny_run, tmp_path):
    from types import SimpleNamespace

    from mg_factor.apps.run_files import RunFiles

    args = SimpleNamespace(out=str(tmp_path / "out"), rerun=str(tmp_path / "run.rrd"), plots=False, compress=False)
    with RunFiles.from_args(args) as files:
        files.write(tiny_run)
        np.save(files.staging / "grasps.npy", _grasps(tiny_run.cloud)[0])  # as `--grasps` writes it
    ent = read_entities(tmp_path / "run.rrd")
    assert ent["/world/cloud"]["Points3D:positions"] == len(tiny_run.cloud.points)
    n_grasp = sum(ent.get(f"/world/grasps/{k}", {}).get("LineStrips3D:strips", 0) for k in ("kept", "rejected"))
    assert n_grasp == 12 * 4  # the sigma filter split them; all four are recorded
    folder = write_folder_recording(tmp_path / "out", tmp_path / "folder.rrd")
    ent = read_entities(folder)
    assert ent["/world/cloud"]["Points3D:positions"] == len(tiny_run.cloud.points)
    for v in tiny_run.scene.views:
        assert "DepthImage:buffer" in ent[f"/world/cameras/{v.name}/depth/refined"]
    # A failed run writes no recording.
    args.rerun = str(tmp_path / "failed.rrd")
    with pytest.raises(RuntimeError):
        with RunFiles.from_args(args) as files:
            files.write(tiny_run)
            raise RuntimeError("boom")
    assert not (tmp_path / "failed.rrd").exists()


def test_sigma_colors_scale():
    c = sigma_colors(np.array([0.0, 1e-4, 0.005, 0.02, np.nan]))
    assert tuple(c[0]) == (150, 150, 150) and tuple(c[4]) == (150, 150, 150)  # unknown
    assert c[1, 2] > c[1, 0] and c[3, 0] > c[3, 2]                             # low blue, high red
