"""``semvps build`` and ``semvps db info / verify / update``: build (or resume, or tile) a
panorama DB over an area, show what a DB holds, check it, and follow a model's label update,
with the progress bars of those long renders."""

from __future__ import annotations

import json
from contextlib import contextmanager
from pathlib import Path
from typing import Optional

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, ProgressColumn, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table
from rich.text import Text

from .common import _TERRAIN_HELP, UserError, _class_set_option, _floats, console, load_scene, out_console, user_errors


class _RateColumn(ProgressColumn):
    """positions/s of a task (rich's own speed estimate)."""

    def render(self, task) -> Text:
        return Text("" if task.speed is None else f"{task.speed:.1f} positions/s", style="cyan")


@contextmanager
def db_progress_bar(label: str):
    """A bar of ``label`` over positions with their rate; a resumed build's first count is not taken as speed."""
    with Progress(TextColumn(f"[bold]{label}"), BarColumn(), MofNCompleteColumn(), TextColumn("positions"), _RateColumn(),
                  TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn(), console=console, transient=False) as prog:
        task = prog.add_task(label, total=None)
        state = {"first": None}

        def update(done: int, total: int) -> None:
            if state["first"] is None:  # a resumed build starts part-way: do not count that as speed
                state["first"] = done
                prog.reset(task, total=total, completed=done)
            else:
                prog.update(task, completed=done, total=total)

        yield update


@contextmanager
def tiles_progress_bar():
    """(positions update, tiles update) of a tiled build: a bar over the tiles, one over the tile rendering."""
    with Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  console=console, transient=False) as prog:
        tiles = prog.add_task("tiles", total=None)
        tile = prog.add_task("rendering", total=None)

        def on_tile(done: int, total: int, tid: str) -> None:
            prog.update(tiles, completed=done, total=total, description=f"tiles (last {tid})" if tid else "tiles")

        def on_positions(done: int, total: int) -> None:
            prog.update(tile, completed=done, total=total)

        yield on_positions, on_tile


def _build_scene(spec: str, crs, lod, class_set: str, terrain: Path | None = None):
    """The scene ``semvps build`` renders: in the named class set, or (auto) in the one
    ``localize --class-set auto`` picks for it with a generic segmenter."""
    from ..classcompat import choose_for_generic_segmenter

    want = _class_set_option(class_set)
    sc = load_scene(spec, crs, lod, class_set=want, terrain=terrain)
    if want is None:
        choice = choose_for_generic_segmenter(sc)
        if choice.class_set != sc.class_set:
            sc = load_scene(spec, crs, lod, class_set=choice.class_set, terrain=terrain)
        console.print(f"class set {choice.name} (auto: {choice.reason}; pass --class-set to store another)", highlight=False)
    return sc


def _model_files(models: list[str]) -> list[Path]:
    """The files hashed into the DB: the models named (folders expanded by the DB), an OBJ's .mtl too."""
    if any(m.startswith("synthetic:") for m in models):
        return []
    files = [Path(m) for m in models]
    files += [f.with_suffix(".mtl") for f in files if f.suffix.lower() == ".obj" and f.with_suffix(".mtl").is_file()]
    return files


