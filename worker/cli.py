"""`edible-caustics design | serve | worker`: the engine and the service from a terminal."""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import sys
from pathlib import Path

from pydantic import ValidationError

EXIT_USAGE = 2
EXIT_FAILED = 1


def parse_dims(text: str) -> tuple[float, ...]:
    """'104' or '100x60x50' (also '100,60,50') -> floats."""
    parts = [p for p in text.lower().replace(",", "x").replace("*", "x").split("x") if p.strip()]
    try:
        vals = tuple(float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r} is not a size in mm such as 104 or 100x60x50") from None
    if not vals or any(v <= 0 for v in vals):
        raise argparse.ArgumentTypeError(f"{text!r}: sizes must be positive millimetres")
    return vals


def _pydantic_message(exc: ValidationError) -> str:
    lines = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err.get("loc", ())) or "parameters"

        msg = str(err.get("msg", "invalid")).removeprefix("Value error, ")
        lines.append(msg if loc == "parameters" else f"{loc}: {msg}")
    return "; ".join(lines)


def build_parser() -> argparse.ArgumentParser:
    from worker.engine.params import PRESETS, SHAPES

    ap = argparse.ArgumentParser(prog="edible-caustics",
                                 description="Design caustic jellies and print their molds.")
    sub = ap.add_subparsers(dest="command", required=True)

    d = sub.add_parser("design", help="design a jelly for a target image")
    d.add_argument("target", type=Path, help="grayscale target image (colour is converted)")
    d.add_argument("--shape", choices=SHAPES, default="hemisphere")
    d.add_argument("--size", type=parse_dims, default=None, metavar="MM",
                   help="hemisphere: diameter; cube: edge; half_cylinder: LENGTHxDIAMETER; "
                        "rectangular_prism: WxDxH (mm). Default: about 300 ml")
    d.add_argument("--preset", choices=list(PRESETS), default="standard")
    d.add_argument("--out", type=Path, required=True, help="output folder")
    d.add_argument("--light-height", type=float, dest="light_height_mm", metavar="MM")
    d.add_argument("--ior", type=float)
    d.add_argument("--extent", type=parse_dims, dest="extent_mm", metavar="WxH",
                   help="caustic rectangle in mm (default: largest inside the footprint)")
    d.add_argument("--lambda", type=float, dest="smoothing", help="smoothing weight (0: off)")
    d.add_argument("--iterations", type=int)
    d.add_argument("--learning-rate", type=float, dest="learning_rate")
    d.add_argument("--render-res", type=int, dest="render_res")
    d.add_argument("--heightmap-res", type=int, dest="heightmap_res")
    d.add_argument("--upsampling-steps", type=int, dest="upsampling_steps")
    d.add_argument("--spp", type=int, help="rays per pixel per iteration")
    d.add_argument("--verify-spp", type=int, dest="verify_spp")
    d.add_argument("--mesh-res", type=int, dest="mesh_res")
    d.add_argument("--renderer", choices=["fast", "mitsuba"])
    d.add_argument("--init", choices=["flat", "ot"])
    d.add_argument("--max-displacement", type=float, dest="max_displacement_mm", metavar="MM",
                   help="bound on the heightmap's displacement of the top (default 20)")
    d.add_argument("--smooth-last-level", action="store_const", const=False, dest="mesh_aware",
                   help="optimise the last level on the smooth heightmap instead of the "
                        "exported mesh's flat facets (for comparison)")
    d.add_argument("--wall", type=float, dest="mold_wall_mm", metavar="MM")
    d.add_argument("--seed", type=int)
    d.add_argument("--force", action="store_true", help="replace a finished output folder")
    d.add_argument("--quiet", action="store_true", help="no progress bar")

    s = sub.add_parser("serve", help="run the web service (API, a worker, embedded Redis)")
    s.add_argument("--host", default="127.0.0.1")
    s.add_argument("--port", type=int, default=8000)

    w = sub.add_parser("worker", help="run an RQ worker for design jobs")
    w.add_argument("--burst", action="store_true", help="exit when the queue is empty")
    return ap


OVERRIDES = ("light_height_mm", "ior", "extent_mm", "smoothing", "iterations", "learning_rate",
             "render_res", "heightmap_res", "upsampling_steps", "spp", "verify_spp", "mesh_res",
             "renderer", "init", "max_displacement_mm", "mesh_aware", "mold_wall_mm", "seed")


def cmd_design(args: argparse.Namespace) -> int:
    from worker.engine.design import Cancelled, Progress, design, plan
    from worker.engine.images import TargetImageError, load_target
    from worker.engine.params import DesignParams

    try:
        target = load_target(args.target)
        overrides = {k: getattr(args, k) for k in OVERRIDES}
        params = DesignParams.from_preset(args.preset, shape=args.shape, size_mm=args.size,
                                          **overrides)
        plan(target, params)  # validate everything before touching the output folder
    except TargetImageError as exc:
        print(f"error: {args.target}: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except ValidationError as exc:
        print(f"error: {_pydantic_message(exc)}", file=sys.stderr)
        return EXIT_USAGE
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_USAGE

    out: Path = args.out
    if out.exists() and not out.is_dir():
        print(f"error: {out} exists and is not a folder", file=sys.stderr)
        return EXIT_USAGE
    if (out / "result.json").exists():
        if not args.force:
            print(f"error: {out} already holds a finished design; use --force to replace it",
                  file=sys.stderr)
            return EXIT_USAGE
        shutil.rmtree(out)

    bar = None
    if not args.quiet:
        from tqdm import tqdm

        bar = tqdm(total=params.iterations, unit="it", dynamic_ncols=True, file=sys.stderr)

    def on_progress(p: Progress) -> None:
        if bar is None:
            return
        if p.stage == "optimize":
            bar.n = p.iteration
            bar.set_postfix_str(f"loss {p.loss:.4g}" if p.loss is not None else "")
            bar.refresh()
        else:
            bar.set_description(p.stage)

    try:
        result = design(target, params, out, on_progress=on_progress)
    except Cancelled:
        print("cancelled; run the same command again to resume", file=sys.stderr)
        return EXIT_FAILED
    except KeyboardInterrupt:
        print("\ninterrupted; run the same command again to resume from the checkpoint",
              file=sys.stderr)
        return 130
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_FAILED
    finally:
        if bar is not None:
            bar.close()
    fid = result["fidelity"]
    print(json.dumps({
        "out": str(out), "seconds": result["seconds"]["total"],
        "seconds_per_iteration": result["seconds_per_iteration"],
        "ssim": fid["ssim"], "correlation": fid["correlation"],
        "fraction_in_extent": fid["fraction_in_extent"],
        "jelly_ml": result["jelly"]["volume_ml"], "mold": str(out / "mold.stl"),
    }, indent=2))
    return 0


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    args = build_parser().parse_args(argv)
    if args.command == "design":
        return cmd_design(args)
    if args.command == "serve":
        from worker.service import serve

        serve(args.host, args.port)
        return 0
    if args.command == "worker":
        from worker.service import run_worker

        run_worker(burst=args.burst)
        return 0
    return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
