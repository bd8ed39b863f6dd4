"""`/docs`: Swagger UI from the installed `swagger-ui-bundle-v2` package, so the API docs work offline.

FastAPI's own `/docs` loads Swagger UI from a CDN and `/redoc` loads ReDoc from one; the dashboard and its
API must work with no internet, so both are switched off in `server/app.py` and this router serves the same
page with the bundle's files (Swagger UI 5, which reads OpenAPI 3.1). Without the package `/docs` says
how to install it and points at `/openapi.json`; it never reaches out.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, HTTPException, Request
from fastapi.openapi.docs import get_swagger_ui_html, get_swagger_ui_oauth2_redirect_html
from fastapi.responses import FileResponse, HTMLResponse

router = APIRouter(include_in_schema=False)

ASSETS = {
    "swagger-ui-bundle.js": "text/javascript",
    "swagger-ui.css": "text/css",
    "favicon-32x32.png": "image/png",
}


def swagger_ui_dir() -> Path | None:
    try:
        import swagger_ui_bundle
    except ImportError:
        return None
    path = Path(swagger_ui_bundle.swagger_ui_path)
    return path if (path / "swagger-ui-bundle.js").is_file() else None


@router.get("/docs")
def swagger_ui(request: Request) -> HTMLResponse:
    root = request.scope.get("root_path", "")
    openapi_url = f"{root}{request.app.openapi_url}"
    if swagger_ui_dir() is None:
        return HTMLResponse(
            "<!doctype html><title>mhit API</title><p>Swagger UI is not installed "
            "(<code>pip install swagger-ui-bundle-v2</code>). The OpenAPI schema: "
            f'<a href="{openapi_url}">{openapi_url}</a></p>'
        )
    return get_swagger_ui_html(
        openapi_url=openapi_url,
        title=f"{request.app.title} - API",
        swagger_js_url=f"{root}/docs/assets/swagger-ui-bundle.js",
        swagger_css_url=f"{root}/docs/assets/swagger-ui.css",
        swagger_favicon_url=f"{root}/docs/assets/favicon-32x32.png",
        oauth2_redirect_url=f"{root}/docs/oauth2-redirect",
    )


@router.get("/docs/oauth2-redirect")
def swagger_ui_redirect() -> HTMLResponse:
    return get_swagger_ui_oauth2_redirect_html()


@router.get("/docs/assets/{name}")
def swagger_ui_asset(name: str) -> FileResponse:
    folder = swagger_ui_dir()
    if name not in ASSETS or folder is None:
        raise HTTPException(status_code=404, detail=f"no docs asset {name!r}")
    return FileResponse(
        folder / name, media_type=ASSETS[name], headers={"Cache-Control": "public, max-age=86400"}
    )
