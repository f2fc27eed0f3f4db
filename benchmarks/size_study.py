"""Size study of a DEM fit's sample: the geometry factor of every packing (issue 15).

Where the correspondence principle holds (quasi-static, small strain, one law shape for every
contact: docs/fitting.md), a packing's fitted contact law is the bulk law divided by the
packing's geometry factor alpha_eff (m, bulk / contact compliance): every k and c moves by
that one factor, the time constants not at all. So the packing-to-packing spread of every
fitted normal parameter *is* the spread of alpha_eff, and its mean over packings moves with
the sample size as the fitted law does. Each value here is one equilibrium solve
(`fitting.dem.geometry_factor`), no simulation: the study costs one packing build and one
solve (with its compile) per (size, seed).

    python benchmarks/size_study.py --sizes 120 250 500 1000 --seeds 0 1 2 3 4 5 \
        --out benchmarks/results/size_study

Writes OUT.csv (one row per packing) and OUT.md (command, machine, load, the table per size:
mean, relative std (ddof = 1), min, max of alpha_eff, the change of the mean from the previous
size, and the seconds per packing; and the contact law each packing's alpha_eff gives,
``fitting.dem.contact_from_bulk(bulk fit, alpha_eff)``, averaged per size: what the fit returns
to the ramp's first-order shift, docs/fitting.md). The scene is the fit config's (default
configs/fit_dem_peg1500_qs.toml: its scene and fit.scene_set, the data's compression test).
``--report``: rewrite OUT.md from OUT.csv (keeping OUT.md's command, date and machine lines),
no packing built; ``--append``: add this run's rows (and header lines) to OUT's.
"""

from __future__ import annotations

import argparse
import csv
import datetime
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))


def factor_of(raw, sets, t, d, guess, ratio, n: int, seed: int) -> dict:
    """One packing: build it (the fit's scene at n particles, packing.seed = seed) and solve
    its geometry factor."""
    from fitting import dem

    t0 = time.perf_counter()
    over = sets + [f"packing.n_particles={n}", f"packing.seed={seed}"]
    prob = dem.make_problem(raw, t, d, guess, ratio, overrides=over)
    t1 = time.perf_counter()
    g = dem.geometry_factor(prob)
    t2 = time.perf_counter()
    return {
        "n_particles": int(prob.setup.sim.scene.n),
        "seed": seed,
        "geometry_factor_m": g,
        "build_s": round(t1 - t0, 2),
        "solve_s": round(t2 - t1, 2),
    }


def table(rows: list[dict]) -> list[dict]:
    """Per size: seeds, mean, relative std (ddof = 1), min, max of alpha_eff; the relative
    change of the mean from the previous (smaller) size; mean seconds per packing."""
    out, prev = [], None
    for n in sorted({r["n_particles"] for r in rows}):
        g = np.array([r["geometry_factor_m"] for r in rows if r["n_particles"] == n])
        sec = [r["build_s"] + r["solve_s"] for r in rows if r["n_particles"] == n]
        mean = float(g.mean())
        out.append(
            {
                "n_particles": n,
                "seeds": int(g.size),
                "mean_m": mean,
                "spread": float(g.std(ddof=1) / mean) if g.size > 1 else float("nan"),
                "min_m": float(g.min()),
                "max_m": float(g.max()),
                "change": float("nan") if prev is None else (mean - prev) / prev,
                "seconds": float(np.mean(sec)),
            }
        )
        prev = mean
    return out


def law_table(rows: list[dict], bulk) -> list[str]:
    """Markdown rows: per size, the mean over seeds of the law contact_from_bulk(bulk, alpha)."""
    from fitting import dem

    out = [
        "| N | k_maxwell (N/m) | c_maxwell (N s/m) | k_kelvin (N/m) | c_kelvin (N s/m) |",
        "|---:|---:|---:|---:|---:|",
    ]
    for n in sorted({r["n_particles"] for r in rows}):
        laws = [
            dem.law_dict(dem.contact_from_bulk(bulk, r["geometry_factor_m"]))
            for r in rows
            if r["n_particles"] == n
        ]
        mean = {k: np.mean([law[k] for law in laws], axis=0) for k in laws[0]}
        kk = ", ".join(f"{x:.4g}" for x in mean["k_kelvin"])
        ck = ", ".join(f"{x:.4g}" for x in mean["c_kelvin"])
        out.append(f"| {n} | {mean['k_maxwell']:.4g} | {mean['c_maxwell']:.4g} | {kk} | {ck} |")
    return out


