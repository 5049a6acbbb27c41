"""Material segmentation with an ONNX model (onnxruntime), paper §3.7-3.8 and §5.2.

The paper labels photos by hand and proposes a network for the future; this plugin runs
any semantic-segmentation network exported to ONNX and maps its classes to materials.

A sidecar config next to the model (``MODEL.onnx.json`` or ``MODEL.onnx.toml``) says how
to feed it::

    {
      "input_size": [512, 512],            # (H, W) the network takes (the photo is resized)
      "mean": [123.675, 116.28, 103.53],   # per channel, in the order the network takes
      "std": [58.395, 57.12, 57.375],
      "scale": 1.0,                        # pixel values 0..255 are multiplied by this first
      "channel_order": "RGB",              # or "BGR"
      "layout": "NCHW",                    # or "NHWC"
      "output": "logits",                  # (N, C, h, w) scores, or "labels" (N, h, w) ids
      "label_set": "ade20k",               # ade20k | cityscapes | materials
      "mapping": "ade20k"                  # preset, mapping file (relative to the config),
    }                                      # or an inline table (see mappings.mapping_from_dict)

Input: x = (pixel * scale - mean) / std. The output may be smaller than the input (it is
upsampled, nearest, to the photo's size after the argmax).

Install the runtime with ``pip install 'semvps[onnx]'``.
"""

from __future__ import annotations

import json
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..camera import Intrinsics
from ..classes import MATERIALS, VOID, ClassSet
from ..errors import SegmenterUnavailable  # defined there, re-exported here
from ..query import DEFAULT_MAX_PIXELS, QueryError, fit_intrinsics, open_image, resample_labels_nearest, decode_image
from .mappings import PRESETS, Mapping, mapping_from_dict, resolve_mapping


def _import_onnxruntime():
    try:
        import onnxruntime  # noqa: PLC0415
    except ImportError as e:
        raise SegmenterUnavailable(
            "the ONNX segmenter needs onnxruntime, which is not installed: pip install 'semvps[onnx]' "
            f"(or pip install onnxruntime) [{e}]") from None
    return onnxruntime


@dataclass(frozen=True)
class SegmenterConfig:
    input_size: tuple[int, int]
    mapping: Mapping
    mean: tuple[float, ...] = (0.0, 0.0, 0.0)
    std: tuple[float, ...] = (1.0, 1.0, 1.0)
    scale: float = 1.0
    channel_order: str = "RGB"
    layout: str = "NCHW"
    output: str = "logits"
    label_set: str = ""
    input_name: str | None = None
    output_name: str | None = None


_CONFIG_KEYS = {"input_size", "mean", "std", "scale", "channel_order", "layout", "output", "label_set", "mapping",
                "input_name", "output_name"}


def sidecar_path(model_path: str | Path) -> Path:
    """``MODEL.onnx.json`` or ``MODEL.onnx.toml`` beside the model (the first that exists)."""
    m = Path(model_path)
    cands = [m.with_name(m.name + ".json"), m.with_name(m.name + ".toml")]
    for c in cands:
        if c.exists():
            return c
    raise QueryError(f"no segmenter config for {m}: expected {cands[0]} or {cands[1]} "
                     "(input_size, mean, std, channel_order, layout, output, label_set, mapping)")


def load_config(path: str | Path, class_set: ClassSet = MATERIALS) -> SegmenterConfig:
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as e:
        raise QueryError(f"cannot read segmenter config {p}: {e.strerror or e}") from None
    try:
        d = tomllib.loads(text) if p.suffix.lower() == ".toml" else json.loads(text)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as e:
        raise QueryError(f"segmenter config {p} is not valid {p.suffix.lstrip('.').upper() or 'JSON'}: {e}") from None
    return config_from_dict(d, class_set, base_dir=p.parent, name=str(p))


