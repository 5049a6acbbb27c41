"""semvps: semantic visual positioning against labelled 3D city models.

The public API (everything else is internal and may change)::

    import semvps
    scene = semvps.load_scene("city.obj", crs="EPSG:2326")
    loc = semvps.Localizer(scene, db=None)
    query = semvps.load_query("labels.png", palette="auto", camera="fx=..,fy=..,cx=..,cy=..,width=..,height=..")
    prior = semvps.Prior(position_model=(E, N, U), yaw_deg=40.0, pitch_deg=2.0, roll_deg=0.0, accuracy_m=None)
    result = loc.localize(query, prior)
    result.to_json()

Names are resolved lazily (PEP 562), so ``import semvps`` does no work.
"""

__version__ = "0.2.0"

__all__ = ["load_scene", "load_query", "Prior", "Config", "CONFIGS", "DEFAULT_CONFIG", "Localizer", "LocalizationResult",
           "LocalizeError", "__version__"]

_API = {"load_scene", "load_query", "Prior", "Config", "CONFIGS", "DEFAULT_CONFIG", "Localizer"}


def __getattr__(name: str):
    if name in _API:
        from . import api

        return getattr(api, name)
    if name in ("LocalizationResult", "LocalizeError"):
        from . import localize

        return getattr(localize, name)
    raise AttributeError(f"module 'semvps' has no attribute {name!r}")


def __dir__():
    return sorted(__all__)
