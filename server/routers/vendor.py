"""Third-party JavaScript for the dashboard, served from installed Python packages.

The dashboard must work with no internet and the repository must not carry copies of other projects'
bundles, so the browser fetches them from here: `plotly.min.js` is the file the `plotly` wheel ships in its
`package_data`. Mount this router before the static `web/` mount at `/` so that it wins.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from fastapi import APIRouter, HTTPException
from fastapi.responses import FileResponse

router = APIRouter(tags=["dashboard"])

# name the browser asks for -> (package, path inside it)
_VENDOR_FILES: dict[str, tuple[str, str]] = {
    "plotly.min.js": ("plotly", "package_data/plotly.min.js"),
}


def vendor_path(name: str) -> Path | None:
    """Where an installed package keeps the file, or None when the package (or file) is missing."""
    entry = _VENDOR_FILES.get(name)
    if entry is None:
        return None
    package, inner = entry
    try:
        path = Path(str(resources.files(package).joinpath(inner)))
    except ModuleNotFoundError:
        return None
    return path if path.is_file() else None


@router.get("/vendor/{name}", include_in_schema=False)
def vendor_file(name: str) -> FileResponse:
    path = vendor_path(name)
    if path is None:
        raise HTTPException(status_code=404, detail=f"unknown vendor file {name!r}")
    # Versioned by the installed package, so a day of caching is safe and keeps page loads fast.
    return FileResponse(
        path, media_type="text/javascript", headers={"Cache-Control": "public, max-age=86400"}
    )
