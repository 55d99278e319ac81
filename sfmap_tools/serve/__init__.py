"""``sfmap serve``: the localizer as an HTTP service for apps in any language.

:func:`create_app` builds the FastAPI application (:mod:`.app`) over a pool of localizer
worker processes (:mod:`.pool`, :mod:`.worker`), each with the map open once; device
sessions (:mod:`.sessions`) are pinned to a worker and keep their own track; answers carry
an OGC GeoPose (:mod:`.geopose`). Needs the ``serve`` extra (FastAPI, uvicorn).
"""

from .app import ServeSettings, create_app
from .geopose import camera_geopose

__all__ = ["ServeSettings", "camera_geopose", "create_app"]
