"""Command line: thin typer wrappers over the stage functions.

Every user-facing error is one line ``error: ...`` and exit code 2.
"""

from __future__ import annotations

import json
import math
import re
import sys
from contextlib import contextmanager
from pathlib import Path
from typing import Optional

import numpy as np
import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, ProgressColumn, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table
from rich.text import Text

#: Plain click help (rich_markup_mode None): it wraps every option's name and help at the
#: terminal's width (80 columns included) where rich's panels cut them with an ellipsis.
app = typer.Typer(add_completion=False, no_args_is_help=True, rich_markup_mode=None,
                  help="semvps: semantic visual positioning against labelled 3D city models.")
console = Console(stderr=True)
out_console = Console()


class UserError(Exception):
    pass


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
    from .api import load_scene as _load
    from .geo import validate_crs

    crs = None if crs is None else validate_crs(crs, "--crs")
    if terrain is not None and str(spec).startswith("synthetic:"):
        raise UserError(f"--terrain {terrain}: a synthetic city has its own ground; give a model file")
    return _load(spec, crs, lod=lod, rules=rules, class_set=class_set, terrain=terrain)


_TERRAIN_HELP = "GeoTIFF DTM (any CRS) as the model's ground, instead of the TIN guessed from the building bases"


def _prior_position(scene, latlon: str | None, position: str | None, names=("--prior-latlon", "--prior-position")):
    """Local-frame position from LAT,LON[,H] or E,N[,U] (model CRS), and whether a height was given."""
    from .api import scene_geo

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


@app.command()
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
    from .demo import run_demo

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
        out_console.print(f"accuracy (68 %): horizontal {u.horizontal_accuracy_m:.2f} m, yaw {u.yaw_accuracy_deg:.2f}°")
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


@app.command()
def render(
    scene: str = typer.Argument(..., help="model file/folder or synthetic:PRESET[:SEED][:model|reality]"),
    out: Path = typer.Option(..., "--out", help="output PNG (in --palette)"),
    position: Optional[str] = typer.Option(None, help="E,N[,U] in the model CRS (U default: ground + 1.5 m)"),
    latlon: Optional[str] = typer.Option(None, help="LAT,LON[,H] WGS84"),
    yaw_deg: float = typer.Option(0.0), pitch_deg: float = typer.Option(0.0), roll_deg: float = typer.Option(0.0),
    camera: Optional[str] = typer.Option(None, help="fov_deg=120,width=1000,height=750 | fx=..,fy=..,cx=..,cy=..,width=..,height=.."),
    panorama: bool = typer.Option(False, help="render an equirectangular panorama instead"),
    pano_height_px: int = typer.Option(720, help="panorama height (width = 2x)"),
    ids: bool = typer.Option(False, help="write class ids (8-bit) instead of palette colours (= --palette ids)"),
    palette: str = typer.Option(
        "materials", help="materials (the class set's own) | paper | coarse | fine | cityscapes | ade20k (what that "
        "data set's segmenter would give) | ids",
    ),
    class_set: str = typer.Option("materials", help="class set to render in: materials | coarse | fine"),
    crs: Optional[str] = typer.Option(None, help="CRS of the model where the file has none, e.g. EPSG:2326"),
    lod: Optional[str] = typer.Option(None, help="LoD to read from CityJSON/CityGML (default: highest)"),
    rules: Optional[Path] = typer.Option(None, help="material rules TOML (default: the shipped rules)"),
    terrain: Optional[Path] = typer.Option(None, help=_TERRAIN_HELP),
):
    """Render a label image (perspective or panorama) of a scene at a pose."""
    from .camera import parse_camera
    from .frames import Pose
    from .render import RayCaster
    from .search.candidates import ground_below
    from .segment.mappings import OUTPUT_PALETTES, colorize
    from .viz import save_png_atomic

    with user_errors():
        yaw, pitch, roll = _angle(yaw_deg, "--yaw-deg"), _angle(pitch_deg, "--pitch-deg", -90, 90), _angle(roll_deg, "--roll-deg")
        pal = "ids" if ids else palette.strip().lower()
        if pal not in OUTPUT_PALETTES:
            raise UserError(f"--palette {palette}: choose from {', '.join(OUTPUT_PALETTES)}")
        cs = _class_set_option(class_set)
        if cs is None:
            raise UserError("--class-set auto: render needs a class set (materials, coarse or fine)")
        sc = load_scene(scene, crs, lod, rules, class_set=cs, terrain=terrain)
        p, has_z = _prior_position(sc, latlon, position, names=("--latlon", "--position"))
        with RayCaster(sc) as rc:
            if not has_z:
                zg, ok = ground_below(rc, p[None, :2])
                p[2] = (zg[0] if ok[0] else 0.0) + 1.5
            pose = Pose(tuple(float(v) for v in p), yaw, pitch, roll)
            if panorama:
                labels = rc.panorama(pose.position_m, pano_height_px).labels
            else:
                labels = rc.perspective(pose, parse_camera(camera)).labels
        save_png_atomic(out, colorize(labels, pal, sc.class_set))
    out_console.print(f"wrote {out} ({labels.shape[1]}x{labels.shape[0]}, class set {sc.class_set.name}, palette {pal})")


