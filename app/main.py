"""`create_app(settings)`: the FastAPI app with its API, the Gradio UI at /ui and the page at /."""

from __future__ import annotations

import asyncio
import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI
from fastapi.staticfiles import StaticFiles
from fastapi_offline import FastAPIOffline

from app.catalog import DEFAULT_ID, resolve
from app.errors import ServiceError, install_error_handlers
from app.inference import InferenceService
from app.jobs import JobManager
from app.jobstore import JobStore
from app.metrics import Metrics, MetricsMiddleware
from app.routes import health, inference, jobs, models, pages
from app.schemas import JOB_STATES
from app.settings import Settings

log = logging.getLogger(__name__)

DESCRIPTION = """Disparity, uncertainty and masked-view reconstruction of rectified stereo
pairs with UniTT-Stereo. Send `left` and `right` as multipart files or base64 JSON.
The UI is at [/ui](/ui).
Training jobs (`/jobs`) need `Authorization: Bearer <UNITT_API_TOKEN>`. CroCo v2 / CroCo-Stereo
weights are CC BY-NC-SA 4.0 (non-commercial); see `/models` for the licence of the active model."""


def initial_models(settings: Settings, store: JobStore) -> list[tuple[str, str | None]]:
    """What to load at start-up: the configured checkpoint, else the last activated one,
    else the embedded default."""
    if settings.checkpoint:
        return [(settings.checkpoint, settings.checkpoint)]
    remembered = store.get_value(models.ACTIVE_KEY)
    if remembered and remembered != DEFAULT_ID:
        try:
            entry = resolve(settings, remembered)
            return [(entry.id, entry.spec), (DEFAULT_ID, None)]
        except ServiceError:
            log.warning("the last activated model %s is gone; serving the default", remembered)
    return [(DEFAULT_ID, None)]


@asynccontextmanager
async def lifespan(app: FastAPI) -> AsyncIterator[None]:
    state = app.state
    state.jobs.start()
    state.service.start(initial_models(state.settings, state.store))  # /readyz is 503 until loaded
    try:
        yield
    finally:
        await asyncio.to_thread(state.jobs.stop)
        await asyncio.to_thread(state.service.close)
        state.store.close()


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or Settings()
    # FastAPI whose /docs and /redoc take Swagger UI and ReDoc from the package, not a CDN
    app = FastAPIOffline(title="UniTT-Stereo", version="1.0", description=DESCRIPTION,
                         lifespan=lifespan)
    metrics = Metrics()
    store = JobStore(settings.jobs_dir / "jobs.db")
    metrics.track_jobs(store.counts, JOB_STATES)
    app.state.settings, app.state.metrics, app.state.store = settings, metrics, store
    app.state.service = InferenceService(settings, metrics)
    app.state.jobs = JobManager(settings, store)
    install_error_handlers(app)
    app.add_middleware(MetricsMiddleware, metrics=metrics)
    for module in (inference, health, models, jobs, pages):
        app.include_router(module.router)
    if settings.static_dir.is_dir():
        app.mount("/static", StaticFiles(directory=settings.static_dir), name="static")
    if settings.ui:
        from app.ui import mount_ui

        mount_ui(app, app.state.service, app.state.jobs, settings)
    return app


def serve(host: str | None = None, port: int | None = None, checkpoint: str | None = None) -> None:
    """`unitt serve`: settings from UNITT_* env vars, overridden by the arguments given;
    then uvicorn."""
    import uvicorn

    given = {"host": host, "port": port, "checkpoint": checkpoint}
    settings = Settings(**{k: v for k, v in given.items() if v is not None})
    logging.basicConfig(
        level=settings.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    uvicorn.run(
        create_app(settings),
        host=settings.host,
        port=settings.port,
        log_level=settings.log_level,
        timeout_graceful_shutdown=10,
    )
