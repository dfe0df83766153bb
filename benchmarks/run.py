#!/usr/bin/env python
"""Benchmark of the design engine: speed, memory and fidelity per target x preset.

    python benchmarks/run.py [--targets heart,photo] [--presets standard,fine,paper]
                             [--paper-iterations 12] [--verify-rays 256]
                             [--shape hemisphere] [--quick] [--work benchmarks/out]

Each design runs in its own subprocess (this script re-invoked with ``_one``) so that its
peak RSS is its own. The child runs ``design()`` (image to STL files, including the
engine's own verification render), reads its peak RSS, then renders the exported jelly.stl
again with ``--verify-rays`` rays per pixel (seed differs from the engine's) and once more
with its top quantized to 0.1 mm layers, and writes a JSON line of figures.

The ``paper`` preset (Mitsuba differentiable light tracing, 1000 iterations at 256 rays/px)
runs with its iterations capped at ``--paper-iterations``; its full wall time is
extrapolated from the measured seconds per iteration, its fidelity is the capped design's.

Results (small, committed): benchmarks/results/{results.md,results.json,<target>.png}.
Design outputs: the --work folder (git-ignored). --quick writes its results under the
work folder instead, so a smoke test never overwrites the committed figures.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

T_START = time.perf_counter()
ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

TARGETS = {
    "heart": ("examples/heart.png", "line art"),
    "text": ("examples/text.png", "text"),
    "gradient": ("examples/gradient.png", "smooth gradient"),
    "photo": ("examples/photo.png", "photograph"),
}
PRESETS = ("standard", "fine", "paper")
PAPER_FULL_ITERATIONS = 1000
LAYER_MM = 0.1
LINE_ART = ("heart", "text")
# Parameters that shrink every preset to draft size for --quick (a smoke test, not figures).
QUICK = {
    "standard": ("draft", {}),
    "fine": ("draft", dict(render_res=96, heightmap_res=96, mesh_res=128, iterations=60)),
    "paper": ("paper", dict(render_res=48, heightmap_res=48, upsampling_steps=2, spp=4,
                            mesh_res=48, verify_spp=8)),
}
BUDGET_S = 35 * 60  # above this projected total, paper runs on heart and photo only


# --------------------------------------------------------------------------------------
# child: one design
# --------------------------------------------------------------------------------------

def _rss_mb(who: int) -> float:
    kb = resource.getrusage(who).ru_maxrss  # KiB on Linux
    return kb / 1024.0


def run_one(a: argparse.Namespace) -> None:
    import numpy as np
    import trimesh

    from worker.engine import images
    from worker.engine.checks.metrics import fidelity
    from worker.engine.design import design, plan
    from worker.engine.params import DesignParams
    from worker.engine.render.mitsuba_render import render_mesh_caustic

    out = Path(a.out)
    overrides = json.loads(a.overrides)
    params = DesignParams.from_preset(a.base_preset, shape=a.shape, **overrides)
    target = images.load_target(ROOT / TARGETS[a.target][0])
    p = plan(target, params)
    t0 = time.perf_counter()
    result = design(target, params, out)
    t_design = time.perf_counter() - t0
    rss_design = _rss_mb(resource.RUSAGE_SELF)
    outer = time.perf_counter() - T_START  # process start (imports, target) to STL files

    hw = tuple(result["resolutions"]["render"])
    extent = tuple(result["extent_mm"])
    jelly = trimesh.load(out / "jelly.stl", force="mesh")
    v = np.asarray(jelly.vertices, np.float64)
    f = np.asarray(jelly.faces, np.int64)

    def verify(vertices: np.ndarray, seed: int) -> tuple[dict, np.ndarray, float]:
        t = time.perf_counter()
        r = render_mesh_caustic(vertices, f, params.light_height_mm, params.ior, extent, hw,
                                a.verify_rays, seed=seed)
        fid = fidelity(np.asarray(r.image, np.float64), p.target)
        inc = float(r.incident_flux)
        return ({"ssim": round(fid["ssim"], 4), "correlation": round(fid["correlation"], 4),
                 "fraction_in_extent": round(r.flux_in_extent / inc, 4) if inc else 0.0,
                 "fraction_on_plate": round(r.flux_on_plate / inc, 4) if inc else 0.0},
                np.asarray(r.image, np.float32), time.perf_counter() - t)

    fid, img, t_verify = verify(v, seed=params.seed + 1000)
    np.save(out / "bench_caustic.npy", img)
    q = v.copy()
    top = q[:, 2] > 1e-6
    q[top, 2] = np.round(q[top, 2] / LAYER_MM) * LAYER_MM
    fid_q, _, t_verify_q = verify(q, seed=params.seed + 1000)
    moved = float(np.abs(q[:, 2] - v[:, 2]).max())

    row = {
        "target": a.target,
        "preset": a.preset,
        "base_preset": a.base_preset,
        "overrides": overrides,
        "iterations": result["iterations"],
        "image_hw": list(hw),
        "optimizer_spp": result["rays"]["optimizer_spp"],
        "engine_verify_spp": result["rays"]["verify_rays_per_pixel"],
        "wall_s": {"design_total": result["seconds"]["total"], "design_call": round(t_design, 3),
                   "outer": round(outer, 3), **{k: v for k, v in result["seconds"].items()
                                                if k != "total"}},
        "cpu_s": result.get("cpu_seconds", {}),
        "seconds_per_iteration": result["seconds_per_iteration"],
        "peak_rss_mb": round(rss_design, 1),
        "peak_rss_mb_incl_bench_verify": round(_rss_mb(resource.RUSAGE_SELF), 1),
        "verify_rays_per_pixel": a.verify_rays,
        "verify_seconds": round(t_verify, 2),
        "fidelity": fid,
        "fidelity_quantized_0p1mm": {**{k: fid_q[k] for k in ("ssim", "correlation",
                                                               "fraction_in_extent")},
                                     "max_z_change_mm": round(moved, 4),
                                     "seconds": round(t_verify_q, 2)},
        "engine_fidelity": result["fidelity"],
        "optimizer_vs_mesh": result["optimizer_vs_mesh"],
        "variant": result["engine"]["variant"],
        "engine_commit": a.commit,
        "params": result["params"],
        "out_dir": str(out),
    }
    Path(a.result).write_text(json.dumps(row, indent=2))


# --------------------------------------------------------------------------------------
# parent
# --------------------------------------------------------------------------------------

def machine_info() -> dict:
    cpu = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        mem_gb = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    except (ValueError, OSError):
        mem_gb = float("nan")
    return {"cpu": cpu, "cores": os.cpu_count(), "memory_gb": round(mem_gb, 1),
            "python": platform.python_version(), "platform": platform.platform(),
            "date": _dt.datetime.now().astimezone().isoformat(timespec="seconds"),
            "load_avg_at_start": [round(x, 2) for x in os.getloadavg()]}


def engine_commit() -> str:
    """HEAD, with '+dirty' when worker/ differs from it (others edit the tree meanwhile)."""
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT,
                              capture_output=True, text=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "worker"], cwd=ROOT,
                               capture_output=True, text=True).stdout.strip()
        return head + ("+dirty" if dirty else "") if head else "unknown"
    except OSError:
        return "unknown"


def spawn(target: str, preset: str, a: argparse.Namespace, work: Path) -> dict:
    if a.quick:
        base, overrides = QUICK[preset]
        overrides = dict(overrides)
    else:
        base, overrides = preset, {}
    if preset == "paper":
        overrides["iterations"] = a.paper_iterations
    out = work / f"{target}-{preset}"
    out.mkdir(parents=True, exist_ok=True)
    res = out / "bench_row.json"
    res.unlink(missing_ok=True)
    (out / "checkpoint.npz").unlink(missing_ok=True)  # always a fresh design, never resumed
    cmd = [sys.executable, str(Path(__file__).resolve()), "_one", "--target", target,
           "--preset", preset, "--base-preset", base, "--overrides", json.dumps(overrides),
           "--shape", a.shape, "--verify-rays", str(a.verify_rays), "--out", str(out),
           "--result", str(res), "--commit", engine_commit()]
    print(f"  -> {target:8s} {preset:8s} ...", end="", flush=True)
    t = time.perf_counter()
    with open(out / "bench_log.txt", "w") as log:
        proc = subprocess.run(cmd, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)
    wall = time.perf_counter() - t
    if proc.returncode != 0 or not res.is_file():
        tail = (out / "bench_log.txt").read_text()[-2000:]
        print(f" FAILED (rc {proc.returncode}, {wall:.0f} s)\n{tail}")
        return {"target": target, "preset": preset, "error": tail, "rc": proc.returncode}
    row = json.loads(res.read_text())
    row["wall_s"]["subprocess"] = round(wall, 3)
    fq = row["fidelity_quantized_0p1mm"]
    print(f" {row['wall_s']['design_total']:.1f} s design, {row['seconds_per_iteration']:.3f}"
          f" s/it, {row['peak_rss_mb']:.0f} MB, SSIM {row['fidelity']['ssim']:.3f}"
          f" r {row['fidelity']['correlation']:.3f} in-extent"
          f" {row['fidelity']['fraction_in_extent']:.3f} | 0.1 mm: SSIM {fq['ssim']:.3f}"
          f" r {fq['correlation']:.3f}  ({wall:.0f} s with bench renders)", flush=True)
    return row


def paper_full_s(row: dict) -> float:
    """Extrapolated wall time of paper at its full 1000 iterations (same machine)."""
    w = row["wall_s"]
    fixed = w["design_total"] - w["optimize"]  # init, export, engine verify
    return fixed + row["seconds_per_iteration"] * PAPER_FULL_ITERATIONS


def tone(img, size: int):
    import numpy as np
    from PIL import Image

    img = np.nan_to_num(np.asarray(img, np.float64))
    white = float(np.percentile(img, 99.5)) or float(img.max()) or 1.0
    v = np.clip(img / white, 0, 1) ** (1 / 2.2)
    return Image.fromarray((v * 255 + 0.5).astype(np.uint8)).resize((size, size),
                                                                  Image.Resampling.LANCZOS)


def side_by_side(target: str, rows: dict, res_dir: Path, work: Path, size: int = 256) -> Path:
    import numpy as np
    from PIL import Image, ImageDraw

    from worker.engine import images

    tgt = images.load_target(ROOT / TARGETS[target][0])
    panels = [("target", Image.fromarray((np.clip(tgt, 0, 1) * 255 + 0.5).astype(np.uint8))
               .resize((size, size), Image.Resampling.LANCZOS))]
    for preset in PRESETS:
        row = rows.get((target, preset))
        if not row or "error" in row:
            continue
        arr = np.load(Path(row["out_dir"]) / "bench_caustic.npy")
        label = preset if preset != "paper" else f"paper, capped {row['iterations']} it"
        label += f"  SSIM {row['fidelity']['ssim']:.2f} r {row['fidelity']['correlation']:.2f}"
        panels.append((label, tone(arr, size)))
    pad, bar = 6, 18
    w = len(panels) * size + (len(panels) + 1) * pad
    canvas = Image.new("L", (w, size + bar + 2 * pad), 255)
    d = ImageDraw.Draw(canvas)
    for i, (label, im) in enumerate(panels):
        x = pad + i * (size + pad)
        canvas.paste(im.convert("L"), (x, pad + bar))
        d.text((x + 2, pad + 2), label, fill=0)
    path = res_dir / f"{target}.png"
    canvas.save(path, optimize=True)
    return path


def check(name: str, ok: bool, margin: str) -> dict:
    return {"check": name, "pass": bool(ok), "margin": margin}


def evaluate(rows: dict, targets: list[str], presets: list[str], quick: bool) -> list[dict]:
    out: list[dict] = []

    def get(t: str, p: str) -> dict | None:
        r = rows.get((t, p))
        return r if r and "error" not in r else None

    for t in targets:
        s = get(t, "standard")
        if "standard" in presets:
            if s is None:
                out.append(check(f"standard design of {t} ran", False, "failed"))
                continue
            wall = s["wall_s"]["design_total"]
            out.append(check(f"{t}: standard < 60 s wall", wall < 60,
                             f"{wall:.1f} s ({60 - wall:+.1f} s headroom)"))
            pp = get(t, "paper")
            if pp is not None:
                for k in ("ssim", "correlation"):
                    a, b = s["fidelity"][k], pp["fidelity"][k]
                    out.append(check(f"{t}: standard {k} >= paper's (paper capped at "
                                     f"{pp['iterations']} it)", a >= b,
                                     f"{a:.3f} vs {b:.3f} ({a - b:+.3f})"))
                full = paper_full_s(pp)
                ratio = full / wall
                out.append(check(f"{t}: standard >= 10x faster than paper (extrapolated "
                                 f"{PAPER_FULL_ITERATIONS} it)", ratio >= 10,
                                 f"{ratio:.0f}x ({full:.0f} s vs {wall:.1f} s)"))
            if t in LINE_ART:
                a, b = s["fidelity"]["ssim"], s["fidelity"]["correlation"]
                out.append(check(f"{t}: standard SSIM >= 0.6", a >= 0.6,
                                 f"{a:.3f} ({a - 0.6:+.3f})"))
                out.append(check(f"{t}: standard correlation >= 0.9", b >= 0.9,
                                 f"{b:.3f} ({b - 0.9:+.3f})"))
            if t == "photo":
                b = s["fidelity"]["correlation"]
                out.append(check("photo: standard correlation >= 0.8", b >= 0.8,
                                 f"{b:.3f} ({b - 0.8:+.3f})"))
        fn = get(t, "fine")
        if "fine" in presets:
            if fn is None:
                out.append(check(f"fine design of {t} ran", False, "failed"))
            else:
                wall = fn["wall_s"]["design_total"]
                out.append(check(f"{t}: fine < 300 s wall", wall < 300,
                                 f"{wall:.1f} s ({300 - wall:+.1f} s headroom)"))
    if quick:
        for c in out:
            c["check"] += " [--quick: draft-sized, not meaningful]"
    return out


def fmt_table(rows: dict, targets: list[str], presets: list[str], paper_ref: dict) -> str:
    hdr = ("| target | preset | iterations | wall s (design, incl. engine verify) | wall s "
           "(outer: process start to STL) | s / iteration | x faster than paper full | "
           "peak RSS MB | SSIM | corr | light in extent | SSIM 0.1 mm | corr 0.1 mm | "
           "optimizer vs mesh corr |")
    lines = [hdr, "|" + "---|" * 14]
    for t in targets:
        for p in presets:
            r = rows.get((t, p))
            if r is None:
                continue
            if "error" in r:
                lines.append(f"| {t} | {p} | FAILED (rc {r.get('rc')}) |" + " |" * 11)
                continue
            w = r["wall_s"]
            ref = paper_ref.get(t)
            if p == "paper":
                it = f"{r['iterations']} (capped; full {PAPER_FULL_ITERATIONS})"
                wall = f"{w['design_total']:.1f} (capped); {paper_full_s(r):.0f} extrapolated"
                ratio = "1 (reference)"
            else:
                it = str(r["iterations"])
                wall = f"{w['design_total']:.1f}"
                ratio = f"{ref / w['design_total']:.0f}x" if ref else "n/a"
            f, q = r["fidelity"], r["fidelity_quantized_0p1mm"]
            lines.append(
                f"| {t} | {p}{' (capped)' if p == 'paper' else ''} | {it} | {wall} | "
                f"{w['outer']:.1f} | {r['seconds_per_iteration']:.3f} | {ratio} | "
                f"{r['peak_rss_mb']:.0f} | {f['ssim']:.3f} | {f['correlation']:.3f} | "
                f"{f['fraction_in_extent']:.3f} | {q['ssim']:.3f} | {q['correlation']:.3f} | "
                f"{r['optimizer_vs_mesh']['correlation']:.3f} |")
    return "\n".join(lines)


STAGE_COLUMNS = ("start", "init", "optimize", "export", "verify", "verify_printed", "dessert",
                 "tolerance")


def fmt_stage_table(rows: dict, targets: list[str], presets: list[str]) -> str:
    """Each design's stages (design.STAGES): wall s / process CPU s (all threads)."""
    hdr = ("| target | preset | " + " | ".join(STAGE_COLUMNS) + " | design total | "
           "outer (whole process) | peak RSS MB |")
    lines = [hdr, "|" + "---|" * (len(STAGE_COLUMNS) + 5)]
    for t in targets:
        for p in presets:
            r = rows.get((t, p))
            if r is None or "error" in r:
                continue
            w, c = r["wall_s"], r.get("cpu_s", {})
            cells = [f"{w[k]:.2f} / {c[k]:.2f}" if k in w and k in c else
                     (f"{w[k]:.2f}" if k in w else "-") for k in STAGE_COLUMNS]
            lines.append(f"| {t} | {p} | " + " | ".join(cells) +
                         f" | {w['design_total']:.1f} | {w['outer']:.1f} | "
                         f"{r['peak_rss_mb']:.0f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--targets", default=",".join(TARGETS))
    ap.add_argument("--presets", default=",".join(PRESETS))
    ap.add_argument("--paper-iterations", type=int, default=12)
    ap.add_argument("--paper-targets", default="auto",
                    help="targets for paper: 'auto' (all, unless the projected total exceeds "
                    "35 min, then heart and photo), 'all', or a list")
    ap.add_argument("--verify-rays", type=int, default=256)
    ap.add_argument("--shape", default="hemisphere")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--work", default=str(ROOT / "benchmarks" / "out"))
    ap.add_argument("--results", default=None, help="results folder (default "
                    "benchmarks/results; with --quick <work>/results-quick)")
    a = ap.parse_args(argv)
    targets = [t for t in a.targets.split(",") if t]
    presets = [p for p in a.presets.split(",") if p]
    bad = [t for t in targets if t not in TARGETS] + [p for p in presets if p not in PRESETS]
    if bad:
        ap.error(f"unknown target/preset: {', '.join(bad)}")
    if a.quick:
        a.verify_rays = min(a.verify_rays, 16)
        a.paper_iterations = min(a.paper_iterations, 3)
    work = Path(a.work).resolve()
    res_dir = Path(a.results or (work / "results-quick" if a.quick
                                 else ROOT / "benchmarks" / "results")).resolve()
    res_dir.mkdir(parents=True, exist_ok=True)
    info = machine_info()
    print(f"Edible Caustics benchmark{' (--quick smoke test)' if a.quick else ''}: "
          f"{info['cpu']}, {info['cores']} cores, shape {a.shape}, verify {a.verify_rays} rays/px")
    t_all = time.perf_counter()
    rows: dict = {}
    notes: list[str] = []
    for p in ("standard", "fine"):
        if p in presets:
            print(f"{p}:")
            for t in targets:
                rows[(t, p)] = spawn(t, p, a, work)
    if "paper" in presets:
        print(f"paper (iterations capped at {a.paper_iterations}):")
        if a.paper_targets == "auto":
            order = [t for t in ("heart", "photo") if t in targets] + \
                    [t for t in targets if t not in ("heart", "photo")]
        elif a.paper_targets == "all":
            order = list(targets)
        else:
            order = [t for t in a.paper_targets.split(",") if t in targets]
        done_s: list[float] = []
        for i, t in enumerate(order):
            if a.paper_targets == "auto" and done_s and t not in ("heart", "photo"):
                projected = time.perf_counter() - t_all + sum(done_s) / len(done_s) * (
                    len(order) - i)
                if projected > BUDGET_S:
                    skipped = order[i:]
                    notes.append(
                        f"paper ran on {', '.join(order[:i])} only: running it on "
                        f"{', '.join(skipped)} too would have taken the whole benchmark to "
                        f"about {projected / 60:.0f} min (> {BUDGET_S / 60:.0f} min budget).")
                    print("  " + notes[-1])
                    break
            t1 = time.perf_counter()
            rows[(t, "paper")] = spawn(t, "paper", a, work)
            done_s.append(time.perf_counter() - t1)

    paper_ref = {t: paper_full_s(r) for (t, p), r in rows.items()
                 if p == "paper" and "error" not in r}
    if paper_ref:  # one machine-wide reference for targets where paper did not run
        mean_ref = sum(paper_ref.values()) / len(paper_ref)
        for t in targets:
            if t not in paper_ref:
                paper_ref[t] = mean_ref
                if "standard" in presets or "fine" in presets:
                    notes.append(f"{t}: speed ratio against the mean paper extrapolation "
                                 f"({mean_ref:.0f} s) of the targets where paper ran.")

    print("\nSpeed against paper (extrapolated to its full "
          f"{PAPER_FULL_ITERATIONS} iterations, same machine, same run):")
    for (t, p), r in rows.items():
        if "error" in r:
            continue
        if p == "paper":
            print(f"  {t:8s} paper: {r['seconds_per_iteration']:.2f} s/it measured over "
                  f"{r['iterations']} capped iterations -> {paper_full_s(r):.0f} s "
                  f"({paper_full_s(r) / 3600:.2f} h) for {PAPER_FULL_ITERATIONS}; fidelity at "
                  f"the cap: SSIM {r['fidelity']['ssim']:.3f} r {r['fidelity']['correlation']:.3f}")
        elif t in paper_ref:
            ref = paper_ref[t]
            w = r["wall_s"]["design_total"]
            pp_it = rows.get((t, "paper"), {}).get("seconds_per_iteration",
                                                   ref / PAPER_FULL_ITERATIONS)
            print(f"  {t:8s} {p:8s}: {w:.1f} s wall = {ref / w:.0f}x faster than paper; "
                  f"{r['seconds_per_iteration']:.3f} s/it = "
                  f"{pp_it / r['seconds_per_iteration']:.0f}x"
                  f" faster per iteration; outer {r['wall_s']['outer']:.1f} s = "
                  f"{ref / r['wall_s']['outer']:.0f}x")

    checks = evaluate(rows, targets, presets, a.quick)
    print("\nChecks:")
    for c in checks:
        print(f"  {'PASS' if c['pass'] else 'FAIL'}  {c['check']}: {c['margin']}")

    pngs = [side_by_side(t, rows, res_dir, work) for t in targets]
    variant = next((r["variant"] for r in rows.values() if "variant" in r), "unknown")
    total = time.perf_counter() - t_all
    info["mitsuba_variant"] = variant
    info["benchmark_wall_s"] = round(total, 1)
    table = fmt_table(rows, targets, presets, paper_ref)
    md = [
        "# Benchmark" + (" (--quick smoke test: draft-sized, figures not meaningful)"
                         if a.quick else ""),
        "",
        "`" + " ".join(["python benchmarks/run.py", *sys.argv[1:]]) + "`",
        "",
        f"- machine: {info['cpu']}, {info['cores']} cores, {info['memory_gb']} GB RAM, "
        f"{info['platform']}, Python {info['python']}",
        f"- Mitsuba variant: `{variant}`",
        f"- date: {info['date']}; load average at start {info['load_avg_at_start']}; whole "
        f"benchmark {total / 60:.1f} min",
        f"- shape: {a.shape}; each design in its own subprocess (peak RSS is the child's "
        "`RUSAGE_SELF` high-water mark right after `design()` returns)",
        f"- fidelity: a separate Mitsuba render of the exported `jelly.stl` (read back with "
        f"trimesh) at {a.verify_rays} rays per pixel at the preset's render resolution, "
        "against the target, both scaled to unit mean (`worker.engine.checks.metrics.fidelity`); "
        "'light in extent' = flux_in_extent / incident_flux",
        f"- '0.1 mm': the same render of the jelly with the z of every vertex above the base "
        f"rounded to a multiple of {LAYER_MM} mm (FDM layer height)",
        "- wall s (design) = `result.json` seconds.total: image to STL files including the "
        "engine's own verification render; outer = the child process from start (imports, "
        "loading the target) to the STL files",
        f"- **paper is capped**: {a.paper_iterations} of its {PAPER_FULL_ITERATIONS} "
        "iterations (the coarse-to-fine schedule is spread over the capped count). Its "
        "fidelity is that of the capped design, not of the full method; its full wall time "
        f"is extrapolated as (total - optimize) + s/iteration x {PAPER_FULL_ITERATIONS}",
        "- 'optimizer vs mesh corr': correlation of the optimizer's own final image with the "
        "engine's verification render of the mesh (from result.json)",
        "",
        table,
        "",
        "## Stage times",
        "",
        "wall s / process CPU s (user + system, all threads) of each stage "
        "(`result.json` seconds and cpu_seconds); on a shared machine the wall times grow "
        "with the load, the CPU times much less. Peak RSS as above.",
        "",
        fmt_stage_table(rows, targets, presets),
        "",
        "## Checks",
        "",
        *[f"- **{'PASS' if c['pass'] else 'FAIL'}** {c['check']}: {c['margin']}" for c in checks],
        "",
    ]
    if notes:
        md += ["## Notes", "", *[f"- {n}" for n in notes], ""]
    md += ["## Images", "",
           "Target | standard | fine | paper (capped), tone-mapped verification renders:", "",
           *[f"![{p.stem}]({p.name})" for p in pngs], ""]
    (res_dir / "results.md").write_text("\n".join(md))
    (res_dir / "results.json").write_text(json.dumps({
        "machine": info, "args": vars(a), "notes": notes, "checks": checks,
        "paper_full_extrapolated_s": paper_ref,
        "rows": [r for r in rows.values()]}, indent=2))
    print(f"\n{table}\n\n{fmt_stage_table(rows, targets, presets)}\n\n"
          f"wrote {res_dir}/results.md, results.json, "
          f"{', '.join(p.name for p in pngs)} in {total / 60:.1f} min")
    # A FAIL of a target is a finding, not a broken run: exit 1 only when a design crashed.
    return 1 if any("error" in r for r in rows.values()) else 0


def child_main(argv: list[str]) -> None:
    ap = argparse.ArgumentParser()
    for k in ("target", "preset", "base-preset", "overrides", "shape", "out", "result",
              "commit"):
        ap.add_argument(f"--{k}", required=True)
    ap.add_argument("--verify-rays", type=int, required=True)
    run_one(ap.parse_args(argv))


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "_one":
        child_main(sys.argv[2:])
    else:
        sys.exit(main())
