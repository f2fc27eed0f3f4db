"""The report of benchmarks/bench_tradeoff.py: tradeoff.md (tables, findings) and the Pareto plot
tradeoff_pareto.png (error vs wall time, log-log, labelled points, front drawn)."""

from __future__ import annotations

import os
import textwrap
from pathlib import Path

from bench_tradeoff import pareto_front

COLS = [
    ("variant", "variant"),
    ("particles", "P"),
    ("dt_fraction", "dt / stable"),
    ("dt_s", "dt s"),
    ("mass_scaling", "mass x"),
    ("steps", "steps"),
    ("wall_s", "wall s"),
    ("compile_s", "compile s"),
    ("particle_steps_per_s", "particle-steps/s"),
    ("rel_rms_err", "rel rms err"),
    ("max_rel_err", "max rel err"),
    ("error_vs", "error vs"),
]
STUDIES = [
    ("reference", "Reference and its convergence"),
    ("dt", "Time step and scheme"),
    ("chaos", "Chaos floor: the base run with its initial positions perturbed by 1e-12"),
    ("mass", "Mass scaling (dt = 0.9 of the larger stable step)"),
    ("dtype", "float32 vs float64 (dt = 0.9)"),
    ("combo", "Combinations"),
    ("skin", "Neighbour rebuild policy (skin 0 = rebuild every step; dt of the 0.1 R skin)"),
    ("kelvin", "Number of Kelvin units N (cost only: a different material per N)"),
    ("particles", "Particle count (coarse-graining), against the largest packing"),
    ("linear", "Linear law (spring || dashpot)"),
    ("lattice", "Lattice scene against its closed form"),
]


def atomic_write(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file and a rename (never half a file)."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def _f(x) -> float | None:
    try:
        return float(x)
    except (TypeError, ValueError):
        return None


def _table(rows) -> list[str]:
    out = ["| " + " | ".join(h for _, h in COLS) + " |", "|" + "---|" * len(COLS)]
    for r in rows:
        out.append("| " + " | ".join(str(r.get(k, "")) for k, _ in COLS) + " |")
    notes = [f"- {r['variant']}: {r['note']}" for r in rows if r.get("note")]
    return out + ([""] + notes if notes else [])


def findings(rows) -> list[str]:
    by = {r["variant"]: r for r in rows}
    base = by.get("exponential dt 0.9")
    out = []
    ref2 = by.get("reference, dt/2")
    errs = [
        (float(r["rel_rms_err"]), r["variant"])
        for r in rows
        if r["error_vs"] == "ref" and r["study"] != "reference" and _f(r["rel_rms_err"])
    ]
    if ref2 and errs:
        a = float(ref2["rel_rms_err"])
        (lo, lo_v), (hi, hi_v) = min(errs), max(errs)
        out.append(
            f"- Reference: halving its dt changes J by {a:.3g} (rel rms). The other rows' errors "
            f"against it range from {lo:.3g} ({lo_v}; {lo / a:.2g}x that) to {hi:.3g} ({hi_v}; "
            f"{hi / a:.2g}x)."
        )
    if base:
        bw = float(base["wall_s"])
        for r in rows:
            if r is base or r["study"] in ("reference", "lattice", "particles", "linear"):
                continue
            w = _f(r["wall_s"])
            if w is None:
                continue
            e = r["rel_rms_err"] or "-"
            out.append(
                f"- {r['variant']}: {bw / w:.2f}x the speed of the base (exponential, dt 0.9, "
                f"float64, mass x1, skin 0.1), rel rms error {e} (base {base['rel_rms_err']})."
            )
    return out


def plot(path: Path, rows, info) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pts = [
        r
        for r in rows
        if r["error_vs"] == "ref" and r["study"] not in ("reference",) and _f(r["rel_rms_err"])
    ]
    ref = [r for r in rows if r["variant"] == "reference, dt/2"]
    xy = [(float(r["wall_s"]), float(r["rel_rms_err"])) for r in pts]
    front = pareto_front(xy)
    fig, ax = plt.subplots(figsize=(10, 7))
    colours = {"dt": "C0", "mass": "C1", "dtype": "C2", "combo": "C3", "skin": "C4"}
    for r, (x, y) in zip(pts, xy, strict=True):
        ax.scatter(x, y, color=colours.get(r["study"], "k"), s=25, zorder=3)
        ax.annotate(r["variant"], (x, y), fontsize=7, xytext=(4, 3), textcoords="offset points")
    fx = [xy[i] for i in front]
    ax.plot([p[0] for p in fx], [p[1] for p in fx], "k--", lw=1, label="Pareto front", zorder=2)
    for r in ref:
        ax.axhline(
            float(r["rel_rms_err"]), color="grey", lw=0.8, ls=":", label="reference vs its dt/2"
        )
    for r in rows:
        if r["study"] == "chaos" and _f(r["rel_rms_err"]):
            ax.axhline(
                float(r["rel_rms_err"]),
                color="red",
                lw=0.8,
                ls="-.",
                label="chaos floor (positions x (1 + 1e-12))",
            )
    for s, c in colours.items():
        ax.scatter([], [], color=c, label=s)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("wall time of one forward rollout, s (compile excluded)")
    ax.set_ylabel("rel rms error of J(t) vs the reference")
    ax.set_title(
        f"creep-test scene, {info['n0']} particles, 0.3 s of creep, 300 records: error vs time"
    )
    ax.legend(fontsize=8, loc="best")
    ax.grid(True, which="both", alpha=0.3)
    footer = textwrap.fill(
        f"{info['cmd']}  |  {info['cpu']}, nproc {info['nproc']}, jax {info['jax']}  |  "
        f"load {info['load_start']} -> {info['load_end']}  |  {info['date']}",
        190,
    )
    fig.text(0.01, 0.005, footer, fontsize=6.5, va="bottom")
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=120)
    plt.close(fig)
    os.replace(tmp, path)