def _accuracy(value: float | None, flag: str, unit: str, max_value: float) -> float | None:
    from .search.region import RegionError, check_accuracy

    try:
        return check_accuracy(value, flag, max_value=max_value, unit=unit)
    except RegionError as e:
        raise UserError(str(e)) from None


def _config(name: str, flag: str = "--preset"):
    from .api import CONFIGS

    if name not in CONFIGS:
        raise UserError(f"{flag} {name}: unknown (choose from {', '.join(CONFIGS)})")
    return CONFIGS[name]


def save_depth(path: Path, depth_m: np.ndarray) -> list[Path]:
    """``path`` (.npy, float32 metres, inf = sky) and a 16-bit PNG beside it in millimetres (0 = sky or > 65.5 m)."""
    from PIL import Image

    from .io import atomic_write
    from .render import depth_mm_uint16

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
    from .likelihood import LikelihoodParams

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
        from .uncertainty import load_temperature

        cfg = cfg.with_(params=LikelihoodParams.load(params), temperature=load_temperature(params))
    return cfg


#: db.store.DEFAULT_CACHE_DIR_BYTES (8 GiB) bounds the folder
_CACHE_DIR_HELP = "with --db: keep a disk copy of the DB objects read, at most 8 GiB (a rerun reads them from disk, not the store)"


@app.command()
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
    from . import viz
    from .api import Localizer, Prior, load_query as api_load_query
    from .io import atomic_write_json
    from .search.region import MAX_ACCURACY_M

    with user_errors():
        yaw = None if prior_yaw_deg is None else _angle(prior_yaw_deg, "--prior-yaw-deg")
        pitch, roll = _angle(prior_pitch_deg, "--prior-pitch-deg", -90, 90), _angle(prior_roll_deg, "--prior-roll-deg")
        acc = _accuracy(prior_accuracy_m, "--prior-accuracy-m", "m", MAX_ACCURACY_M)
        yacc = _accuracy(prior_yaw_accuracy_deg, "--prior-yaw-accuracy-deg", "deg", 1e6)
        vacc = _accuracy(prior_altitude_accuracy_m, "--prior-altitude-accuracy-m", "m", MAX_ACCURACY_M)
        cfg = _localize_config(preset, scorer, refine, escalate, working_width_px, camera_height_m, depth is not None, params)
        from .classes import get_class_set

        try:
            want = None if class_set.strip().lower() == "auto" else get_class_set(class_set)
        except KeyError as e:
            raise UserError(f"--class-set {class_set}: {e.args[0]} or auto") from None
        sc = load_scene(model, crs, lod, rules, class_set=want, terrain=terrain)
        q_in = api_load_query(query, palette=palette, camera=camera, unknown=unknown, exif=exif or True,
                              distortion=distortion, class_set=sc.class_set)
        if want is None:
            from .api import choose_class_set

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
            from .priors import gnss_from_nmea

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
            from .db import open_db
            from .db.mapped import db_for_class_set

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


@app.command("localize-batch")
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
    from .batch import BatchSpec, run_batch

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
    from . import viz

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


