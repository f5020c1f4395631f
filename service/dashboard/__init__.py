"""The web dashboard served at ``/``: a static single-page app (``static/``) over the
public API, three.js vendored by ``scripts/build_dashboard.sh`` (no CDN).

:func:`mount` adds its routes to the FastAPI app (``service/api/main.py``).
"""

from .routes import mount

__all__ = ["mount"]
