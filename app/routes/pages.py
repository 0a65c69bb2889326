"""The plain page at `/` (static/index.html)."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import FileResponse

from app.deps import SettingsDep
from app.errors import ServiceError

router = APIRouter(include_in_schema=False)


@router.get("/")
def index(settings: SettingsDep) -> FileResponse:
    page = settings.static_dir / "index.html"
    if not page.is_file():
        raise ServiceError(
            404, f"no page at {page}; set UNITT_STATIC_DIR to the project's static/ folder"
        )
    return FileResponse(page, media_type="text/html")
