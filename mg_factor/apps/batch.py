"""``mg-factor batch SOURCE --out DIR``: many scenes, one Dask task per scene (and camera).

SOURCE is one of

* ``synthetic:N`` (seeds 0..N-1) or ``synthetic:A-B`` (seeds A..B): seeded synthetic tabletop scenes (``demo``);
* a GraspNet-1Billion root (``scenes/scene_XXXX``): scenes by ``scene_ids`` or ``split``, one task per camera;
* a folder of RGB-D sequence folders, or a text file listing capture folders / ``synthetic:SEED`` entries,
  one per line (``#`` starts a comment).

Each task writes ``DIR/scenes/<key>/`` exactly as the single-scene commands do (staged and swapped in, so a
killed task leaves the previous result), and returns one summary row. The batch is

* resumable: a scene whose ``report.json`` carries the same configuration hash is skipped without starting a
  cluster; any change of the configuration (or of the scene's identity) reruns it;
* isolated: an exception is caught in the task and recorded with its one-line message and exit class; a worker
  that dies is recorded too, and the other scenes go on;
* light on the client: nothing heavy is imported here, the pipeline is imported on the workers.

Executors: ``scheduler=None`` starts an embedded ``LocalCluster`` (one single-threaded worker process per core),
an address (``tcp://host:8786``, or ``DASK_SCHEDULER_ADDRESS``) uses an existing cluster, ``'synchronous'`` runs
the tasks in this process through Dask's synchronous scheduler (tests, debugging).
"""
from __future__ import annotations

import csv
import gc
import hashlib
import io
import json
import math
import os
import re
import resource
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Optional, Sequence

from mg_factor.errors import DegenerateError, InputError, MGFactorError

SYNTHETIC = "synthetic"
CAPTURE = "capture"
STATUSES = ("ok", "skipped", "failed")


@dataclass(frozen=True)
class SceneTask:
    """One unit of work: a synthetic seed, or a capture folder (with a GraspNet camera)."""

    key: str
    """Output folder name under DIR/scenes/ (unique in the batch)."""
    kind: str
    """'synthetic' or 'capture'."""
    seed: int = 0
    """Synthetic scene seed (kind 'synthetic')."""
    path: str = ""
    """Capture folder (kind 'capture'): a GraspNet scene folder or an RGB-D sequence folder."""
    camera: str = "realsense"
    """GraspNet camera of the task ('realsense', 'kinect' or 'both'); ignored for RGB-D sequences."""


@dataclass(frozen=True)
class BatchConfig:
    """Per-scene settings of a batch (the single-scene commands' options). Plain values only, so the client
    hashes them without importing the pipeline; the worker builds the stage configs from them."""

    n_views: int = 5
    """Views per scene: synthetic views rendered, or coverage-sampled capture views (default 5)."""
    view_ids: Optional[tuple] = None
    """Capture view / frame ids to load instead of sampling (default None: sample ``n_views``)."""
    view_seed: int = 0
    """Capture view-sampling seed (default 0)."""
    long_side_px: int = 512
    """Capture working resolution, long side px (default 512)."""
    synthetic_size: tuple = (512, 288)
    """Synthetic image (width, height) px (default 512 x 288, the demo's)."""
    preset: str = "smooth"
    """Synthetic simulator preset (default 'smooth')."""
    family: Optional[str] = None
    """Synthetic front-end error family (``simulator.FAMILIES`` or 'random'); default None (the preset)."""
    matcher: str = "dense"
    """Synthetic correspondences: 'dense' (default) or 'ground_truth'."""
    frontend_matcher: str = "flow"
    """Capture stereo correspondences: 'flow' (default) or 'disparity'."""
    pose_sigma: Optional[tuple] = None
    """(rot rad, trans m) pose prior sigmas to refine poses jointly; default None (poses fixed)."""
    plots: bool = False
    """Write the figures per scene (``OutputConfig.plots``; default False)."""
    compress: bool = False
    """Deflate the .npz files (``OutputConfig.compress``; default False)."""

    def task_hash(self, task: SceneTask) -> str:
        """Configuration hash of one task: what decides its outputs (the task's identity, the settings that
        apply to its kind, the package version)."""
        from mg_factor import __version__

        d = asdict(self)
        synthetic_only = ("synthetic_size", "preset", "family", "matcher")
        capture_only = ("view_ids", "view_seed", "long_side_px", "frontend_matcher")
        for k in capture_only if task.kind == SYNTHETIC else synthetic_only:
            d.pop(k)
        ident = asdict(task)
        ident.pop("key")
        if task.kind == CAPTURE:
            ident["path"] = str(Path(task.path).resolve())
        blob = json.dumps({"version": __version__, "task": ident, "config": d}, sort_keys=True, default=list)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]


