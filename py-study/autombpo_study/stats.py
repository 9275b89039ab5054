"""The protocols' pre-registered statistics, exactly as frozen: docs/study/PROTOCOL.md ("Metrics",
"Tests and decision rule": final-epoch return, mean over epochs, success = final >= -300;
Welch's t-test on the pooled arm's per-seed means, two-sided and one-sided "below", the paired
t-test by seed and Mann-Whitney U as checks) and docs/study/PROTOCOL-2.md ("Tests and decision
rule": the paired t-test of argmax - sample on per-seed means, with its 95 % t interval and the
Wilcoxon signed-rank test as its check) and docs/study/PROTOCOL-3.md ("Tests and decision rule":
the same paired test with its 97.5 % interval too, Holm's correction over a family of two, and
McNemar's test of success on paired seeds).
"""

from __future__ import annotations

import math

import numpy as np
from scipy import stats

from .results import finite

SUCCESS = -300.0


def describe(runs: dict[int, list[float]], seeds: list[int]) -> dict:
    """One arm's runs on `seeds`: final-epoch mean, std and 95 % t half-width, mean over epochs,
    success rate and each seed's final; failed (non-finite) and missing seeds by name."""
    done = {s: r for s, r in runs.items() if s in seeds and r and finite(r)}
    failed = sorted(s for s, r in runs.items() if s in seeds and not (r and finite(r)))
    finals = np.array([done[s][-1] for s in sorted(done)], dtype=float)
    aucs = np.array([float(np.mean(done[s])) for s in sorted(done)], dtype=float)
    n = len(finals)
    out = {"n": n, "missing": sorted(set(seeds) - set(done) - set(failed)), "failed": failed}
    if n == 0:
        return out
    std = float(finals.std(ddof=1)) if n > 1 else 0.0
    half = float(stats.t.ppf(0.975, n - 1) * std / math.sqrt(n)) if n > 1 else float("nan")
    out.update(
        final_mean=float(finals.mean()),
        final_std=std,
        final_ci95=half,
        auc_mean=float(aucs.mean()),
        success_rate=float(np.mean(finals >= SUCCESS)),
        finals={str(s): done[s][-1] for s in sorted(done)},
    )
    return out


def per_seed(arms: dict, names: list[str], seeds: list[int]) -> dict[int, float]:
    """For each seed every named arm ran, the mean of their final returns."""
    out = {}
    for s in seeds:
        values = [arms[a][s][-1] for a in names if s in arms.get(a, {}) and finite(arms[a][s])]
        if len(values) == len(names):
            out[s] = float(np.mean(values))
    return out


def seed_means(values: dict[str, dict[int, float]], names: list[str], seeds: list[int]) -> dict[int, float]:
    """For each seed all named arms have, the mean of their values (per_seed for any value)."""
    return {s: float(np.mean([values[a][s] for a in names]))
            for s in seeds if all(s in values.get(a, {}) for a in names)}


def pooled_row(arms: dict, names: list[str], seeds: list[int]) -> dict:
    """The named arms' runs on `seeds` described together, and their per-seed means (a seed
    counts where every named arm ran it)."""
    flat = [arms[a][s] for a in names for s in seeds if s in arms.get(a, {}) and arms[a][s] and finite(arms[a][s])]
    finals_all = np.array([r[-1] for r in flat], dtype=float)
    means = per_seed(arms, names, seeds)
    n = len(finals_all)
    std = float(finals_all.std(ddof=1)) if n > 1 else 0.0
    return {
        "n": n,
        "n_seeds": len(means),
        "final_mean": float(finals_all.mean()) if n else None,
        "final_std": std,
        "final_ci95": float(stats.t.ppf(0.975, n - 1) * std / math.sqrt(n)) if n > 1 else None,
        "auc_mean": float(np.mean([np.mean(r) for r in flat])) if n else None,
        "success_rate": float(np.mean(finals_all >= SUCCESS)) if n else None,
        "arms": names,
        "per_seed_means": {str(s): v for s, v in means.items()},
    }


