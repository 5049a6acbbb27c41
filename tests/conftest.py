from pathlib import Path

import numpy as np
import pytest

from semvps.citymodel.scene import Scene

REPO = Path(__file__).resolve().parents[1]
#: The real data the tests read (city models, reference fixtures), committed with the tests;
#: sources and licences in tests/data/SOURCES.md.
DATA_DIR = Path(__file__).resolve().parent / "data"


def data_path(*parts: str) -> Path:
    """A file under tests/data; fails (not skips) naming the path when it is missing."""
    p = DATA_DIR.joinpath(*parts)
    if not p.exists():
        pytest.fail(f"test data missing: {p} (tests/data is part of the repository; see tests/data/SOURCES.md)")
    return p


def bare_obj(scene: Scene, folder: Path) -> tuple[Path, Path]:
    """``scene`` as OBJ+MTL (``export.save_obj``) and the same file stripped of its materials and
    groups (no mtllib / usemtl / g lines), as a plain LoD2 mesh export is: (with MTL, bare)."""
    from semvps.citymodel.export import save_obj

    p = save_obj(scene, Path(folder) / f"{scene.name or 'scene'}.obj")
    lines = [ln for ln in p.read_text().splitlines() if not ln.startswith(("mtllib", "usemtl", "g "))]
    bare = p.with_name(p.stem + "_bare.obj")
    bare.write_text("\n".join(lines) + "\n")
    return p, bare


def box_scene(half_x: float = 5.0, half_y: float = 4.0, height: float = 6.0, origin=(0.0, 0.0, 0.0)) -> Scene:
    """A closed box room [-hx, hx] x [-hy, hy] x [0, h], inward-facing; class per side:
    floor 5 (others), ceiling 3 (metal), north wall 2 (glass), south 1 (stone), east 4 (foliage), west 0 (sky)."""
    hx, hy, h = half_x, half_y, height
    v = np.array([[-hx, -hy, 0], [hx, -hy, 0], [hx, hy, 0], [-hx, hy, 0], [-hx, -hy, h], [hx, -hy, h], [hx, hy, h], [-hx, hy, h]], float)
    quads = {
        5: (0, 1, 2, 3),  # floor z=0
        3: (4, 5, 6, 7),  # ceiling z=h
        2: (3, 2, 6, 7),  # north y=+hy
        1: (0, 1, 5, 4),  # south y=-hy
        4: (1, 2, 6, 5),  # east x=+hx
        0: (0, 3, 7, 4),  # west x=-hx
    }
    faces, cls = [], []
    for c, (a, b, cc, d) in quads.items():
        faces += [(a, b, cc), (a, cc, d)]
        cls += [c, c]
    return Scene(v, np.array(faces), np.array(cls, np.uint8), origin_m=np.array(origin, float), name="box")


@pytest.fixture
def box():
    return box_scene()


def block_scene(ground_z: float = 0.0) -> Scene:
    """A 200 m ground quad (others) with one closed 10x10x20 m building (stone) at x, y in [0, 10],
    and a 3 m-deep overhang (metal slab at z = 4-4.5 m) in front of its south face (y in [-3, 0])."""
    verts, faces, cls = [], [], []

    def quad(a, b, c, d, k):
        i = len(verts)
        verts.extend([a, b, c, d])
        faces.extend([(i, i + 1, i + 2), (i, i + 2, i + 3)])
        cls.extend([k, k])

    g = ground_z
    quad((-100, -100, g), (100, -100, g), (100, 100, g), (-100, 100, g), 5)

    def box(x0, y0, z0, x1, y1, z1, k):
        quad((x0, y0, z0), (x1, y0, z0), (x1, y0, z1), (x0, y0, z1), k)
        quad((x1, y0, z0), (x1, y1, z0), (x1, y1, z1), (x1, y0, z1), k)
        quad((x1, y1, z0), (x0, y1, z0), (x0, y1, z1), (x1, y1, z1), k)
        quad((x0, y1, z0), (x0, y0, z0), (x0, y0, z1), (x0, y1, z1), k)
        quad((x0, y0, z1), (x1, y0, z1), (x1, y1, z1), (x0, y1, z1), k)
        quad((x0, y0, z0), (x0, y1, z0), (x1, y1, z0), (x1, y0, z0), k)

    box(0, 0, g, 10, 10, g + 20, 1)
    box(0, -3, g + 4, 10, 0, g + 4.5, 3)
    return Scene(np.array(verts, float), np.array(faces), np.array(cls, np.uint8), name="block")


@pytest.fixture(scope="module")
def zurich():
    """The shipped Zurich LoD2 subset (CityJSON, EPSG:2056), as loaded with the default rules."""
    from semvps.citymodel.load import load_model

    return load_model(data_path("citymodels", "zurich_subset_lod2.city.json")).scene


@pytest.fixture(scope="module")
def rotterdam():
    """The shipped Rotterdam subset (CityJSON without a CRS: EPSG:7415 given)."""
    from semvps.citymodel.load import load_model

    return load_model(data_path("citymodels", "rotterdam_subset.city.json"), crs="EPSG:7415").scene


def moto_s3_bucket(prefix: str):
    """A generator for fixtures: a moto S3 server on 127.0.0.1 (the ``moto[server]`` of the test
    extra), the standard AWS variables pointing at it, and a bucket ``PREFIX-<random>`` of the
    caller's own (moto's in-process backend outlives a server, so buckets are never shared);
    yields ``s3://bucket`` and stops the server after."""
    import socket
    import uuid

    moto_server = pytest.importorskip("moto.server", reason="pip install -e '.[test]' (moto[server])")
    from semvps.db import store as S

    with socket.socket() as sk:
        sk.bind(("127.0.0.1", 0))
        port = sk.getsockname()[1]
    mp = pytest.MonkeyPatch()
    srv = moto_server.ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    srv.start()
    mp.setenv("AWS_ENDPOINT_URL", f"http://127.0.0.1:{port}")
    for k, v in (("AWS_ACCESS_KEY_ID", "testing"), ("AWS_SECRET_ACCESS_KEY", "testing"), ("AWS_DEFAULT_REGION", "us-east-1")):
        mp.setenv(k, v)
    mp.delenv("AWS_ENDPOINT_URL_S3", raising=False)
    mp.delenv("AWS_PROFILE", raising=False)
    bucket = f"{prefix}-{uuid.uuid4().hex[:8]}"
    S.filesystem(S.location(f"s3://{bucket}")).mkdir(bucket)
    try:
        yield f"s3://{bucket}"
    finally:
        mp.undo()
        srv.stop()