# --- sources --------------------------------------------------------------------------------------------

def parse_source(source: str, scene_ids: Optional[Sequence[int]] = None, split: Optional[str] = None,
                 cameras: Sequence[str] = ("realsense",)) -> list[SceneTask]:
    """The tasks of a SOURCE string (see the module docstring). ``InputError`` names what is wrong."""
    m = re.fullmatch(r"synthetic:(\d+)(?:-(\d+))?", source.strip())
    if m:
        a, b = (0, int(m[1]) - 1) if m[2] is None else (int(m[1]), int(m[2]))
        if b < a:
            raise InputError(f"batch source '{source}': empty seed range")
        return [SceneTask(f"synthetic_{s:04d}", SYNTHETIC, seed=s) for s in range(a, b + 1)]
    if source.startswith("synthetic"):
        raise InputError(f"batch source '{source}': write synthetic:N (seeds 0..N-1) or synthetic:A-B")
    p = Path(source)
    if p.is_file():
        return _dedupe(_list_file_tasks(p, cameras))
    if not p.is_dir():
        raise InputError(f"batch source '{source}' is neither synthetic:N, a folder nor a list file")
    if (p / "scenes").is_dir():
        return _graspnet_tasks(p, scene_ids, split, cameras)
    if scene_ids is not None or split is not None:
        raise InputError(f"batch source '{source}': --scenes / --split need a GraspNet-1Billion root (scenes/ inside)")
    subs = sorted(q for q in p.iterdir() if q.is_dir() and not q.name.startswith("."))
    if not subs:
        raise InputError(f"batch source '{source}': no capture folders inside")
    return _dedupe([_capture_task(q, c) for q in subs for c in _cameras_of(q, cameras)])


def _graspnet_tasks(root: Path, scene_ids, split, cameras) -> list[SceneTask]:
    from mg_factor.datasets.graspnet import graspnet_split

    if scene_ids is not None and split is not None:
        raise InputError("batch: give --scenes or --split, not both")
    present = {int(q.name[6:]): q for q in (root / "scenes").glob("scene_[0-9][0-9][0-9][0-9]") if q.is_dir()}
    if scene_ids is None and split is None:
        ids = sorted(present)
    else:
        ids = list(scene_ids) if scene_ids is not None else graspnet_split(split)
    if not ids:
        raise InputError(f"batch source '{root}': no scenes/scene_XXXX folders inside")
    # A requested scene that is not on disk is still a task: it fails with the loader's message, in the summary.
    return [_capture_task(present.get(i, root / "scenes" / f"scene_{i:04d}"), c) for i in ids for c in cameras]


def _cameras_of(folder: Path, cameras) -> Sequence[str]:
    graspnet = (folder / "realsense").is_dir() or (folder / "kinect").is_dir()
    return cameras if graspnet else ("realsense",)


def _capture_task(folder: Path, camera: str) -> SceneTask:
    graspnet = (folder / "realsense").is_dir() or (folder / "kinect").is_dir() or folder.name.startswith("scene_")
    key = f"{folder.name}_{camera}" if graspnet else folder.name
    return SceneTask(_safe_key(key), CAPTURE, path=str(folder), camera=camera)