def build(
    models: Optional[list[str]] = typer.Argument(None, help="model file(s) or folder, or synthetic:PRESET[:SEED]"),
    out: Optional[str] = typer.Option(None, "--out", help="the DB to write: a folder (DB.zarr) or URL (s3://bucket/prefix/DB.zarr, ...)"),
    center: Optional[str] = typer.Option(None, help="LAT,LON (WGS84) centre of a disc; with --radius-m"),
    radius_m: Optional[float] = typer.Option(None, help="radius of the disc around --center (m)"),
    bbox: Optional[str] = typer.Option(None, help="XMIN,YMIN,XMAX,YMAX in the model CRS (m)"),
    polygon: Optional[Path] = typer.Option(None, help="GeoJSON file with Polygon/MultiPolygon areas (WGS84 lon/lat)"),
    spacing_m: float = typer.Option(1.0, help="grid spacing (m); nodes at multiples of it in the local frame"),
    height_m: float = typer.Option(1.5, help="camera height above the lowest surface below (m)"),
    pano_res_deg: float = typer.Option(0.25, help="panorama resolution (deg per pixel; 180/res must be whole)"),
    levels_deg: str = typer.Option("1,2,4", help="coarser levels (deg, comma-separated; '' for none); the fast search uses them"),
    depth: bool = typer.Option(False, "--depth", help="also store the range (float16, inf = sky)"),
    scheduler: Optional[str] = typer.Option(None, help="'local' (Dask LocalCluster) or a Dask scheduler address"),
    workers: int = typer.Option(2, help="threads (or LocalCluster processes)"),
    overwrite: bool = typer.Option(False, "--overwrite", help="discard an existing DB at --out and start over"),
    crs: Optional[str] = typer.Option(None, help="CRS of the model where the file has none, e.g. EPSG:2326"),
    lod: Optional[str] = typer.Option(None, help="LoD to read from CityJSON/CityGML"),
    json_out: Optional[Path] = typer.Option(None, "--json", help="also write the build report as JSON"),
    class_set: str = typer.Option(
        "auto", help="class set to store: auto (what localize --class-set auto picks for this model and a generic "
        "segmenter: coarse for LoD2) | materials | coarse | fine",
    ),
    terrain: Optional[Path] = typer.Option(None, help=_TERRAIN_HELP),
    tile_m: Optional[float] = typer.Option(
        None, "--tile-m", help="build the area as square tiles of this edge (m, a whole multiple of --spacing-m): one DB per "
        "tile under OUT/tiles/ and OUT/catalog.json, which every --db accepts"),
    update: Optional[str] = typer.Option(
        None, "--update", help="follow the existing DB to --model UPDATED instead of building: only the panorama pixels that "
        "may see a changed face are re-cast (as semvps db update; resumable)"),
    model: Optional[str] = typer.Option(None, "--model", help="with --update: the updated model (same geometry as the DB's)"),
    changes: Optional[Path] = typer.Option(None, "--changes", help="with --update: its CHANGES.json (the changed faces)"),
    old_model: Optional[str] = typer.Option(None, "--old-model", help="with --update: the model the DB was rendered from "
                                            "(default: the DB's recorded model files)"),
):
    """Build (or resume) a panorama DB: label panoramas of a grid of street positions over an area."""
    if update is not None or model is not None:  # `semvps build --update DB --model UPDATED`: semvps db update
        with user_errors():
            if update is None or model is None:
                raise UserError("--update DB and --model UPDATED go together (follow the DB to the updated model)")
            if models or out is not None:
                raise UserError("--update DB updates that DB in place: give no model arguments and no --out (the model is --model)")
        return db_update_cmd(update, model=model, changes=changes, old_model=old_model, crs=crs, workers=workers,
                             json_out=json_out)
    with user_errors():
        if not models or out is None:
            raise UserError("give the model(s) to build from and --out DB (or --update DB --model UPDATED to follow a DB)")
        if changes is not None or old_model is not None:
            raise UserError("--changes and --old-model are used only with --update")
    from ..db import Area, build_database, build_tiled
    from ..api import scene_geo
    from ..io import atomic_write_json

    with user_errors():
        if sum(x is not None for x in (center, bbox, polygon)) != 1:
            raise UserError("give exactly one area: --center LAT,LON with --radius-m, --bbox XMIN,YMIN,XMAX,YMAX or --polygon FILE.geojson")
        if (center is None) != (radius_m is None):
            raise UserError("--center and --radius-m go together")
        levels = _floats(levels_deg, 1, 16, "--levels-deg") if levels_deg.strip() else []
        sc = _build_scene(",".join(models), crs, lod, class_set, terrain)
        if center is not None:
            lat, lon = _floats(center, 2, 2, "--center")
            area = Area.disc_latlon(lat, lon, radius_m, scene_geo(sc))
        elif bbox is not None:
            area = Area.box_model(*_floats(bbox, 4, 4, "--bbox"), origin_m=sc.origin_m)
        else:
            area = Area.from_geojson(polygon, scene_geo(sc))
        console.print(f"[bold]semvps build[/]: {sc.name} ({sc.n_faces} triangles), {area.describe()}, "
                      f"{spacing_m:g} m grid, {pano_res_deg:g}° panoramas, levels {levels or 'none'} -> {out}")
        if tile_m is not None:
            with tiles_progress_bar() as (upd, tiles_upd):
                rep = build_tiled(sc, area, out=out, tile_m=tile_m, spacing_m=spacing_m, height_m=height_m,
                                  pano_res_deg=pano_res_deg, levels_deg=levels, depth=depth, overwrite=overwrite,
                                  scheduler=scheduler, n_workers=workers, progress=upd, tile_progress=tiles_upd,
                                  model_files=_model_files(models))
        else:
            with db_progress_bar("rendering") as upd:
                rep = build_database(sc, area, out=out, spacing_m=spacing_m, height_m=height_m, pano_res_deg=pano_res_deg,
                                     levels_deg=levels, depth=depth, overwrite=overwrite, scheduler=scheduler,
                                     n_workers=workers, progress=upd, model_files=_model_files(models))
        if json_out:
            atomic_write_json(json_out, rep.to_json())
    for w in rep.warnings:
        console.print(f"[yellow]warning:[/] {w}")
    if rep.noop:
        out_console.print(f"{out}: already complete ({rep.n_positions} positions); nothing to do")
        return
    ex = ", ".join(f"{v} {k.replace('_', ' ')}" for k, v in rep.excluded.items() if v)
    if tile_m is not None:
        out_console.print(f"wrote {out}: {rep.n_tiles} tiles of {rep.tile_m:g} m ({rep.n_empty_tiles} without positions), "
                          f"{rep.n_positions} positions of {rep.n_grid_nodes} grid nodes ({ex or 'none excluded'}); rendered "
                          f"{rep.n_rendered} in {rep.n_tiles_rendered} tiles{' (resumed)' if rep.resumed else ''} in "
                          f"{rep.seconds:.1f} s ({rep.scheduler}); {rep.bytes_on_disk / 1e6:.1f} MB on disk; catalog "
                          f"{out.rstrip('/')}/catalog.json")
        return
    out_console.print(f"wrote {out}: {rep.n_positions} positions of {rep.n_grid_nodes} grid nodes ({ex or 'none excluded'}); "
                      f"rendered {rep.n_rendered}{f' (resumed, {rep.n_already_done} were done)' if rep.resumed else ''} "
                      f"in {rep.seconds:.1f} s ({rep.positions_per_s:.1f} positions/s, {rep.scheduler}); "
                      f"{rep.bytes_on_disk / 1e6:.1f} MB on disk, {rep.bytes_per_position / 1e3:.1f} kB/position")


