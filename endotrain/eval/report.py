"""The evaluation report: the paper's Table 1 (window RPE, coverage, per sequence) and Table 2 (texture and
illumination bins) as Markdown, CSV, JSON and LaTeX (booktabs), per-window errors, and plots.

``report_summary`` turns an ``EvaluationResult`` into plain numbers once; every writer formats that summary.
"""

from __future__ import annotations

import csv
import io
import os
from pathlib import Path
from typing import Any

import numpy as np

from endocal.artifacts import atomic_path, header, write_json
from endocal.errors import EndoError, SettingError
from endocal.plots import pyplot, save_figure
from endotrain.eval import metrics
from endotrain.eval.evaluate import EvaluationResult, MethodResult
from endotrain.eval.plots import write_eval_plots

REPORT_SCHEMA = "endo.eval"
REPORT_SCHEMA_VERSION = 2  # 2: Table 1 averages the sequences' means (the paper's "All (6)")


def _bin_coverage(result: EvaluationResult, score: str, method_ranks: np.ndarray) -> dict[str, float]:
    """Share (%) of the split's candidate windows in the low and the high bin of ``score`` that the method scored
    (``method_ranks``: its windows' global ranks): a method that registers no low-texture window has no error
    there, and this says so."""
    bins = result.bins[score]
    return {label: 100.0 * np.count_nonzero(in_bin(method_ranks)) / bins.count if bins.count else float("nan")
            for label, in_bin in (("low", bins.low), ("high", bins.high))}


def _over_sequences(per_seq: dict[str, dict[str, Any]], members: list[str], key: str) -> dict[str, float | int]:
    """The paper's Table 1 aggregate of ``key`` over ``members``: the mean and (population) std of the sequences'
    own means, ``n`` the sequences with a scored window. The paper's "All (6)" is this: 8.60 +- 16.1 mm for SfM-SIFT
    is (44.56 + 5 x 1.41) / 6 with the std of those six means, which pooled windows cannot give. Every sequence then
    weighs the same, however many windows a method scored on it."""
    means = [per_seq[s][key]["mean"] for s in members if per_seq[s][key]["n"]]
    return metrics.error_summary(np.asarray(means)).to_dict()


def _method_summary(result: EvaluationResult, m: MethodResult) -> dict[str, Any]:
    win = m.windows()
    sc = result.window_scores(m)
    per_seq = {}
    for seq in result.sequences:
        sel = win["sequence"] == seq
        per_seq[seq] = {"trans_mm": metrics.error_summary(win["trans_mm"][sel]).to_dict(),
                        "rot_deg": metrics.error_summary(win["rot_deg"][sel]).to_dict(),
                        "coverage_pct": m.coverage_pct([seq]), "windows": int(sel.sum())}
        if seq in m.scale:
            per_seq[seq]["sim3_scale"] = m.scale[seq]
        if seq in m.runtime_s:
            per_seq[seq]["runtime_s"] = m.runtime_s[seq]
        if seq in m.inputs:
            per_seq[seq]["input"] = m.inputs[seq]
        if seq in m.rollout:
            per_seq[seq]["rollout"] = m.rollout[seq]
    challenge = result.config.challenge
    groups = {}
    if challenge is not None:
        for label, in_group in (("challenge", True), ("others", False)):
            sel = (win["sequence"] == challenge) == in_group
            members = [q for q in result.sequences if (q == challenge) == in_group]
            groups[label] = {"sequences": members, "trans_mm": _over_sequences(per_seq, members, "trans_mm"),
                             "rot_deg": _over_sequences(per_seq, members, "rot_deg"),
                             "coverage_pct": m.coverage_pct(members), "windows": int(sel.sum())}
    bins = {}
    for score in ("texture", "illum"):
        ranks = sc[f"{score}_rank"]
        bins[score] = {"trans_mm": metrics.compare_bins(win["trans_mm"], ranks, result.bins[score]).to_dict(),
                       "rot_deg": metrics.compare_bins(win["rot_deg"], ranks, result.bins[score]).to_dict(),
                       "coverage_pct": _bin_coverage(result, score, ranks)}
    out: dict[str, Any] = {
        "id": m.key, "name": m.name, "kind": m.kind,
        "trans_mm": _over_sequences(per_seq, result.sequences, "trans_mm"),
        "rot_deg": _over_sequences(per_seq, result.sequences, "rot_deg"),
        "windows_trans_mm": metrics.error_summary(win["trans_mm"]).to_dict(),
        "windows_rot_deg": metrics.error_summary(win["rot_deg"]).to_dict(),
        "coverage_pct": m.coverage_pct(), "windows": int(len(win["start"])),
        "per_sequence": per_seq, "bins": bins, "notes": list(m.notes),
    }
    if m.settings:
        out["settings"] = m.settings
    if groups:
        out["breakdown"] = groups
    if m.runtime_s:
        total = sum(m.runtime_s.values())
        out["runtime_s"] = total
        if m.kind in ("policy", "sanity") and total > 0:
            out["windows_per_s"] = len(win["start"]) / total
    if m.confidence:
        dis = np.concatenate([c[0] for c in m.confidence.values()])
        err = np.concatenate([c[1] for c in m.confidence.values()])
        out["confidence"] = {"spearman_disagreement_vs_error": metrics.spearman(dis, err),
                             "frames": int(np.count_nonzero(np.isfinite(dis) & np.isfinite(err)))}
    if m.rollout:
        keys = sorted({k for r in m.rollout.values() for k in r})
        out["rollout"] = {k: float(np.mean([r[k] for r in m.rollout.values() if k in r])) for k in keys}
    return out