def _list_file_tasks(path: Path, cameras) -> list[SceneTask]:
    try:
        lines = path.read_text().splitlines()
    except UnicodeDecodeError as e:
        raise InputError(f"batch list '{path}' is not a text file ({e.reason})") from None
    if len(lines) > 100_000:
        raise InputError(f"batch list '{path}' has {len(lines)} lines; split it (at most 100000 scenes per batch)")
    tasks = []
    for n, line in enumerate(lines, 1):
        entry = line.split("#", 1)[0].strip()
        if not entry:
            continue
        if entry.startswith("synthetic:"):
            m = re.fullmatch(r"synthetic:(\d+)", entry)
            if not m:
                raise InputError(f"batch list '{path}' line {n}: '{entry}' (a list entry is synthetic:SEED)")
            tasks.append(SceneTask(f"synthetic_{int(m[1]):04d}", SYNTHETIC, seed=int(m[1])))
            continue
        q = Path(entry) if Path(entry).is_absolute() else path.parent / entry
        if not q.is_dir():  # a typo or not a list at all: say so now, not after starting a cluster
            raise InputError(f"batch list '{path}' line {n}: '{entry}' is not a folder (each line: a capture folder "
                             "or synthetic:SEED)")
        tasks += [_capture_task(q, c) for c in _cameras_of(q, cameras)]
    if not tasks:
        raise InputError(f"batch list '{path}' names no scenes")
    return tasks


def _safe_key(s: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]", "_", s).strip(".") or "_"


def _dedupe(tasks: list[SceneTask]) -> list[SceneTask]:
    seen: dict = {}
    out = []
    for t in tasks:
        n = seen.get(t.key, 0)
        seen[t.key] = n + 1
        out.append(t if n == 0 else replace(t, key=f"{t.key}_{n + 1}"))
    return out


# --- one task (runs on a worker) ------------------------------------------------------------------------

def exit_class(e: BaseException) -> str:
    """What kind of failure: 'input' / 'degenerate' (the data), 'memory', 'os' (files), 'internal' (a bug)."""
    if isinstance(e, DegenerateError):
        return "degenerate"
    if isinstance(e, (InputError, MGFactorError)):
        return "input"
    if isinstance(e, MemoryError):
        return "memory"
    if isinstance(e, OSError):
        return "os"
    return "internal"


def one_line(e: BaseException) -> str:
    msg = " ".join(str(e).split()) or type(e).__name__
    return msg if isinstance(e, MGFactorError) else f"{type(e).__name__}: {msg}"


def read_report(folder: Path) -> Optional[dict]:
    """A complete report.json of ``folder`` (parsed), or None."""
    try:
        rep = json.loads((folder / "report.json").read_text())
    except (OSError, ValueError):
        return None
    return rep if isinstance(rep, dict) else None


def peak_rss_mb() -> float:
    """This process's peak resident set size so far (MiB)."""
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return r / 1024 ** 2 if sys.platform == "darwin" else r / 1024


def _release_memory() -> None:
    """Drop the scene's arrays now, and hand freed heap pages back to the OS (glibc keeps them otherwise)."""
    gc.collect()
    try:
        import ctypes

        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


def _run_synthetic(task: SceneTask, cfg: BatchConfig):
    from mg_factor.datasets.synthetic import SyntheticSceneConfig
    from mg_factor.demo import DemoConfig, run_demo

    w, h = cfg.synthetic_size
    demo = DemoConfig(seed=task.seed, n_views=cfg.n_views, preset=cfg.preset, family=cfg.family,
                      matcher=cfg.matcher, scene=SyntheticSceneConfig(width=int(w), height=int(h)),
                      pipeline=_pipeline_config(cfg))
    return run_demo(demo)


