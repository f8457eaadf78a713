"""What a single-scene command (demo, reconstruct, grasps) writes, in one place: the output folder, the
optional Rerun recording, and the write / total timings.

A command opens ``RunFiles`` *before* any pipeline work, so a bad ``--out`` / ``--rerun`` (a file, not
writable, someone else's folder, already being written) fails at once, then writes into the staging folder
that is swapped in as ``--out`` when the command succeeds (``mg_factor.io.atomic.output_folder``)::

    with RunFiles.from_args(args) as files:
        result = run_demo(cfg, progress)
        files.write(result)
"""
from __future__ import annotations

import os
import sys
import time
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

from mg_factor.errors import InputError
from mg_factor.io.outputs import OutputConfig, write_result


def add_output_options(parser) -> None:
    """``--plots``, ``--compress`` and ``--rerun FILE.rrd`` (the ``--out`` option stays with each command)."""
    d = OutputConfig()
    parser.add_argument("--plots", action="store_true", default=d.plots,
                        help="also write depth_errors.png and consistency.png (matplotlib, several seconds; default off)")
    parser.add_argument("--compress", action="store_true", default=d.compress,
                        help="deflate the .npz outputs (~25%% smaller, 5-10x slower to write; default off)")
    parser.add_argument("--rerun", default=None, metavar="FILE.rrd",
                        help="also write a Rerun recording of the run (cameras, RGB, segmentation, depth per stage, "
                             "matches, scale points, cloud coloured by sigma); open with 'rerun FILE.rrd'")


def check_output_file(path, option: str = "--rerun") -> Path:
    """Validate a single output file's location before any work (not a folder, parent writable)."""
    p = Path(path).expanduser().absolute()
    if p.is_dir():
        raise InputError(f"{option} '{path}' is a folder; give a file name")
    from mg_factor.io.atomic import check_creatable

    check_creatable(p, f"{option} '{path}'")
    if p.exists() and not os.access(p, os.W_OK):
        raise InputError(f"{option} '{path}': not writable")
    return p


@dataclass
class RunFiles:
    """The files of one command run. Use as a context manager around the whole command."""

    out_dir: Path
    config: OutputConfig = OutputConfig()
    rerun_path: Optional[Path] = None
    t_start: float = 0.0
    staging: Optional[Path] = None

    @classmethod
    def from_args(cls, args) -> "RunFiles":
        """From ``--out`` and the ``add_output_options`` flags; validates both locations (``InputError``) and
        starts the command's clock. The lock is taken on ``with``."""
        from mg_factor.io.atomic import check_output_dir

        t0 = time.perf_counter()
        check_output_dir(args.out)
        rerun = getattr(args, "rerun", None)
        cfg = OutputConfig(plots=bool(getattr(args, "plots", False)), compress=bool(getattr(args, "compress", False)))
        return cls(Path(args.out), cfg, check_output_file(rerun) if rerun else None, t0)

    def __enter__(self) -> "RunFiles":
        from mg_factor.io.atomic import output_folder

        if not self.t_start:
            self.t_start = time.perf_counter()
        self._stack = ExitStack()
        self.staging = self._stack.enter_context(output_folder(self.out_dir))
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        try:
            if exc_type is None and self.rerun_path is not None and self._result is not None:
                self._record()
        except BaseException:
            self._stack.__exit__(*sys.exc_info())  # drop the staging folder, release the lock
            raise
        return self._stack.__exit__(exc_type, exc, tb)

    _result = None

    def write(self, result) -> dict:
        """Write the result files into the staging folder (report.json last); the ``--rerun`` recording is written
        when the ``with`` block ends, so it also shows grasps written into the folder after this call."""
        if self.staging is None:
            raise RuntimeError("RunFiles.write outside its 'with' block")
        self._result = result
        if self.rerun_path is not None:
            result.report.setdefault("outputs", {})["rerun"] = str(self.rerun_path)
        return write_result(result, self.staging, self.config, self.t_start)

    def _record(self) -> None:
        import numpy as np

        from mg_factor.io.recording import write_recording

        g = self.staging / "grasps.npy"
        grasps = np.load(g, allow_pickle=False) if g.is_file() else None
        write_recording(self._result, self.rerun_path, grasps=grasps)