def report_summary(result: EvaluationResult) -> dict[str, Any]:
    """All numbers of the report as plain JSON-able values (the content of report.json)."""
    cfg = result.config
    doc = header(REPORT_SCHEMA, REPORT_SCHEMA_VERSION, config={**vars(cfg), **result.sources}, inputs=result.inputs())
    doc.update({
        "dataset": result.dataset, "split": cfg.split, "w": cfg.w, "stride": cfg.stride,
        "sequences": result.sequences,
        "candidate_windows": {s: int(len(v["start"])) for s, v in result.scores.items()},
        "bins": {k: {"low_max": b.low_max, "high_min": b.high_min, "windows": b.count,
                     "definition": "bottom / top 25% of all candidate windows of the split, by rank (ties in "
                                   "sequence and start order)"}
                 for k, b in result.bins.items()},
        "aggregates": {"trans_mm, rot_deg": "mean and std of the per-sequence means over the sequences with a scored "
                                            "window, n of them (the paper's Table 1, All)",
                       "windows_trans_mm, windows_rot_deg": "mean and std over all scored windows, pooled",
                       "coverage_pct": "share of the tracked frames with an estimate, pooled over the frames"},
        "scores": {"texture": "mean Sobel magnitude of the source image I_t (paper eq. 2a) over the FOV pixels "
                              "whose 3x3 neighbourhood is inside it (the rim's edge is not texture)",
                   "illum": "|brightness[t+w] - brightness[t]| (paper eq. 2b)"},
        "methods": [_method_summary(result, m) for m in result.methods],
        "notes": list(result.notes),
    })
    return doc


def plus_minus(s: dict[str, Any], digits: int = 2) -> str:
    """``mean ± std`` of a ``{mean, std, n}`` summary, ``n/a`` when it is empty."""
    if not s["n"]:
        return "n/a"
    return f"{s['mean']:.{digits}f} ± {s['std']:.{digits}f}"


def number(x: float | None, digits: int = 2) -> str:
    """``x`` with ``digits`` decimals, ``n/a`` when it is missing or not finite."""
    return "n/a" if x is None or not np.isfinite(x) else f"{x:.{digits}f}"


def table1_rows(summary: dict[str, Any]) -> tuple[list[str], list[list[str]]]:
    """Table 1: per method translation and rotation (mean ± std of the sequences' means), coverage, the sequences and
    windows scored, and per sequence mean translation / rotation."""
    seqs = summary["sequences"]
    cols = ["Method", "Trans. (mm)", "Rot. (deg)", "Cov. (%)", "Sequences", "Windows"]
    challenge = summary["config"].get("challenge")
    if challenge is not None:
        cols += [f"Challenge {challenge} (mm / deg)", f"Other {len(seqs) - 1} (mm / deg)"]
    cols += [f"{s} (mm / deg)" for s in seqs]
    rows = []
    for m in summary["methods"]:
        row = [m["name"], plus_minus(m["trans_mm"]), plus_minus(m["rot_deg"]), number(m["coverage_pct"], 1),
               f"{m['trans_mm']['n']} of {len(seqs)}", str(m["windows"])]
        groups = [m["breakdown"]["challenge"], m["breakdown"]["others"]] if challenge is not None else []
        for ps in groups + [m["per_sequence"][s] for s in seqs]:
            row.append(f"{number(ps['trans_mm']['mean'])} / {number(ps['rot_deg']['mean'])}")
        rows.append(row)
    return cols, rows


