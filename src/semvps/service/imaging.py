"""Uploaded images: sniffing, header sizes, memory estimates, and decoding straight to the
working resolution (no web framework).

A label image is decoded once (PIL, 1-4 bytes a pixel), then resampled nearest-neighbour
to the working width by picking rows and columns exactly as
:func:`semvps.query.resample_labels_nearest` does (pixel centres), and only that small
image is mapped from colours to class ids. The full-size label array, the palette lookup
and the intermediate copies of a full-resolution read never exist, so a request costs its
decoded bytes plus a working-size image. JPEG images are decoded at the smallest DCT scale
that still covers the working size (PIL's ``draft``). Images with lens distortion are the
exception: distortion is removed at full resolution (the query module's path), which the
memory estimate counts.
"""

from __future__ import annotations

import io

import numpy as np

PNG_SIG = b"\x89PNG\r\n\x1a\n"
#: channels a pixel of each PNG colour type decodes to (IHDR colour type)
_PNG_CHANNELS = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}
#: bytes a full-resolution pixel costs on the query module's path (decode, RGBA copy,
#: palette lookup, label array, undistortion maps): measured ~40 B/px, rounded up
FULL_PATH_BYTES_PER_PX = 48
#: bytes a working-size pixel costs in the search (query planes, masks, boundary maps)
WORKING_BYTES_PER_PX = 64


def sniff(data: bytes) -> str | None:
    if data[:8] == PNG_SIG:
        return "PNG"
    if data[:3] == b"\xff\xd8\xff":
        return "JPG"
    return None


def png_header(data: bytes) -> tuple[int, int, int, int] | None:
    """(width, height, bit depth, colour type) of a PNG's IHDR, or None."""
    if len(data) < 33 or data[:8] != PNG_SIG or data[12:16] != b"IHDR":
        return None
    return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big"), data[24], data[25]


def decoded_bytes_per_px(data: bytes, fmt: str, jpeg_bands: int | None = None) -> float:
    """What one pixel costs once decoded by PIL (before any conversion)."""
    if fmt == "PNG":
        hdr = png_header(data)
        if hdr is None:
            return 4.0
        _, _, depth, ctype = hdr
        return _PNG_CHANNELS.get(ctype, 4) * max(1, depth) / 8.0 if depth >= 8 else 1.0
    if fmt == "JPG":
        return float(jpeg_bands or 3)
    if fmt == "RGBA32":
        return 4.0
    return 1.0  # GRAY8


def working_size(width: int, height: int, working_width_px: int | None) -> tuple[int, int]:
    """(w, h) after the resampling Localizer would do (none when the image is narrower)."""
    if not working_width_px or working_width_px >= width:
        return width, height
    f = working_width_px / width
    return max(1, round(width * f)), max(1, round(height * f))


def estimate_request_bytes(width: int, height: int, bytes_per_px: float, working: tuple[int, int], *,
                           full_path: bool, body_bytes: int) -> int:
    """Peak bytes one request needs: its body (raw + base64), the decoded image, either the
    full-resolution path or a working-size copy, and the search at the working size."""
    n = width * height
    ww, wh = working
    cost = 2 * body_bytes + n * bytes_per_px + ww * wh * WORKING_BYTES_PER_PX
    if full_path:
        cost += n * FULL_PATH_BYTES_PER_PX
    return int(cost)


def _rows_cols(width: int, height: int, ww: int, wh: int) -> tuple[np.ndarray, np.ndarray]:
    # the pixel-centre rule of semvps.query.resample_labels_nearest
    rows = np.minimum(((np.arange(wh) + 0.5) * height / wh).astype(np.int64), height - 1)
    cols = np.minimum(((np.arange(ww) + 0.5) * width / ww).astype(np.int64), width - 1)
    return rows, cols


def reduce_to_working_png(data: bytes, working_width_px: int | None) -> tuple[bytes, int, int] | None:
    """Decode a PNG / JPEG label image and resample it nearest-neighbour to the working
    width, keeping its mode and palette; returns (PNG bytes of the small image, full width,
    full height), or None when the image is already no wider than the working width (or in
    a mode this path does not handle: the caller then reads it as it is).

    Raises PIL's exceptions (the caller maps them to 4xx)."""
    from PIL import Image

    with Image.open(io.BytesIO(data)) as im:
        w, h = im.size
        ww, wh = working_size(w, h, working_width_px)
        if (ww, wh) == (w, h) or im.mode not in ("L", "LA", "P", "RGB", "RGBA"):
            return None
        if im.format == "JPEG":
            im.draft(im.mode, (ww, wh))  # DCT scaling: decode at 1/2, 1/4 or 1/8 where that still covers (ww, wh)
        im.load()
        fw, fh = im.size  # the drafted size (JPEG) or the full size
        rows, cols = _rows_cols(fw, fh, ww, wh)
        # one row at a time: never a full-size numpy copy of the decoded image
        out = np.stack([np.asarray(im.crop((0, int(r), fw, int(r) + 1)))[0, cols] for r in rows])
        if im.mode == "P":
            small = Image.frombytes("P", (ww, wh), np.ascontiguousarray(out).tobytes())
            pal = im.getpalette()
            if pal is not None:
                small.putpalette(pal)
        else:
            small = Image.fromarray(np.ascontiguousarray(out))
        buf = io.BytesIO()
        kw = {"transparency": im.info["transparency"]} if im.mode == "P" and "transparency" in im.info else {}
        small.save(buf, format="PNG", **kw)
        return buf.getvalue(), w, h