@app.command()
def inspect(
    model: str = typer.Argument(..., help="model file(s) (comma-separated) or a folder of tiles"),
    json_out: bool = typer.Option(False, "--json", help="print the report as JSON"),
    crs: Optional[str] = typer.Option(None, help="CRS where the file has none (or to override it)"),
    lod: Optional[str] = typer.Option(None, help="LoD to read (default: highest per object)"),
    rules: Optional[Path] = typer.Option(None, help="material rules TOML (default: the shipped rules of the class set)"),
    class_set: str = typer.Option("materials", help="class set to label with: materials (the paper's six) | coarse | fine"),
    streets: int = typer.Option(0, "--streets", help="also print N free street positions to try (most wall nearby)"),
    terrain: Optional[Path] = typer.Option(None, help=_TERRAIN_HELP),
):
    """Report what a city model holds: objects, triangles, CRS, bbox (model CRS and WGS84), area per class, warnings."""
    from .citymodel.load import load_model

    with user_errors():
        paths = [Path(p) for p in model.split(",")]
        for p in paths:
            if not p.exists():
                raise UserError(f"model {str(p)!r} not found")
        from .classes import get_class_set

        if crs is not None:
            from .geo import validate_crs

            crs = validate_crs(crs, "--crs")
        loaded = load_model(paths if len(paths) > 1 else paths[0], crs=crs, lod=lod, rules=rules, class_set=get_class_set(class_set),
                            terrain=terrain)
        rep = loaded.report
        if streets < 0:
            raise UserError(f"--streets {streets}: must be >= 0")
        found = _street_positions(loaded.scene, streets) if streets else []
    d = rep.to_dict()
    if streets:
        d["street_positions"] = [{"position_model": list(f.position_model_m), "latlon": f.latlon,
                                  "wall_m_within_30m": f.wall_length_m, "nearest_wall_m": f.nearest_wall_m} for f in found]
    if json_out:
        d.pop("object_ids", None)
        out_console.print_json(json.dumps(d))
        return
    tab = Table(title=f"semvps inspect — {', '.join(d['files'])}", show_header=False)
    tab.add_column("field", style="bold")
    tab.add_column("value")
    bb, ll = d.get("bbox_model"), d.get("bbox_wgs84")
    rows = [
        ("formats", ", ".join(d["formats"])), ("objects", f"{d['objects']} {d['object_types']}"),
        ("surfaces / triangles", f"{d['polygons']} / {d['triangles']}"), ("CRS", f"{d['crs']} (declared: {d['crs_declared']})"),
        ("bbox model CRS", "" if not bb else f"E {bb[0]:.1f}..{bb[3]:.1f}, N {bb[1]:.1f}..{bb[4]:.1f}, U {bb[2]:.1f}..{bb[5]:.1f}"),
        ("bbox WGS84", "" if not ll else f"lat {ll[0]:.6f}..{ll[2]:.6f}, lon {ll[1]:.6f}..{ll[3]:.6f}"),
        ("LoDs", str(d["lods"])), ("area per class (m²)", ", ".join(f"{k} {v:.0f}" for k, v in d["area_per_class_m2"].items() if v)),
        ("surfaces per rule", str(d["surfaces_per_rule"])),
        ("unlabelled / skipped", f"{d['unlabelled_surfaces']} / {d['skipped_surfaces']}"),
        ("label textures / missing", f"{len(d['label_textures'])} / {len(d['missing_textures'])}"),
        ("degenerate / non-planar / invalid", f"{d['degenerate_polygons']} / {d['nonplanar_polygons']} / {d['invalid_polygons']}"),
        ("ground added", str(d["ground_added"])), ("ground", (d.get("ground") or {}).get("description", "")),
        ("surface types", rep.surface_types_line()),
        ("warnings", str(d["warning_counts"])),
    ]
    for k, v in rows:
        tab.add_row(k, v)
    if not out_console.is_terminal:
        out_console.width = 140
    out_console.print(tab)
    for w in d["warnings"][:10]:
        out_console.print(f"[yellow]warning:[/] {w}", highlight=False)
    if len(d["warnings"]) > 10:
        out_console.print(f"... {len(d['warnings']) - 10} more warnings (see --json)")
    if streets:
        out_console.print(f"{len(found)} street positions to try (model CRS {d['crs']}, E,N,U in m; camera 1.5 m above "
                          "ground; give them to render --position or localize --prior-position):", highlight=False)
        for f in found:
            e, n, u = f.position_model_m
            ll = f" (lat {f.latlon[0]:.6f}, lon {f.latlon[1]:.6f})" if f.latlon else ""
            out_console.print(f"  --position {e:.1f},{n:.1f},{u:.1f}{ll}: {f.wall_length_m:.0f} m of wall within 30 m, "
                              f"nearest {f.nearest_wall_m:.1f} m", highlight=False)