def table2_rows(summary: dict[str, Any]) -> tuple[list[str], list[list[str]]]:
    """Table 2: translation RPE (mm, mean ± std) in the low and high texture / illumination-change bins, |Δ|; a
    method that covers only part of a bin's windows shows that share in brackets."""
    cols = ["Method", "Texture low", "Texture high", "Texture |Δ|", "ΔIllum. low", "ΔIllum. high", "ΔIllum. |Δ|"]
    rows = []
    for m in summary["methods"]:
        row = [m["name"]]
        for score in ("texture", "illum"):
            b = m["bins"][score]["trans_mm"]
            coverage = m["bins"][score].get("coverage_pct", {})
            row += [_with_coverage(plus_minus(b[k]), coverage.get(k)) for k in ("low", "high")] + [number(b["delta"])]
        rows.append(row)
    return cols, rows


def _with_coverage(cell: str, coverage_pct: float | None) -> str:
    if coverage_pct is None or not np.isfinite(coverage_pct) or coverage_pct >= 99.95:
        return cell
    # Whole percent, but never 100 for a bin with a window missing, nor 0 for one with a window scored.
    shown = f"{coverage_pct:.0f}" if 0.5 <= coverage_pct < 99.5 or coverage_pct == 0 else \
        f"{coverage_pct:.1f}" if coverage_pct >= 0.05 else "<0.1"
    return f"{cell} ({shown} % covered)"


