"""Fig. 8, Table II, the clearing table and the paper's qualitative findings, beside the paper's values.

|G*| of one detected object in one observation is the number of its planned grasps of a flavour that pass
the feasibility test (velvet.experiments.feasibility). The mixed set is the lowest-energy half of the
pinch set plus the lowest-energy half of the envelope set (NOTES.md: "mixed = half each"); its |G*| is
counted from the same per-grasp outcomes, so it costs no extra motion planning.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Sequence

import numpy as np

__all__ = ["PAPER_TABLE_II", "PAPER_CLEARING", "STUDY_FLAVOURS", "table_ii", "qualitative_checks",
           "table_ii_markdown", "figure_8", "clearing_summary", "report_markdown", "SIGNIFICANCE_LEVEL"]

#: Flavours of Table II (columns).
STUDY_FLAVOURS = ("pinch", "envelope", "mixed")
#: Table II of the paper (NOTES.md): {objects in the scene: {flavour: (mean, std)}} of |G*| per object.
PAPER_TABLE_II = {
    5: {"pinch": (7.5, 12.3), "envelope": (1.3, 3.4), "mixed": (3.3, 8.0)},
    4: {"pinch": (4.7, 6.2), "envelope": (1.4, 3.2), "mixed": (2.1, 3.5)},
    3: {"pinch": (5.1, 8.9), "envelope": (1.5, 2.5), "mixed": (2.1, 4.2)},
    2: {"pinch": (8.4, 9.3), "envelope": (4.0, 5.7), "mixed": (4.6, 8.0)},
}
#: The paper's clutter clearing with pull-in (Sec. IV-C): 5 of 5 objects in 6 attempts, one drop.
PAPER_CLEARING = {"objects": 5, "retrieved": 5, "attempts": 6, "drops": 1}
#: "Significantly better" is a one-sided Mann-Whitney U test at this level.
SIGNIFICANCE_LEVEL = 0.05


def _stats(values: Sequence[float]) -> dict:
    values = [float(v) for v in values]
    if not values:
        return {"n": 0, "mean": None, "std": None, "median": None}
    return {"n": len(values), "mean": float(np.mean(values)), "std": float(np.std(values)),
            "median": float(np.median(values))}


def table_ii(rows: Sequence[dict]) -> dict:
    """Rows (one per observation x detected object: subset, n_objects, object, feasible {flavour: n}) ->
    {"by_objects": {n: {flavour: stats}}, "isolated": {flavour: stats}, "cluttered": {flavour: stats},
    "per_object_isolated": {object: {flavour: [|G*|...]}}}."""
    by_objects: dict[int, dict] = {}
    for n in sorted({r["n_objects"] for r in rows}, reverse=True):
        of_n = [r for r in rows if r["n_objects"] == n]
        by_objects[n] = {f: _stats([r["feasible"][f] for r in of_n]) for f in STUDY_FLAVOURS}
    isolated = [r for r in rows if r["subset"] == "S_I"]
    cluttered = [r for r in rows if r["subset"] == "S_C"]
    per_object: dict[str, dict] = {}
    for r in isolated:
        entry = per_object.setdefault(r["object"], {f: [] for f in STUDY_FLAVOURS})
        for f in STUDY_FLAVOURS:
            entry[f].append(int(r["feasible"][f]))
    return {"by_objects": by_objects, "isolated": {f: _stats([r["feasible"][f] for r in isolated])
                                                   for f in STUDY_FLAVOURS},
            "cluttered": {f: _stats([r["feasible"][f] for r in cluttered]) for f in STUDY_FLAVOURS},
            "per_object_isolated": per_object}


def _one_sided_greater(a: Sequence[float], b: Sequence[float]) -> float | None:
    """p of a Mann-Whitney U test that ``a`` tends to be greater than ``b`` (None: too few values)."""
    if len(a) < 2 or len(b) < 2:
        return None
    from scipy.stats import mannwhitneyu

    if np.ptp(np.concatenate([a, b])) == 0:
        return 1.0  # all equal: not greater
    return float(mannwhitneyu(a, b, alternative="greater").pvalue)


def qualitative_checks(rows: Sequence[dict]) -> dict:
    """The paper's findings, each {"holds": bool | None (not decidable on this data), "evidence": ...}."""
    def values(subset, flavour, n=None):
        return [float(r["feasible"][flavour]) for r in rows
                if (subset is None or r["subset"] == subset) and (n is None or r["n_objects"] == n)]

    checks = {}
    for subset, label in (("S_I", "isolation"), ("S_C", "clutter")):
        pinch, envelope = values(subset, "pinch"), values(subset, "envelope")
        holds = None if not pinch else bool(np.mean(pinch) > np.mean(envelope))
        checks[f"pinch_more_feasible_than_envelope_in_{label}"] = {
            "holds": holds, "evidence": {"pinch_mean": _stats(pinch)["mean"], "envelope_mean": _stats(envelope)["mean"],
                                         "n": len(pinch), "p_pinch_greater": _one_sided_greater(pinch, envelope)}}
    counts = sorted({r["n_objects"] for r in rows})
    env_by_n = {n: _stats(values(None, "envelope", n))["mean"] for n in counts}
    pin_by_n = {n: _stats(values(None, "pinch", n))["mean"] for n in counts}
    # "difficulty grows with clutter": envelope |G*| falls as objects are added; Spearman's rho over all rows
    holds = None
    rho = None
    if len(counts) >= 2:
        from scipy.stats import spearmanr

        n_values = [r["n_objects"] for r in rows]
        env_values = [r["feasible"]["envelope"] for r in rows]
        if np.ptp(env_values) > 0:
            rho = float(spearmanr(n_values, env_values).statistic)
            holds = bool(rho < 0 and env_by_n[counts[0]] > env_by_n[counts[-1]])
        else:
            holds = False
    checks["envelope_difficulty_grows_with_clutter"] = {
        "holds": holds, "evidence": {"envelope_mean_by_objects": env_by_n, "pinch_mean_by_objects": pin_by_n,
                                     "spearman_rho_objects_vs_envelope": rho}}
    mixed, envelope = values(None, "mixed"), values(None, "envelope")
    p = _one_sided_greater(mixed, envelope)
    checks["mixed_not_significantly_better_than_envelope"] = {
        "holds": None if p is None else bool(p >= SIGNIFICANCE_LEVEL),
        "evidence": {"mixed_mean": _stats(mixed)["mean"], "envelope_mean": _stats(envelope)["mean"],
                     "p_mixed_greater_mann_whitney": p, "level": SIGNIFICANCE_LEVEL, "n": len(mixed)}}
    return checks


