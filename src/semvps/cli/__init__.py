"""Command line: thin typer wrappers over the stage functions, one module a concern.

* :mod:`.common`: the consoles, the one-line user errors, the options several commands share
* :mod:`.localization`: ``demo``, ``localize``, ``localize-batch``
* :mod:`.models`: ``render``, ``inspect``, ``synth``
* :mod:`.evaluation`: ``evaluate``, ``calibrate``
* :mod:`.serving`: ``serve``
* :mod:`.db`: ``build``, ``db info``, ``db verify``, ``db update``
* ``track`` and ``update-model``: their wrappers live beside their engines
  (:mod:`semvps.track.cli`, :mod:`semvps.update.cli`)

Every user-facing error is one line ``error: ...`` and exit code 2.  This module makes the
typer ``app`` (the ``semvps`` entry point, ``semvps.cli:app``) and registers the commands in
the order ``semvps --help`` lists them; the command modules do not import it.
"""

from __future__ import annotations

import typer

from .common import SEARCH_UNITS, UserError, cli_words, console, fail, load_scene, out_console, progress_bar, user_errors
from .db import build, db_app, db_info_cmd, db_progress_bar, db_update_cmd, db_verify_cmd, tiles_progress_bar
from .evaluation import calibrate, evaluate
from .localization import demo, localize, localize_batch, save_depth
from .models import inspect, render, synth
from .serving import serve

__all__ = [
    "SEARCH_UNITS", "UserError", "app", "build", "calibrate", "cli_words", "console", "db_app", "db_info_cmd", "db_progress_bar",
    "db_update_cmd", "db_verify_cmd", "demo", "evaluate", "fail", "inspect", "load_scene", "localize", "localize_batch", "main",
    "out_console", "progress_bar", "render", "save_depth", "serve", "synth", "tiles_progress_bar", "user_errors",
]

#: Plain click help (rich_markup_mode None): it wraps every option's name and help at the
#: terminal's width (80 columns included) where rich's panels cut them with an ellipsis.
app = typer.Typer(add_completion=False, no_args_is_help=True, rich_markup_mode=None,
                  help="semvps: semantic visual positioning against labelled 3D city models.")

app.command()(demo)
app.command()(render)
app.command()(localize)
app.command("localize-batch")(localize_batch)
app.command()(inspect)
app.command()(synth)
app.command()(evaluate)
app.command()(calibrate)
app.command()(serve)
app.command()(build)
app.add_typer(db_app, name="db")


def _register_engine_commands() -> None:
    """Commands whose typer wrappers live beside their engine packages (thin, like the rest)."""
    from ..track.cli import track_command

    app.command("track")(track_command)
    try:
        from ..update.cli import update_model_command
    except ImportError:  # pragma: no cover - the update package is optional while it is being written
        return
    app.command("update-model")(update_model_command)


_register_engine_commands()


def main() -> None:  # pragma: no cover
    app()
