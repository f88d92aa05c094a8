"""Placeholder: this command is being written."""

import typer


def register(app: typer.Typer) -> None:
    """Add this module's commands to the app."""