def _run_capture(task: SceneTask, cfg: BatchConfig):
    from mg_factor.apps.reconstruct import ReconstructConfig, run_reconstruct
    from mg_factor.frontends.stereo import StereoConfig

    rc = ReconstructConfig(camera=task.camera, view_ids=cfg.view_ids, n_views=cfg.n_views, seed=cfg.view_seed,
                           long_side_px=cfg.long_side_px, stereo=StereoConfig(matcher=cfg.frontend_matcher),
                           pipeline=_pipeline_config(cfg))
    return run_reconstruct(task.path, rc)


def _pipeline_config(cfg: BatchConfig):
    from mg_factor.config import PipelineConfig

    pc = PipelineConfig()
    if cfg.pose_sigma is not None:
        pc = replace(pc, refine=replace(pc.refine, pose_sigma=tuple(cfg.pose_sigma)))
    return pc


def run_scene(task: SceneTask, cfg: BatchConfig, out_root: str) -> dict:
    """Run one task into ``out_root/scenes/<key>``; return its summary row. Never raises for a scene's failure."""
    from mg_factor.io.atomic import output_folder
    from mg_factor.io.outputs import OutputConfig, write_result

    t0 = time.perf_counter()
    folder = Path(out_root) / "scenes" / task.key
    h = cfg.task_hash(task)
    row = {"key": task.key, "kind": task.kind, "source": task.path or f"synthetic:{task.seed}",
           "camera": task.camera if task.kind == CAPTURE else "", "config_hash": h,
           "out_dir": str(Path("scenes") / task.key)}
    try:
        with output_folder(folder) as staging:
            result = _run_synthetic(task, cfg) if task.kind == SYNTHETIC else _run_capture(task, cfg)
            result.report["batch"] = {"config_hash": h, "task": asdict(task), "config": asdict(cfg)}
            report = write_result(result, staging, OutputConfig(plots=cfg.plots, compress=cfg.compress), t0)
        row.update(status="ok", exit_class="", error="", **headline(report))
        del result, report
    except Exception as e:  # isolation: one scene's failure is its row, never the batch's
        row.update(status="failed", exit_class=exit_class(e), error=one_line(e))
    _release_memory()
    row.update(seconds=time.perf_counter() - t0, worker_pid=os.getpid(), worker_peak_rss_mb=peak_rss_mb())
    return row


def _get(d, *keys):
    for k in keys:
        if not isinstance(d, dict) or k not in d:
            return None
        d = d[k]
    return d


def headline(report: dict) -> dict:
    """The summary columns of one report (None where a scene has no reference for a metric)."""
    rel = _get(report, "scale", "per_view_rel_error")
    final = "refined" if "refined" in report.get("metrics", {}) else "scaled"
    return {
        "n_views": report.get("n_views"),
        "n_points": _get(report, "metrics", "fused", "n_points") or _get(report, "outputs", "n_points"),
        "scale_rel_error_max": max(rel) if rel else None,
        "depth_median_abs_mm": _get(report, "metrics", final, "fused", "median_abs_mm"),
        "depth_acc_1cm": _get(report, "metrics", final, "fused", "acc_1cm"),
        "consistency_mm": _get(report, "metrics", final, "consistency_mm"),
        "cloud_chamfer_mm": _get(report, "metrics", "fused", "chamfer_mm"),
        "cloud_fscore_5mm": _get(report, "metrics", "fused", "fscore_5mm"),
        "sigma_coverage_2sigma": _get(report, "uncertainty", "coverage_2sigma"),
        "time_total_s": _get(report, "timings_s", "total"),
        "time_write_s": _get(report, "timings_s", "write"),
    }


