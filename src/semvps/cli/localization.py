"""``semvps demo``, ``semvps localize`` and ``semvps localize-batch``: localize label images
(a generated query, one photo, a frame table on a Dask cluster) against a city model."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Optional

import numpy as np
import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from .common import (
    _CACHE_DIR_HELP,
    _TERRAIN_HELP,
    SEARCH_UNITS,
    UserError,
    _accuracy,
    _angle,
    _config,
    _prior_position,
    console,
    load_scene,
    out_console,
    progress_bar,
    user_errors,
)


def demo(
    scenario: str = typer.Option("street", help="street | foliage | alley"),
    seed: int = typer.Option(0, help="seed of the city and of the query"),
    out: Path = typer.Option(Path("out/demo"), help="output folder for PNGs and result.json"),
    preset: str = typer.Option(
        "auto", help="configuration (auto: the region from the prior's stated accuracy; paper-imu: the paper's 40 m / ±30°)",
    ),
    scorer: str = typer.Option("fast", help="fast | exact (exact is the paper's exhaustive scorer: use a small preset)"),
    save_model: Optional[Path] = typer.Option(None, help="also save the generated model as OBJ+MTL (class names as materials)"),
):
    """Generate a city, render a phone-like query from its reality, localize it on its model."""
    from ..demo import run_demo

    with user_errors():
        cfg = _config(preset)
        console.print(f"[bold]semvps demo[/]: scenario [cyan]{scenario}[/], seed {seed}, configuration [cyan]{cfg.name}[/]")
        with progress_bar(f"{scorer} search", SEARCH_UNITS.get(scorer, "steps")) as upd:
            r = run_demo(scenario, seed, out, config=cfg, save_model=save_model, progress=upd, scorer=scorer)
    t, pr, est = r.case.truth, r.case.prior, r.result
    if not out_console.is_terminal:
        out_console.width = 120  # logs and pipes: don't squeeze the table to 80 columns
    tab = Table(title=f"semvps demo — {scenario}, seed {seed}")
    for c in ("", "E local (m)", "N local (m)", "U (m)", "yaw° (grid)", "pitch°", "roll°", "err (m)", "yaw err°"):
        tab.add_column(c, justify="right", no_wrap=True)

    def row(name, p, e, ye):
        tab.add_row(name, f"{p.position_m[0]:.2f}", f"{p.position_m[1]:.2f}", f"{p.position_m[2]:.2f}", f"{p.yaw_deg:.1f}",
                    f"{p.pitch_deg:.1f}", f"{p.roll_deg:.1f}", e, ye)

    row("truth", t, "", "")
    row("prior", pr, f"{r.prior_error_m:.2f}", f"{r.prior_yaw_error_deg:.1f}")
    row("estimate", est.pose, f"{r.horizontal_error_m:.2f}", f"{r.yaw_error_deg:.1f}")
    out_console.print(tab)
    out_console.print("E, N local: the model CRS minus the scene origin; yaw from grid north "
                      "(result.json: position_model in the model CRS, lat/lon in WGS84)", highlight=False)
    lat, lon, h = est.latlon_h
    out_console.print(f"estimate WGS84: {lat:.7f}, {lon:.7f}, h {h:.2f} m ({est.crs}); status {est.status} {est.reason}")
    if est.uncertainty is not None:
        u = est.uncertainty
        out_console.print(f"accuracy (68 %): horizontal {u.horizontal_accuracy_m:.2f} m, yaw {u.yaw_accuracy_deg:.2f}° "
                          f"(the posterior's spread, which the status reads: {u.status_spread_m:.2f} m)")
    out_console.print(f"scores: dice {est.scores['dice']:.3f}  jaccard {est.scores['jaccard']:.3f}  bf {est.scores['bf']:.3f}  "
                      f"likelihood {est.scores['likelihood']:.4f}; {est.candidates_evaluated} candidates in "
                      f"{est.timing_s['total_s']:.1f} s")
    rep = est.search_report.to_json() if est.search_report else None
    if rep:
        reg = rep["region"]
        out_console.print(f"search region: {reg['radius_m']:.1f} m, yaw ±{reg['yaw_range_deg']:.0f}° ({reg['source']}); "
                          f"escalations: {len(rep['escalations'])}")
    if r.case.clipped:
        out_console.print("note: the drawn GNSS error was clipped to fit inside the fixed search space")
    for k, v in r.files.items():
        out_console.print(f"wrote {k}: {v}")


def save_depth(path: Path, depth_m: np.ndarray) -> list[Path]:
    """``path`` (.npy, float32 metres, inf = sky) and a 16-bit PNG beside it in millimetres (0 = sky or > 65.5 m)."""
    from PIL import Image

    from ..io import atomic_write
    from ..render import depth_mm_uint16

    path = Path(path)

    def write_npy(tmp: str) -> None:
        with open(tmp, "wb") as f:
            np.save(f, np.asarray(depth_m, dtype=np.float32))

    atomic_write(path, write_npy)
    mm = depth_mm_uint16(depth_m)
    png = path.with_suffix(".png")
    atomic_write(png, lambda tmp: Image.fromarray(mm).save(tmp, format="PNG"))
    return [path, png]


def _localize_config(preset: str, scorer: str, refine: bool, escalate: bool, working_width_px: int, camera_height_m: float,
                     depth: bool, params: Path | None):
    """The configuration ``semvps localize`` (and ``localize-batch``) runs with, from their flags."""
    from ..likelihood import LikelihoodParams

    if not (math.isfinite(camera_height_m) and 0.0 <= camera_height_m <= 1000.0):
        raise UserError(f"--camera-height-m {camera_height_m}: must be in [0, 1000] m")
    if working_width_px < 0 or 0 < working_width_px < 16:
        raise UserError(f"--working-width-px {working_width_px}: must be 0 (full resolution) or >= 16")
    if scorer not in ("fast", "exact"):
        raise UserError(f"--scorer {scorer}: choose fast or exact")
    base = _config(preset)
    cfg = base.with_(scorer=scorer, refine=refine and base.refine, working_width_px=working_width_px or None,
                     escalate=escalate and base.escalate, depth=depth, camera_height_m=float(camera_height_m))
    if params is not None:
        from ..uncertainty import load_temperature

        cfg = cfg.with_(params=LikelihoodParams.load(params), temperature=load_temperature(params))
    return cfg


def localize(
    model: str = typer.Option(..., help="model file/folder or synthetic:PRESET[:SEED]"),
    query: Path = typer.Option(..., help="label PNG: 8-bit class ids or RGB in a palette (--palette)"),
    json_out: Path = typer.Option(..., "--json", help="output JSON"),
    prior_latlon: Optional[str] = typer.Option(None, help="LAT,LON[,H] WGS84"),
    prior_position: Optional[str] = typer.Option(None, help="E,N[,U] in the model CRS"),
    prior_nmea: Optional[str] = typer.Option(
        None, help="NMEA GGA/RMC (+ GST) sentences, ';'-separated or a file: position and stated accuracy",
    ),
    prior_yaw_deg: Optional[float] = typer.Option(
        None, help="IMU yaw, clockwise from grid north (omit: no compass, the full circle is searched)",
    ),
    prior_pitch_deg: float = typer.Option(0.0), prior_roll_deg: float = typer.Option(0.0),
    prior_accuracy_m: Optional[float] = typer.Option(
        None, help="stated GNSS horizontal accuracy (68 % radius, m): the search disc is 2.01x it, in [10, 150] m",
    ),
    prior_yaw_accuracy_deg: Optional[float] = typer.Option(
        None, help="stated compass accuracy (68 %, deg): the yaw range is ±min(180, 3x it)",
    ),
    prior_altitude_accuracy_m: Optional[float] = typer.Option(
        None, help="stated vertical accuracy of the prior's altitude (68 %, m; with --prior-nmea default: GST's altitude "
        "sigma): the cameras stand at that altitude",
    ),
    camera_height_m: float = typer.Option(
        1.5, help="camera height above the ground where the prior has no altitude with an accuracy (m; 1.5: a phone in the hand)",
    ),
    terrain: Optional[Path] = typer.Option(None, help=_TERRAIN_HELP),
    camera: Optional[str] = typer.Option(None, help="camera spec (default: the query's EXIF, else 120° diagonal)"),
    preset: str = typer.Option(
        "auto", help="configuration: auto (region from the prior's accuracy) | paper-imu | paper-full | demo | "
        "small | tiny | dice | jaccard | bf | skyline",
    ),
    working_width_px: int = typer.Option(250, help="match at this width (0 = full resolution)"),
    scorer: str = typer.Option("fast", help="fast (FFT panorama scorer + exact re-ranking) | exact (every candidate, the reference)"),
    refine: bool = typer.Option(True, help="refine position and yaw below the grid by exact rendering"),
    escalate: bool = typer.Option(True, help="search the next ring and the full yaw circle when the answer is on the rim or not trusted"),
    db: Optional[str] = typer.Option(None, help="panorama DB (semvps build) of --model, a folder or URL (s3://, gs://, az://, "
                                                "file://): candidates and panoramas are read from it"),
    cache_dir: Optional[Path] = typer.Option(None, help=_CACHE_DIR_HELP),
    params: Optional[Path] = typer.Option(None, help="likelihood params JSON from `semvps calibrate` (default: paper Table I)"),
    plots: Optional[Path] = typer.Option(None, help="folder for match / heatmap / map PNGs"),
    depth: Optional[Path] = typer.Option(None, help="write the model's depth at the answer: OUT.npy (m) and OUT.png (16-bit mm)"),
    crs: Optional[str] = typer.Option(None, help="CRS where the model file has none, e.g. EPSG:2326"),
    palette: str = typer.Option(
        "auto", help="query palette: auto (whichever of the class set's own, paper, coarse, Cityscapes, ADE20K, fine "
        "explains the most pixels) | ids | materials | paper | coarse | fine | cityscapes | ade20k | mapping.toml",
    ),
    unknown: str = typer.Option("error", help="unknown query colours: error | void"),
    lod: Optional[str] = typer.Option(None, help="LoD to read from CityJSON/CityGML (default: highest)"),
    rules: Optional[Path] = typer.Option(None, help="material rules TOML (default: the shipped rules)"),
    exif: Optional[Path] = typer.Option(None, help="photo whose EXIF gives the camera (default: the query file's own EXIF)"),
    distortion: Optional[str] = typer.Option(None, help="lens distortion to remove first, e.g. k1=-0.12,k2=0.03"),
    class_set: str = typer.Option(
        "auto", help="class set to match in: auto (from the model and the query: coarse for LoD2 + a generic segmenter) | "
        "materials | coarse | fine",
    ),
):
    """Localize a segmented photo against a city model."""
    from .. import viz
    from ..api import Localizer, Prior, load_query as api_load_query
    from ..io import atomic_write_json
    from ..search.region import MAX_ACCURACY_M

    with user_errors():
        yaw = None if prior_yaw_deg is None else _angle(prior_yaw_deg, "--prior-yaw-deg")
        pitch, roll = _angle(prior_pitch_deg, "--prior-pitch-deg", -90, 90), _angle(prior_roll_deg, "--prior-roll-deg")
        acc = _accuracy(prior_accuracy_m, "--prior-accuracy-m", "m", MAX_ACCURACY_M)
        yacc = _accuracy(prior_yaw_accuracy_deg, "--prior-yaw-accuracy-deg", "deg", 1e6)
        vacc = _accuracy(prior_altitude_accuracy_m, "--prior-altitude-accuracy-m", "m", MAX_ACCURACY_M)
        cfg = _localize_config(preset, scorer, refine, escalate, working_width_px, camera_height_m, depth is not None, params)
        from ..classes import get_class_set

        try:
            want = None if class_set.strip().lower() == "auto" else get_class_set(class_set)
        except KeyError as e:
            raise UserError(f"--class-set {class_set}: {e.args[0]} or auto") from None
        sc = load_scene(model, crs, lod, rules, class_set=want, terrain=terrain)
        q_in = api_load_query(query, palette=palette, camera=camera, unknown=unknown, exif=exif or True,
                              distortion=distortion, class_set=sc.class_set)
        if want is None:
            from ..api import choose_class_set

            choice = choose_class_set(sc, q_in)
            if choice.class_set != sc.class_set and rules is not None:  # the user's rules say what the model is labelled in
                console.print(f"class set {sc.class_set.name} (auto: the --rules file's; without it: {choice.name}, "
                              f"{choice.reason})", highlight=False)
            else:
                if choice.class_set != sc.class_set:  # reload both in the chosen set: rules and palettes map into it directly
                    sc = load_scene(model, crs, lod, None, class_set=choice.class_set, terrain=terrain)
                    q_in = api_load_query(query, palette=palette, camera=camera, unknown=unknown, exif=exif or True,
                                          distortion=distortion, class_set=sc.class_set)
                console.print(f"class set {choice.name} (auto: {choice.reason})", highlight=False)
        for w in q_in.warnings:
            console.print(f"[yellow]warning:[/] {w}", highlight=False)
        if prior_nmea is not None:
            if prior_latlon is not None or prior_position is not None:
                raise UserError("give one of --prior-nmea, --prior-latlon or --prior-position")
            from ..priors import gnss_from_nmea

            text = Path(prior_nmea).read_text() if Path(prior_nmea).is_file() else prior_nmea.replace(";", "\n")
            g = gnss_from_nmea(text)
            ll = (g.lat_deg, g.lon_deg) if g.h_m is None else (g.lat_deg, g.lon_deg, g.h_m)
            prior = Prior(latlon=ll, yaw_deg=yaw, pitch_deg=pitch, roll_deg=roll,
                          accuracy_m=acc if acc is not None else g.horizontal_accuracy_m, yaw_accuracy_deg=yacc,
                          altitude_accuracy_m=(vacc if vacc is not None else g.altitude_accuracy_m) if g.h_m is not None else None)
        else:
            p, has_z = _prior_position(sc, prior_latlon, prior_position)
            pm = sc.to_model(np.asarray(p))
            prior = Prior(position_model=tuple(float(v) for v in (pm if has_z else pm[:2])), yaw_deg=yaw, pitch_deg=pitch,
                          roll_deg=roll, accuracy_m=acc, yaw_accuracy_deg=yacc, altitude_accuracy_m=vacc if has_z else None)
        db_obj = None
        if db is not None:
            from ..db import open_db
            from ..db.mapped import db_for_class_set

            db_obj = db_for_class_set(open_db(db, cache_dir=cache_dir), sc.class_set)
            if db_obj.class_set.name != getattr(db_obj, "stored_class_set", db_obj.class_set).name:
                console.print(f"panorama DB {db}: stored in class set {db_obj.stored_class_set.name}, served in "
                              f"{sc.class_set.name} by merging its classes", highlight=False)
        with Localizer(sc, db=db_obj, strict_db=False) as loc, progress_bar(f"{scorer} search", SEARCH_UNITS[scorer]) as upd:
            res = loc.localize(q_in, prior, cfg, progress=upd)
            if plots:
                viz.plot_match(plots / "match.png", res.query_labels, res.best_labels, sc.class_set)
                _plot_search(plots, sc, loc.prior_pose(prior), res)
        if depth is not None:
            for f in save_depth(depth, res.depth_m):
                console.print(f"wrote {f}")
        atomic_write_json(json_out, res.to_json())
    pose = res.to_json()["pose"]
    for e in (res.search_report.escalations if res.search_report else []):
        console.print(f"[yellow]escalated[/] to {e['radius_m']:.0f} m, ±{e['yaw_range_deg']:.0f}° ({e['reason']}); "
                      f"{'taken' if e['taken'] else 'kept the first answer'}", highlight=False)
    out_console.print(f"pose: lat {pose['lat']}, lon {pose['lon']}, h {pose['h']:.2f} m, yaw {pose['yaw_deg']:.1f}°, "
                      f"pitch {pose['pitch_deg']:.1f}°, roll {pose['roll_deg']:.1f}°; status {res.status}; wrote {json_out}")


def localize_batch(
    model: str = typer.Option(..., help="model file/folder or synthetic:PRESET[:SEED] (every worker opens it once)"),
    frames: Path = typer.Option(..., help="FRAMES.csv with the columns of `semvps track` (image, t_s, E,N[,U] or lat,lon[,h], ...)"),
    camera: str = typer.Option(..., help="camera spec of every frame, e.g. fov_deg=60,width=640,height=480"),
    out: Path = typer.Option(..., help="RESULTS.jsonl: one line a frame (the `localize --json` document + image, row), "
                                       "appended as answers arrive; rows already in it are skipped"),
    db: Optional[str] = typer.Option(None, help="panorama DB of --model, a folder or URL (s3://, gs://, az://, file://)"),
    cache_dir: Optional[Path] = typer.Option(None, help=_CACHE_DIR_HELP + " (on each worker)"),
    scheduler: str = typer.Option("local", help="'local' (a Dask LocalCluster on 127.0.0.1) or a Dask scheduler address"),
    workers: int = typer.Option(2, help="LocalCluster worker processes (one thread each)"),
    overwrite: bool = typer.Option(False, "--overwrite", help="start afresh instead of resuming --out"),
    crs: Optional[str] = typer.Option(None, help="CRS where the model file has none, e.g. EPSG:2326"),
    palette: str = typer.Option("auto", help="label palette: auto | ids | materials | paper | coarse | fine | cityscapes | "
                                              "ade20k | mapping.toml"),
    class_set: str = typer.Option("auto", help="class set: auto (per frame, as `semvps localize`) | materials | coarse | fine"),
    preset: str = typer.Option("auto", help="configuration, as `semvps localize --preset`"),
    working_width_px: int = typer.Option(250, help="match at this width (0 = full resolution)"),
    scorer: str = typer.Option("fast", help="fast | exact"),
    refine: bool = typer.Option(True, help="refine position and yaw below the grid by exact rendering"),
    escalate: bool = typer.Option(True, help="search the next ring when the answer is on the rim or not trusted"),
    camera_height_m: float = typer.Option(1.5, help="camera height above the ground (m)"),
    params: Optional[Path] = typer.Option(None, help="likelihood params JSON from `semvps calibrate`"),
):
    """Localize every row of a frame table on its own (as `semvps localize`), on a Dask cluster, to JSON lines."""
    from ..batch import BatchSpec, run_batch

    with user_errors():
        cfg = _localize_config(preset, scorer, refine, escalate, working_width_px, camera_height_m, False, params)
        spec = BatchSpec(model=model, camera=camera, config=cfg, db=db, crs=crs, palette=palette, class_set=class_set.strip().lower(),
                         cache_dir=None if cache_dir is None else str(cache_dir))
        with Progress(TextColumn("[bold]localize-batch"), BarColumn(), MofNCompleteColumn(), TextColumn("frames"),
                      TextColumn("{task.fields[failed]} failed"), TimeElapsedColumn(), TimeRemainingColumn(),
                      console=console, transient=False) as prog:
            task = prog.add_task("frames", total=None, failed=0)
            summary = run_batch(spec, frames, out, scheduler=scheduler, n_workers=workers, overwrite=overwrite,
                                progress=lambda done, total, failed: prog.update(task, completed=done, total=total, failed=failed))
    out_console.print(f"{summary.localized} localized, {summary.failed} failed, {summary.skipped} already in {out} "
                      f"({summary.rows} rows; {summary.wall_s:.1f} s on {summary.where}); wrote {out}", highlight=False)


def _plot_search(plots: Path, scene, prior_pose, res) -> None:
    """heatmap.png and map.png of a result: one colour map, metres from the prior, the 68 % circle."""
    from .. import viz

    c = res.search.candidates
    vals = res.search.position_likelihood()
    p0 = np.asarray(prior_pose.position_m[:2], float)
    grid_off = np.median(np.asarray(c.positions_m)[:, :2] - p0 - np.asarray(c.grid_ij) * c.spacing_m, axis=0)
    acc = res.uncertainty.horizontal_accuracy_m if res.uncertainty is not None else None
    est = np.asarray(res.pose.position_m[:2], float) - p0
    viz.plot_heatmap(plots / "heatmap.png", c.grid_ij, c.spacing_m, vals, estimate_offset_m=est, accuracy_m=acc,
                     radius_m=res.region_radius_m, grid_offset_m=grid_off)
    viz.plot_map(plots / "map.png", scene, prior=prior_pose, estimate=res.pose, radius_m=res.region_radius_m,
                 positions_m=c.positions_m, values=vals, accuracy_m=acc)
