"""CRS names as found in city-model files or given by users -> ``"EPSG:n"``."""

from __future__ import annotations

import re

from ..errors import ModelError

__all__ = ["resolve_crs"]

_EPSG_RX = re.compile(r"EPSG[:/]+(?:[\d.]+[:/]+)?(\d+)", re.IGNORECASE)
# German AdV CRS names (urn:adv:crs:ETRS89_UTM32*DE_DHHN2016_NH, ...), common in CityGML
_ADV = {"ETRS89_UTM32": 25832, "ETRS89_UTM33": 25833,
        "DE_DHDN_3GK2": 31466, "DE_DHDN_3GK3": 31467, "DE_DHDN_3GK4": 31468, "DE_DHDN_3GK5": 31469}


def resolve_crs(value: str, where: str) -> str:
    """A CRS as found in a file or given by a user -> its horizontal part as ``"EPSG:n"``.

    Takes ``urn:ogc:def:crs:EPSG::7415``, ``urn:ogc:def:crs,crs:EPSG::25832,crs:EPSG::5783``,
    ``https://www.opengis.net/def/crs/EPSG/0/2056``, ``EPSG:31467``, AdV names, WKT, ...
    Compound CRSs give their horizontal component. Raises ModelError (naming ``where``) for
    an unknown or geographic CRS.
    """
    from pyproj import CRS
    from pyproj.exceptions import CRSError

    s = str(value).strip()
    if not s:
        raise ModelError(f"{where}: empty CRS")
    candidates: list = []
    codes = _EPSG_RX.findall(s)
    if codes:
        candidates = [int(c) for c in codes]
    else:
        for k, code in _ADV.items():
            if k in s.upper():
                candidates = [code]
                break
    crs_objs = []
    if candidates:
        for c in candidates:
            try:
                crs_objs.append(CRS.from_epsg(c))
            except (CRSError, OverflowError, ValueError, TypeError):
                raise ModelError(f"{where}: unknown CRS EPSG:{c} (in {s!r})") from None
    else:
        try:
            crs_objs = [CRS.from_user_input(s)]
        except (CRSError, OverflowError, ValueError, TypeError) as e:
            raise ModelError(f"{where}: unknown CRS {s!r}: {e}") from None
    for c in crs_objs:
        if c.is_compound and c.sub_crs_list:
            c = c.sub_crs_list[0]
        if c.is_vertical:
            continue
        if c.is_geographic:
            raise ModelError(f"{where}: CRS {s!r} is geographic (degrees); city models need a projected CRS in metres")
        epsg = c.to_epsg()
        return f"EPSG:{epsg}" if epsg else c.to_wkt()
    raise ModelError(f"{where}: CRS {s!r} has no horizontal part")