def _street_positions(scene, n: int):
    from .db.coverage import street_positions
    from .render import RayCaster

    with RayCaster(scene) as rc:
        return street_positions(rc, n)


@app.command()
def synth(
    out: Path = typer.Option(..., "--out", help="output .obj (a .mtl is written beside it)"),
    scenario: str = typer.Option("street", help="street | foliage | alley"),
    seed: int = typer.Option(0),
    reality: bool = typer.Option(False, help="save the reality (with trees, people, vehicles) instead of the model"),
    bare_mesh: bool = typer.Option(False, "--bare-mesh", help="the buildings as one mesh, as LoD2 downloads are: no groups, "
                                   "materials nor ground"),
    unshared_vertices: bool = typer.Option(False, "--unshared-vertices", help="with --bare-mesh: every face its own vertices"),
):
    """Save a generated city as OBJ+MTL in HK1980 Grid coordinates (EPSG:2326), material names = class names."""
    from .citymodel import synthetic
    from .citymodel.export import save_bare_obj, save_obj

    with user_errors():
        if unshared_vertices and not bare_mesh:
            raise UserError("--unshared-vertices goes with --bare-mesh")
        city = synthetic.make_city(scenario, seed)
        sc = city.reality if reality else city.model
        if bare_mesh:
            save_bare_obj(sc, out, unshared=unshared_vertices)
        else:
            save_obj(sc, out)
    out_console.print(f"wrote {out} ({sc.n_faces} triangles, CRS {sc.crs}; load with --crs {sc.crs})")


@app.command()
def evaluate(
    scenario: str = typer.Option("all", help="street | foliage | alley | all, or a comma-separated list"),
    queries: int = typer.Option(30, help="queries per scenario"),
    seed: int = typer.Option(0, help="seed of the cities and of the queries"),
    noise: str = typer.Option("ideal", help="ideal | elastic:ALPHA[:SIGMA] (pixels at the working resolution)"),
    preset: str = typer.Option(
        "auto", help="configuration of the combined method (auto: region from the stated accuracy; paper-imu: the paper's fixed space)",
    ),
    out: Path = typer.Option(Path("out/evaluation"), help="run folder (resumable: finished queries are kept)"),
    methods: str = typer.Option("all", help="all | comma-separated combined,dice,jaccard,bf,skyline,gnss"),
    search: str = typer.Option("auto", help="auto (fast if available) | fast | exact"),
    params: Optional[Path] = typer.Option(None, help="likelihood params JSON from `semvps calibrate` (default: paper Table I)"),
    temperature: Optional[float] = typer.Option(None, help="posterior temperature (default: the params file's, else built in)"),
    query_source: str = typer.Option("reality", help="reality | model (the ideal case)"),
    overwrite: bool = typer.Option(False, help="redo queries already in the run folder"),
    report: Optional[Path] = typer.Option(None, help="also write a Markdown report here (plots in its img/ folder)"),
    sequences: bool = typer.Option(False, "--sequences", help="also run the sequence study (walks, a burst): single vs online vs smoothed"),
):
    """The paper's comparison (Tables III and VI) on the synthetic scenes: every method on the same queries."""
    from .evaluate import evaluate as run_evaluate
    from .evaluate.report import table_iii_markdown, table_vi_markdown, write_report, write_tables
    from .likelihood import PAPER_TABLE_I

    with user_errors():
        scen = ("street", "foliage", "alley") if scenario == "all" else tuple(s.strip() for s in scenario.split(",") if s.strip())
        ms = None if methods == "all" else tuple(m.strip() for m in methods.split(",") if m.strip())
        with progress_bar("evaluate", "queries") as upd:
            r = run_evaluate(scen, queries, seed, noise, preset, out, methods=ms, search=search,
                             params=params if params is not None else PAPER_TABLE_I, temperature=temperature,
                             query_source=query_source, overwrite=overwrite, progress=lambda d, t, msg: upd(d, t))
        s = r.summary()
        files = write_tables(s, out)
        if sequences:
            from .evaluate.sequences import sequence_study, sequences_markdown

            with progress_bar("sequences", "sequences") as upd:
                seq = sequence_study(seed=seed, out_dir=out, overwrite=overwrite, progress=lambda d, t, msg: upd(d, t))
            out_console.print(sequences_markdown(seq), highlight=False)
        if report is not None:
            files["report"] = str(write_report(out, out_md=report, calibration_path=params))
    if not out_console.is_terminal:
        out_console.width = 160
    out_console.print(table_iii_markdown(s), highlight=False)
    out_console.print(table_vi_markdown(s), highlight=False)
    c = s["groups"]["all"]["combined"]
    out_console.print(f"{len(r.records)} queries; truth inside the 68 % radius: {100 * c['coverage_68']:.0f} %; "
                      f"status ok/low_confidence/failed: {c['status']['ok']}/{c['status']['low_confidence']}/{c['status']['failed']}")
    for k, v in files.items():
        out_console.print(f"wrote {k}: {v}")