def config_from_dict(d: dict, class_set: ClassSet = MATERIALS, base_dir: Path | None = None, name: str = "config") -> SegmenterConfig:
    if not isinstance(d, dict):
        raise QueryError(f"segmenter {name}: expected a table")
    bad = sorted(set(d) - _CONFIG_KEYS)
    if bad:
        raise QueryError(f"segmenter {name}: unknown keys {bad} (allowed: {sorted(_CONFIG_KEYS)})")
    if "input_size" not in d:
        raise QueryError(f"segmenter {name}: input_size [H, W] is required")
    size = d["input_size"]
    if not (isinstance(size, (list, tuple)) and len(size) == 2 and all(isinstance(v, int) and v > 0 for v in size)):
        raise QueryError(f"segmenter {name}: input_size must be [H, W] positive integers, got {size!r}")

    def vec(key, default):
        v = d.get(key, default)
        if isinstance(v, (int, float)):
            v = [v] * 3
        if not (isinstance(v, (list, tuple)) and len(v) == 3 and all(isinstance(x, (int, float)) and math.isfinite(x) for x in v)):
            raise QueryError(f"segmenter {name}: {key} must be 3 finite numbers, got {v!r}")
        return tuple(float(x) for x in v)

    mean, std = vec("mean", (0.0, 0.0, 0.0)), vec("std", (1.0, 1.0, 1.0))
    if any(s == 0 for s in std):
        raise QueryError(f"segmenter {name}: std must not be 0, got {std}")
    scale = d.get("scale", 1.0)
    if not (isinstance(scale, (int, float)) and math.isfinite(scale) and scale > 0):
        raise QueryError(f"segmenter {name}: scale must be a positive number, got {scale!r}")
    order = str(d.get("channel_order", "RGB")).upper()
    layout = str(d.get("layout", "NCHW")).upper()
    output = str(d.get("output", "logits")).lower()
    if order not in ("RGB", "BGR"):
        raise QueryError(f"segmenter {name}: channel_order must be RGB or BGR, got {order!r}")
    if layout not in ("NCHW", "NHWC"):
        raise QueryError(f"segmenter {name}: layout must be NCHW or NHWC, got {layout!r}")
    if output not in ("logits", "labels"):
        raise QueryError(f"segmenter {name}: output must be 'logits' (N, C, h, w) or 'labels' (N, h, w), got {output!r}")
    label_set = d.get("label_set", "")
    spec = d.get("mapping", label_set or None)
    if spec is None:
        raise QueryError(f"segmenter {name}: give label_set (ade20k | cityscapes | materials) or a mapping")
    if isinstance(spec, dict):
        mapping = mapping_from_dict(spec, name=f"{name} mapping", class_set=class_set)
    elif isinstance(spec, str) and base_dir is not None and spec.lower().endswith((".toml", ".json")):
        mapping = resolve_mapping(Path(spec) if Path(spec).is_absolute() else base_dir / spec, class_set)
    else:
        mapping = resolve_mapping(spec, class_set)
    if mapping.labels is None:
        raise QueryError(f"segmenter {name}: mapping {mapping.name!r} has no source classes; "
                         "a network's output channels need a label set (base = ... or labels = [...])")
    if (isinstance(label_set, str) and label_set.lower() in PRESETS and "mapping" in d
            and mapping.labels.name.lower() != label_set.lower()):
        raise QueryError(f"segmenter {name}: label_set {label_set!r} but the mapping is for {mapping.labels.name!r}")
    mapping.class_lut(class_set)
    return SegmenterConfig(
        input_size=(int(size[0]), int(size[1])), mapping=mapping, mean=mean, std=std, scale=float(scale),
        channel_order=order, layout=layout, output=output, label_set=str(label_set or mapping.labels.name),
        input_name=d.get("input_name"), output_name=d.get("output_name"),
    )


def _rectify_args(rectify_with):
    """(Intrinsics, pitch, roll) from a tuple (K, pitch, roll) / (K, OrientationPrior)."""
    if not isinstance(rectify_with, (tuple, list)) or len(rectify_with) not in (2, 3):
        raise QueryError("rectify_with must be (Intrinsics, pitch_deg, roll_deg) or (Intrinsics, OrientationPrior)")
    k = rectify_with[0]
    if not isinstance(k, Intrinsics):
        raise QueryError(f"rectify_with[0] must be Intrinsics, got {type(k).__name__}")
    if len(rectify_with) == 2:
        o = rectify_with[1]
        if not hasattr(o, "pitch_deg") or not hasattr(o, "roll_deg"):
            raise QueryError("rectify_with[1] must have pitch_deg and roll_deg (an OrientationPrior)")
        return k, float(o.pitch_deg), float(o.roll_deg)
    return k, rectify_with[1], rectify_with[2]


