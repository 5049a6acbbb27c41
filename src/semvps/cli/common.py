"""What the commands of the CLI share: the two consoles (stderr for messages and progress,
stdout for results), the one-line user error (``error: ...``, exit code 2) with library
keywords turned into the flags as typed, the parsing of comma-separated numbers and angles,
the scene / prior position / preset / class set options, and the search progress bar."""

from __future__ import annotations

import math
import re
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

console = Console(stderr=True)
out_console = Console()


class UserError(Exception):
    """A bad input, reported as one line ``error: ...`` and exit code 2 (:func:`user_errors`)."""


#: Help of --terrain (the commands that load a model file).
_TERRAIN_HELP = "GeoTIFF DTM (any CRS) as the model's ground, instead of the TIN guessed from the building bases"
#: Help of --cache-dir; db.store.DEFAULT_CACHE_DIR_BYTES (8 GiB) bounds the folder
_CACHE_DIR_HELP = "with --db: keep a disk copy of the DB objects read, at most 8 GiB (a rerun reads them from disk, not the store)"


#: The library names its parameters; the CLI names its flags (as typed).
_FLAG_WORDS = (
    ("pass crs='EPSG:...'", "pass --crs EPSG:N"), ("crs='local'", "--crs local"), ("(pass crs= to override)", "(pass --crs to override)"),
    ("Prior.accuracy_m", "--prior-accuracy-m"), ("Prior.yaw_accuracy_deg", "--prior-yaw-accuracy-deg"),
    ("Prior.yaw_deg", "--prior-yaw-deg"), ("Prior.pitch_deg", "--prior-pitch-deg"), ("Prior.roll_deg", "--prior-roll-deg"),
)


#: ``name='value'`` (a library keyword in a message) -> ``--name value`` (the flag as typed).
_KEYWORD_RX = re.compile(r"\b([a-z][a-z0-9_]*)='([^']*)'")


def cli_words(msg: str) -> str:
    for lib, flag in _FLAG_WORDS:
        msg = msg.replace(lib, flag)
    return _KEYWORD_RX.sub(lambda m: f"--{m.group(1).replace('_', '-')} {m.group(2)}", msg)


def fail(msg: str) -> None:
    console.print(f"[bold red]error:[/] {cli_words(msg)}", highlight=False, soft_wrap=True)
    raise typer.Exit(2)


@contextmanager
def user_errors():
    """Turn the project's input errors into a one-line message and exit code 2."""
    try:
        yield
    except typer.Exit:
        raise
    except (UserError, ValueError, FileNotFoundError, KeyError, OSError) as e:
        msg = str(e) if not isinstance(e, KeyError) else str(e.args[0])
        fail(msg)


#: What one step of a search's progress is: the fast matcher reports each cascade level,
#: the exact scorer each candidate position.
SEARCH_UNITS = {"fast": "cascade levels", "exact": "positions"}


@contextmanager
def progress_bar(label: str, unit: str):
    """A progress bar of ``label`` counting ``unit`` (named in the bar: ``2/4 cascade levels``)."""
    with Progress(TextColumn(f"[bold]{label}"), BarColumn(), MofNCompleteColumn(), TextColumn(unit),
                  TimeElapsedColumn(), TimeRemainingColumn(), console=console, transient=False) as prog:
        task = prog.add_task(label, total=None)

        def update(done: int, total: int) -> None:
            prog.update(task, completed=done, total=total)

        yield update


def _floats(text: str, n_min: int, n_max: int, what: str) -> list[float]:
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        raise UserError(f"{what} {text!r}: expected {n_min}-{n_max} comma-separated numbers") from None
    if not (n_min <= len(vals) <= n_max):
        raise UserError(f"{what} {text!r}: expected {n_min}-{n_max} comma-separated numbers, got {len(vals)}")
    if not all(math.isfinite(v) for v in vals):
        raise UserError(f"{what} {text!r}: values must be finite")
    return vals


def _angle(value: float, name: str, lo: float = -360.0, hi: float = 360.0) -> float:
    if not math.isfinite(value) or not lo <= value <= hi:
        raise UserError(f"{name} = {value}: must be a finite angle in [{lo}, {hi}] degrees")
    return float(value)


def load_scene(spec: str, crs: str | None = None, lod: str | None = None, rules: Path | None = None, class_set=None,
               terrain: Path | None = None):
    """A model file/folder, or ``synthetic:PRESET[:SEED][:model|reality]`` (the engine's :func:`semvps.load_scene`);
    ``terrain``: a GeoTIFF DTM as the model's ground (``--terrain``)."""
    from ..api import load_scene as _load
    from ..geo import validate_crs

    crs = None if crs is None else validate_crs(crs, "--crs")
    if terrain is not None and str(spec).startswith("synthetic:"):
        raise UserError(f"--terrain {terrain}: a synthetic city has its own ground; give a model file")
    return _load(spec, crs, lod=lod, rules=rules, class_set=class_set, terrain=terrain)


def _prior_position(scene, latlon: str | None, position: str | None, names=("--prior-latlon", "--prior-position")):
    """Local-frame position from LAT,LON[,H] or E,N[,U] (model CRS), and whether a height was given."""
    from ..api import scene_geo

    n_ll, n_pos = names
    if (latlon is None) == (position is None):
        raise UserError(f"give exactly one of {n_ll} LAT,LON[,H] or {n_pos} E,N[,U]")
    if latlon is not None:
        v = _floats(latlon, 2, 3, n_ll)
        geo = scene_geo(scene)
        if geo is None:
            raise UserError(f"{n_ll} needs a scene with a CRS (pass --crs EPSG:N)")
        p = geo.local_from_latlon(v[0], v[1], v[2] if len(v) > 2 else None)
        return p, len(v) > 2
    v = _floats(position, 2, 3, n_pos)
    p = scene.to_local(np.array([v[0], v[1], v[2] if len(v) > 2 else scene.origin_m[2]]))
    return p, len(v) > 2


def _accuracy(value: float | None, flag: str, unit: str, max_value: float) -> float | None:
    from ..search.region import RegionError, check_accuracy

    try:
        return check_accuracy(value, flag, max_value=max_value, unit=unit)
    except RegionError as e:
        raise UserError(str(e)) from None


def _config(name: str, flag: str = "--preset"):
    from ..api import CONFIGS

    if name not in CONFIGS:
        raise UserError(f"{flag} {name}: unknown (choose from {', '.join(CONFIGS)})")
    return CONFIGS[name]


def _class_set_option(name: str, flag: str = "--class-set"):
    """None for auto, else the named class set (one-line error naming the flag)."""
    from ..classes import get_class_set

    if name.strip().lower() == "auto":
        return None
    try:
        return get_class_set(name.strip().lower())
    except KeyError as e:
        raise UserError(f"{flag} {name}: {e.args[0]} or auto") from None