def tests(a: dict[int, float], b: dict[int, float]) -> dict:
    """Welch (two-sided, and one-sided for a < b), paired t by seed, Mann-Whitney U."""
    xa, xb = np.array(list(a.values())), np.array(list(b.values()))
    if len(xa) < 2 or len(xb) < 2:
        return {"n": [len(xa), len(xb)]}
    welch = stats.ttest_ind(xa, xb, equal_var=False)
    below = stats.ttest_ind(xa, xb, equal_var=False, alternative="less")
    common = sorted(set(a) & set(b))
    paired = stats.ttest_rel([a[s] for s in common], [b[s] for s in common]) if len(common) > 1 else None
    mw = stats.mannwhitneyu(xa, xb, alternative="two-sided")
    return {
        "n": [len(xa), len(xb)],
        "mean_difference": float(xa.mean() - xb.mean()),
        "welch_t": float(welch.statistic),
        "welch_p": float(welch.pvalue),
        "welch_p_below": float(below.pvalue),
        "paired_n": len(common),
        "paired_p": float(paired.pvalue) if paired is not None else None,
        "mann_whitney_p": float(mw.pvalue),
    }


def paired(a: dict[int, float], b: dict[int, float]) -> dict:
    """a − b on the seeds both have: the mean difference with its 95 % t interval, the paired
    t-test and the Wilcoxon signed-rank test (two-sided)."""
    common = sorted(set(a) & set(b))
    d = np.array([a[s] - b[s] for s in common], dtype=float)
    out = {"n": len(common)}
    if len(d) == 0:
        return out
    out["mean_difference"] = float(d.mean())
    # Equal differences (none at all, when the arms are the same) leave both tests undefined.
    if len(d) < 2 or np.ptp(d) == 0:
        return out | {"ci95": None, "paired_t": None, "paired_p": None, "wilcoxon_p": None}
    half = stats.t.ppf(0.975, len(d) - 1) * d.std(ddof=1) / math.sqrt(len(d))
    t = stats.ttest_rel([a[s] for s in common], [b[s] for s in common])
    return out | {
        "ci95": [float(d.mean() - half), float(d.mean() + half)],
        "paired_t": float(t.statistic),
        "paired_p": float(t.pvalue),
        "wilcoxon_p": float(stats.wilcoxon(d).pvalue),
    }


def t_interval(differences, level: float) -> list[float] | None:
    """The two-sided `level` t interval of the mean of paired differences (None below two, or
    when every difference is the same and the interval is a point without a spread)."""
    d = np.asarray(differences, dtype=float)
    if len(d) < 2 or np.ptp(d) == 0:
        return None
    half = stats.t.ppf(0.5 + level / 2, len(d) - 1) * d.std(ddof=1) / math.sqrt(len(d))
    return [float(d.mean() - half), float(d.mean() + half)]


def holm(pvalues: dict[str, float | None], alpha: float = 0.05) -> dict[str, dict]:
    """Holm's step-down correction over a family: the smallest p is compared with alpha / m, the
    next with alpha / (m - 1), ..., stopping at the first that fails; each test's adjusted p
    (the running maximum of (m - i) p_(i), capped at 1) is below alpha exactly where it is
    rejected. An undefined p (a test that could not be made) is never rejected and still counts
    in m, so it does not loosen the others' thresholds."""
    m = len(pvalues)
    order = sorted(pvalues, key=lambda k: (pvalues[k] is None, pvalues[k] if pvalues[k] is not None else 0.0))
    out, running, stopped = {}, 0.0, False
    for i, key in enumerate(order):
        p = pvalues[key]
        threshold = alpha / (m - i)
        if p is None:
            out[key] = {"threshold": threshold, "adjusted_p": None, "rejected": False}
            stopped = True
            continue
        running = max(running, min(1.0, (m - i) * p))
        rejected = not stopped and p < threshold
        stopped = stopped or not rejected
        out[key] = {"threshold": threshold, "adjusted_p": running, "rejected": rejected}
    return {k: out[k] for k in pvalues}


def mcnemar(a: dict[int, bool], b: dict[int, bool]) -> dict:
    """McNemar's exact test of two paired binary outcomes on the seeds both have: the two-sided
    binomial test of the discordant pairs (a only against b only); p 1 without a discordant pair."""
    common = sorted(set(a) & set(b))
    only_a = sum(bool(a[s]) and not b[s] for s in common)
    only_b = sum(bool(b[s]) and not a[s] for s in common)
    p = float(stats.binomtest(only_a, only_a + only_b, 0.5).pvalue) if only_a + only_b else 1.0
    return {"n": len(common), "only_x": only_a, "only_y": only_b, "p": p}


def clean(value):
    """A summary for JSON: a statistic that is undefined or infinite on constant values (a
    t-test's NaN or ±inf) is null, not an invalid NaN."""
    if isinstance(value, dict):
        return {k: clean(v) for k, v in value.items()}
    if isinstance(value, list):
        return [clean(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def fmt(x, digits=1) -> str:
    return "—" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}f}"