def header(cmd: str, info: dict, load: tuple, start: str) -> list[str]:
    return [
        f"- command: `{cmd}`",
        f"- date: {start}; load average at start {load[0]}, at end {load[1]}",
        f"- machine: nproc = {info['nproc']}, CPU: {info['cpu']}; jax {info['jax']} "
        f"({info['backend']}), Python {info['python']}",
    ]


def write_md(path: Path, head: list[str], rows, config, bulk) -> None:
    lines = [
        "# Size study: the geometry factor of the fit's packings",
        "",
        "Produced by `benchmarks/size_study.py` (see its docstring: under the correspondence",
        "principle every fitted k and c of a packing is the bulk law / alpha_eff, so the spread",
        "and the size trend of alpha_eff are those of the fitted normal law). Real measurements.",
        "",
        *head,
        f"- scene: {config} (its scene and fit.scene_set; compression)",
        "",
        "| N | seeds | mean alpha_eff (m) | spread (rel. std) | min (m) | max (m) "
        "| mean vs previous N | s per packing |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in table(rows):
        change = "" if np.isnan(r["change"]) else f"{100 * r['change']:+.1f} %"
        lines.append(
            f"| {r['n_particles']} | {r['seeds']} | {r['mean_m']:.4e} | "
            f"{100 * r['spread']:.1f} % | {r['min_m']:.4e} | {r['max_m']:.4e} | {change} | "
            f"{r['seconds']:.0f} |"
        )
    lines += [
        "",
        "The contact law per size (mean over the seeds; every k and c has alpha's spread):",
    ]
    lines += ["", *law_table(rows, bulk)]
    path.write_text("\n".join(lines) + "\n")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="configs/fit_dem_peg1500_qs.toml")
    ap.add_argument("--sizes", type=int, nargs="+", default=[120, 250, 500, 1000])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4, 5])
    ap.add_argument("--out", default="benchmarks/results/size_study")
    ap.add_argument("--set", nargs="*", default=[], help="more scene overrides (key=value)")
    ap.add_argument("--report", action="store_true", help="rewrite OUT.md from OUT.csv")
    ap.add_argument("--append", action="store_true", help="add to OUT.csv's rows (and header)")
    args = ap.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", True)
    from machine import loadavg, machine_info

    from dem_jax.config import load_toml
    from fitting import dem
    from fitting.bulk import fit_bulk
    from fitting.data import load_curve
    from fitting.modes import data_path

    start = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    load0 = loadavg()
    cfg_path = Path(args.config)
    f = load_toml(cfg_path)["fit"]
    raw = load_toml(cfg_path.parent / f["scene"])
    curve = load_curve(data_path(f["data"], cfg_path.parent))
    sets = [s for s in f["scene_set"] if not s.startswith("packing.n_particles")]
    sets += ["load.mode=compression"] + args.set
    ramp = next((float(s.split("=")[1]) for s in sets if s.startswith("load.ramp=")), 0.0)
    keep = curve.time >= 2 * ramp
    bulk = fit_bulk(
        (curve.time[keep], curve.compliance[keep]), f["n_kelvin"], starts=16
    )  # as fit_dem
    guess = dem.contact_from_bulk(bulk, 2e-3)  # any law: alpha_eff does not depend on it
    ratio = f.get("shear_ratio", 0.5) or None
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    md = out.with_suffix(".md")
    keep = ("- command:", "- date:", "- machine:")
    old_rows, old_head = [], []
    if args.report or args.append:  # the measured rows, their runs' own header lines
        with out.with_suffix(".csv").open() as fh:
            old_rows = [
                {k: (int(v) if k in ("n_particles", "seed") else float(v)) for k, v in r.items()}
                for r in csv.DictReader(fh)
            ]
        text = md.read_text() if md.exists() else ""
        old_head = [ln for ln in text.splitlines() if ln.startswith(keep)]
    if args.report:
        write_md(md, old_head, old_rows, cfg_path, bulk)
        print(md.read_text())
        return 0
    rows = list(old_rows)
    for n in args.sizes:
        for s in args.seeds:
            rows.append(factor_of(raw, sets, curve.time, curve.compliance, guess, ratio, n, s))
            print(json.dumps(rows[-1]), flush=True)
            with (out.with_suffix(".csv")).open("w", newline="") as fh:  # after every packing
                w = csv.DictWriter(fh, fieldnames=list(rows[0]))
                w.writeheader()
                w.writerows(rows)
    cmd = "python benchmarks/size_study.py " + " ".join(sys.argv[1:] if argv is None else argv)
    head = old_head + header(cmd, machine_info(), (load0, loadavg()), start)
    write_md(md, head, rows, cfg_path, bulk)
    print(md.read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