@app.command()
def calibrate(
    runs: list[Path] = typer.Argument(..., help="evaluation run folders (from `semvps evaluate`)"),
    out: Path = typer.Option(..., "--out", help="params JSON to write (give it to localize/evaluate --params)"),
    no_temperature: bool = typer.Option(False, help="fit Table I only, not the posterior temperature"),
    target_coverage: float = typer.Option(0.68, help="coverage the 68 % radius should reach"),
    class_set: str = typer.Option(
        "materials", help="class set to fit Table I in: materials (the runs' scores) | coarse (their ground truths re-rendered "
        "in the coarse set; no temperature fit)",
    ),
):
    """Fit Table I (Gaussian per metric at the ground truth) and the posterior temperature from runs."""
    from .evaluate.calibrate import CALIBRATED_SETS, calibrate_runs
    from .likelihood import PAPER_TABLE_I

    with user_errors():
        if class_set not in CALIBRATED_SETS:
            raise UserError(f"--class-set {class_set}: choose from {', '.join(CALIBRATED_SETS)} (fine keeps the paper's Table I: "
                            "the synthetic cities carry no fine-only materials)")
        cmd = " ".join(["semvps calibrate", *(str(r) for r in runs), "--out", str(out)]
                       + (["--class-set", class_set] if class_set != "materials" else [])
                       + (["--no-temperature"] if no_temperature else []))
        cal = calibrate_runs(runs, out, fit_temp=not no_temperature, target_coverage=target_coverage, class_set=class_set,
                             source=cmd)
    tab = Table(title=f"Table I from {cal.n_queries} ground truths" + (f", class set {class_set}" if class_set != "materials" else ""))
    for c in ("metric", "mean", "std", "paper mean", "paper std"):
        tab.add_column(c, justify="right")
    for m in ("dice", "jaccard", "bf"):
        g, p = getattr(cal.params, m), getattr(PAPER_TABLE_I, m)
        tab.add_row(m, f"{g.mean:.4f}", f"{g.std:.4f}", f"{p.mean:.4f}", f"{p.std:.4f}")
    out_console.print(tab)
    if cal.temperature_fit:
        t = cal.temperature_fit
        held = f"{100 * t['heldout_coverage']:.0f} %" if t.get("heldout_coverage") is not None else "n/a"
        out_console.print(f"posterior temperature {t['temperature']:g}: truth inside the 68 % radius in {100 * t['coverage']:.0f} % "
                          f"of {t['n_queries']} queries (held-out {held})")
    out_console.print(f"wrote {out}")