def _skipped_row(task: SceneTask, report: dict, h: str) -> dict:
    return {"key": task.key, "kind": task.kind, "source": task.path or f"synthetic:{task.seed}",
            "camera": task.camera if task.kind == CAPTURE else "", "config_hash": h,
            "out_dir": str(Path("scenes") / task.key), "status": "skipped", "exit_class": "", "error": "",
            **headline(report), "seconds": 0.0, "worker_pid": None, "worker_peak_rss_mb": None}


# --- the batch (client side) ----------------------------------------------------------------------------

@dataclass(frozen=True)
class ExecutorConfig:
    """Where the tasks run."""

    scheduler: Optional[str] = None
    """None (default): an embedded LocalCluster; 'synchronous': in this process through Dask's synchronous
    scheduler; otherwise the address of a running Dask scheduler (e.g. tcp://head:8786)."""
    n_workers: Optional[int] = None
    """Embedded cluster: worker processes (default: one per core, ``os.cpu_count()``)."""
    dashboard_address: str = ":8787"
    """Embedded cluster: dashboard address (':0' picks a free port). Default ':8787'."""
    progress: bool = True
    """Show a progress bar (tqdm, on stderr) and the dashboard link. Default True."""


def pending_tasks(tasks: Sequence[SceneTask], cfg: BatchConfig, out_root: Path) -> tuple[list, list]:
    """(tasks to run, rows of the tasks skipped because their complete report has the same configuration hash)."""
    todo, skipped = [], []
    for t in tasks:
        h = cfg.task_hash(t)
        rep = read_report(out_root / "scenes" / t.key)
        if rep is not None and _get(rep, "batch", "config_hash") == h:
            skipped.append(_skipped_row(t, rep, h))
        else:
            todo.append(t)
    return todo, skipped


def run_batch(tasks: Sequence[SceneTask], out_root, cfg: BatchConfig = BatchConfig(),
              executor: ExecutorConfig = ExecutorConfig()) -> dict:
    """Run the pending tasks, write DIR/summary.{json,csv,md}; return the summary (``summary['n_failed']``)."""
    from mg_factor.io.atomic import _FolderLock, check_output_dir

    t0 = time.perf_counter()
    keys = [t.key for t in tasks]
    if len(set(keys)) != len(keys):
        raise InputError("batch: two tasks share an output folder name")
    out_root = check_output_dir(out_root, markers=("summary.json", "scenes"))
    out_root.mkdir(parents=True, exist_ok=True)
    lock = _FolderLock(out_root / "scenes")  # one batch per output root at a time
    lock.acquire(out_root)
    try:
        todo, rows = pending_tasks(tasks, cfg, out_root)
        info = {"executor": "none (all scenes up to date)", "dashboard": None, "n_workers": 0}
        if todo:
            rows += _execute(todo, cfg, out_root, executor, info)
        order = {k: i for i, k in enumerate(keys)}
        rows.sort(key=lambda r: order[r["key"]])
        summary = _summary(rows, cfg, info, time.perf_counter() - t0)
        write_summary(out_root, summary)
    finally:
        lock.release()
    return summary


def _execute(todo, cfg, out_root: Path, ex: ExecutorConfig, info: dict) -> list[dict]:
    bar = _progress_bar(len(todo), ex.progress)
    rows = []
    try:
        if ex.scheduler == "synchronous":
            import dask

            info.update(executor="dask synchronous scheduler", n_workers=1)
            for t in todo:
                rows.append(dask.delayed(run_scene, pure=False)(t, cfg, str(out_root)).compute(scheduler="synchronous"))
                bar.update(1)
            return rows
        rows = _execute_distributed(todo, cfg, out_root, ex, info, bar)
    finally:
        bar.close()
    return rows