#: ``semvps db``: the commands on a built DB (the package adds it to the app as ``db``).
db_app = typer.Typer(no_args_is_help=True, rich_markup_mode=None, help="Inspect and check panorama DBs.")


@db_app.command("info")
def db_info_cmd(
    db: str = typer.Argument(..., help="the DB: a folder (DB.zarr) or URL (s3://, gs://, az://, file://)"),
    as_json: bool = typer.Option(False, "--json", help="print the full info as JSON"),
):
    """What a DB holds: positions, levels, grid, CRS, bounds, size, provenance; a tiled DB's tiles."""
    from ..db import db_info, is_catalog, tiled_info

    with user_errors():
        tiled = is_catalog(db)
        info = tiled_info(db) if tiled else db_info(db)
    if as_json:
        out_console.print_json(json.dumps(info))
        return
    if tiled:
        _print_tiled_info(db, info)
        return
    tab = Table(title=f"panorama DB {db}", show_header=False)
    tab.add_column("field", style="bold")
    tab.add_column("value")
    tab.add_row("status", f"{info['status']}" + (f" ({info['n_units_complete']} of {info['n_units']} chunks)" if "n_units" in info else ""))
    if "n_positions" in info:
        g = info["grid"]
        tab.add_row("positions", f"{info['n_positions']} of {g['n_grid_nodes']} grid nodes, {g['spacing_m']:g} m apart, "
                                 f"camera {g['height_m']:g} m above ground")
        tab.add_row("excluded", ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in g["excluded"].items()))
        tab.add_row("levels", "; ".join(f"{lv['level']}: {lv['res_deg']:g}° {lv['width_px']}x{lv['height_px']}" for lv in info["levels"]))
        tab.add_row("depth", "yes (float16 m)" if info["depth"] else "no")
        tab.add_row("classes", f"{info['class_set']}: {', '.join(info['class_names'])}")
        tab.add_row("CRS / origin", f"{info['crs']} / {info['origin_m']}")
        if info["bounds_latlon_deg"]:
            (la0, lo0), (la1, lo1) = info["bounds_latlon_deg"]
            tab.add_row("WGS84 bounds", f"lat {la0:.6f}..{la1:.6f}, lon {lo0:.6f}..{lo1:.6f}")
        tab.add_row("size", f"{info['bytes_on_disk'] / 1e6:.1f} MB, {info['bytes_per_position'] / 1e3:.1f} kB/position")
        tab.add_row("model", f"{info['scene']['name']} ({info['scene']['n_faces']} triangles, sha256 {info['scene']['sha256'][:12]}…)")
        for m in info["model_files"] or []:
            tab.add_row("model file", f"{m['path']} (sha256 {m['sha256'][:12]}…)")
    tab.add_row("created", f"{info.get('created_utc')} by semvps {info.get('semvps_version')}; "
                           f"completed {info.get('completed_utc') or '-'}")
    out_console.print(tab)


