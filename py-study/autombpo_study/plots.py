"""The study's figures, each written as NAME.svg and NAME.png (matplotlib, Agg): final returns
per run, learning curves (rliable's IQM with its bootstrap band, Agarwal et al., NeurIPS 2021),
probability of improvement, performance profiles, the controllers' schedules and protocol 2's
paired differences. The SVG is byte-stable (fixed hash salt, no date), so a regenerated figure
of unchanged results leaves git clean.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from . import robust  # noqa: E402
from .stats import SUCCESS  # noqa: E402

# Text stays text in the SVG (searchable, smaller); the salt keeps its ids the same run to run.
plt.rcParams.update({"svg.fonttype": "none", "svg.hashsalt": "autombpo-study", "font.size": 9, "axes.grid": True, "grid.color": "#ddd"})
PALETTE = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2", "#17becf",
           "#7f7f7f", "#bcbd22", "#393b79", "#637939"]


def save(fig, out: Path, name: str) -> list[Path]:
    paths = [out / f"{name}.svg", out / f"{name}.png"]
    fig.savefig(paths[0], metadata={"Date": None})
    fig.savefig(paths[1], dpi=100, metadata={"Software": None})
    plt.close(fig)
    return paths


def finals(rows: list[dict], out: Path, name: str = "finals") -> list[Path]:
    """One row an arm: each run's final return (a dot, jittered), the mean and its 95 % t
    interval (the protocol's), and rliable's IQM (a diamond). Rows: label, values, mean, ci95, iqm."""
    fig, ax = plt.subplots(figsize=(9, 0.32 * len(rows) + 1.2))
    rng = np.random.default_rng(0)
    for i, row in enumerate(rows):
        y = len(rows) - 1 - i
        color = PALETTE[i % len(PALETTE)]
        v = np.asarray(row["values"], dtype=float)
        ax.scatter(v, y + rng.uniform(-0.22, 0.22, len(v)), s=7, color=color, alpha=0.5, linewidths=0)
        if row.get("mean") is not None:
            half = row.get("ci95") or 0.0
            ax.errorbar(row["mean"], y, xerr=half, fmt="|", color="black", markersize=12, capsize=0, lw=1.5)
        if row.get("iqm") is not None:
            ax.plot(row["iqm"], y, "D", color="black", markersize=4, fillstyle="none")
    ax.axvline(SUCCESS, color="#2ca02c", ls="--", lw=1)
    ax.set_yticks(range(len(rows)), [f"{r['label']} (n {len(r['values'])})" for r in reversed(rows)])
    ax.set_xlabel(f"final-epoch evaluation return (dashed: success threshold {SUCCESS:g})")
    ax.set_title("Final-epoch return per run (dot), mean and 95 % interval (bar), IQM (diamond)")
    fig.tight_layout()
    return save(fig, out, name)


def _drawable(panels: list[tuple[str, list[dict]]]) -> list[tuple[str, list[dict]]]:
    """The panels and lines that have runs: a horizon or an arm without runs yet (a protocol in
    progress) has no line to draw."""
    panels = [(title, [line for line in lines if len(line["runs" if "runs" in line else "values"])])
              for title, lines in panels]
    return [(title, lines) for title, lines in panels if lines]


def curves(panels: list[tuple[str, list[dict]]], out: Path, name: str = "curves") -> list[Path]:
    """Evaluation return per epoch, a panel per horizon: for a line with `band`, rliable's IQM
    over its runs and the IQM's 95 % bootstrap band; otherwise the IQM alone (thin), the runs
    themselves where an arm has at most 8. Lines: label, runs (a runs x epochs matrix), band."""
    panels = _drawable(panels)
    if not panels:
        return []
    fig, axes = plt.subplots(1, len(panels), figsize=(6 * len(panels), 4.2), squeeze=False)
    for ax, (title, lines) in zip(axes[0], panels):
        for i, line in enumerate(lines):
            runs, color = line["runs"], PALETTE[i % len(PALETTE)]
            epochs = np.arange(1, runs.shape[1] + 1)
            label = f"{line['label']} ({len(runs)})"
            if len(runs) <= 8:
                ax.plot(epochs, runs.T, color=color, lw=0.8, alpha=0.7)
                ax.plot([], [], color=color, label=label)
            elif line.get("band"):
                iqm, band = robust.iqm_curve(runs)
                ax.plot(epochs, iqm, color=color, lw=2, label=label)
                ax.fill_between(epochs, band[0], band[1], color=color, alpha=0.18, lw=0)
            else:
                iqm = robust.iqm_points(runs)
                ax.plot(epochs, iqm, color=color, lw=1, ls=line.get("ls", ":"), label=label)
        ax.set_title(title)
        ax.set_xlabel("epoch")
        ax.set_ylabel("evaluation return (IQM over runs)")
        ax.legend(fontsize=7, loc="lower right")
    fig.suptitle("Learning curves: IQM of the runs' evaluation returns, 95 % stratified bootstrap band")
    fig.tight_layout()
    return save(fig, out, name)


def improvement(pairs: list[dict], out: Path, name: str = "improvement") -> list[Path]:
    """rliable's probability of improvement of X over Y with its 95 % interval, a row a pair."""
    pairs = [p for p in pairs if "probability" in p]
    fig, ax = plt.subplots(figsize=(7, 0.4 * len(pairs) + 1.2))
    for i, p in enumerate(pairs):
        y = len(pairs) - 1 - i
        lo, hi = p["ci95"]
        ax.plot([lo, hi], [y, y], color=PALETTE[i % len(PALETTE)], lw=6, alpha=0.5, solid_capstyle="butt")
        ax.plot(p["probability"], y, "|", color="black", markersize=14, mew=2)
    ax.axvline(0.5, color="black", ls="--", lw=1)
    ax.set_xlim(0, 1)
    ax.set_yticks(range(len(pairs)), [f"P({p['x']} > {p['y']})" for p in reversed(pairs)])
    ax.set_xlabel("probability that a run of X ends above a run of Y (95 % stratified bootstrap interval)")
    ax.set_title("Probability of improvement (rliable)")
    fig.tight_layout()
    return save(fig, out, name)


def profiles(panels: list[tuple[str, list[dict]]], out: Path, name: str = "profiles") -> list[Path]:
    """rliable's performance profiles of final returns: the share of runs above tau, with its
    95 % band. Lines: label, values."""
    panels = _drawable(panels)
    if not panels:
        return []
    fig, axes = plt.subplots(1, len(panels), figsize=(6 * len(panels), 4.2), squeeze=False)
    for ax, (title, lines) in zip(axes[0], panels):
        every = np.concatenate([np.asarray(line["values"], dtype=float) for line in lines])
        taus = np.linspace(every.min() - 1.0, every.max() + 1.0, 81)
        for i, line in enumerate(lines):
            color = PALETTE[i % len(PALETTE)]
            share, band = robust.profile(line["values"], taus)
            ax.plot(taus, share, color=color, lw=1.5, label=f"{line['label']} ({len(line['values'])})")
            ax.fill_between(taus, band[0], band[1], color=color, alpha=0.15, lw=0)
        ax.axvline(SUCCESS, color="#2ca02c", ls="--", lw=1)
        ax.set_title(title)
        ax.set_xlabel("final-epoch return τ (dashed: success threshold)")
        ax.set_ylabel("share of runs with final return > τ")
        ax.legend(fontsize=7, loc="lower left")
    fig.suptitle("Performance profiles (rliable score distributions), 95 % stratified bootstrap band")
    fig.tight_layout()
    return save(fig, out, name)


def schedules(sched: dict, out: Path, name: str = "schedules") -> list[Path]:
    """The share of runs training the model at each hyper-step, per controller arm, with the
    fixed arms' shares as dashed lines."""
    arms = [(n, d) for n, d in sched.items() if "n" in d and not n.startswith("long-")]
    fig, ax = plt.subplots(figsize=(9, 3.8))
    for fixed, dash in (("mbpo", (6, 3)), ("best-fixed", (2, 2))):
        ax.axhline(sched[fixed]["model_trained_share"], color="black", dashes=dash, lw=1, label=f"{fixed} (fixed)")
    for i, (arm, d) in enumerate(arms):
        share = d["model_trained_share"]
        ax.plot(range(len(share)), share, color=PALETTE[i % len(PALETTE)], lw=1.5, label=f"{arm} (n {d['n']})")
    per_epoch = next((d["hyper_steps_per_epoch"] for _, d in arms), 8)
    steps = max((len(d["model_trained_share"]) for _, d in arms), default=1)
    ax.set_xticks(range(0, steps, per_epoch))
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel(f"hyper-step ({per_epoch} an epoch)")
    ax.set_ylabel("share of runs that train the model")
    ax.set_title("Share of runs that train the model, per hyper-step (evaluation runs)")
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
    fig.tight_layout()
    return save(fig, out, name)


def paired(rows: list[dict], out: Path, name: str = "paired",
           xlabel: str = "argmax − sample, final-epoch return of the same evaluation seed",
           title: str = "argmax − sample by seed (dot), mean and 95 % t interval (bar)", unit: str = "") -> list[Path]:
    """Per-seed differences a row a comparison (a dot a seed), with the mean difference and its
    95 % t interval (the protocol's paired test). Rows: label, differences, mean, ci95; the
    defaults name protocol 2's comparison, `unit` follows each row's n."""
    fig, ax = plt.subplots(figsize=(10, 0.45 * len(rows) + 1.3))
    rng = np.random.default_rng(0)
    for i, row in enumerate(rows):
        y = len(rows) - 1 - i
        d = np.asarray(row["differences"], dtype=float)
        ax.scatter(d, y + rng.uniform(-0.2, 0.2, len(d)), s=10, color=PALETTE[i % len(PALETTE)], alpha=0.6,
                   linewidths=0)
        if row.get("ci95"):
            lo, hi = row["ci95"]
            ax.plot([lo, hi], [y, y], color="black", lw=2)
        if row.get("mean") is not None:
            ax.plot(row["mean"], y, "|", color="black", markersize=14, mew=2)
    ax.axvline(0, color="black", ls="--", lw=1)
    ax.set_yticks(range(len(rows)), [f"{r['label']} (n {len(r['differences'])}{unit})" for r in reversed(rows)])
    ax.set_xlabel(xlabel)
    ax.set_title(title)
    fig.tight_layout()
    return save(fig, out, name)
