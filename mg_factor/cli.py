"""Command-line interface: ``mg-factor <command> ...`` (also ``python -m mg_factor``).

Each subcommand is a small function that parses its options into configs and calls library code.
Errors a user can act on (``MGFactorError``) are printed as one line with exit status 2.
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from mg_factor.errors import MGFactorError


def _cmd_demo(args) -> int:
    from dataclasses import replace

    from mg_factor.demo import DemoConfig, run_demo, write_demo_outputs
    from mg_factor.progress import Progress

    cfg = DemoConfig(seed=args.seed, n_views=args.views, preset=args.preset)
    if args.scale_estimator:
        cfg = replace(cfg, pipeline=replace(cfg.pipeline, scale=replace(cfg.pipeline.scale, estimator=args.scale_estimator)))
    progress = Progress(quiet=args.quiet)
    result = run_demo(cfg, progress)
    write_demo_outputs(result, Path(args.out))
    progress.log(f"wrote {Path(args.out) / 'report.json'}")
    print(json.dumps(_summary(result.report), indent=2))
    return 0


def _summary(report: dict) -> dict:
    out = {"metrics": report.get("metrics", {}), "timings_s": report.get("timings_s", {})}
    if "per_view_rel_error" in report.get("scale", {}):
        out["scale_rel_error"] = report["scale"]["per_view_rel_error"]
        out["baseline_rel_error"] = report["scale"]["baseline_rel_error"]
    return out


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mg-factor", description=__doc__.splitlines()[0])
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = p.add_subparsers(dest="command", required=True)

    d = sub.add_parser("demo", help="run the full pipeline on a synthetic tabletop scene with exact ground truth")
    d.add_argument("--out", default="mg_factor_demo", help="output folder (default: %(default)s)")
    d.add_argument("--seed", type=int, default=0, help="scene and simulator seed (default: %(default)s)")
    d.add_argument("--views", type=int, default=5, help="number of views (default: %(default)s)")
    d.add_argument("--preset", default="smooth", choices=["smooth", "pixel_noise"],
                   help="simulator error preset (default: %(default)s)")
    d.add_argument("--scale-estimator", choices=["median", "ratio_of_sums"], default=None,
                   help="per-view scale estimator (default: median)")
    d.add_argument("--quiet", action="store_true", help="no progress lines")
    d.set_defaults(func=_cmd_demo)
    # Further subcommands register below (one function each).
    return p


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args) or 0)
    except MGFactorError as e:
        print(f"mg-factor {args.command}: error: {e}", file=sys.stderr)
        return 2
    except FileNotFoundError as e:
        print(f"mg-factor {args.command}: error: file not found: {e.filename or e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
