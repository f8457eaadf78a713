"""Screenshot of the Rerun viewer showing a recording, for the README (no GPU needed).

    Xvfb :99 -screen 0 1600x1000x24 &
    DISPLAY=:99 PATH=.venv/bin:$PATH .venv/bin/python scripts/rerun_screenshot.py demo.rrd docs/rerun_demo.png

The viewer (``rerun`` from rerun-sdk) runs in a virtual X display on Mesa's software Vulkan (lavapipe,
``mesa-vulkan-drivers``); its own ``save_screenshot`` writes the rendered frame. The headless viewer
(``--headless``) renders only small recordings in time on the software rasterizer, so a virtual display is used.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import time
from pathlib import Path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("rrd")
    ap.add_argument("png")
    ap.add_argument("--size", default="1200x750", help="viewer window, logical points (default: %(default)s)")
    ap.add_argument("--wait", type=float, default=40.0, help="seconds to let the recording load (default: %(default)s)")
    a = ap.parse_args(argv)
    import rerun as rr

    os.environ.setdefault("WGPU_BACKEND", "vulkan")
    os.environ.setdefault("XDG_RUNTIME_DIR", "/tmp")
    viewer = rr.Viewer.spawn(headless=os.environ.get("DISPLAY") is None, port=9879, hide_welcome_screen=True,
                             extra_args=["--window-size", a.size])
    try:
        viewer.open(str(Path(a.rrd).resolve()))
        time.sleep(a.wait)
        if os.environ.get("DISPLAY"):
            subprocess.run(["xdotool", "mousemove", "0", "0"], check=False)  # no hover tooltip in the picture
            time.sleep(3)
        out = Path(a.png).resolve()
        out.unlink(missing_ok=True)
        try:
            viewer.save_screenshot(str(out))
        except TimeoutError:  # a software-rendered frame outlasts the client's 15 s; the viewer still saves it
            for _ in range(60):
                if out.is_file() and out.stat().st_size:
                    time.sleep(2)
                    break
                time.sleep(2)
            else:
                raise SystemExit(f"{a.png}: the viewer wrote no screenshot in 2 minutes")
    finally:
        viewer.quit()
    print(f"wrote {a.png}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