def write_report(out: Path, rows, peg, grad_lines, curves, info) -> None:
    md = [
        "# Speed-accuracy trade study (creep-test scene; lattice closed form)",
        "",
        "Produced by `benchmarks/bench_tradeoff.py` (see its docstring for the variants and the "
        "error metrics); plot:",
        "`tradeoff_pareto.png`; data: `tradeoff.csv`, `tradeoff_peg_kelvin.csv`. All numbers "
        "are real measurements of this",
        "run (no illustrative figures) except the linear law's wall time, *projected* from a "
        "short run (marked).",
        "",
        f"- command: `{info['cmd']}` (size `{info['size']}`: {info['n0']}-sphere packing)",
        f"- date: {info['date']}; total wall time {info['total_s'] / 60:.1f} min; load average "
        f"at start {info['load_start']}, at end {info['load_end']}",
        f"- machine: nproc = {info['nproc']}, CPU: {info['cpu']}; jax {info['jax']} (cpu), "
        f"Python {info['python']}; engine: {info['engine']}",
        "- the machine (2 cores) is shared with other jobs: at load 10-20 a wall time is "
        "uncertain by up to ~3x; each rollout is timed once",
        "  (runs under 3 s: median of up to 3), compile apart (`jit(...).lower().compile()`).",
        f"- errors: `rel rms err` = rms(J - J_ref) / rms(J_ref) over all 300 records (t = 1 ms .. "
        f"0.3 s); `max rel err` = max |J - J_ref| / J_ref over t >= {info['t_min']:g} s (2 load "
        "ramps). `error vs`: ref = the converged reference (same packing, float64, exponential, "
        f"mass x1, dt = {info['ref_fraction']} of the stable step); n=... = the largest packing; "
        "closed form = the lattice formula.",
        "",
    ]
    for key, title in STUDIES:
        sel = [r for r in rows if r["study"] == key]
        if not sel:
            continue
        md += [f"## {title}", ""] + _table(sel) + [""]
    if peg:
        md += [
            "## How many Kelvin units the PEG 1500 curve needs (closed-form bulk fit)",
            "",
            "`fitting.bulk.fit_bulk(load_curve('fitting/data/peg1500_purwar1984.csv'), 'auto', "
            "n_max=4)` (the curve is computed from",
            "published six-element parameters, not raw readings); N = 0: the best spring || "
            "dashpot, `fit_linear` in the script.",
            "",
            "| N | model | parameters | rms relative residual | AICc | chosen |",
            "|---:|---|---:|---:|---:|---|",
        ]
        for r in peg:
            md.append(
                f"| {r['n_kelvin']} | {r['model']} | {r['n_params']} | {r['rms_relative']} | "
                f"{r['aicc']} | {r['chosen']} |"
            )
        md.append("")
    md += (
        [
            "## Gradients: checkpointing (memory vs recompute)",
            "",
            "Not re-measured here: the rows of `benchmarks/results/gradient_cost.csv` "
            "(`benchmarks/bench_gradient.py`, 36-sphere",
            "lattice, see `gradient_cost.md` for its command and machine). `x forward` = time over "
            "the forward run; temp = XLA scratch.",
            "",
        ]
        + grad_lines
        + [""]
    )
    md += ["## Findings (computed from the rows above)", ""] + findings(rows) + [""]
    atomic_write(out / "tradeoff.md", "\n".join(md) + "\n")
    plot(out / "tradeoff_pareto.png", rows, info)
