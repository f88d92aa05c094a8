"""``endo simulate``: a synthetic tracked-endoscopy session with exact ground truth."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import typer

from cli.common import console, handle_errors, job, single_bar_progress, table

EXAMPLE = "Example: endo simulate --out session --preset fast --seed 0 --preview"


def register(app: typer.Typer) -> None:
    """Add the ``simulate`` command to the ``endo`` app."""
    app.command("simulate", epilog=EXAMPLE)(handle_errors(simulate, interrupted="interrupted; nothing was written to "
                                                                                "--out"))


def simulate(
    out: Path = typer.Option(..., "--out", help="Session folder to create (refused if it exists and is not empty)."),
    preset: str = typer.Option("demo", "--preset", help="Session size: tiny, fast, demo or bench."),
    seed: int = typer.Option(0, "--seed", help="Random seed; the same seed gives the same session on a machine."),
    no_noise: bool = typer.Option(False, "--no-noise", help="No tracker, timestamp or sensor noise (dropouts stay)."),
    preview: bool = typer.Option(False, "--preview", help="Also write preview.png, a contact sheet of frames."),
    force: bool = typer.Option(False, "--force", help="Replace an existing, non-empty --out folder."),
) -> None:
    """Simulate a session: checkerboard calibration video, endoscopy sequences, tracker logs, session.toml, truth."""
    import time

    from endocal.sim.presets import get_preset
    from endocal.sim.session import SESSION_FILES, load_truth, simulate_session
    from endocal.writable import check_out_folder, check_writable

    get_preset(preset)
    check_out_folder(out, force, SESSION_FILES)
    check_writable(out.parent)
    start = time.perf_counter()
    with job("simulating", plain_every=10) as bar:
        toml = simulate_session(out, preset=preset, seed=seed, noise=not no_noise, force=force,
                                progress=single_bar_progress(bar), preview=preview)
    elapsed = time.perf_counter() - start
    _print_truth(load_truth(out), preset, seed)
    console.print(f"wrote {toml} in {elapsed:.1f} s" + (f" (and {Path(out) / 'preview.png'})" if preview else ""))


def _print_truth(truth: dict[str, Any], preset: str, seed: int) -> None:
    import numpy as np

    rows = [(sid, s["specimen"], s["side"], s["phase"], len(s["frame_times_s"]), f"{100 * s['tracked'].mean():.0f}%",
             f"{100 * s['rich_fraction'].mean():.0f}%", "yes" if s.get("challenge") else "")
            for sid, s in truth["sequences"].items()]
    calib = truth["calibration"]
    rows.insert(0, ("calibration", "-", "-", "-", len(calib["frame_times_s"]), f"{100 * calib['tracked'].mean():.0f}%",
                    "-", ""))
    console.print(table(f"endo simulate --preset {preset} --seed {seed}",
                        ["recording", "specimen", "side", "phase", "frames", "tracked", "rich texture",
                         "challenge"], rows))
    camera = truth["camera"]
    console.print(f"camera {camera.model} {camera.width}x{camera.height}, f = {camera.fx:.2f} px; "
                  f"clock offset {1000 * truth['time_offset_s']:+.1f} ms; "
                  f"marker {np.linalg.norm(truth['T_marker_camera'][:3, 3]):.0f} mm from the lens")
