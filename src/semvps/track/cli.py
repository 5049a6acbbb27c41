"""``semvps track``: the typer command, registered by the integrator with
``app.command("track")(track_command)``.  It does not import :mod:`semvps.cli` (track is
the engine layer); its error handling mirrors ``cli.user_errors``: one line ``error: ...``
on stderr and exit code 2."""

from __future__ import annotations

import math
from contextlib import contextmanager
from pathlib import Path
from typing import Optional

import typer

__all__ = ["track_command"]


@contextmanager
def _user_errors():
    try:
        yield
    except typer.Exit:
        raise
    except (ValueError, FileNotFoundError, KeyError, OSError) as e:
        msg = str(e) if not isinstance(e, KeyError) else str(e.args[0])
        typer.echo(f"error: {msg.splitlines()[0] if msg else type(e).__name__}", err=True)
        raise typer.Exit(2)


def _scene_in_class_set(model: str, crs, class_set: str, rows, camera, palette, terrain=None):
    """The model loaded in the class set to match in: the named one, or (``auto``) the one
    :func:`semvps.api.choose_class_set` picks for the model and the first readable frame."""
    from ..api import choose_class_set, load_query, load_scene
    from ..classes import get_class_set

    try:
        want = None if class_set.strip().lower() == "auto" else get_class_set(class_set)
    except KeyError as e:
        raise ValueError(f"--class-set {class_set}: {e.args[0]} or auto") from None
    scene = load_scene(model, crs, class_set=want, terrain=terrain)
    if want is not None:
        return scene
    for f in rows:
        if f.error or f.image is None or not f.image.is_file():
            continue
        try:
            q = load_query(f.image, palette=palette, camera=camera, class_set=scene.class_set)
        except (ValueError, OSError):
            continue
        choice = choose_class_set(scene, q)
        typer.echo(f"class set {choice.name} (auto, from {f.image.name}: {choice.reason})")
        return scene if choice.class_set == scene.class_set else load_scene(model, crs, class_set=choice.class_set,
                                                                            terrain=terrain)
    return scene


def track_command(
    model: str = typer.Option(..., help="model file/folder or synthetic:PRESET[:SEED]"),
    frames: Path = typer.Option(..., help="FRAMES.csv: image,t_s,E,N[,U] or lat,lon[,h], IMU and odometry columns"),
    camera: str = typer.Option(..., help="camera spec, e.g. fx=2380,fy=2380,width=2464,height=2056 or fov_deg=60,width=..,height=.."),
    json_out: Path = typer.Option(..., "--json", help="output JSON (one row per frame, input order)"),
    crs: Optional[str] = typer.Option(None, help="CRS where the model file has none, e.g. EPSG:2326"),
    db: Optional[Path] = typer.Option(None, help="panorama DB (semvps build) of --model"),
    palette: str = typer.Option("auto", help="label palette: auto | ids | materials | cityscapes | ade20k | mapping.toml"),
    online: bool = typer.Option(False, "--online", help="filtered poses (each frame from the frames up to it); default: smoothed"),
    plots: Optional[Path] = typer.Option(None, help="folder for the track map PNG"),
    class_set: str = typer.Option(
        "auto", help="class set to match in: auto (from the model and the first readable frame, as `semvps localize`) | "
        "materials | coarse | fine",
    ),
    terrain: Optional[Path] = typer.Option(
        None, help="GeoTIFF DTM (any CRS) as the model's ground, instead of the TIN guessed from the building bases",
    ),
    camera_height_m: float = typer.Option(
        1.5, help="camera height above the ground where a frame has no altitude with an accuracy (m; 1.5: a phone in the hand)",
    ),
    prior_altitude_accuracy_m: Optional[float] = typer.Option(
        None, help="stated vertical accuracy of the frames' altitudes (U / h columns; 68 %, m): the cameras stand at them",
    ),
):
    """Localize a sequence of frames (a walk, a drive, a photo burst) with a filter and a smoother."""
    with _user_errors():
        from ..api import Localizer
        from ..io import atomic_write_json
        from .frames import read_frames
        from .run import track

        from ..api import get_config
        from ..search.region import MAX_ACCURACY_M, check_accuracy
        from .run import TrackOptions

        if not (math.isfinite(camera_height_m) and 0.0 <= camera_height_m <= 1000.0):
            raise ValueError(f"--camera-height-m {camera_height_m}: must be in [0, 1000] m")
        vacc = check_accuracy(prior_altitude_accuracy_m, "--prior-altitude-accuracy-m", max_value=MAX_ACCURACY_M, unit="m")
        if terrain is not None and model.startswith("synthetic:"):
            raise ValueError(f"--terrain {terrain}: a synthetic city has its own ground; give a model file")
        rows = read_frames(frames, bad_rows="report")  # a bad row is reported in its place; the rest runs
        scene = _scene_in_class_set(model, crs, class_set, rows, camera, palette, terrain)
        cfg = get_config(None).with_(camera_height_m=float(camera_height_m))
        with Localizer(scene, db) as loc:
            res = track(loc, rows, camera, palette=palette, online=online, config=cfg,
                        options=TrackOptions(altitude_accuracy_m=vacc))
        out = res.to_json()
        atomic_write_json(json_out, out)
        if plots is not None:
            from .plots import plot_track

            plot_track(Path(plots) / "track.png", res)
    n_ok = sum(1 for r in out["frames"] if r["status"] != "failed")
    typer.echo(f"{n_ok}/{len(out['frames'])} frames localized ({out['mode']}); wrote {json_out}")
