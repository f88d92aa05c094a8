"""``endo view``: a rerun recording of one sequence (video, tracked frustum, estimates, per-frame errors)."""

from __future__ import annotations

from pathlib import Path

import typer

from cli.common import console, handle_errors

EXAMPLE = ("Example: endo view dataset --sequence S04_L_pre --policy run/best.pt --sfm-report report --out "
           "S04_L_pre.rrd")


def register(app: typer.Typer) -> None:
    """Add the ``view`` command to the ``endo`` app."""
    app.command("view", epilog=EXAMPLE)(handle_errors(view))


def view(
    dataset: Path = typer.Argument(..., help="dataset folder made by endo build-dataset (holds manifest.json)"),
    sequence: str = typer.Option(..., "--sequence", help="sequence id to record (any split)"),
    out: Path = typer.Option(..., "--out", help="the .rrd recording to write (open it with `rerun FILE`)"),
    policy: Path | None = typer.Option(None, "--policy", help="policy checkpoint whose windows are shown"),
    sfm_report: Path | None = typer.Option(None, "--sfm-report",
                                           help="endo eval report folder whose sfm/<sequence>/models are shown"),
    trajectories: Path | None = typer.Option(None, "--trajectories",
                                             help="folder of <sequence>.txt (TUM) or <sequence>/sparse/N models"),
    w: int = typer.Option(8, "--w", help="window length in steps (paper: 8)"),
    device: str = typer.Option("auto", "--device", help="where the policy runs: auto, cuda or cpu"),
    force: bool = typer.Option(False, "--force", help="overwrite an existing recording"),
) -> None:
    """Record one sequence for the rerun viewer: its video in the tracked camera's frustum, the true path against
    the policy's and SfM's windows, and every method's per-frame error on one scrubbable timeline (needs
    endo[view])."""
    from endotrain.view import ViewConfig, write_view

    cfg = ViewConfig(sequence=sequence, w=w, policy=None if policy is None else str(policy),
                     sfm_report=None if sfm_report is None else str(sfm_report),
                     trajectories=None if trajectories is None else str(trajectories), device=device)
    path = write_view(dataset, out, cfg, force=force)
    console.print(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB); open it with: rerun {path}")