def _execute_distributed(todo, cfg, out_root: Path, ex: ExecutorConfig, info: dict, bar) -> list[dict]:
    import logging
    import warnings

    import dask
    from distributed import Client, LocalCluster, as_completed

    logging.getLogger("distributed").setLevel(logging.ERROR)  # the progress bar and the summary say what matters
    address = ex.scheduler or os.environ.get("DASK_SCHEDULER_ADDRESS")
    # Worker processes: one BLAS/OpenMP thread each (the processes are the parallelism), and *no*
    # MALLOC_TRIM_THRESHOLD_, which Dask sets by default: a fixed trim threshold turns off glibc's dynamic mmap
    # threshold, so every large array is mmapped and zero-faulted afresh; measured 1.75x slower on the demo
    # (3.5 s -> 6.2 s). Memory is handed back by ``_release_memory`` after each scene instead.
    environ = {"OMP_NUM_THREADS": 1, "MKL_NUM_THREADS": 1, "OPENBLAS_NUM_THREADS": 1}
    with dask.config.set({"distributed.scheduler.allowed-failures": 0, "distributed.worker.daemon": False,
                          "distributed.nanny.pre-spawn-environ": environ}):
        cluster = None
        if address:
            client = Client(address)
            info["executor"] = f"dask cluster at {address}"
        else:
            n = ex.n_workers or os.cpu_count() or 1
            with warnings.catch_warnings():  # "port 8787 is in use, using another": the link below says which
                warnings.simplefilter("ignore")
                cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                       dashboard_address=ex.dashboard_address, silence_logs=logging.CRITICAL)
            client = Client(cluster)
            info["executor"] = f"embedded LocalCluster ({n} single-threaded worker processes)"
        try:
            info["n_workers"] = len(client.scheduler_info().get("workers", {}))
            info["dashboard"] = client.dashboard_link
            if ex.progress:
                print(f"mg-factor batch: {len(todo)} scenes on {info['executor']}; dashboard {client.dashboard_link}",
                      file=sys.stderr, flush=True)
            futures = {client.submit(run_scene, t, cfg, str(out_root), key=f"scene-{t.key}-{cfg.task_hash(t)}",
                                     pure=False, retries=0): t for t in todo}
            rows = []
            for fut in as_completed(futures):
                t = futures[fut]
                try:
                    rows.append(fut.result())
                except Exception as e:  # the worker died (segfault, OOM kill) or the task could not be sent
                    h = cfg.task_hash(t)
                    rows.append({"key": t.key, "kind": t.kind, "source": t.path or f"synthetic:{t.seed}",
                                 "camera": t.camera if t.kind == CAPTURE else "", "config_hash": h,
                                 "out_dir": str(Path("scenes") / t.key), "status": "failed",
                                 "exit_class": "worker_died" if type(e).__name__ == "KilledWorker" else "internal",
                                 "error": one_line(e), "seconds": None, "worker_pid": None,
                                 "worker_peak_rss_mb": None})
                fut.release()  # nothing of a finished scene stays on the cluster
                bar.update(1)
            return rows
        finally:
            client.close()
            if cluster is not None:
                cluster.close()


def _progress_bar(n: int, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=n, desc="mg-factor batch", unit="scene", disable=not enabled, file=sys.stderr)


def _summary(rows: list[dict], cfg: BatchConfig, info: dict, wall_s: float) -> dict:
    n = {s: sum(r["status"] == s for r in rows) for s in STATUSES}
    ran = n["ok"] + n["failed"]
    return {"n_scenes": len(rows), "n_ok": n["ok"], "n_skipped": n["skipped"], "n_failed": n["failed"],
            "wall_s": wall_s, "scenes_per_hour": ran / wall_s * 3600 if ran else None, **info,
            "config": asdict(cfg), "scenes": rows}


SUMMARY_COLUMNS = ("key", "status", "exit_class", "error", "kind", "source", "camera", "n_views", "n_points",
                   "scale_rel_error_max", "depth_median_abs_mm", "depth_acc_1cm", "consistency_mm",
                   "cloud_chamfer_mm", "cloud_fscore_5mm", "sigma_coverage_2sigma", "time_total_s",
                   "time_write_s", "seconds", "worker_pid", "worker_peak_rss_mb", "config_hash", "out_dir")


