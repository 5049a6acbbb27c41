"""Segmentation noise for the Monte-Carlo study (paper §4.4): elastic distortion (Simard et al. 2003).

A displacement field is drawn per pixel from uniform(-1, 1) for each axis, smoothed by a
Gaussian of standard deviation ``sigma_px`` and scaled by ``alpha_px``; the label image is
resampled through it with nearest-neighbour lookup (labels are never blended: a class id
either moves or it does not).  ``alpha_px = 0`` (level 0) is the identity.

Units: ``alpha_px`` and ``sigma_px`` are pixels of the image being distorted (the 250-px
working resolution in the evaluation).  Because the smoothed field has a small spread
(about ``0.58 / (2 sqrt(pi) sigma)`` before scaling), ``alpha_px`` is large compared with
the displacement it produces: :func:`displacement_rms_px` gives the expected RMS shift.

The noise spec strings accepted by :func:`parse_noise` (and ``evaluate(noise=...)``):

* ``"ideal"``: no noise (ideal segmentation, paper §4.2);
* ``"elastic:ALPHA"`` or ``"elastic:ALPHA:SIGMA"``: elastic distortion with that alpha
  (and sigma, default :data:`DEFAULT_SIGMA_PX`) in working-resolution pixels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter, map_coordinates

__all__ = ["DEFAULT_SIGMA_PX", "NoiseSpec", "parse_noise", "elastic_distort", "displacement_field", "displacement_rms_px",
           "segmentation_errors"]

#: Smoothing of the displacement field at the 250-px working resolution (Simard used 4 px on
#: 28-px digits; 6 px at 250x188 keeps the distortion a smooth warp of region contours).
DEFAULT_SIGMA_PX = 6.0


@dataclass(frozen=True)
class NoiseSpec:
    kind: str = "ideal"  # "ideal" | "elastic"
    alpha_px: float = 0.0
    sigma_px: float = DEFAULT_SIGMA_PX

    def __str__(self) -> str:
        return "ideal" if self.kind == "ideal" else f"elastic:{self.alpha_px:g}:{self.sigma_px:g}"

    def apply(self, labels: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        if self.kind == "ideal":
            return np.array(labels, copy=True)
        return elastic_distort(labels, self.alpha_px, self.sigma_px, rng)


def parse_noise(spec: "str | NoiseSpec | None") -> NoiseSpec:
    """``"ideal"`` | ``"elastic:ALPHA[:SIGMA]"`` -> :class:`NoiseSpec` (raises ValueError naming the problem)."""
    if spec is None:
        return NoiseSpec()
    if isinstance(spec, NoiseSpec):
        return spec
    s = str(spec).strip().lower()
    if s in ("", "ideal", "none"):
        return NoiseSpec()
    parts = s.split(":")
    if parts[0] != "elastic" or len(parts) not in (2, 3):
        raise ValueError(f"noise must be 'ideal' or 'elastic:ALPHA[:SIGMA]' (pixels at the working resolution), got {spec!r}")
    try:
        alpha = float(parts[1])
        sigma = float(parts[2]) if len(parts) == 3 else DEFAULT_SIGMA_PX
    except ValueError:
        raise ValueError(f"noise {spec!r}: ALPHA and SIGMA must be numbers") from None
    if not (math.isfinite(alpha) and alpha >= 0 and math.isfinite(sigma) and sigma > 0):
        raise ValueError(f"noise {spec!r}: need ALPHA >= 0 and SIGMA > 0")
    return NoiseSpec("elastic", alpha, sigma)


def displacement_field(shape: tuple[int, int], alpha_px: float, sigma_px: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(dy, dx), each (H, W) float: uniform(-1, 1) per pixel, Gaussian-smoothed (sigma), scaled by alpha."""
    h, w = shape
    dy = gaussian_filter(rng.uniform(-1.0, 1.0, (h, w)), sigma_px, mode="constant", cval=0.0) * alpha_px
    dx = gaussian_filter(rng.uniform(-1.0, 1.0, (h, w)), sigma_px, mode="constant", cval=0.0) * alpha_px
    return dy, dx


def displacement_rms_px(alpha_px: float, sigma_px: float = DEFAULT_SIGMA_PX) -> float:
    """Expected RMS of one displacement component away from the border:
    ``alpha * sqrt(1/3) / (2 sqrt(pi) sigma)`` (variance of uniform(-1,1) is 1/3; a 2-D
    Gaussian kernel has squared L2 norm ``1 / (4 pi sigma^2)``)."""
    return float(alpha_px) * math.sqrt(1.0 / 3.0) / (2.0 * math.sqrt(math.pi) * float(sigma_px))


def elastic_distort(labels: np.ndarray, alpha_px: float, sigma_px: float = DEFAULT_SIGMA_PX,
                    rng: np.random.Generator | None = None) -> np.ndarray:
    """Elastically distort a label image (H, W) uint8; nearest-neighbour resampling, edges clamp.

    ``out[i, j] = labels[round(i + dy[i, j]), round(j + dx[i, j])]``.  ``alpha_px == 0``
    returns an unchanged copy.

    >>> lab = np.arange(12, dtype=np.uint8).reshape(3, 4)
    >>> bool((elastic_distort(lab, 0.0) == lab).all())
    True
    """
    a = np.asarray(labels)
    if a.ndim != 2:
        raise ValueError(f"labels must be a 2-D label image, got shape {a.shape}")
    if not (math.isfinite(float(alpha_px)) and alpha_px >= 0):
        raise ValueError(f"alpha_px must be >= 0, got {alpha_px}")
    if not (math.isfinite(float(sigma_px)) and sigma_px > 0):
        raise ValueError(f"sigma_px must be > 0, got {sigma_px}")
    if alpha_px == 0:
        return np.array(a, copy=True)
    rng = rng if rng is not None else np.random.default_rng()
    dy, dx = displacement_field(a.shape, float(alpha_px), float(sigma_px), rng)
    ii, jj = np.meshgrid(np.arange(a.shape[0], dtype=float), np.arange(a.shape[1], dtype=float), indexing="ij")
    out = map_coordinates(a, [ii + dy, jj + dx], order=0, mode="nearest")
    return out.astype(a.dtype, copy=False)


def segmentation_errors(distorted: np.ndarray, ideal: np.ndarray, n_classes: int, bf_threshold_px: float | None = None) -> dict[str, float]:
    """The paper's two segmentation errors of a distorted query against the ideal image (§4.4).

    * ``regional``: 1 - mean(Dice, Jaccard) with the paper's weighting (eq. 9-14, the
      ideal image in the role of the candidate, the distorted one as the query);
    * ``contour``: 1 - BF (eq. 15-18, the same roles and the default threshold);
    * ``pixel``: plain share of valid pixels whose class differs (for reference).
    """
    from ..classes import VOID
    from ..metrics import boundary_f1, dice, jaccard

    d = dice(distorted, ideal, n_classes)
    j = jaccard(distorted, ideal, n_classes)
    bf = boundary_f1(distorted, ideal, n_classes, bf_threshold_px)
    valid = (np.asarray(distorted) != VOID) & (np.asarray(ideal) != VOID)
    pix = float((np.asarray(distorted)[valid] != np.asarray(ideal)[valid]).mean()) if valid.any() else 1.0
    return {"regional": 1.0 - 0.5 * (d + j), "contour": 1.0 - bf, "pixel": pix, "dice": d, "jaccard": j, "bf": bf}
