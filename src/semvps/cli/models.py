"""``semvps render``, ``semvps inspect`` and ``semvps synth``: commands on one city model
(a label image of it at a pose, a report of what it holds, a generated city saved as OBJ)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer
from rich.table import Table

from .common import _TERRAIN_HELP, UserError, _angle, _class_set_option, _prior_position, load_scene, out_console, user_errors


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
    from ..camera import parse_camera
    from ..frames import Pose
    from ..render import RayCaster
    from ..search.candidates import ground_below
    from ..segment.mappings import OUTPUT_PALETTES, colorize
    from ..viz import save_png_atomic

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
    from ..citymodel.load import load_model

    with user_errors():
        paths = [Path(p) for p in model.split(",")]
        for p in paths:
            if not p.exists():
                raise UserError(f"model {str(p)!r} not found")
        from ..classes import get_class_set

        if crs is not None:
            from ..geo import validate_crs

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
    from ..db.coverage import street_positions
    from ..render import RayCaster

    with RayCaster(scene) as rc:
        return street_positions(rc, n)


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
    from ..citymodel import synthetic
    from ..citymodel.export import save_bare_obj, save_obj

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