def _fmt(stats: dict | None) -> str:
    if not stats or stats.get("mean") is None:
        return "-"
    return f"{stats['mean']:.1f} ± {stats['std']:.1f} (n={stats['n']})"


def table_ii_markdown(table: dict) -> str:
    lines = ["| objects in scene | " + " | ".join(f"{f} (ours)" for f in STUDY_FLAVOURS) + " | "
             + " | ".join(f"{f} (paper)" for f in STUDY_FLAVOURS) + " |",
             "|---|" + "---|" * (2 * len(STUDY_FLAVOURS))]
    for n in sorted(set(table["by_objects"]) | set(PAPER_TABLE_II), reverse=True):
        ours = table["by_objects"].get(n, {})
        paper = PAPER_TABLE_II.get(n)
        paper_cells = [f"{paper[f][0]} ± {paper[f][1]}" if paper else "-" for f in STUDY_FLAVOURS]
        lines.append(f"| {n}{' (S^I)' if n == 1 else ''} | " + " | ".join(_fmt(ours.get(f)) for f in STUDY_FLAVOURS)
                     + " | " + " | ".join(paper_cells) + " |")
    return "\n".join(lines) + "\n"


def figure_8(table: dict, path: Path) -> Path:
    """Box plot of |G*| per object by flavour in the isolated scenes (the paper's Fig. 8), PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    per_object = table["per_object_isolated"]
    names = sorted(per_object)
    colours = {"pinch": "#4c72b0", "envelope": "#dd8452", "mixed": "#55a868"}
    fig, ax = plt.subplots(figsize=(max(4.0, 1.6 * len(names) + 1.5), 3.6), dpi=120)
    width = 0.25
    for k, flavour in enumerate(STUDY_FLAVOURS):
        data = [per_object[n][flavour] for n in names]
        positions = [i + (k - 1) * width for i in range(len(names))]
        if data:
            parts = ax.boxplot(data, positions=positions, widths=width * 0.9, patch_artist=True,
                               medianprops={"color": "black"})
            for box in parts["boxes"]:
                box.set_facecolor(colours[flavour])
        ax.plot([], [], "s", color=colours[flavour], label=flavour)
    ax.set_xticks(range(len(names)), names)
    ax.set_ylabel("feasible grasps |G*| per observation")
    ax.set_title("Feasible grasps in isolated scenes (S^I), cf. paper Fig. 8")
    ax.legend(loc="upper right", fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def clearing_summary(runs: Sequence[dict]) -> dict:
    """{"pull_in" | "no_pull_in": {tables, objects, retrieved, attempts, drops, attempts_per_object}}."""
    out = {}
    for mode, flag in (("pull_in", True), ("no_pull_in", False)):
        of_mode = [r for r in runs if r["pull_in"] == flag]
        objects = sum(len(r["objects"]) for r in of_mode)
        retrieved = sum(r["retrieved"] for r in of_mode)
        attempts = sum(r["attempts"] for r in of_mode)
        out[mode] = {"tables": len(of_mode), "objects": objects, "retrieved": retrieved, "attempts": attempts,
                     "drops": sum(r["drops"] for r in of_mode),
                     "attempts_per_retrieved": attempts / retrieved if retrieved else None,
                     "retrieved_fraction": retrieved / objects if objects else None}
    return out


def report_markdown(*, table: dict, checks: dict, clearing: dict | None, clearing_note: str | None,
                    detection: dict, figure: str, size: str) -> str:
    def verdict(check: dict) -> str:
        return {True: "holds", False: "does NOT hold", None: "not decidable on this data"}[check["holds"]]

    lines = [f"# velvet reproduce: {size}", "", f"![Fig. 8]({figure})", "",
             "## Table II: feasible grasps per detected object (mean ± std)", "", table_ii_markdown(table),
             "## Recognition (feasibility is tested on detected objects only)", "",
             f"- observations: {detection['observations']}, object instances we have models of: "
             f"{detection['instances']}, detected: {detection['detected']}, false detections: "
             f"{detection['false']}", "", "## The paper's qualitative findings", ""]
    for name, check in checks.items():
        evidence = ", ".join(f"{k}={_short(v)}" for k, v in check["evidence"].items())
        lines.append(f"- {name.replace('_', ' ')}: **{verdict(check)}** ({evidence})")
    lines += ["", "## Clutter clearing (pinch set)", ""]
    if clearing is None:
        lines.append(f"not available: {clearing_note}")
    else:
        lines.append("| mode | tables | objects | retrieved | attempts | drops |")
        lines.append("|---|---|---|---|---|---|")
        for mode, s in clearing.items():
            lines.append(f"| {mode} | {s['tables']} | {s['objects']} | {s['retrieved']} | {s['attempts']} | "
                         f"{s['drops']} |")
        p = PAPER_CLEARING
        lines.append(f"| paper, pull-in | 1 | {p['objects']} | {p['retrieved']} | {p['attempts']} | {p['drops']} |")
    return "\n".join(lines) + "\n"


def _short(value) -> str:
    if isinstance(value, float):
        return "nan" if math.isnan(value) else f"{value:.3g}"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k}: {_short(v)}" for k, v in value.items()) + "}"
    return str(value)
