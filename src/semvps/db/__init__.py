"""The panorama database (offline stage) in parts; the public face is :mod:`semvps.database`.

* :mod:`.area`    where to build: a disc, a box or (GeoJSON) polygons, in the scene's local frame
* :mod:`.layout`  the Zarr store layout, metadata, checksums, label downsampling, errors
* :mod:`.build`   grid planning and the (parallel, resumable, Dask-capable) build
* :mod:`.reader`  :class:`PanoramaDB` (read-only, a ``PanoramaProvider``) and ``candidates_from_db``
* :mod:`.verify`  ``db_info`` and ``verify_database``
"""
