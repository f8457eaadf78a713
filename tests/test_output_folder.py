"""Output folders: staging + swap (exactly one run's files), lock against a second writer, cleanup after a kill,
validation before work, umask-following permissions, npz layout."""
from __future__ import annotations

import os
import signal
import stat
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from mg_factor.errors import InputError
from mg_factor.io.atomic import _FolderLock, check_output_dir, output_folder, write_json, write_npz


def _files(folder):
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file())


def _hidden_siblings(out):
    return sorted(p.name for p in out.parent.iterdir() if p.name.startswith(f".{out.name}."))


def test_swap_leaves_exactly_this_runs_files(tmp_path):
    out = tmp_path / "run"
    with output_folder(out) as st:
        (st / "depth").mkdir()
        write_npz(st / "depth" / "000035.npz", depth=np.ones((2, 2), np.float32))
        write_json(st / "report.json", {"views": ["000035"]})
    assert _files(out) == ["depth/000035.npz", "report.json"]
    with output_folder(out) as st:
        (st / "depth").mkdir()
        write_npz(st / "depth" / "000016.npz", depth=np.ones((2, 2), np.float32))
        assert (out / "depth" / "000035.npz").exists()  # the previous result stays readable until the swap
        write_json(st / "report.json", {"views": ["000016"]})
    assert _files(out) == ["depth/000016.npz", "report.json"]
    assert _hidden_siblings(out) == []


def test_failed_run_keeps_previous_result_and_no_temporaries(tmp_path):
    out = tmp_path / "run"
    with output_folder(out) as st:
        write_json(st / "report.json", {"run": 1})
    with pytest.raises(OSError, match="disk full"):
        with output_folder(out) as st:
            write_json(st / "report.json", {"run": 2})
            raise OSError("disk full")
    assert _files(out) == ["report.json"] and '"run": 1' in (out / "report.json").read_text()
    assert _hidden_siblings(out) == []


def test_second_writer_gets_one_line_error(tmp_path):
    out = tmp_path / "run"
    with output_folder(out):
        with pytest.raises(InputError, match=f"being written by another mg-factor run \\(pid {os.getpid()}\\)") as e:
            with output_folder(out):
                pass
        assert "\n" not in str(e.value)
    with output_folder(out):  # released afterwards
        pass


def test_cli_refuses_busy_folder_before_any_work(tmp_path, capsys):
    import mg_factor.demo  # noqa: F401  (cold imports are not what this measures)
    from mg_factor.cli import main

    out = tmp_path / "busy"
    lock = _FolderLock(out.absolute())
    lock.acquire(out)
    try:
        t = time.perf_counter()
        assert main(["demo", "--out", str(out), "--views", "2", "--quiet"]) == 2
        assert time.perf_counter() - t < 2.0  # refused before the scene is even generated
    finally:
        lock.release()
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "being written by another mg-factor run" in err[0]


def test_killed_run_leaves_nothing_a_rerun_does_not_remove(tmp_path):
    out = tmp_path / "run"
    with output_folder(out) as st:
        write_json(st / "report.json", {"run": 1})
    code = textwrap.dedent(f"""
        import os, signal
        from mg_factor.io.atomic import output_folder, atomic_write
        with output_folder({str(out)!r}) as st:
            with atomic_write(st / "fused.ply") as f:
                f.write(b"half")
                os.kill(os.getpid(), signal.SIGKILL)
    """)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True)
    assert proc.returncode == -signal.SIGKILL
    left = _hidden_siblings(out)
    assert any("staging" in n for n in left)  # what a kill leaves: the staging folder (and the lock file)
    assert _files(out) == ["report.json"]     # the previous result is untouched
    with output_folder(out) as st:            # the kernel released the lock with the process
        write_json(st / "report.json", {"run": 3})
    assert _hidden_siblings(out) == [] and _files(out) == ["report.json"]


def test_check_output_dir_refuses_before_work(tmp_path):
    f = tmp_path / "a_file"
    f.write_text("x")
    with pytest.raises(InputError, match="is a file"):
        check_output_dir(f)
    with pytest.raises(InputError, match="is a file, not a folder"):
        check_output_dir(f / "sub")
    foreign = tmp_path / "photos"
    foreign.mkdir()
    (foreign / "holiday.jpg").write_text("x")
    with pytest.raises(InputError, match="holds no mg-factor result"):
        check_output_dir(foreign)
    assert check_output_dir(tmp_path / "new" / "deeper") == (tmp_path / "new" / "deeper")
    if os.geteuid() != 0:  # root may write anywhere
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        with pytest.raises(InputError, match="no write permission"):
            check_output_dir(ro / "out")


@pytest.mark.parametrize("umask", [0o022, 0o027])
def test_files_follow_the_umask(tmp_path, umask):
    old = os.umask(umask)
    try:
        with output_folder(tmp_path / "run") as st:
            write_json(st / "report.json", {})
            write_npz(st / "a.npz", x=np.zeros(3))
    finally:
        os.umask(old)
    for name in ("report.json", "a.npz"):
        assert stat.S_IMODE((tmp_path / "run" / name).stat().st_mode) == 0o666 & ~umask
    assert stat.S_IMODE((tmp_path / "run").stat().st_mode) == 0o777 & ~umask


@pytest.mark.parametrize("level", [0, 1, 6])
def test_npz_round_trip_any_level(tmp_path, level):
    rng = np.random.default_rng(0)
    arrays = {"depth": rng.random((30, 40)).astype(np.float32), "valid": rng.random((30, 40)) > 0.5,
              "name": np.array("view_7"), "K": np.eye(3)}
    write_npz(tmp_path / "a.npz", level, **arrays)
    with np.load(tmp_path / "a.npz", allow_pickle=False) as z:
        assert sorted(z.files) == sorted(arrays)
        for k, v in arrays.items():
            np.testing.assert_array_equal(z[k], v)
            assert z[k].dtype == v.dtype


def test_single_file_temporaries_of_a_killed_writer_are_removed(tmp_path):
    from mg_factor.io.atomic import atomic_path

    target = tmp_path / "run.rrd"
    code = textwrap.dedent(f"""
        import os, signal
        from mg_factor.io.atomic import atomic_path
        with atomic_path({str(target)!r}) as tmp:
            tmp.write_bytes(b"half")
            os.kill(os.getpid(), signal.SIGKILL)
    """)
    assert subprocess.run([sys.executable, "-c", code]).returncode == -signal.SIGKILL
    assert len([p for p in tmp_path.iterdir() if p.name.startswith(".run.")]) == 1
    with atomic_path(target) as live:
        live.write_bytes(b"x")
        with atomic_path(target) as other:  # a concurrent writer never removes a live temporary
            other.write_bytes(b"y")
            assert live.exists()
    assert target.read_bytes() == b"x" and sorted(p.name for p in tmp_path.iterdir()) == ["run.rrd"]


@pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="needs Linux /proc")
def test_unwritable_location_that_access_allows_is_refused_up_front():
    # Root passes os.access everywhere; /proc still refuses file creation. The check must find that out
    # before any work, not when the lock or the staging folder is created at the end.
    with pytest.raises(InputError, match="cannot create files in '/proc'"):
        check_output_dir("/proc/mg_factor_out")
