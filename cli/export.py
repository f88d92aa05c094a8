"""``endo export``: trajectories as TUM / KITTI, a sequence as a COLMAP text model, camera.json as ROS / OpenCV YAML."""

from __future__ import annotations

from pathlib import Path

import typer

from cli import common
from cli.common import console, dataset_argument, handle_errors, job, method_options, table, window_options

TRAJECTORIES_EXAMPLE = "endo export trajectories dataset --out exported --policy run/best.pt --rollout --format kitti"

DATASET = dataset_argument()
METHODS = method_options()
WINDOWS = window_options("export")
RUN = common.evaluation_options()


def register(app: typer.Typer) -> None:
    """Add the ``export`` command group to the ``endo`` app."""
    group = typer.Typer(help="Write endo's poses and calibration in the formats of other tools (evo, COLMAP, ROS, "
                             "OpenCV).", epilog=f"Example: {TRAJECTORIES_EXAMPLE}", no_args_is_help=True,
                        rich_markup_mode=None)
    group.command("trajectories", epilog=f"Example: {TRAJECTORIES_EXAMPLE}")(trajectories_cmd)
    group.command("colmap", epilog="Example: endo export colmap dataset S04_L_pre --out colmap_S04")(colmap_cmd)
    group.command("camera", epilog="Example: endo export camera camera.json --to ros")(camera_cmd)
    app.add_typer(group, name="export")


@handle_errors
def trajectories_cmd(
    dataset: Path = DATASET,
    fmt: list[str] = typer.Option(["tum"], "--format", help="tum | kitti (repeatable)"),
    unit: str = typer.Option("m", "--unit", help="unit of the positions: m (TUM/KITTI's own) | mm"),
    out: Path = typer.Option(..., "--out", help="export folder: <format>/truth|<method>/<kind>/<sequence>.txt"),
    policy: list[Path] = METHODS["policy"],
    baseline: list[str] = METHODS["baseline"],
    trajectories: list[Path] = typer.Option([], "--trajectories", help="folder of external trajectories, as for "
                                                                       "endo eval (repeatable)"),
    split: str = WINDOWS["split"],
    rollout: bool = typer.Option(False, "--rollout", help="also export the policy's autoregressive rollout"),
    w: int = WINDOWS["w"],
    stride: int = WINDOWS["stride"],
    steps: int = WINDOWS["steps"],
    symmetries: str = WINDOWS["symmetries"],
    noise_draws: int = WINDOWS["noise_draws"],
    seed: int = WINDOWS["seed"],
    batch: int = RUN["batch"],
    match: str = RUN["match"],
    mapper: str = RUN["mapper"],
    sfm_size_px: str = RUN["sfm_size"],
    sfm_threads: int = RUN["sfm_threads"],
    challenge: str = RUN["challenge"],
    device: str = RUN["device"],
    force: bool = typer.Option(False, "--force", help="replace an earlier export in --out"),
) -> None:
    """Ground truth and every method's trajectories (oracle windows, rollout, aligned SfM) per sequence.

    export.json lists each file with the evo command that reproduces endo's figure from it (evo_ape on a
    windows file is endo's window RPE) and endo's figures themselves.
    """
    from endocal.writable import check_writable
    from endotrain.eval.export import export_trajectories

    check_writable(out)
    cfg = common.evaluation_config(policy, split=split, w=w, stride=stride, steps=steps,
                                   symmetries=symmetries, noise_draws=noise_draws, seed=seed, batch=batch,
                                   rollout=rollout, match=match, mapper=mapper, sfm_size_px=sfm_size_px,
                                   sfm_threads=sfm_threads, challenge=challenge, device=device)
    with job(f"evaluating split {split}") as bar:
        result = export_trajectories(dataset, out, cfg, formats=fmt, unit=unit, policies=policy,
                                     trajectories=trajectories, baselines=baseline, force=force, progress=bar)
    rows = [(r["format"], r["method"], r["kind"], r["sequence"], r["poses"]) for r in result.files]
    console.print(table(f"exported to {out} ({unit})", ["format", "method", "kind", "sequence", "poses"], rows))
    for note in result.notes:
        console.print(note, style="yellow")
    console.print(f"files and the evo commands that reproduce endo's figures: {result.manifest}")


@handle_errors
def colmap_cmd(
    dataset: Path = DATASET,
    sequence: str = typer.Argument(..., help="sequence id to export"),
    out: Path = typer.Option(..., "--out", help="COLMAP project folder: images/ and sparse/0/"),
    frame: str = typer.Option("anchor", "--frame", help="world frame of the poses: anchor | tracker"),
    unit: str = typer.Option("mm", "--unit", help="unit of the positions: mm | m"),
    force: bool = typer.Option(False, "--force", help="overwrite an existing export in --out"),
) -> None:
    """One sequence's tracked frames as a COLMAP text model (PINHOLE camera, known poses, no points) with the
    undistorted frames as PNG: the start for triangulation, NeRF or Gaussian splatting.
    """
    from endocal.writable import check_writable
    from endotrain.eval.export import export_colmap

    check_writable(out)
    result = export_colmap(dataset, sequence, out, frame=frame, unit=unit, force=force)
    console.print(f"wrote {result.files[-1]['images']} images and sparse/0 (poses in the {frame} frame, {unit}) to "
                  f"{out}")


@handle_errors
def camera_cmd(
    camera: Path = typer.Argument(..., help="camera.json from endo calib intrinsics"),
    to: str = typer.Option(..., "--to", help="ros (camera_info YAML) | opencv (FileStorage YAML)"),
    out: Path = typer.Option(None, "--out", help="output file (default: camera.json's name with .<to>.yaml)"),
    force: bool = typer.Option(False, "--force", help="overwrite an existing file"),
) -> None:
    """A camera.json as a ROS camera_info YAML or an OpenCV FileStorage YAML.
    """
    from endocal.export.camera import export_camera
    from endocal.writable import check_writable

    out = out or camera.with_name(f"{camera.stem}.{to}.yaml")
    common.refuse_existing([out], force, inputs=(camera,))
    check_writable(out.parent)
    path = export_camera(camera, out, to, force=force)
    console.print(f"wrote {path}")
