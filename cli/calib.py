"""``endo calib``: intrinsic and hand-eye calibration."""

import typer


def register(app: typer.Typer) -> None:
    """Add the ``calib`` command group to the ``endo`` app."""
    from cli import calib_handeye, calib_intrinsics

    calib = typer.Typer(help="Calibrate the endoscope: intrinsics from a checkerboard, hand-eye and clock offset.",
                        no_args_is_help=True, rich_markup_mode=None)
    calib_intrinsics.register(calib)
    calib_handeye.register(calib)
    app.add_typer(calib, name="calib")
