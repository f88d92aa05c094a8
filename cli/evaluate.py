"""``endo eval``: score a policy, external trajectories, the SfM baseline and the sanity rows on a dataset split."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import typer

from cli.common import (
    console,
    dataset_argument,
    evaluation_config,
    evaluation_options,
    handle_errors,
    job,
    method_options,
    table,
    window_options,
)

EXAMPLE = "Example: endo eval dataset --policy run/best.pt --baseline sfm-sift --split test --out report"

DATASET = dataset_argument()
METHODS = method_options()
WINDOWS = window_options("evaluate")
RUN = evaluation_options()


def register(app: typer.Typer) -> None:
    """Add this module's commands to the ``endo`` app."""
    app.command("eval", epilog=EXAMPLE)(eval_command)


@handle_errors
def eval_command(
    dataset: Path = DATASET,
    out: Path = typer.Option(..., "--out", help="report folder (tables .md/.csv/.json/.tex, plots, windows.csv)"),
    policy: list[Path] = METHODS["policy"],
    baseline: list[str] = METHODS["baseline"],
    trajectories: list[Path] = typer.Option([], "--trajectories",
                                            help="folder of <sequence>.txt (TUM, metres) or <sequence>/sparse/N (COLMAP"
                                                 "/GLOMAP) trajectories; repeatable, one method per folder"),
    split: str = WINDOWS["split"],
    w: int = WINDOWS["w"],
    stride: int = WINDOWS["stride"],
    steps: int = WINDOWS["steps"],
    symmetries: str = WINDOWS["symmetries"],
    noise_draws: int = WINDOWS["noise_draws"],
    seed: int = WINDOWS["seed"],
    batch: int = RUN["batch"],
    rollout: bool = typer.Option(False, "--rollout", help="also run autoregressive rollouts (ATE, drift)"),
    match: str = RUN["match"],
    mapper: str = RUN["mapper"],
    sfm_size_px: str = RUN["sfm_size"],
    sfm_threads: int = RUN["sfm_threads"],
    plot_sequence: str = typer.Option(None, help="sequence whose trajectory is plotted (default: the longest)"),
    challenge: str = RUN["challenge"],
    device: str = RUN["device"],
    force: bool = typer.Option(False, "--force", help="replace --out when it holds an earlier report: the "
                               "whole folder, with anything else in it"),
) -> None:
    """Evaluate methods with the paper's window RPE (oracle state), coverage and texture/illumination bins."""
    from endotrain.eval.evaluate import evaluate
    from endotrain.eval.report import write_report

    cfg = evaluation_config(policy, split=split, w=w, stride=stride, steps=steps, symmetries=symmetries,
                            noise_draws=noise_draws, seed=seed, batch=batch, rollout=rollout, match=match,
                            mapper=mapper, sfm_size_px=sfm_size_px, sfm_threads=sfm_threads, challenge=challenge,
                            device=device)
    _check_out(out, force, dataset, split, plot_sequence)
    from endocal.writable import replacing_folder

    # The report (and SfM's models) go into a hidden folder that replaces --out only when all of it is written.
    with replacing_folder(out, force, ("report.json",)) as part:
        with job(f"evaluating split {split}") as bar:
            result = evaluate(dataset, cfg, policies=policy, trajectories=trajectories, baselines=baseline,
                              workdir=part, progress=bar)
        summary = write_report(result, part, plot_sequence=plot_sequence)
    _print_tables(summary, w, split, len(result.sequences))
    _print_notes(summary)
    console.print(f"report written to {out}")


def _check_out(out: Path, force: bool, dataset: Path, split: str, plot_sequence: str | None) -> None:
    """Before any work: the report folder may be written (empty or new, or ``--force``; a writable folder) and the
    plotted sequence is in the split."""
    from endocal.writable import check_out_folder, check_writable
    from endotrain.eval.report import check_report_request

    check_out_folder(out, force, ("report.json",))
    check_report_request(out, force, dataset, split, plot_sequence)
    check_writable(out)


def _print_tables(summary: dict[str, Any], w: int, split: str, n_sequences: int) -> None:
    from endotrain.eval.report import number, plus_minus

    rows = [(m["name"], plus_minus(m["trans_mm"], 3), plus_minus(m["rot_deg"], 3), number(m["coverage_pct"], 1),
             f"{m['trans_mm']['n']} of {n_sequences}", m["windows"])
            for m in summary["methods"]]
    console.print(table(f"Window RPE, w={w}, split {split}: mean ± std of the sequences' means",
                        ["method", "trans (mm)", "rot (deg)", "coverage %", "sequences", "windows"], rows))
    seq_rows = [(m["name"], seq, number(ps["trans_mm"]["mean"], 3), number(ps["rot_deg"]["mean"], 3),
                 number(ps["coverage_pct"], 1), ps["windows"])
                for m in summary["methods"] for seq, ps in m["per_sequence"].items()]
    console.print(table("Per sequence (mean)", ["method", "sequence", "trans (mm)", "rot (deg)", "coverage %",
                                                "windows"], seq_rows))
    rows2 = []
    for m in summary["methods"]:
        t, i = m["bins"]["texture"]["trans_mm"], m["bins"]["illum"]["trans_mm"]
        rows2.append((m["name"], number(t["low"]["mean"], 3), number(t["high"]["mean"], 3), number(t["delta"], 3),
                      number(i["low"]["mean"], 3), number(i["high"]["mean"], 3), number(i["delta"], 3)))
    console.print(table("Translation RPE (mm) by bin (bottom / top 25% of all windows)",
                        ["method", "tex low", "tex high", "|Δ|", "illum low", "illum high", "|Δ|"], rows2))


def _print_notes(summary: dict[str, Any]) -> None:
    """Each method's extra figures, then its notes and the report's in yellow (as plain text: no markup)."""
    extra, notes = [], []
    for m in summary["methods"]:
        if "confidence" in m and m["kind"] == "policy":
            extra.append(f"{m['name']}: Spearman(window disagreement, error) = "
                         f"{m['confidence']['spearman_disagreement_vs_error']:.3f} over {m['confidence']['frames']} "
                         "frames")
        if m.get("rollout") and "ate_se3_mm" in m["rollout"]:
            r = {k: m["rollout"].get(k, float("nan")) for k in ("ate_sim3_mm", "ate_se3_mm", "drift_per_100mm")}
            extra.append(f"{m['name']} rollout: ATE Sim(3) {r['ate_sim3_mm']:.3f} mm, SE(3) {r['ate_se3_mm']:.3f} mm, "
                         f"drift {r['drift_per_100mm']:.2f} mm per 100 mm")
        if m["kind"] in ("trajectory", "sfm"):
            scales = [ps["sim3_scale"] for ps in m["per_sequence"].values() if "sim3_scale" in ps]
            if scales:
                extra.append(f"{m['name']}: Sim(3) scale per sequence " + ", ".join(f"{s:.4g}" for s in scales))
        if "runtime_s" in m and m["kind"] == "sfm":
            inputs = sorted({ps["input"] for ps in m["per_sequence"].values() if "input" in ps})
            extra.append(f"{m['name']}: {m['runtime_s']:.1f} s in all, "
                         f"{m['runtime_s'] / max(len(m['per_sequence']), 1):.1f} s per sequence, on the "
                         + "; ".join(inputs))
        notes += [f"{m['name']}: {n}" for n in m["notes"]]
    for line in extra:
        console.print(line)
    for line in notes + summary["notes"]:
        console.print(line, style="yellow")
