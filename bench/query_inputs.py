"""Query inputs, measured (issue: real query inputs).

1. Cityscapes-palette queries with people and cars, rendered from a synthetic city's
   reality and coloured as a Cityscapes segmenter would (building for stone and glass —
   Cityscapes has no glass class —, pole for metal, vegetation, sky, road, person, car):
   localized with dynamic objects read as void (the shipped preset) and, on the same
   queries, with a custom mapping that reads them as `others`. Mean / median horizontal
   and yaw errors of both.
2. A narrow mobile-mapping camera (2464x2056, fx = fy = 2380 px) and the paper's phone
   camera (1000x750, 120° diagonal) at the same poses, localized on the same scene.

Run: ``.venv/bin/python bench/query_inputs.py [--queries N]`` -> bench/results/query_inputs.json
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write_json  # noqa: E402

from semvps.camera import Intrinsics  # noqa: E402
from semvps.citymodel import synthetic  # noqa: E402
from semvps.citymodel.scene import Scene  # noqa: E402
from semvps.classes import VOID  # noqa: E402
from semvps.frames import Pose  # noqa: E402
import semvps  # noqa: E402
from semvps.localize import horizontal_error_m, yaw_error_deg  # noqa: E402
from semvps.render import RayCaster  # noqa: E402

#: materials -> the Cityscapes class a Cityscapes-trained segmenter would output
CITYSCAPES_RGB = {0: (70, 130, 180), 1: (70, 70, 70), 2: (70, 70, 70), 3: (153, 153, 153), 4: (107, 142, 35), 5: (128, 64, 128)}
PERSON_RGB, CAR_RGB = (220, 20, 60), (0, 0, 142)

DYNAMIC_AS_OTHERS_TOML = """
base = "cityscapes"
[classes]
person = "others"
rider = "others"
car = "others"
"""


def with_void(scene: Scene, object_ids: set[int]) -> Scene:
    cls = scene.face_class.copy()
    cls[np.isin(scene.face_object, list(object_ids))] = VOID
    return Scene(scene.vertices_m, scene.faces, cls, scene.origin_m, scene.crs, scene.class_set, scene.face_object, name=scene.name)


def cityscapes_query(city, pose: Pose, k: Intrinsics) -> np.ndarray:
    """RGB (H, W, 3) in the Cityscapes palette: static classes from the reality, people and cars on top."""
    peds = {d.object_id for d in city.dynamic_objects if d.kind == "pedestrian"}
    cars = {d.object_id for d in city.dynamic_objects if d.kind == "vehicle"}
    with RayCaster(city.reality) as r_all, RayCaster(with_void(city.reality, peds)) as r_p, RayCaster(with_void(city.reality, cars)) as r_c:
        lab = r_all.perspective(pose, k).labels
        is_ped = r_p.perspective(pose, k).labels == VOID
        is_car = r_c.perspective(pose, k).labels == VOID
    rgb = np.zeros((*lab.shape, 3), np.uint8)
    for c, col in CITYSCAPES_RGB.items():
        rgb[lab == c] = col
    rgb[is_ped] = PERSON_RGB
    rgb[is_car] = CAR_RGB
    return rgb


def draw_poses(city, rng, n: int) -> list[Pose]:
    """Camera 4-9 m from a random pedestrian or vehicle, looking at it (±15°): scenes where dynamic objects matter."""
    poses = []
    dyn = city.dynamic_objects
    while len(poses) < n:
        d = dyn[int(rng.integers(len(dyn)))]
        a = rng.uniform(0, 2 * np.pi)
        r = rng.uniform(4.0, 9.0)
        xy = np.array(d.center_m) + r * np.array([np.cos(a), np.sin(a)])
        if city.inside_building(xy[None])[0] or city.facade_distance_m(xy[None])[0] < 2.0 or city.near_dynamic(xy[None])[0]:
            continue
        yaw = np.degrees(np.arctan2(d.center_m[0] - xy[0], d.center_m[1] - xy[1])) + rng.uniform(-15, 15)
        poses.append(Pose((float(xy[0]), float(xy[1]), 1.5), float(yaw), float(rng.normal(0, 2)), 0.0))
    return poses


def perturb(rng, truth: Pose, err_m: float = 3.0, yaw_err_deg: float = 6.0) -> Pose:
    a = rng.uniform(0, 2 * np.pi)
    r = rng.uniform(0, err_m)
    return Pose((truth.position_m[0] + r * np.cos(a), truth.position_m[1] + r * np.sin(a), truth.position_m[2]),
                float(truth.yaw_deg + rng.uniform(-yaw_err_deg, yaw_err_deg)), truth.pitch_deg, truth.roll_deg)


def summarize(errs: list[tuple[float, float]]) -> dict:
    e = np.array(errs)
    return {"n": len(e), "mean_m": float(e[:, 0].mean()), "median_m": float(np.median(e[:, 0])), "mean_yaw_deg": float(e[:, 1].mean())}


def run(n_queries: int = 10, seed: int = 0, preset_name: str = "auto", prior_error_m: float = 8.0) -> dict:
    cfg = semvps.CONFIGS[preset_name]
    city = synthetic.make_city("street", seed)
    rng = np.random.default_rng(seed)
    phone = Intrinsics.from_fov(120, 1000, 750)
    narrow = Intrinsics(2380.0, 2380.0, 1232.0, 1028.0, 2464, 2056)
    out: dict = {"scene": "street", "seed": seed, "preset": preset_name, "prior_error_max_m": prior_error_m, "scorer": "fast + refine"}
    void_e, others_e, dyn_share = [], [], []
    phone_e, narrow_e = [], []
    with tempfile.TemporaryDirectory() as td, semvps.Localizer(city.model) as loc, \
            RayCaster(with_void(city.reality, {d.object_id for d in city.dynamic_objects})) as real_rc:
        mapping = Path(td) / "dyn_others.toml"
        mapping.write_text(DYNAMIC_AS_OTHERS_TOML)
        for i, truth in enumerate(draw_poses(city, rng, n_queries)):
            p = perturb(rng, truth, err_m=prior_error_m, yaw_err_deg=20.0)
            # the prior a phone states: uniform in a disc of prior_error_m holds 68 % within 0.82 of it; yaw uniform ±20°
            prior = semvps.Prior(position_model=tuple(city.model.to_model(np.asarray(p.position_m))), yaw_deg=p.yaw_deg,
                                 pitch_deg=p.pitch_deg, roll_deg=p.roll_deg, accuracy_m=0.82 * prior_error_m, yaw_accuracy_deg=13.6)
            png = Path(td) / f"q{i}.png"
            rgb = cityscapes_query(city, truth, phone)
            Image.fromarray(rgb).save(png)
            dyn_share.append(float((np.all(rgb == PERSON_RGB, -1) | np.all(rgb == CAR_RGB, -1)).mean()))
            for palette, errs in (("cityscapes", void_e), (str(mapping), others_e)):
                q = semvps.load_query(png, palette=palette, camera=phone)
                r = loc.localize(q, prior, cfg)
                errs.append((horizontal_error_m(r.pose, truth), yaw_error_deg(r.pose, truth)))
            for k, errs in ((phone, phone_e), (narrow, narrow_e)):
                lab = real_rc.perspective(truth, k).labels
                r = loc.localize((lab, k), prior, cfg)
                errs.append((horizontal_error_m(r.pose, truth), yaw_error_deg(r.pose, truth)))
            print(f"query {i}: dynamic share {dyn_share[-1]:.1%}; void {void_e[-1][0]:.2f} m / others {others_e[-1][0]:.2f} m; "
                  f"phone {phone_e[-1][0]:.2f} m / narrow {narrow_e[-1][0]:.2f} m")
    out["cityscapes_dynamic_as_void"] = summarize(void_e)
    out["cityscapes_dynamic_as_others"] = summarize(others_e)
    out["dynamic_pixel_share_mean"] = float(np.mean(dyn_share))
    out["camera_phone_1000x750_120deg"] = summarize(phone_e)
    out["camera_narrow_2464x2056_f2380"] = summarize(narrow_e)
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--queries", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--preset", default="auto", help="a configuration of semvps.CONFIGS")
    ap.add_argument("--prior-error-m", type=float, default=8.0, help="prior position error drawn uniformly in a disc of this radius")
    a = ap.parse_args()
    out = run(a.queries, a.seed, a.preset, a.prior_error_m)
    v, o = out["cityscapes_dynamic_as_void"], out["cityscapes_dynamic_as_others"]
    print(f"Cityscapes queries ({v['n']}, {out['dynamic_pixel_share_mean']:.1%} of pixels people/cars): dynamic as void "
          f"mean {v['mean_m']:.2f} m (median {v['median_m']:.2f}), as others mean {o['mean_m']:.2f} m (median {o['median_m']:.2f}); "
          f"ratio others/void {o['mean_m'] / max(v['mean_m'], 1e-9):.2f}")
    p, n = out["camera_phone_1000x750_120deg"], out["camera_narrow_2464x2056_f2380"]
    print(f"cameras: phone 1000x750/120° mean {p['mean_m']:.2f} m, {p['mean_yaw_deg']:.2f}°; "
          f"narrow 2464x2056 f=2380 mean {n['mean_m']:.2f} m, {n['mean_yaw_deg']:.2f}°")
    print(f"wrote {write_json('query_inputs', out)}")


if __name__ == "__main__":
    main()