def _fmt(v) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def write_summary(out_root: Path, summary: dict) -> None:
    """DIR/summary.json (everything), summary.csv (one row per scene), summary.md (a table for humans)."""
    from mg_factor.io.atomic import atomic_write, write_json

    write_json(out_root / "summary.json", summary)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=SUMMARY_COLUMNS, extrasaction="ignore")
    w.writeheader()
    for r in summary["scenes"]:
        w.writerow({k: _fmt(r.get(k)) for k in SUMMARY_COLUMNS})
    with atomic_write(out_root / "summary.csv", "w") as f:
        f.write(buf.getvalue())
    cols = ("key", "status", "scale_rel_error_max", "depth_median_abs_mm", "consistency_mm", "cloud_fscore_5mm",
            "time_total_s", "error")
    lines = [f"# mg-factor batch: {summary['n_ok']} ok, {summary['n_skipped']} skipped, {summary['n_failed']} failed",
             "", f"{summary['executor']}; wall {summary['wall_s']:.1f} s"
             + (f"; {summary['scenes_per_hour']:.0f} scenes/hour" if summary["scenes_per_hour"] else ""), "",
             "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in summary["scenes"]:
        lines.append("| " + " | ".join(_fmt(r.get(k)).replace("|", "/") for k in cols) + " |")
    with atomic_write(out_root / "summary.md", "w") as f:
        f.write("\n".join(lines) + "\n")


# --- CLI ------------------------------------------------------------------------------------------------

def _scene_ids(text: str) -> tuple:
    """'0-99' / '3,7,100-105' -> ids."""
    import argparse

    ids = []
    for part in text.split(","):
        m = re.fullmatch(r"\s*(\d+)\s*(?:-\s*(\d+)\s*)?", part)
        if not m or (m[2] and int(m[2]) < int(m[1])):
            raise argparse.ArgumentTypeError(f"'{text}' is not a scene id list like 0-99 or 3,7,100-105")
        ids += range(int(m[1]), int(m[2] or m[1]) + 1)
    return tuple(ids)


def _positive_int(text: str) -> int:
    import argparse

    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not an integer") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"{v} is not >= 1")
    return v


def _size(text: str) -> tuple:
    import argparse

    m = re.fullmatch(r"(\d+)x(\d+)", text.strip())
    if not m or not (16 <= int(m[1]) <= 4096 and 16 <= int(m[2]) <= 4096):
        raise argparse.ArgumentTypeError(f"'{text}' is not WIDTHxHEIGHT (16-4096 px each), e.g. 512x288")
    return int(m[1]), int(m[2])


def add_batch_parser(sub) -> None:
    """Register ``mg-factor batch``."""
    from mg_factor.cli_checks import float_in
    from mg_factor.frontends.simulator import FAMILIES

    d = BatchConfig()
    b = sub.add_parser("batch", help="many scenes (synthetic:N, a GraspNet-1Billion root, a folder or list of "
                       "capture folders) as Dask tasks; resumable; DIR/summary.{csv,json,md}")
    b.add_argument("source", help="synthetic:N | synthetic:A-B | GraspNet root | folder of RGB-D sequences | "
                   "list file (one capture folder or synthetic:SEED per line)")
    b.add_argument("--out", required=True, help="batch folder: DIR/scenes/<scene>/ and DIR/summary.*")
    b.add_argument("--scenes", type=_scene_ids, default=None, help="GraspNet scene ids, e.g. 0-99 or 3,7,100-105")
    b.add_argument("--split", default=None, help="GraspNet split: train, test, test_seen, test_similar, test_novel")
    b.add_argument("--camera", nargs="+", default=["realsense"], choices=["realsense", "kinect", "both"],
                   help="GraspNet camera(s), one task per scene and camera (default: realsense)")
    b.add_argument("--views", type=_positive_int, default=d.n_views, help="views per scene (default: %(default)s)")
    b.add_argument("--view-ids", default=None, help="capture view ids for every scene, e.g. 0,64,128 (default: sample)")
    b.add_argument("--seed", type=int, default=d.view_seed, help="capture view-sampling seed (default: %(default)s)")
    b.add_argument("--long-side", type=_positive_int, default=d.long_side_px,
                   help="capture working long side px (default: %(default)s)")
    b.add_argument("--synthetic-size", type=_size, default=d.synthetic_size, metavar="WxH",
                   help="synthetic image size (default: 512x288)")
    b.add_argument("--preset", default=d.preset, choices=["smooth", "pixel_noise"],
                   help="synthetic simulator preset (default: %(default)s)")
    b.add_argument("--family", default=None, choices=[*FAMILIES, "random"],
                   help="synthetic front-end error family (docs/simulator.md); overrides --preset; 'random' draws "
                        "the family per seed")
    b.add_argument("--matcher", default=d.matcher, choices=["dense", "ground_truth"],
                   help="synthetic correspondences (default: %(default)s)")
    b.add_argument("--frontend-matcher", default=d.frontend_matcher, choices=["flow", "disparity"],
                   help="capture stereo correspondences (default: %(default)s)")
    b.add_argument("--pose-sigma", nargs=2, type=float_in(0, None, lo_open=True), metavar=("ROT_DEG", "TRANS_MM"), default=None,
                   help="refine the poses jointly with these prior sigmas; default: poses fixed")
    b.add_argument("--plots", action="store_true", help="write the figures per scene (default off)")
    b.add_argument("--compress", action="store_true", help="deflate the .npz outputs (default off)")
    b.add_argument("--scheduler", default=None,
                   help="Dask scheduler address (tcp://host:8786) or 'synchronous'; default: DASK_SCHEDULER_ADDRESS "
                        "or an embedded LocalCluster with one worker per core")
    b.add_argument("--workers", type=_positive_int, default=None,
                   help="embedded cluster: worker processes (default: one per core)")
    b.add_argument("--quiet", action="store_true", help="no progress bar")
    b.set_defaults(func=cmd_batch)


def cmd_batch(args) -> int:
    """Exit status 0: every scene ok or up to date; 3: some scene failed (see DIR/summary.md); 2: bad arguments."""
    ids = None
    if args.view_ids:
        try:
            ids = tuple(int(x) for x in args.view_ids.split(",") if x.strip())
        except ValueError:
            raise InputError(f"--view-ids '{args.view_ids}' is not a comma-separated list of integers") from None
    cfg = BatchConfig(n_views=args.views, view_ids=ids, view_seed=args.seed, long_side_px=args.long_side,
                      synthetic_size=tuple(args.synthetic_size), preset=args.preset, family=args.family,
                      matcher=args.matcher, frontend_matcher=args.frontend_matcher,
                      pose_sigma=None if args.pose_sigma is None else
                      (math.radians(args.pose_sigma[0]), args.pose_sigma[1] / 1000.0),
                      plots=args.plots, compress=args.compress)
    tasks = parse_source(args.source, args.scenes, args.split, tuple(dict.fromkeys(args.camera)))
    summary = run_batch(tasks, args.out, cfg, ExecutorConfig(scheduler=args.scheduler, n_workers=args.workers,
                                                             progress=not args.quiet))
    print(json.dumps({k: summary[k] for k in ("n_scenes", "n_ok", "n_skipped", "n_failed", "wall_s",
                                              "scenes_per_hour")}, indent=2))
    for r in summary["scenes"]:
        if r["status"] == "failed":
            print(f"mg-factor batch: {r['key']} failed ({r['exit_class']}): {r['error']}", file=sys.stderr)
    print(f"mg-factor batch: wrote {Path(args.out) / 'summary.md'}", file=sys.stderr)
    return 3 if summary["n_failed"] else 0