@app.command()
def serve(
    model: Optional[str] = typer.Option(None, help="model file/folder or synthetic:PRESET[:SEED] (loaded once, at start-up)"),
    db: Optional[str] = typer.Option(None, help="panorama DB (Zarr) built from --model, a folder or URL (s3://, gs://, az://, "
                                                "file://): candidates and panoramas from it"),
    cache_dir: Optional[Path] = typer.Option(None, help=_CACHE_DIR_HELP),
    host: str = typer.Option("127.0.0.1", help="bind address; anything but loopback needs --api-key"),
    port: int = typer.Option(8000, help="TCP port"),
    workers: int = typer.Option(2, help="localization worker threads"),
    queue_size: Optional[int] = typer.Option(None, help="requests that may wait for a worker before 503 (default 2 x workers)"),
    timeout_s: float = typer.Option(60.0, help="per-request time limit (504 past it)"),
    max_body_bytes: int = typer.Option(10_000_000, help="request body limit (413 past it)"),
    segmenter: Optional[Path] = typer.Option(None, help="ONNX segmentation model (+ sidecar config) for photos (image_kind=photo)"),
    allow_preset: Optional[list[str]] = typer.Option(
        None, "--allow-preset", help="configurations clients may ask for (repeat; default: auto, tiny, small)",
    ),
    default_preset: Optional[str] = typer.Option(None, help="configuration when a request names none (default: auto)"),
    pano_res_deg: float = typer.Option(0.25, help="candidate panorama resolution"),
    working_width_px: int = typer.Option(250, help="match at this width"),
    header_timeout_s: float = typer.Option(10.0, help="a request head must arrive within this (idle connections too)"),
    body_timeout_s: float = typer.Option(20.0, help="a request body must arrive within this (408)"),
    keep_alive_s: float = typer.Option(5.0, help="idle keep-alive connections close after this"),
    limit_concurrency: Optional[int] = typer.Option(None, help="connections beyond this get 503 (default 8 x (workers + queue) + 16)"),
    request_memory_mb: Optional[float] = typer.Option(None, help="per-request memory budget (default: from the working size)"),
    server_memory_mb: Optional[float] = typer.Option(None, help="server-wide memory budget (default 768)"),
    max_sessions: int = typer.Option(64, help="tracking sessions open at once"),
    session_ttl_s: float = typer.Option(300.0, help="a session expires this long after its last frame"),
    session_store: Optional[str] = typer.Option(
        None, help="redis://HOST:PORT/DB: keep the sessions in Redis, shared by every replica started on it (default: in this process)"),
    crs: Optional[str] = typer.Option(None, help="CRS where the model file has none, e.g. EPSG:2326"),
    terrain: Optional[Path] = typer.Option(None, help=_TERRAIN_HELP),
    api_key: Optional[str] = typer.Option(
        None, envvar="SEMVPS_API_KEY", help="clients must send it as X-API-Key (env SEMVPS_API_KEY; comma-separated: one per client)",
    ),
    log_level: str = typer.Option("info", help="uvicorn log level"),
    learn: bool = typer.Option(False, "--learn", help="learn surface changes from the traffic (off by default; needs --learn-out)"),
    learn_out: Optional[Path] = typer.Option(
        None, "--learn-out", help="with --learn: folder where POST /v1/model/updates writes updated models (never a client path)",
    ),
    learn_keep: int = typer.Option(5, "--learn-keep", help="with --learn: updated model versions kept (older ones deleted)"),
    learn_admin_keys: Optional[str] = typer.Option(
        None, "--learn-admin-keys", help="with --learn on a keyed server: the API keys (comma-separated) that may read the "
        "evidence and write (none by default)",
    ),
    learn_write_interval_s: float = typer.Option(10.0, "--learn-write-interval-s", help="with --learn: a write at most this often"),
    learn_db: bool = typer.Option(False, "--learn-db", help="with --learn and a local --db: build each written model's DB "
                                  "version beside it (only what sees a change re-rendered), verify it and swap it in while serving"),
    learn_cell_edge_m: Optional[float] = typer.Option(
        None, "--learn-cell-edge-m", help="with --learn: learn partial facade changes on wall cells of at most this edge "
        "(1.5 is a good value), written as update-model --cell-edge-m writes them (OBJ, label textures)"),
    learn_texel_m: Optional[float] = typer.Option(
        None, "--learn-texel-m", help="with --learn-cell-edge-m: texel edge of the label textures of partly changed faces "
        "(default 0.1 m)"),
    max_client_connections: int = typer.Option(16, help="open connections per client address (more are closed at once)"),
    max_client_requests: Optional[int] = typer.Option(
        None, help="requests one client (key, else address) may have admitted at once (default (workers + queue) / 2)"),
    warm_up: bool = typer.Option(True, "--warm-up/--no-warm-up",
                                 help="with --db: one self-localization at start-up, then fill the DB cache nearest its centre"),
):
    """Serve localization over HTTP (OSCP GeoPose): POST /v1/localize and /geopose, sessions, viewer at /, API docs at /docs."""
    with user_errors():
        try:
            from .service.server import serve as run_server
        except ImportError as e:
            raise UserError(f"semvps serve needs the service extra: pip install 'semvps[service]' ({e.name} is missing)") from None
        if model is None:
            raise UserError("give --model MODEL (a model file/folder or synthetic:PRESET[:SEED]); --db DB reads panoramas built from it")
        if crs is not None:
            from .geo import validate_crs

            crs = validate_crs(crs, "--crs")
        if not model.startswith("synthetic:") and not Path(model).exists():
            raise UserError(f"model {model!r} not found")
        if db is not None and "://" not in db and not Path(db).exists():  # a URL is opened (and checked) at start-up
            raise UserError(f"panorama DB {db} not found")
        if segmenter is not None and not segmenter.exists():
            raise UserError(f"segmenter {segmenter} not found")
        if cache_dir is not None and db is None:
            raise UserError("--cache-dir is used only with --db (it keeps a disk copy of the DB's objects)")
        if terrain is not None and model.startswith("synthetic:"):
            raise UserError(f"--terrain {terrain}: a synthetic city has its own ground; give a model file")
        if terrain is not None and not terrain.is_file():
            raise UserError(f"--terrain {terrain}: no such file")
        for name in allow_preset or ():
            _config(name, "--allow-preset")
        if default_preset is not None:
            _config(default_preset, "--default-preset")
        if learn and learn_out is None:
            raise UserError("--learn needs --learn-out DIR: the folder where POST /v1/model/updates writes the updated models")
        if learn_out is not None and not learn:
            raise UserError("--learn-out is used only with --learn (learning is off by default)")
        if learn_db and not (learn and db is not None):
            raise UserError("--learn-db needs --learn (with --learn-out DIR) and --db DB: the served DB follows the learnt models")
        if learn_cell_edge_m is not None and not learn:
            raise UserError("--learn-cell-edge-m needs --learn (with --learn-out DIR)")
        if learn_cell_edge_m is not None and not learn_cell_edge_m > 0:
            raise UserError(f"--learn-cell-edge-m {learn_cell_edge_m}: must be > 0 (metres)")
        if learn_texel_m is not None and learn_cell_edge_m is None:
            raise UserError("--learn-texel-m is used only with --learn-cell-edge-m (label textures of partly changed faces)")
        if learn_texel_m is not None and not learn_texel_m > 0:
            raise UserError(f"--learn-texel-m {learn_texel_m}: must be > 0 (metres)")
        mb = 2**20
        code = run_server(model, host=host, port=port, api_key=api_key, workers=workers, queue_size=queue_size,
                          timeout_s=timeout_s, max_body_bytes=max_body_bytes, crs=crs, terrain=terrain, db=db,
                          db_cache_dir=cache_dir, segmenter=segmenter, allowed_presets=allow_preset, default_preset=default_preset,
                          pano_res_deg=pano_res_deg,
                          log_level=log_level, header_timeout_s=header_timeout_s, body_timeout_s=body_timeout_s,
                          keep_alive_s=keep_alive_s, limit_concurrency=limit_concurrency,
                          request_memory_bytes=None if request_memory_mb is None else int(request_memory_mb * mb),
                          server_memory_bytes=None if server_memory_mb is None else int(server_memory_mb * mb),
                          working_width_px=working_width_px, max_sessions=max_sessions, session_ttl_s=session_ttl_s,
                          session_store=session_store,
                          learn_out=learn_out if learn else None, warm_up=warm_up, learn_keep=learn_keep,
                          learn_admin_keys=learn_admin_keys, learn_write_interval_s=learn_write_interval_s,
                          learn_db=learn_db, learn_cell_edge_m=learn_cell_edge_m, learn_texel_m=learn_texel_m,
                          max_client_connections=max_client_connections, max_client_requests=max_client_requests)
    if code:
        fail("the service did not start (the log above says why)")