class OnnxSegmenter:
    """Photo -> material labels with an ONNX segmentation network.

    ``segment(photo, rectify_with=None)``: preprocessing (resize to the input size,
    channel order, scale / mean / std, layout) -> inference -> argmax -> nearest upsampling
    to the photo's size -> mapping to materials. With ``rectify_with = (K, pitch, roll)`` the
    photo is first rectified to a level camera (paper §3.7: networks see level views better),
    segmented, and the labels de-rectified back to the photo's pixels (VOID where the
    rectified view had no photo pixels).
    """

    def __init__(self, model_path: str | Path, config_path: str | Path | None = None,
                 class_set: ClassSet = MATERIALS, providers: list[str] | None = None):
        ort = _import_onnxruntime()
        self.model_path = Path(model_path)
        if not self.model_path.exists():
            raise QueryError(f"ONNX model {self.model_path} does not exist")
        cfg_path = Path(config_path) if config_path is not None else sidecar_path(self.model_path)
        self.class_set = class_set
        self.config = load_config(cfg_path, class_set)
        try:
            self.session = ort.InferenceSession(str(self.model_path), providers=providers or ["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises its own exception types
            raise QueryError(f"cannot load ONNX model {self.model_path}: {e}") from None
        ins, outs = self.session.get_inputs(), self.session.get_outputs()
        self._in = self._pick(ins, self.config.input_name, "input")
        self._out = self._pick(outs, self.config.output_name, "output")
        self._check_input_shape()
        self._check_output_shape()
        self._lut = self.config.mapping.class_lut(class_set)

    def _pick(self, items, wanted, what):
        names = [i.name for i in items]
        if wanted is None:
            if len(items) != 1 and what == "input":
                raise QueryError(f"ONNX model {self.model_path} has {len(items)} inputs {names}; set input_name in the config")
            return items[0]
        for i in items:
            if i.name == wanted:
                return i
        raise QueryError(f"ONNX model {self.model_path} has no {what} {wanted!r} (it has {names})")

    def _check_input_shape(self) -> None:
        shape = list(self._in.shape)
        if len(shape) != 4:
            raise QueryError(f"ONNX model {self.model_path} input {self._in.name!r} has shape {shape}; expected 4-D ({self.config.layout})")
        h, w = self.config.input_size
        want = [None, 3, h, w] if self.config.layout == "NCHW" else [None, h, w, 3]
        for i, (s, e) in enumerate(zip(shape, want)):
            if e is not None and isinstance(s, int) and s > 0 and s != e:
                raise QueryError(f"ONNX model {self.model_path} input {self._in.name!r} has shape {shape} but the config "
                                 f"says {self.config.layout} with input_size {[h, w]} (dimension {i}: {s} != {e})")

    def _check_output_shape(self) -> None:
        """Refuse at load time a static class count that does not fit the mapping."""
        shape = list(self._out.shape or [])
        if self.config.output == "logits" and len(shape) == 4 and isinstance(shape[1], int) and shape[1] > 0:
            self._class_count_fits(shape[1])

    def _class_count_fits(self, c: int) -> None:
        n = self.n_classes
        if c != n:
            raise QueryError(f"ONNX model {self.model_path} outputs {c} classes but the mapping "
                             f"{self.config.mapping.name!r} (label set {self.config.mapping.labels.name!r}) has {n}")

    @property
    def n_classes(self) -> int:
        return self.config.mapping.labels.n

    # --- pipeline ---------------------------------------------------------------------

    def preprocess(self, rgb: np.ndarray) -> np.ndarray:
        """(H, W, 3) uint8 RGB -> the network's input tensor (resized, normalised, laid out)."""
        c = self.config
        h, w = c.input_size
        x = _resize(rgb, w, h).astype(np.float32)
        if c.channel_order == "BGR":
            x = x[..., ::-1]
        x = (x * np.float32(c.scale) - np.asarray(c.mean, np.float32)) / np.asarray(c.std, np.float32)
        if c.layout == "NCHW":
            x = np.transpose(x, (2, 0, 1))
        return np.ascontiguousarray(x[None], dtype=np.float32)

    def class_indices(self, rgb: np.ndarray) -> np.ndarray:
        """Source-class index per pixel of the network's output grid (h, w)."""
        y = self.session.run([self._out.name], {self._in.name: self.preprocess(rgb)})[0]
        y = np.asarray(y)
        n = self.n_classes
        if self.config.output == "logits":
            if y.ndim == 3:
                y = y[None]
            if y.ndim != 4 or y.shape[0] != 1:
                raise QueryError(f"ONNX model {self.model_path} output {self._out.name!r} has shape {list(y.shape)}; "
                                 "expected logits (1, C, h, w)")
            self._class_count_fits(int(y.shape[1]))
            return np.argmax(y[0], axis=0)
        y = np.squeeze(y)
        if y.ndim != 2:
            raise QueryError(f"ONNX model {self.model_path} output {self._out.name!r} has shape {list(np.shape(y))}; "
                             "expected labels (1, h, w)")
        if not np.issubdtype(y.dtype, np.integer):
            y = np.rint(y)
        if y.size and (y.min() < 0 or y.max() >= n):
            raise QueryError(f"ONNX model {self.model_path} outputs class ids {int(y.min())}..{int(y.max())} but the "
                             f"mapping {self.config.mapping.name!r} has {n} classes (0..{n - 1})")
        return y.astype(np.int64)

    def _segment_rgb(self, rgb: np.ndarray) -> np.ndarray:
        idx = self.class_indices(rgb)
        idx = resample_labels_nearest(idx, rgb.shape[1], rgb.shape[0])
        return self._lut[idx]

    def segment(self, photo, rectify_with=None, max_pixels: int = DEFAULT_MAX_PIXELS) -> np.ndarray:
        """Material labels (H, W) uint8 (VOID = 255) of a photo (path or (H, W, 3) uint8 RGB)."""
        rgb = read_photo(photo, max_pixels)
        if rectify_with is None:
            return self._segment_rgb(rgb)
        k, pitch, roll = _rectify_args(rectify_with)
        return self._segment_rectified(rgb, fit_intrinsics(k, rgb.shape[1], rgb.shape[0]), pitch, roll)

    def _segment_rectified(self, rgb: np.ndarray, k: Intrinsics, pitch: float, roll: float) -> np.ndarray:
        """Rectify straight into the network's input grid (no full-size canvas), segment,
        and de-rectify from the output grid to the photo's pixels."""
        from scipy import ndimage

        from ..rectify import derectify, rectified_intrinsics, rectify_with_mask

        kr = rectified_intrinsics(k, pitch, roll)  # level camera holding the whole photo
        h_in, w_in = self.config.input_size
        k_in = _resize_camera(kr, w_in, h_in)
        # shrink the photo first (area averaging) to about the input's scale, so the warp
        # does not alias; then one warp into the input grid
        s = min(1.0, max(w_in / kr.width, h_in / kr.height) * 1.5)
        if s < 1.0:
            ws, hs = max(1, round(rgb.shape[1] * s)), max(1, round(rgb.shape[0] * s))
            small, ks = _resize(rgb, ws, hs), _resize_camera(k, ws, hs)
        else:
            small, ks = rgb, k
        rect, valid = rectify_with_mask(small, ks, pitch, roll, "linear", k_in, 0)
        if not valid.any():
            return np.full(rgb.shape[:2], VOID, np.uint8)
        if not valid.all():  # the network sees the nearest photo pixel, not a black border
            _, (ii, jj) = ndimage.distance_transform_edt(~valid, return_indices=True)
            rect = rect[ii, jj]
        idx = self.class_indices(rect)
        ho, wo = idx.shape
        lab = self._lut[idx]
        lab[~resample_labels_nearest(valid, wo, ho)] = VOID
        return derectify(lab, k, pitch, roll, _resize_camera(kr, wo, ho))


def _resize(rgb: np.ndarray, w: int, h: int) -> np.ndarray:
    import cv2

    if rgb.shape[:2] == (h, w):
        return rgb
    shrink = w < rgb.shape[1] and h < rgb.shape[0]
    return cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


def _resize_camera(k: Intrinsics, w: int, h: int) -> Intrinsics:
    """The camera of an image stretched to w x h (pixel-centre convention: scale u, v)."""
    sx, sy = w / k.width, h / k.height
    return Intrinsics(k.fx * sx, k.fy * sy, k.cx * sx, k.cy * sy, int(w), int(h))


def read_photo(photo, max_pixels: int = DEFAULT_MAX_PIXELS) -> np.ndarray:
    """A photo as (H, W, 3) uint8 RGB: a path (EXIF orientation applied) or an array."""
    if isinstance(photo, np.ndarray):
        a = photo
        if a.ndim == 2:
            a = np.repeat(a[..., None], 3, axis=2)
        if a.ndim != 3 or a.shape[2] not in (3, 4) or a.dtype != np.uint8:
            raise QueryError(f"photo array must be (H, W, 3) uint8 RGB, got {a.shape} {a.dtype}")
        if a.shape[0] * a.shape[1] > max_pixels:
            raise QueryError(f"photo is {a.shape[1]}x{a.shape[0]}, over the limit of {max_pixels / 1e6:.1f} MP")
        return np.ascontiguousarray(a[..., :3])
    from PIL import ImageOps

    im = open_image(photo, max_pixels, "photo")
    try:
        decode_image(im, str(photo), "photo")
        im = ImageOps.exif_transpose(im)
        return np.asarray(im.convert("RGB"))
    finally:
        im.close()
