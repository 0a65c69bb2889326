"""The inference service shared by the routes and the UI: the active model, warm-up, the queue.

Routes and UI hand `run`/`run_sync` a function of the active model; it runs on an inference
thread, so the event loop only parses requests and writes responses.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import Future
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np

from app.errors import ServiceError
from app.metrics import Metrics
from app.queue import InferenceQueue, QueueFull
from app.schemas import PredictOptions, ReconstructOptions
from app.settings import Settings

if TYPE_CHECKING:
    from model import Prediction, Reconstruction

log = logging.getLogger(__name__)
T = TypeVar("T")
_WARMUP_SHAPE = (64, 128, 3)


@dataclass
class ActiveModel:
    """A loaded, warmed-up model and the predictor around it."""

    id: str
    predictor: Any  # model.Predictor
    metadata: dict[str, Any]
    device: str
    loaded_at: datetime = field(default_factory=lambda: datetime.now(UTC))


def resolve_device(device: str) -> str:
    if device != "auto":
        return device
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


class InferenceService:
    def __init__(self, settings: Settings, metrics: Metrics) -> None:
        self.settings = settings
        self.metrics = metrics
        self.queue = InferenceQueue(settings.inference_threads, settings.queue_size)
        metrics.track_queue(lambda: self.queue.waiting, lambda: self.queue.running)
        self.active: ActiveModel | None = None
        self.error: str | None = None
        self._activate_lock = threading.Lock()
        self._loader: threading.Thread | None = None
        self._closing = threading.Event()

    @property
    def ready(self) -> bool:
        return self.active is not None

    # -- loading ---------------------------------------------------------------------------
    def load(self, model_id: str, spec: str | None) -> ActiveModel:
        """Load `spec` (see model.load_model), build its predictor and warm it up. Blocking."""
        from model import Predictor, load_model

        t0 = time.perf_counter()
        net = load_model(spec)
        device = resolve_device(self.settings.device)
        predictor = Predictor(
            net,
            device=device,
            precision=self.settings.precision,
            tile_overlap=self.settings.tile_overlap,
            max_side=self.settings.max_side,
            tile_size=self.settings.tile_size,
            compile=self.settings.compile,
            refine=self.settings.refine,
        )
        if self.settings.warmup and not self._closing.is_set():
            pair = np.random.default_rng(0).integers(0, 255, _WARMUP_SHAPE, dtype=np.uint8)
            predictor.predict(pair, pair)
            predictor.reconstruct(pair, pair, mask_ratio=0.5)
        log.info("model %s loaded on %s in %.1f s", model_id, device, time.perf_counter() - t0)
        return ActiveModel(model_id, predictor, dict(getattr(net, "metadata", {}) or {}), device)

    def activate(self, model_id: str, spec: str | None) -> ActiveModel:
        """Load a model and make it the active one; the old one serves until the swap."""
        with self._activate_lock:
            new = self.load(model_id, spec)
            self.active, self.error = new, None
            self.metrics.ready.set(1)
            return new

    def start(self, candidates: list[tuple[str, str | None]]) -> None:
        """Background start-up: try each (id, spec) in turn; /readyz stays 503 until one loads."""

        if self._closing.is_set():  # a second lifespan of the same app
            self._closing.clear()
            self.queue = InferenceQueue(self.settings.inference_threads, self.settings.queue_size)

        def worker() -> None:
            errors = []
            for model_id, spec in candidates:
                if self._closing.is_set():
                    return
                try:
                    self.activate(model_id, spec)
                    return
                except Exception as exc:  # a bad checkpoint must not kill the process
                    log.exception("could not load model %s", model_id)
                    errors.append(f"{model_id}: {exc}")
            self.error = "; ".join(errors) or "no model configured"

        self._loader = threading.Thread(target=worker, name="unitt-model-load", daemon=True)
        self._loader.start()

    # -- running ---------------------------------------------------------------------------
    def _submit(self, fn: Callable[[ActiveModel], T]) -> Future[T]:
        active = self.active
        if active is None:
            why = (
                f"the model failed to load: {self.error}"
                if self.error
                else "the model is still loading"
            )
            raise ServiceError(
                503,
                f"{why}; retry later (GET /readyz says when it is ready)",
                {"Retry-After": str(self.settings.retry_after_s)},
            )
        try:
            return self.queue.submit(lambda: fn(active))
        except QueueFull:
            self.metrics.rejected.inc()
            raise ServiceError(
                503,
                f"the inference queue is full ({self.queue.capacity} requests); "
                f"retry after {self.settings.retry_after_s} s",
                {"Retry-After": str(self.settings.retry_after_s)},
            ) from None

    async def run(self, fn: Callable[[ActiveModel], T]) -> T:
        return await asyncio.wrap_future(self._submit(fn))

    def run_sync(self, fn: Callable[[ActiveModel], T]) -> T:
        return self._submit(fn).result()

    # -- the two model calls (blocking; called on an inference thread) -----------------------
    def predict(
        self, active: ActiveModel, left: np.ndarray, right: np.ndarray, opts: PredictOptions
    ) -> Prediction:
        with _model_call(self.metrics, "disparity"):
            return active.predictor.predict(
                left,
                right,
                tile_overlap=opts.tile_overlap,
                max_side=opts.max_side,
                mask_ratio=opts.mask_ratio,
                seed=opts.seed,
                refine=opts.refine,
            )

    def reconstruct(
        self, active: ActiveModel, left: np.ndarray, right: np.ndarray, opts: ReconstructOptions
    ) -> Reconstruction:
        with _model_call(self.metrics, "reconstruct"):
            return active.predictor.reconstruct(
                left, right, mask_ratio=opts.mask_ratio, seed=opts.seed
            )

    def close(self, timeout: float = 120.0) -> None:
        """Stop taking work; wait for a model load in progress (torch must not run at exit)."""
        self._closing.set()
        self.queue.shutdown()
        if self._loader is not None:
            self._loader.join(timeout)


@contextmanager
def _model_call(metrics: Metrics, kind: str) -> Iterator[None]:
    """Time one model call; the predictor's ValueError (bad sizes) -> 422, out of memory -> 413."""
    t0 = time.perf_counter()
    try:
        yield
    except ValueError as exc:
        raise ServiceError(422, str(exc)) from exc
    except RuntimeError as exc:  # torch.OutOfMemoryError is a RuntimeError
        if type(exc).__name__ != "OutOfMemoryError":
            raise
        raise ServiceError(
            413, "the pair does not fit in the model's memory; send smaller images or set max_side"
        ) from exc
    finally:
        metrics.inference.labels(kind).observe(time.perf_counter() - t0)