class _RateColumn(ProgressColumn):
    """positions/s of a task (rich's own speed estimate)."""

    def render(self, task) -> Text:
        return Text("" if task.speed is None else f"{task.speed:.1f} positions/s", style="cyan")


@contextmanager
def db_progress_bar(label: str):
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


def _class_set_option(name: str, flag: str = "--class-set"):
    """None for auto, else the named class set (one-line error naming the flag)."""
    from .classes import get_class_set

    if name.strip().lower() == "auto":
        return None
    try:
        return get_class_set(name.strip().lower())
    except KeyError as e:
        raise UserError(f"{flag} {name}: {e.args[0]} or auto") from None


def _build_scene(spec: str, crs, lod, class_set: str, terrain: Path | None = None):
    """The scene ``semvps build`` renders: in the named class set, or (auto) in the one
    ``localize --class-set auto`` picks for it with a generic segmenter."""
    from .classcompat import choose_for_generic_segmenter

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


@app.command()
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
        None, "--update", help="follow the existing DB to --model UPDATED instead of building: only the positions whose "
        "panoramas see a changed face are re-rendered (as semvps db update; resumable)"),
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
    from .db import Area, build_database, build_tiled
    from .api import scene_geo
    from .io import atomic_write_json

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


db_app = typer.Typer(no_args_is_help=True, rich_markup_mode=None, help="Inspect and check panorama DBs.")
app.add_typer(db_app, name="db")


