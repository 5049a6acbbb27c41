"""Real query inputs: label images, cameras (EXIF, lens distortion), working resolution.

A query is a material label image (uint8 class ids, 255 = void) plus the intrinsics of the
camera that took it (paper §3.5). This module reads what people actually have:

* label PNGs as class ids (indexed / greyscale 8-bit), in the paper's palette, in the
  Cityscapes or ADE20K palettes (mapped to materials by the presets of
  :mod:`semvps.segment.mappings`), or in any palette described by a TOML mapping;
* cameras from a spec (``fov_deg=..`` / ``fx=..``), from a photo's EXIF, with Brown-Conrady
  lens distortion removed;
* a working resolution (e.g. 250 px wide) with the intrinsics scaled to match. The
  boundary-F threshold scales by itself: the metrics' default tolerance is 0.75 % of the
  image diagonal, so it is the same fraction of the image at any working width.

All input errors are :class:`QueryError` (a ``ValueError``) and name the file and the
problem. Nothing here runs at import time.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

import numpy as np

from .camera import Intrinsics, parse_camera, parse_key_values
from .classes import MATERIALS, VOID, ClassSet
from .errors import QueryError  # defined there, re-exported here


#: Largest label image / photo accepted, in pixels (checked from the header, before decoding).
DEFAULT_MAX_PIXELS = 50_000_000
PALETTES = ("auto", "ids", "materials", "paper", "coarse", "fine", "cityscapes", "ade20k")
_PNG_SIG = b"\x89PNG\r\n\x1a\n"


@dataclass(frozen=True)
class LabelImage:
    """A decoded label image: ``labels`` (H, W) uint8 class ids of the class set, VOID = 255.

    ``source`` says how it was read (e.g. ``"rgb:cityscapes (auto)"``); ``unknown_colors``
    holds the colours (or single-channel values) that were not in the palette, with their
    pixel counts (they are VOID when ``unknown="void"``). ``producible_classes`` holds the
    ids of the class set that the image's source can ever produce when it was read through a
    palette mapping (Cityscapes, ADE20K, a TOML mapping: Cityscapes can produce no glass),
    None when every class is possible (class ids, the class set's own palette).
    """

    labels: np.ndarray
    source: str
    warnings: tuple[str, ...] = ()
    unknown_colors: dict = field(default_factory=dict)
    producible_classes: tuple[int, ...] | None = None


# --- opening images safely ---------------------------------------------------------------


def _name(src) -> str:
    if isinstance(src, (str, Path)):
        return str(src)
    return str(getattr(src, "name", "<image stream>"))


def _png_header(src) -> tuple[int, int, int, int] | None:
    """(width, height, bit depth, colour type) from a PNG's IHDR, or None if not a PNG."""
    try:
        if isinstance(src, (str, Path)):
            with open(src, "rb") as f:
                head = f.read(33)
        else:
            pos = src.tell()
            head = src.read(33)
            src.seek(pos)
    except OSError:
        return None
    if len(head) < 33 or head[:8] != _PNG_SIG or head[12:16] != b"IHDR":
        return None
    w, h = int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
    return w, h, head[24], head[25]


def open_image(src: str | Path | BinaryIO, max_pixels: int = DEFAULT_MAX_PIXELS, what: str = "image"):
    """Open an image lazily (PIL reads only the header) and refuse it before decoding when
    it is missing, not an image, or larger than ``max_pixels``. Returns the PIL image."""
    from PIL import Image, UnidentifiedImageError

    name = _name(src)
    if max_pixels < 1:
        raise QueryError(f"max_pixels must be >= 1, got {max_pixels}")
    # PIL refuses images over 2 x MAX_IMAGE_PIXELS at open (and warns above it); keep its
    # limit at least ours so that it only ever fires for images we refuse anyway.
    if Image.MAX_IMAGE_PIXELS is not None and Image.MAX_IMAGE_PIXELS < max_pixels:
        Image.MAX_IMAGE_PIXELS = int(max_pixels)
    hdr = _png_header(src)
    if hdr is not None and hdr[0] * hdr[1] > max_pixels:
        raise QueryError(f"{what} {name} is {hdr[0]}x{hdr[1]} = {hdr[0] * hdr[1] / 1e6:.1f} MP, over the limit of "
                         f"{max_pixels / 1e6:.1f} MP (refused before decoding)")
    try:
        im = Image.open(src)
    except FileNotFoundError:
        raise QueryError(f"{what} {name} does not exist") from None
    except Image.DecompressionBombError as e:
        raise QueryError(f"{what} {name} is too large: {e} (limit {max_pixels / 1e6:.1f} MP)") from None
    except UnidentifiedImageError:
        raise QueryError(f"{what} {name} is not an image PIL can read (expected PNG, or JPEG for photos)") from None
    except (OSError, SyntaxError, ValueError) as e:
        raise QueryError(f"cannot open {what} {name}: {e}") from None
    w, h = im.size
    if w * h > max_pixels:
        im.close()
        raise QueryError(f"{what} {name} is {w}x{h} = {w * h / 1e6:.1f} MP, over the limit of "
                         f"{max_pixels / 1e6:.1f} MP (refused before decoding)")
    return im


def decode_image(im, name: str, what: str = "image"):
    """Decode a lazily opened image; truncated / corrupt files raise QueryError naming the file."""
    try:
        im.load()
    except (OSError, SyntaxError, ValueError, EOFError, zlib.error) as e:
        raise QueryError(f"{what} {name} is truncated or corrupt: {e}") from None
    return im


# --- label images ------------------------------------------------------------------------


def read_label_image(
    path: str | Path | BinaryIO,
    palette="auto",
    unknown: str = "error",
    class_set: ClassSet = MATERIALS,
    max_pixels: int = DEFAULT_MAX_PIXELS,
) -> LabelImage:
    """Read a label image into class ids of ``class_set`` (VOID = 255).

    ``palette``:

    * ``"ids"``: a single-channel 8-bit PNG (greyscale or indexed; the palette of an indexed
      PNG is ignored) whose values are class ids (< n classes, or 255 = void).
    * ``"materials"``: colours of ``class_set``'s palette (white = void); a greyscale PNG is
      read as ids.
    * ``"cityscapes"`` / ``"ade20k"``: those data sets' colour tables, mapped to materials by
      the presets (dynamic objects -> void); a greyscale PNG holds Cityscapes train ids
      (255 = ignore) / ADE20K SceneParsing ids (1..150, 0 = other = void).
    * a ``.toml`` (or ``.json``) mapping file, or a :class:`~semvps.segment.mappings.Mapping`.
    * ``"auto"`` (default): greyscale / indexed -> ids; RGB -> whichever of the materials,
      Cityscapes and ADE20K palettes explains the most pixels (materials on a tie).

    ``unknown``: ``"error"`` raises :class:`QueryError` listing the colours (or values) not in
    the palette with their pixel counts; ``"void"`` makes them void and adds a warning.
    Fully transparent pixels are void. 16-bit images, images over ``max_pixels`` (refused
    from the header, before decoding) and truncated files raise :class:`QueryError`.
    """
    from .segment import mappings as mp

    name = _name(path)
    if unknown not in ("error", "void"):
        raise QueryError(f"unknown must be 'error' or 'void', got {unknown!r}")
    mapping = _palette_mapping(palette, class_set)
    hdr = _png_header(path)
    if hdr is not None and hdr[2] == 16:
        raise QueryError(f"label image {name} is a 16-bit PNG; label images must be 8-bit (class ids or an 8-bit palette)")
    im = open_image(path, max_pixels, "label image")
    try:
        fmt = im.format or ""
        mode = im.mode
        if mode in ("I;16", "I;16B", "I;16L", "I;16N", "I", "F"):
            raise QueryError(f"label image {name} has {'16' if mode.startswith('I;16') else '32'}-bit pixels (mode {mode}); "
                             "label images must be 8-bit (class ids or an 8-bit palette)")
        if mode not in ("L", "LA", "P", "PA", "RGB", "RGBA"):
            raise QueryError(f"label image {name} has unsupported pixel mode {mode!r} (expected 8-bit greyscale, indexed or RGB)")
        decode_image(im, name, "label image")
        warnings: list[str] = []
        if fmt.upper() in ("JPEG", "MPO", "WEBP"):
            warnings.append(f"{name} is {fmt}: lossy compression changes label colours; save label images as PNG")
        single = mode in ("L", "LA") or (mode in ("P", "PA") and palette in ("auto", "ids"))
        if single:
            alpha = None
            if mode in ("LA", "PA"):
                alpha = np.asarray(im.getchannel("A")) > 0
                values = np.asarray(im.getchannel(0))
            else:
                values = np.asarray(im)
            if mode.startswith("P") and palette == "auto":
                w = _indexed_palette_disagrees(im, values, class_set)
                if w:
                    warnings.append(f"{name}: {w}")
            if mapping is None:  # auto / ids
                mapping = mp.materials_mapping(class_set)
                how = "ids"
                producible = None
            else:
                how = f"ids:{mapping.name}"
                producible = producible_classes(mapping, class_set)
            labels, unk = mp.map_ids(values, mapping, class_set)
            if alpha is not None:
                labels[~alpha] = VOID
                unk = _recount(values, alpha, unk)
            if unk:
                hint = ""
                if mode.startswith("P"):
                    hint = (" (if this is a colour image saved as an indexed PNG, pass palette='materials' "
                            "(or cityscapes, ade20k, coarse, a mapping file) to read its colours)")
                valid_desc = _valid_ids_desc(mapping, class_set)
                msg = (f"label image {name}: values not in {how} ({valid_desc}): "
                       f"{mp.describe_counts(unk)}{hint}")
                labels = _unknown_policy(labels, unknown, msg, warnings)
            return LabelImage(labels, how, tuple(warnings), dict(unk), producible)

        # colour image
        rgba = np.asarray(im.convert("RGBA")) if mode != "RGB" else None
        rgb = np.asarray(im) if rgba is None else rgba[..., :3]
        valid = None if rgba is None else rgba[..., 3] > 0
        if mapping is None:
            if palette == "ids":
                raise QueryError(f"label image {name} is a colour image (mode {mode}) but palette='ids' expects "
                                 "single-channel class ids; pass palette='auto' (or materials, cityscapes, ade20k, coarse)")
            labels, unk, amb, used = _auto_palette(rgb, valid, class_set)
            how = f"rgb:{used.name} (auto)"
        else:
            used = mapping
            labels, unk, amb = mp.map_colors(rgb, mapping, class_set, valid)
            how = f"rgb:{mapping.name}"
        for c, (names, n) in amb.items():
            warnings.append(f"{name}: colour {c} is shared by {' and '.join(repr(x) for x in names)} in the "
                            f"{used.name} palette, which map to different materials; {n} px read as void "
                            "(use single-channel id PNGs to avoid this)")
        if unk:
            hint = " (JPEG compression changes colours; save label images as PNG)" if fmt.upper() == "JPEG" else ""
            msg = f"label image {name}: {len(unk)} colours not in the {used.name} palette: {mp.describe_counts(unk)}{hint}"
            labels = _unknown_policy(labels, unknown, msg, warnings)
        return LabelImage(labels, how, tuple(warnings), dict(unk), producible_classes(used, class_set))
    finally:
        im.close()


def producible_classes(mapping, class_set: ClassSet = MATERIALS) -> tuple[int, ...] | None:
    """The ids of ``class_set`` a source speaking ``mapping`` can ever produce (sorted), or
    None when it can produce every class (the class set's own palette / ids): what
    :mod:`semvps.classcompat` needs to know about a query's source
    (:meth:`semvps.segment.mappings.Mapping.output_classes`)."""
    out = tuple(sorted(int(c) for c in mapping.output_classes(class_set)))
    return None if set(out) >= set(range(class_set.n)) else out


def _palette_mapping(palette, class_set: ClassSet):
    """None for 'auto'/'ids' (decided per image), else the Mapping the palette names."""
    from .segment import mappings as mp

    if isinstance(palette, mp.Mapping):
        return palette
    if isinstance(palette, str) and palette in ("auto", "ids"):
        return None
    if isinstance(palette, (str, Path)):
        return mp.resolve_mapping(palette, class_set)
    raise QueryError(f"palette must be one of {', '.join(PALETTES)} or a mapping file path, got {palette!r}")


def _auto_palette(rgb, valid, class_set):
    """The palette of :func:`semvps.segment.mappings.auto_candidates` that explains the most
    pixels (the first on a tie), read into ``class_set`` whichever set it is."""
    from .segment import mappings as mp

    best = None
    for m in mp.auto_candidates(class_set):
        labels, unk, amb = mp.map_colors(rgb, m, class_set, valid)
        bad = sum(unk.values())
        if best is None or bad < best[0]:
            best = (bad, labels, unk, amb, m)
        if bad == 0:
            break
    _, labels, unk, amb, m = best
    return labels, unk, amb, m


def _indexed_palette_disagrees(im, values, class_set) -> str | None:
    """When an indexed PNG's colours are the class set's palette but at other indices."""
    pal = im.getpalette()
    if not pal:
        return None
    pal = np.asarray(pal, dtype=np.int32).reshape(-1, 3)
    used = np.unique(values)
    colors = {tuple(int(x) for x in c): i for i, c in enumerate(class_set.colors_rgb)}
    wrong = []
    for v in used.tolist():
        if v >= len(pal) or v == VOID:
            continue
        cid = colors.get(tuple(int(x) for x in pal[v]))
        if cid is None:
            return None  # not the class palette at all: nothing to say
        if cid != v:
            wrong.append((v, class_set.names[cid]))
    if not wrong:
        return None
    w = ", ".join(f"index {v} is coloured as {n}" for v, n in wrong[:6])
    return (f"indexed PNG read as class ids, but its palette disagrees ({w}); pass palette='materials' "
            "to read it by colour instead")


def _recount(values, alpha, unk):
    if not unk:
        return unk
    out = {}
    for v in unk:
        c = int(np.count_nonzero((values == v) & alpha))
        if c:
            out[v] = c
    return out


def _valid_ids_desc(mapping, class_set) -> str:
    keys = sorted(mapping.id_table(class_set))
    if not keys:
        return "none"
    runs, start, prev = [], keys[0], keys[0]
    for k in keys[1:] + [None]:
        if k is not None and k == prev + 1:
            prev = k
            continue
        runs.append(f"{start}" if start == prev else f"{start}..{prev}")
        if k is not None:
            start = prev = k
    return "valid: " + ", ".join(runs)


def _unknown_policy(labels, unknown: str, msg: str, warnings: list[str]):
    if unknown == "error":
        raise QueryError(msg + "; pass unknown='void' to read them as void")
    warnings.append(msg + "; read as void")
    return labels


def labels_from_array(labels, class_set: ClassSet = MATERIALS) -> np.ndarray:
    """Check an in-memory (H, W) class-id array: uint8-able, ids < n or VOID."""
    a = np.asarray(labels)
    if a.ndim != 2 or a.size == 0:
        raise QueryError(f"labels must be a non-empty (H, W) array, got shape {a.shape}")
    if not np.issubdtype(a.dtype, np.integer):
        raise QueryError(f"labels must be integers, got {a.dtype}")
    bad = (a != VOID) & ((a < 0) | (a >= class_set.n))
    if bad.any():
        vals, counts = np.unique(a[bad], return_counts=True)
        lst = ", ".join(f"{v}: {c} px" for v, c in zip(vals.tolist()[:12], counts.tolist()[:12]))
        raise QueryError(f"labels hold values not in class set {class_set.name!r} (0..{class_set.n - 1}, {VOID} = void): {lst}")
    return a.astype(np.uint8)


# --- cameras: EXIF -----------------------------------------------------------------------

_EXIF_IFD = 0x8769
_TAG_ORIENTATION = 0x0112
_TAG_FOCAL = 0x920A
_TAG_F35 = 0xA405
_TAG_FPX = 0xA20E
_TAG_FPY = 0xA20F
_TAG_FPUNIT = 0xA210
_TAG_PIXX = 0xA002
_TAG_PIXY = 0xA003
_FP_UNIT_MM = {1: 25.4, 2: 25.4, 3: 10.0, 4: 1.0, 5: 1e-3}  # EXIF: 2 inch (default), 3 cm; 4 mm, 5 µm (Exif 3)
_DIAG_35MM = math.hypot(36.0, 24.0)


def _num(v) -> float | None:
    if v is None:
        return None
    if isinstance(v, (tuple, list)):
        if len(v) == 2 and all(isinstance(x, (int, float)) for x in v):
            v = v[0] / v[1] if v[1] else float("nan")
        elif len(v) == 1:
            v = v[0]
        else:
            return None
    try:
        f = float(v)
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    return f if math.isfinite(f) and f > 0 else None


def exif_camera(source, sensor_width_mm: float | None = None) -> tuple[Intrinsics, str]:
    """Intrinsics from a photo's EXIF and a note on how they were found.

    ``source``: a path, a binary stream or a PIL image. The intrinsics are for the image as
    displayed (EXIF Orientation applied, so a portrait photo stored sideways gives a portrait
    camera), square pixels, principal point at the centre. Sources, most exact first:

    1. ``FocalLength`` (mm) with ``FocalPlaneXResolution`` / ``FocalPlaneResolutionUnit``
       (pixels per unit on the sensor; rescaled when the stored image was resized from
       ``PixelXDimension``);
    2. ``FocalLength`` with ``sensor_width_mm`` (the sensor's extent along the stored image's
       x axis, for the full stored frame);
    3. ``FocalLengthIn35mmFilm``, read by the diagonal convention (CIPA DC-008): the focal
       length giving the same diagonal field of view on a 36x24 mm frame.

    Raises :class:`QueryError` when the EXIF has none of them.
    """
    from PIL import Image

    own = not isinstance(source, Image.Image)
    im = open_image(source, what="photo") if own else source
    try:
        name = _name(source) if own else str(getattr(source, "filename", "") or "<image>")
        exif = im.getexif()
        sub = exif.get_ifd(_EXIF_IFD) if exif else {}
        w, h = im.size
        orient = exif.get(_TAG_ORIENTATION, 1) if exif else 1
    finally:
        if own:
            im.close()
    transposed = orient in (5, 6, 7, 8)
    f_mm = _num(sub.get(_TAG_FOCAL))
    f35 = _num(sub.get(_TAG_F35))
    fpx, fpy, unit = _num(sub.get(_TAG_FPX)), _num(sub.get(_TAG_FPY)), sub.get(_TAG_FPUNIT, 2)
    fx = fy = None
    note = ""
    if f_mm and fpx and unit in _FP_UNIT_MM:
        per_mm_x = fpx / _FP_UNIT_MM[unit]
        per_mm_y = (fpy or fpx) / _FP_UNIT_MM[unit]
        px_w, px_h = _num(sub.get(_TAG_PIXX)), _num(sub.get(_TAG_PIXY))
        sx = w / px_w if px_w else 1.0
        sy = h / px_h if px_h else sx
        fx, fy = f_mm * per_mm_x * sx, f_mm * per_mm_y * sy
        per = "inch" if unit in (1, 2) else {3: "cm", 4: "mm", 5: "um"}[unit]
        note = f"EXIF FocalLength {f_mm:g} mm x FocalPlaneXResolution {fpx:g}/{per}"
    elif f_mm and sensor_width_mm:
        if not (math.isfinite(sensor_width_mm) and sensor_width_mm > 0):
            raise QueryError(f"sensor_width_mm must be finite and > 0, got {sensor_width_mm}")
        fx = fy = f_mm / float(sensor_width_mm) * w
        note = f"EXIF FocalLength {f_mm:g} mm on a {sensor_width_mm:g} mm wide sensor"
    elif f35:
        fx = fy = f35 * math.hypot(w, h) / _DIAG_35MM
        note = f"EXIF FocalLengthIn35mmFilm {f35:g} mm (diagonal convention)"
    if fx is None:
        if not exif:
            have = "no EXIF at all"
        else:
            have = f"FocalLength {f_mm:g} mm but no FocalPlaneXResolution or sensor width" if f_mm else "no focal length tags"
        raise QueryError(f"{name}: cannot get the camera from EXIF ({have}); it needs FocalLengthIn35mmFilm, "
                         "or FocalLength with FocalPlaneXResolution or a sensor width; "
                         "or give the camera as fov_deg=..,width=..,height=.. or fx=..,fy=..,cx=..,cy=..")
    if transposed:
        w, h, fx, fy = h, w, fy, fx
    k = Intrinsics(fx, fy, w / 2.0, h / 2.0, int(w), int(h))
    if not (1.0 < k.diagonal_fov_deg < 179.0):
        raise QueryError(f"{name}: EXIF gives an implausible camera ({note}: diagonal FOV {k.diagonal_fov_deg:.1f}°)")
    return k, note + (f"; orientation {orient} (transposed)" if transposed else "")


def intrinsics_from_exif(path_or_image, sensor_width_mm: float | None = None) -> Intrinsics:
    """Intrinsics from a photo's EXIF; see :func:`exif_camera`."""
    return exif_camera(path_or_image, sensor_width_mm)[0]


# --- cameras: specs ----------------------------------------------------------------------


def camera_from_spec(spec: str | Intrinsics | None, width: int, height: int) -> Intrinsics:
    """A camera spec for an image of ``width`` x ``height``.

    ``spec`` is :func:`semvps.camera.parse_camera`'s syntax (``fov_deg=..`` or
    ``fx=..,fy=..,cx=..,cy=..``, optional ``width``/``height``), or an :class:`Intrinsics`.
    A missing size is the image's; a camera given for another resolution of the same aspect
    ratio is scaled to the image; any other size mismatch is an error.
    """
    if spec is None or (isinstance(spec, str) and not spec.strip()):
        return Intrinsics.from_fov(120.0, width, height)
    if isinstance(spec, Intrinsics):
        k = spec
    elif isinstance(spec, str):
        keys = {p.split("=", 1)[0].strip() for p in spec.split(",") if "=" in p}
        s = spec
        if "width" not in keys:
            s += f",width={width}"
        if "height" not in keys:
            s += f",height={height}"
        try:
            k = parse_camera(s)
        except ValueError as e:
            raise QueryError(str(e)) from None
    else:
        raise QueryError(f"camera must be a spec string or Intrinsics, got {type(spec).__name__}")
    return fit_intrinsics(k, width, height)


def fit_intrinsics(k: Intrinsics, width: int, height: int) -> Intrinsics:
    """``k`` at the image size ``width`` x ``height`` (same aspect ratio, within a pixel)."""
    if (k.width, k.height) == (width, height):
        return k
    factor = width / k.width
    if abs(k.height * factor - height) > max(1.0, 0.002 * height):
        raise QueryError(f"camera is {k.width}x{k.height} but the image is {width}x{height} "
                         "(different aspect ratio); give the camera for the image's size")
    s = k.scaled(factor)
    return Intrinsics(s.fx, s.fy * height / s.height, s.cx, s.cy * height / s.height, width, height)


# --- lens distortion ---------------------------------------------------------------------


@dataclass(frozen=True)
class BrownConrady:
    """Brown-Conrady lens distortion in OpenCV's model and order (k1, k2, p1, p2, k3),
    for normalised image coordinates (x, y) = ((u - cx) / fx, (v - cy) / fy)."""

    k1: float = 0.0
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0
    k3: float = 0.0

    def __post_init__(self) -> None:
        for k in ("k1", "k2", "p1", "p2", "k3"):
            v = getattr(self, k)
            try:
                ok = math.isfinite(float(v))
            except (TypeError, ValueError):
                ok = False
            if not ok:
                raise QueryError(f"distortion {k} must be a finite number, got {v!r}")

    @property
    def coeffs(self) -> np.ndarray:
        return np.array([self.k1, self.k2, self.p1, self.p2, self.k3], dtype=np.float64)

    @property
    def is_zero(self) -> bool:
        return not np.any(self.coeffs)

    @classmethod
    def parse(cls, spec) -> "BrownConrady":
        """``"k1=-0.1,k2=0.01"``, a dict, a sequence of up to 5 numbers or a BrownConrady."""
        if isinstance(spec, BrownConrady):
            return spec
        if isinstance(spec, dict):
            bad = sorted(set(spec) - {"k1", "k2", "p1", "p2", "k3"})
            if bad:
                raise QueryError(f"distortion: unknown keys {bad} (allowed: k1, k2, p1, p2, k3)")
            return cls(**{k: float(v) for k, v in spec.items()})
        if isinstance(spec, str):
            return cls.parse(parse_key_values(spec, "distortion", QueryError, " (k1, k2, p1, p2, k3)"))
        vals = list(spec)
        if not 1 <= len(vals) <= 5:
            raise QueryError(f"distortion: expected 1..5 coefficients (k1, k2, p1, p2, k3), got {len(vals)}")
        return cls(*[float(v) for v in vals])


def _cv_K(K) -> np.ndarray:
    """Our pixel-centre-at-+0.5 camera matrix -> OpenCV's (pixel centres at integers)."""
    m = np.array(K.K if isinstance(K, Intrinsics) else K, dtype=np.float64).copy()
    if m.shape != (3, 3):
        raise QueryError(f"camera matrix must be 3x3, got {m.shape}")
    m[0, 2] -= 0.5
    m[1, 2] -= 0.5
    return m


def undistort_image(image: np.ndarray, K, dist, interpolation: str = "linear", fill=0) -> np.ndarray:
    """Remove lens distortion: the output is the image an ideal pinhole camera with the same
    ``K`` would take (same size). Pixels whose source falls outside become ``fill``."""
    import cv2

    d = BrownConrady.parse(dist)
    img = np.asarray(image)
    if d.is_zero:
        return img.copy()
    h, w = img.shape[:2]
    if isinstance(K, Intrinsics) and (K.width, K.height) != (w, h):
        raise QueryError(f"camera is {K.width}x{K.height} but the image is {w}x{h}")
    kc = _cv_K(K)
    mx, my = cv2.initUndistortRectifyMap(kc, d.coeffs, None, kc, (w, h), cv2.CV_32FC1)
    flag = {"nearest": cv2.INTER_NEAREST, "linear": cv2.INTER_LINEAR}[interpolation]
    return cv2.remap(img, mx, my, flag, borderMode=cv2.BORDER_CONSTANT, borderValue=fill)


def undistort_labels(labels: np.ndarray, K, dist) -> np.ndarray:
    """Undistort a label image (nearest neighbour; labels stay labels). The output uses the
    same ``K``; pixels with no source become VOID."""
    a = np.asarray(labels)
    if a.ndim != 2:
        raise QueryError(f"labels must be (H, W), got shape {a.shape}")
    return undistort_image(a.astype(np.uint8), K, dist, "nearest", VOID)


# --- working resolution ------------------------------------------------------------------


def resample_labels_nearest(labels: np.ndarray, width: int, height: int) -> np.ndarray:
    """Nearest-neighbour resample by pixel centres (labels stay labels)."""
    h, w = labels.shape[:2]
    rows = np.minimum(((np.arange(height) + 0.5) * h / height).astype(np.int64), h - 1)
    cols = np.minimum(((np.arange(width) + 0.5) * w / width).astype(np.int64), w - 1)
    return labels[rows[:, None], cols[None, :]]


def to_working_resolution(labels: np.ndarray, intrinsics: Intrinsics, width_px: int) -> tuple[np.ndarray, Intrinsics]:
    """Resample labels to ``width_px`` wide (height by the aspect ratio), nearest neighbour,
    with the intrinsics scaled to match (:meth:`Intrinsics.scaled`).

    The paper matches at 1000x750; a working width of 250 is 16x fewer pixels to score. No
    metric threshold needs changing: the boundary-F tolerance defaults to 0.75 % of the image
    diagonal and so scales with the image.
    """
    a = np.asarray(labels)
    if a.ndim != 2:
        raise QueryError(f"labels must be (H, W), got shape {a.shape}")
    if (intrinsics.height, intrinsics.width) != a.shape:
        raise QueryError(f"camera is {intrinsics.width}x{intrinsics.height} but the labels are {a.shape[1]}x{a.shape[0]}")
    try:
        wp = int(width_px)
    except (TypeError, ValueError):
        raise QueryError(f"working width must be an integer, got {width_px!r}") from None
    if wp < 8:
        raise QueryError(f"working width must be >= 8 px, got {width_px}")
    if wp == intrinsics.width:
        return a, intrinsics
    k = intrinsics.scaled(wp / intrinsics.width)
    return resample_labels_nearest(a, k.width, k.height), k


# --- one call for the CLI / service ------------------------------------------------------


@dataclass(frozen=True)
class Query:
    """A query ready to localize: labels (H, W) uint8 and the camera at that size.

    ``producible_classes``: ids (in the query's class set) of every class the query's source
    can ever produce -- from its palette mapping (a Cityscapes segmenter gives no glass;
    :func:`producible_classes`); None where every class is possible (id PNGs, the paper's
    palette). :meth:`semvps.Localizer.localize` resolves model / query class compatibility
    with it (:mod:`semvps.classcompat`). ``class_set``: the set the labels are ids of (None:
    the model's); a query in another set than the model's is converted into the model's.
    """

    labels: np.ndarray
    intrinsics: Intrinsics
    warnings: tuple[str, ...] = ()
    source: str = ""
    camera_source: str = ""
    producible_classes: tuple[int, ...] | None = None
    class_set: ClassSet | None = None
    #: True when no camera was given and no EXIF focal length was found: the intrinsics are
    #: the paper's 120° guess, and an answer on them is at best ``low_confidence``.
    camera_guessed: bool = False


def load_query(
    path: str | Path | BinaryIO,
    *,
    palette="auto",
    unknown: str = "error",
    camera_spec: str | Intrinsics | None = None,
    exif: bool | str | Path = True,
    distortion=None,
    working_width_px: int | None = None,
    class_set: ClassSet = MATERIALS,
    sensor_width_mm: float | None = None,
    max_pixels: int = DEFAULT_MAX_PIXELS,
) -> Query:
    """Read a label image and its camera, undistort, and resample to the working width.

    Camera, first that applies: ``camera_spec``; ``exif`` as a path (that photo's EXIF;
    errors are raised); ``exif=True`` and the label file itself carries EXIF with a focal
    length; else the paper's 120° diagonal at the image size, with a warning. A camera
    given for another resolution of the same aspect ratio is scaled to the image.
    ``distortion`` (:class:`BrownConrady`, ``"k1=..,k2=.."``, dict) is removed at full
    resolution before resampling to ``working_width_px`` (None = keep the resolution).
    """
    li = read_label_image(path, palette=palette, unknown=unknown, class_set=class_set, max_pixels=max_pixels)
    guessed = False
    labels = li.labels
    warnings = list(li.warnings)
    h, w = labels.shape
    if camera_spec is not None and not (isinstance(camera_spec, str) and not camera_spec.strip()):
        k = camera_from_spec(camera_spec, w, h)
        cam_src = "camera spec"
    elif exif not in (True, False, None):
        k0, cam_src = exif_camera(exif, sensor_width_mm)
        k = fit_intrinsics(k0, w, h)
    else:
        k, cam_src = None, ""
        if exif is True and not hasattr(path, "read"):
            try:
                k0, cam_src = exif_camera(path, sensor_width_mm)
                k = fit_intrinsics(k0, w, h)
            except QueryError:
                k = None
        if k is None:
            k = Intrinsics.from_fov(120.0, w, h)
            cam_src = "default: 120° diagonal FOV (paper §3.5)"
            guessed = True
            warnings.append(f"camera guessed: no camera given and no usable EXIF focal length in {_name(path)}; "
                            f"assuming the paper's 120° diagonal field of view at {w}x{h} (a wrong field of view "
                            "moves the answer by metres: give the camera)")
    if distortion is not None:
        d = BrownConrady.parse(distortion)
        if not d.is_zero:
            labels = undistort_labels(labels, k, d)
    if working_width_px:
        labels, k = to_working_resolution(labels, k, working_width_px)
    return Query(labels, k, tuple(warnings), li.source, cam_src, li.producible_classes, class_set, guessed)
