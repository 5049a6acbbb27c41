"""``semvps update-model``: the typer command, registered by the CLI module as

    app.command("update-model")(update_model_command)

It imports nothing above the engine (no semvps.cli / service / evaluate / demo).  Every
input error is one line ``error: ...`` on stderr and exit code 2; outputs are written
atomically, the model only when at least one frame was used.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from ..errors import SemvpsError

__all__ = ["update_model_command"]


def _fail(msg: str) -> None:
    typer.echo(f"error: {msg}", err=True)
    raise typer.Exit(2)


def update_model_command(
    model: str = typer.Option(..., "--model", help="city model file/folder (CityJSON, CityGML, OBJ, ...) or synthetic:PRESET[:SEED]"),
    crs: Optional[str] = typer.Option(None, "--crs", help="CRS where the model file has none, e.g. EPSG:2326"),
    frames: Path = typer.Option(..., "--frames", help="FRAMES.csv (the semvps track frame table)"),
    camera: str = typer.Option(..., "--camera", help="camera spec of the frames, e.g. fov_deg=70 or fx=..,fy=..,cx=..,cy=.."),
    palette: str = typer.Option("auto", "--palette", help="label images: auto | ids | materials | cityscapes | ade20k | mapping.toml"),
    out: Path = typer.Option(..., "--out", help="updated model: .obj (+ .mtl) for any input, .json (CityJSON) for a CityJSON input"),
    report: Optional[Path] = typer.Option(None, "--report", help="CHANGES.json: changes with evidence, frames used/skipped"),
    plots: Optional[Path] = typer.Option(None, "--plots", help="folder for the facades-by-change plan view"),
    terrain: Optional[Path] = typer.Option(
        None, "--terrain", help="GeoTIFF DTM (any CRS) as the model's ground, instead of the TIN guessed from the building bases",
    ),
    cell_edge_m: Optional[float] = typer.Option(
        None, "--cell-edge-m", help="decide per cell: split the walls into cells of at most this edge (1.0 is a good value) "
        "and repaint connected regions of cells (partial facade changes; OBJ output: the input's faces, "
        "partly changed surfaces as label textures)",
    ),
    min_change_m2: float = typer.Option(
        1.0, "--min-change-m2", help="with --cell-edge-m: smallest region of cells that changes (m², as decided and as written)",
    ),
    texel_m: float = typer.Option(
        0.1, "--texel-m", help="with --cell-edge-m: texel edge of the label textures written for partly changed surfaces (m)",
    ),
    scheduler: Optional[str] = typer.Option(
        None, "--scheduler", help="localize the frames on Dask: 'local' (a LocalCluster of --workers processes) or a scheduler "
        "address (its workers must reach the model and the images by the same paths); the result is the serial run's",
    ),
    workers: int = typer.Option(2, "--workers", help="with --scheduler local: worker processes"),
) -> None:
    """Update a city model's surface labels from localized, segmented photos (issue 15)."""
    from ..api import Localizer, load_scene
    from ..io import atomic_write_json
    from .accumulate import is_cityjson
    from .frames import read_frames
    from .run import update_model
    from .write import write_cityjson, write_obj

    try:
        kind = out.suffix.lower()
        if kind not in (".obj", ".json"):
            raise SemvpsError(f"--out {str(out)!r}: write .obj (OBJ + MTL) or .json (CityJSON), got {out.suffix or 'no suffix'!r}")
        src = Path(model) if not model.startswith("synthetic:") else None
        if kind == ".json" and (src is None or not is_cityjson(src)):
            raise SemvpsError(f"--out {str(out)!r}: CityJSON output needs a CityJSON --model; write .obj instead")
        if cell_edge_m is not None:
            if not (cell_edge_m > 0):
                raise SemvpsError(f"--cell-edge-m {cell_edge_m}: must be > 0 (metres)")
        if not (min_change_m2 >= 0):
            raise SemvpsError(f"--min-change-m2 {min_change_m2}: must be >= 0")
        if not (texel_m > 0):
            raise SemvpsError(f"--texel-m {texel_m}: must be > 0 (metres)")
        if scheduler is not None and not scheduler.strip():
            raise SemvpsError("--scheduler: give 'local' or a Dask scheduler address")
        if scheduler is None and workers != 2:
            raise SemvpsError("--workers is used only with --scheduler")
        table = read_frames(frames)
        scene = load_scene(model, crs, terrain=terrain)
        remote = None
        if scheduler is not None:
            from .distributed import UpdateSpec, dask_frames

            spec = UpdateSpec(model=model, camera=camera, palette=palette, crs=crs, terrain=None if terrain is None else str(terrain))
            remote = dask_frames(spec, scheduler.strip(), workers)
        with Localizer(scene) as loc:
            res = update_model(loc, table, camera, palette=palette, cell_edge_m=cell_edge_m, min_change_m2=min_change_m2,
                               texel_m=texel_m, progress=lambda i, n: typer.echo(f"frame {i}/{n}", err=True) if i < n else None,
                               localize_frames=remote)
        outputs = {}
        if res.n_used:
            if kind == ".obj":
                outputs["model"] = str(write_obj(res.scene, out))
                outputs["mtl"] = str(out.with_suffix(".mtl"))
            else:
                # with cells: partly changed surfaces get label textures (update/cityjson_textures.py)
                info = write_cityjson(src, scene, res.changes, out, cells=res.cells,
                                      parent=res.parent, texel_m=texel_m)
                outputs["model"] = str(out)
                outputs["cityjson"] = info
        if plots is not None:
            from .plots import plot_changes

            outputs["plot"] = str(plot_changes(plots / "changes_plan.png", res))
        res.outputs = outputs
        if report is not None:
            atomic_write_json(report, res.to_json())
    except typer.Exit:
        raise
    except (SemvpsError, ValueError, OSError, KeyError) as e:
        _fail(str(e.args[0]) if isinstance(e, KeyError) else str(e))
    s = res.to_json()["summary"]
    if not res.n_used:
        _fail(f"no frame could be used ({s['frames_skipped']} skipped" + (f"; reasons in {report}" if report else "") +
              "): the model was not written")
    typer.echo(f"{s['frames_used']}/{s['frames']} frames used; {s['faces_changed']} faces relabelled "
               f"({s['objects_changed']} objects) of {s['faces_seen']} seen; wrote {out}" + (f" and {report}" if report else ""))