def markdown(cols: list[str], rows: list[list[str]]) -> str:
    """A GitHub-flavoured Markdown table."""
    def cell(s: str) -> str:
        return s.replace("|", "\\|")  # a literal | (as in |Δ|) would split the Markdown cell

    lines = ["| " + " | ".join(map(cell, cols)) + " |", "|" + "|".join(["---"] * len(cols)) + "|"]
    lines += ["| " + " | ".join(map(cell, r)) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def latex(cols: list[str], rows: list[list[str]], caption: str, label: str) -> str:
    """A booktabs LaTeX table (``\\usepackage{booktabs}``)."""
    def esc(s: str) -> str:
        s = s.replace("\\", "\\textbackslash{}")
        for a, b in (("&", "\\&"), ("%", "\\%"), ("_", "\\_"), ("#", "\\#")):
            s = s.replace(a, b)
        return s.replace("±", "$\\pm$").replace("|Δ|", "$|\\Delta|$").replace("Δ", "$\\Delta$")

    spec = "l" + "c" * (len(cols) - 1)
    out = ["\\begin{table}[h]", "  \\centering", f"  \\caption{{{esc(caption)}}}", f"  \\label{{{label}}}",
           f"  \\begin{{tabular}}{{{spec}}}", "  \\toprule", "  " + " & ".join(esc(c) for c in cols) + " \\\\",
           "  \\midrule"]
    out += ["  " + " & ".join(esc(c) for c in r) + " \\\\" for r in rows]
    out += ["  \\bottomrule", "  \\end{tabular}", "\\end{table}"]
    return "\n".join(out) + "\n"


def csv_text(cols: list[str], rows: list[list[Any]]) -> str:
    """CSV text (header ``cols``, then ``rows``) with ``\n`` line ends."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(cols)
    writer.writerows(rows)
    return buf.getvalue()


def table1_csv(summary: dict[str, Any]) -> str:
    """Table 1 in long form with plain numbers: one row per method and sequence, "all" for the whole split (the
    sequences' means averaged, as in Table 1) and "all windows" for every scored window pooled."""
    cols = ["id", "method", "sequence", "trans_mm_mean", "trans_mm_std", "rot_deg_mean", "rot_deg_std", "coverage_pct",
            "windows", "sim3_scale", "runtime_s"]
    rows = []
    for m in summary["methods"]:
        rows.append([m["id"], m["name"], "all", m["trans_mm"]["mean"], m["trans_mm"]["std"], m["rot_deg"]["mean"],
                     m["rot_deg"]["std"], m["coverage_pct"], m["windows"], "", m.get("runtime_s", "")])
        rows.append([m["id"], m["name"], "all windows", m["windows_trans_mm"]["mean"], m["windows_trans_mm"]["std"],
                     m["windows_rot_deg"]["mean"], m["windows_rot_deg"]["std"], m["coverage_pct"], m["windows"], "",
                     ""])
        for s, ps in m["per_sequence"].items():
            rows.append([m["id"], m["name"], s, ps["trans_mm"]["mean"], ps["trans_mm"]["std"], ps["rot_deg"]["mean"],
                         ps["rot_deg"]["std"], ps["coverage_pct"], ps["windows"], ps.get("sim3_scale", ""),
                         ps.get("runtime_s", "")])
    return csv_text(cols, rows)


def table2_csv(summary: dict[str, Any]) -> str:
    """Table 2 in long form: method, score, error kind, low/high mean, std, n, coverage (%) of the bin, |delta|."""
    cols = ["method", "score", "error", "low_mean", "low_std", "low_n", "low_coverage_pct", "high_mean", "high_std",
            "high_n", "high_coverage_pct", "delta"]
    rows = []
    for m in summary["methods"]:
        for score, by_err in m["bins"].items():
            coverage = by_err["coverage_pct"]
            for err in ("trans_mm", "rot_deg"):
                b = by_err[err]
                rows.append([m["name"], score, err, b["low"]["mean"], b["low"]["std"], b["low"]["n"], coverage["low"],
                             b["high"]["mean"], b["high"]["std"], b["high"]["n"], coverage["high"], b["delta"]])
    return csv_text(cols, rows)


def windows_csv(result: EvaluationResult) -> str:
    """Every scored window of every method: method, sequence, start, translation (mm), rotation (deg), scores."""
    cols = ["method", "sequence", "start", "trans_mm", "rot_deg", "texture", "illum"]
    rows = []
    for m in result.methods:
        win = m.windows()
        sc = result.window_scores(m)
        for i in range(len(win["start"])):
            rows.append([m.name, win["sequence"][i], int(win["start"][i]), f"{win['trans_mm'][i]:.6g}",
                         f"{win['rot_deg'][i]:.6g}", f"{sc['texture'][i]:.6g}", f"{sc['illum'][i]:.6g}"])
    return csv_text(cols, rows)


def _write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically (the report folder as a whole was checked against --force)."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def plot_errors(result: EvaluationResult, path: Path) -> None:
    """Box plots of translation and rotation RPE per method."""
    plt = pyplot()

    fig, axes = plt.subplots(1, 2, figsize=(11, 0.5 * len(result.methods) + 2.5))
    names = [m.name for m in result.methods]
    for ax, key, unit in ((axes[0], "trans_mm", "translation RPE (mm)"), (axes[1], "rot_deg", "rotation RPE (deg)")):
        data = [m.windows()[key] if len(m.windows()[key]) else np.array([np.nan]) for m in result.methods]
        ax.boxplot(data, orientation="horizontal", showfliers=True, flierprops={"markersize": 2})
        ax.set_yticks(range(1, len(names) + 1), names if ax is axes[0] else [""] * len(names))
        ax.set_xlabel(unit)
        ax.set_xscale("symlog", linthresh=0.1)
        ax.set_xlim(left=0)
    fig.suptitle(f"Window RPE, w = {result.config.w}, split {result.config.split}")
    fig.tight_layout()
    save_figure(fig, path, dpi=110)


def plot_bins(result: EvaluationResult, path: Path) -> None:
    """Translation RPE of each method in the low and high bin of each score (mean ± std bars)."""
    plt = pyplot()

    fig, axes = plt.subplots(1, 2, figsize=(12, 0.45 * len(result.methods) + 2.5), sharey=True)
    y = np.arange(len(result.methods))
    for ax, score, title in ((axes[0], "texture", "texture"), (axes[1], "illum", "illumination change")):
        for offset, which, colour in ((-0.18, "low", "tab:blue"), (0.18, "high", "tab:orange")):
            means, stds = [], []
            for m in result.methods:
                win = m.windows()
                sel = getattr(result.bins[score], which)(result.window_scores(m)[f"{score}_rank"])
                s = metrics.error_summary(win["trans_mm"][sel])
                means.append(s.mean)
                stds.append(s.std)
            ax.barh(y + offset, means, height=0.34, xerr=stds, color=colour, label=f"{which} 25%", alpha=0.8)
        ax.set_yticks(y, [m.name for m in result.methods])
        ax.set_xlabel("translation RPE (mm)")
        ax.set_title(title)
        ax.legend(loc="lower right")
    fig.tight_layout()
    save_figure(fig, path, dpi=110)


def plot_trajectory(result: EvaluationResult, sequence: str, path: Path) -> None:
    """Truth and every method's estimate of one sequence: top view (x-z) and each position axis over frames."""
    plt = pyplot()

    truth = result.truth[sequence][:, :3, 3]
    fig, axes = plt.subplots(1, 4, figsize=(17, 4))
    axes[0].plot(truth[:, 0], truth[:, 2], "k-", lw=2, label="truth")
    for a, axis in enumerate("xyz"):
        axes[a + 1].plot(truth[:, a], "k-", lw=2, label="truth")
        axes[a + 1].set_title(f"{axis} (mm)")
        axes[a + 1].set_xlabel("frame")
    for m in result.methods:
        est = m.trajectory.get(sequence)
        if est is None or not np.isfinite(est[:, 0, 3]).any():
            continue
        p = est[:, :3, 3]
        dots = axes[0].plot(p[:, 0], p[:, 2], ".", ms=3, label=m.name)[0]
        for a in range(3):
            axes[a + 1].plot(p[:, a], ".", ms=3, color=dots.get_color())
        rolled = m.rollout_trajectory.get(sequence)
        if rolled is not None and m.kind == "policy" and np.isfinite(rolled[:, 0, 3]).any():
            r = rolled[:, :3, 3]
            axes[0].plot(r[:, 0], r[:, 2], "--", lw=1, color=dots.get_color(), label=f"{m.name} rollout")
            for a in range(3):
                axes[a + 1].plot(r[:, a], "--", lw=1, color=dots.get_color())
    axes[0].set_xlabel("x (mm)")
    axes[0].set_ylabel("z (mm)")
    axes[0].set_title(f"{sequence}: top view")
    axes[0].axis("equal")
    axes[0].legend(fontsize=7)
    fig.suptitle("Predicted vs true positions (window predictors: pose at t+w from the oracle state at t; "
                 "trajectories: after Sim(3) alignment; dashed: autoregressive rollout)", fontsize=9)
    fig.tight_layout()
    save_figure(fig, path, dpi=110)


def check_output_dir(out: str | os.PathLike, force: bool) -> None:
    """Refuse to write into a folder that already holds a report unless ``force`` (checked before evaluating)."""
    out = Path(out)
    if out.is_file():
        raise EndoError(f"{out} is a file; give a folder for the report")
    if out.exists() and (out / "report.json").exists() and not force:
        raise EndoError(f"{out} already holds a report; pass --force to overwrite it or choose another folder")


def check_report_request(out: str | os.PathLike, force: bool, dataset: str | os.PathLike, split: str,
                         plot_sequence: str | None) -> None:
    """Refuse, before any evaluation, a report folder that would be overwritten without ``force`` or a plotted
    sequence that is not in ``split``."""
    from endocal.dataset.contract import load_manifest
    from endotrain.eval.evaluate import split_shards

    check_output_dir(out, force)
    if plot_sequence is not None:
        sequences = split_shards(load_manifest(dataset), Path(dataset), split)
        if plot_sequence not in sequences:
            raise SettingError("plot_sequence", "plotted sequence", plot_sequence,
                               f"is not in split {split!r}; choose one of {', '.join(sequences)}")


def write_report(result: EvaluationResult, out: str | os.PathLike, force: bool = False,
                 plot_sequence: str | None = None) -> dict[str, Any]:
    """Write every report file under ``out`` and return the summary. Refuses an existing report without force."""
    out = Path(out)
    check_output_dir(out, force)
    seq = plot_sequence or max(result.sequences, key=lambda s: len(result.truth[s]))
    if seq not in result.truth:
        raise SettingError("plot_sequence", "plotted sequence", seq,
                           f"is not in split {result.config.split!r}; choose one of {', '.join(result.sequences)}")
    out.mkdir(parents=True, exist_ok=True)
    summary = report_summary(result)
    write_json(out / "report.json", summary)
    c1, r1 = table1_rows(summary)
    c2, r2 = table2_rows(summary)
    w = result.config.w
    _write_text(out / "table1.md", markdown(c1, r1))
    _write_text(out / "table2.md", markdown(c2, r2))
    _write_text(out / "table1.csv", table1_csv(summary))
    _write_text(out / "table2.csv", table2_csv(summary))
    _write_text(out / "table1.tex", latex(c1, r1, f"Window-based RPE at w={w} on split {result.config.split}: "
                                                  "mean ± std over the sequences' mean translation (mm) and rotation "
                                                  "(deg), pose coverage (%) of all tracked frames.",
                                          "tab:rpe_traj"))
    _write_text(out / "table2.tex", latex(c2, r2, f"Robustness at w={w}: windows globally stratified into low "
                                                  "(bottom 25%) and high (top 25%) bins; translation RPE in mm.",
                                          "tab:robust_all"))
    _write_text(out / "windows.csv", windows_csv(result))
    plot_errors(result, out / "errors_by_method.png")
    plot_bins(result, out / "errors_by_bin.png")
    plot_trajectory(result, seq, out / f"trajectory_{seq}.png")
    write_eval_plots(result, out, seq)
    return summary