def _print_tiled_info(db: str, info: dict) -> None:
    g = info["grid"]
    tab = Table(title=f"tiled panorama DB {db}", show_header=False)
    tab.add_column("field", style="bold")
    tab.add_column("value")
    tab.add_row("status", str(info["status"]))
    tab.add_row("tiles", f"{info['n_tiles']} of {info['tile_m']:g} m ({info['n_empty_tiles']} more without positions)")
    tab.add_row("positions", f"{info['n_positions']} of {info['n_grid_nodes']} grid nodes, {g['spacing_m']:g} m apart, "
                             f"camera {g['height_m']:g} m above ground")
    tab.add_row("levels", "; ".join(f"{lv['level']}: {lv['res_deg']:g}° {lv['width_px']}x{lv['height_px']}" for lv in info["levels"]))
    tab.add_row("classes", f"{info['class_set']}: {', '.join(info['class_names'])}")
    tab.add_row("CRS / origin", f"{info['crs']} / {info['origin_m']}")
    tab.add_row("size", f"{info['bytes_on_disk'] / 1e6:.1f} MB")
    sc = info.get("scene") or {}
    tab.add_row("model", f"{sc.get('name')} ({sc.get('n_faces')} triangles, sha256 {str(sc.get('sha256'))[:12]}…)")
    tab.add_row("created", f"{info.get('created_utc')} by semvps {info.get('semvps_version')}")
    out_console.print(tab)
    tiles = Table(title="tiles (extent: local frame, m)")
    for col in ("id", "extent xmin, ymin, xmax, ymax", "positions", "complete"):
        tiles.add_column(col)
    for t in info["tiles"]:
        tiles.add_row(t["id"], ", ".join(f"{v:g}" for v in t["extent_m"]), str(t["n_positions"]), "yes" if t["complete"] else "no")
    out_console.print(tiles)


@db_app.command("verify")
def db_verify_cmd(
    db: str = typer.Argument(..., help="the DB: a folder (DB.zarr) or URL (s3://, gs://, az://, file://)"),
    model: Optional[list[Path]] = typer.Option(
        None, "--model", help="model file(s) to compare with the recorded hashes (default: the recorded paths)",
    ),
    json_out: Optional[Path] = typer.Option(None, "--json", help="also write the report as JSON"),
):
    """Check a DB (of a tiled DB, every tile): every chunk present, checksums, metadata, model files unchanged. Exit code 1 on problems."""
    from ..db import is_catalog, verify_database, verify_tiled
    from ..io import atomic_write_json

    with user_errors():
        rep = (verify_tiled if is_catalog(db) else verify_database)(db, model_files=model or None)
        if json_out:
            atomic_write_json(json_out, rep.to_json())
    for w in rep.warnings:
        console.print(f"[yellow]warning:[/] {w}")
    if rep.ok:
        out_console.print(f"{db}: OK — {rep.n_positions} positions, {rep.n_units} chunks, every checksum matches ({rep.seconds:.1f} s)")
        return
    for p in rep.problems:
        out_console.print(f"[red]problem:[/] {p}", soft_wrap=True)
    out_console.print(f"{db}: {len(rep.problems)} problem(s)")
    raise typer.Exit(1)