@db_app.command("info")
def db_info_cmd(
    db: str = typer.Argument(..., help="the DB: a folder (DB.zarr) or URL (s3://, gs://, az://, file://)"),
    as_json: bool = typer.Option(False, "--json", help="print the full info as JSON"),
):
    """What a DB holds: positions, levels, grid, CRS, bounds, size, provenance; a tiled DB's tiles."""
    from .db import db_info, is_catalog, tiled_info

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
    from .db import is_catalog, verify_database, verify_tiled
    from .io import atomic_write_json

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
    """Follow a label update of the model: re-render only the positions whose panoramas see a changed face (resumable)."""
    from .db import is_catalog
    from .db import store as S
    from .db.follow import GIVE_UP_SHARE, changed_triangles, faces_matching, update_database
    from .io import atomic_write_json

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
        with db_progress_bar("re-rendering") as upd:
            rep = update_database(db, new, old_scene=old, changed_faces=faces, model_files=_model_files([model]),
                                  n_workers=workers, progress=upd)
        if json_out:
            atomic_write_json(json_out, rep.to_json())
    if rep.noop:
        out_console.print(f"{db}: already rendered from this model; nothing to do")
        return
    seen = (f"most positions see one (over {int(100 * GIVE_UP_SHARE)} % of a sample), so all" if rep.rerender_all
            else f"{rep.n_affected} of {rep.n_positions} positions see one")
    resumed = f" (resumed, {rep.n_already_done} were done)" if rep.resumed else ""
    out_console.print(f"updated {db}: {rep.faces_changed} faces changed; {seen}, re-rendered {rep.n_rerendered}{resumed} "
                      f"in {rep.seconds:.1f} s (search {rep.seconds_search:.1f} s, render {rep.seconds_render:.1f} s)")


def _register_engine_commands() -> None:
    """Commands whose typer wrappers live beside their engine packages (thin, like the rest)."""
    from .track.cli import track_command

    app.command("track")(track_command)
    try:
        from .update.cli import update_model_command
    except ImportError:  # pragma: no cover - the update package is optional while it is being written
        return
    app.command("update-model")(update_model_command)


_register_engine_commands()


def main() -> None:  # pragma: no cover
    app()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(app())