@db_app.command("update")
def db_update_cmd(
    db: str = typer.Argument(..., help="the DB to update in place: a folder (DB.zarr) or URL (s3://, gs://, az://, file://)"),
    model: str = typer.Option(..., "--model", help="the updated model (semvps update-model --out), same geometry as the DB's"),
    changes: Optional[Path] = typer.Option(None, "--changes", help="its CHANGES.json (update-model --report): the changed faces"),
    old_model: Optional[str] = typer.Option(None, "--old-model", help="the model the DB was rendered from (default: the "
                                            "DB's recorded model files); needed when CHANGES.json names no triangles"),
    crs: Optional[str] = typer.Option(None, help="CRS of the models where the files have none, e.g. EPSG:2326"),
    workers: int = typer.Option(2, help="render threads"),
    json_out: Optional[Path] = typer.Option(None, "--json", help="also write the update report as JSON"),
):
    """Follow a label update of the model: patch only the panorama pixels that may see a changed face (resumable)."""
    from ..db import is_catalog
    from ..db import store as S
    from ..db.follow import changed_triangles, faces_matching, update_database
    from ..io import atomic_write_json

    with user_errors():
        meta = S.read_root_attrs(S.location(db))
        if meta is None and is_catalog(db):
            raise UserError(f"{db} is a tiled DB (catalog.json): db update follows one DB, not a catalog's tiles yet; "
                            "rebuild the tiled DB from the updated model (semvps build ... --tile-m T --overwrite)")
        if meta is None:
            raise UserError(f"{db}: not a semvps panorama DB (or not found)")
        cs = meta["class_set"]["name"]
        faces = old = tris = None
        if changes is not None:
            try:
                doc = json.loads(changes.read_text(encoding="utf-8"))
            except (OSError, ValueError) as e:
                raise UserError(f"--changes {changes}: cannot read it as JSON ({e})") from None
            tris = changed_triangles(doc, f"--changes {changes}")
        new = load_scene(model, crs, class_set=cs)
        if tris is not None:
            same_count = new.n_faces == int(meta["scene"]["n_faces"])  # else faces were split: compare with the old model
            faces = None if tris is None or not same_count else faces_matching(new, tris)
        if faces is None and meta.get("status") != "updating":
            files = [m["path"] for m in meta.get("model_files") or [] if not m["path"].lower().endswith(".mtl")]
            spec = old_model or (",".join(files) if files else None)
            if spec is None:
                raise UserError("the DB records no model files: give --old-model (the model it was built from) or --changes")
            old = load_scene(spec, crs, class_set=cs)
        with db_progress_bar("patching") as upd:
            rep = update_database(db, new, old_scene=old, changed_faces=faces, model_files=_model_files([model]),
                                  n_workers=workers, progress=upd)
        if json_out:
            atomic_write_json(json_out, rep.to_json())
    if rep.noop:
        out_console.print(f"{db}: already rendered from this model; nothing to do")
        return
    resumed = f" (resumed, {rep.n_already_done} were done)" if rep.resumed else ""
    out_console.print(f"updated {db}: {rep.faces_changed} faces changed; {rep.n_affected} of {rep.n_positions} positions see one, "
                      f"patched {rep.n_patched}, rendered {rep.n_rendered_whole} whole{resumed} ({rep.pixels_cast_share:.1%} of a "
                      f"build's rays) in {rep.seconds:.1f} s (search {rep.seconds_search:.1f} s, patch {rep.seconds_render:.1f} s)")
