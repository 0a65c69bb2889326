"""The Gradio UI at /ui: run a pair, see disparity/uncertainty/reconstruction, start a job.

It calls the same service functions as the HTTP routes (queue, limits, job manager).
Offline by construction: analytics off, system fonts only, no share links.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import time
import uuid
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from app.deps import check_token
from app.encoding import npy_bytes, pfm_bytes, png16_bytes
from app.errors import ServiceError
from app.images import check_pair
from app.inference import ActiveModel, InferenceService
from app.jobs import TERMINAL, JobManager, describe
from app.schemas import JobRequest, PredictOptions, ReconstructOptions
from app.settings import Settings

if TYPE_CHECKING:
    import gradio as gr

SYSTEM_FONTS = ("ui-sans-serif", "system-ui", "-apple-system", "Segoe UI", "Roboto", "sans-serif")
MONO_FONTS = ("ui-monospace", "SFMono-Regular", "Menlo", "Consolas", "monospace")
CROPS = {"64x128 (quick CPU run)": (64, 128), "128x256": (128, 256), "preset default": None}
_DOWNLOAD_TTL_S = 3600
_OUTPUT = {"interactive": False, "format": "png", "buttons": ["download", "fullscreen"]}  # no share


def _gradio() -> Any:
    """Import gradio with analytics off (the variable must be set before the import)."""
    os.environ["GRADIO_ANALYTICS_ENABLED"] = "False"
    import gradio

    return gradio


def example_pairs(settings: Settings) -> list[list[str]]:
    """[left, right] paths of static/examples/*_left.png that have a *_right.png."""
    folder = settings.static_dir / "examples"
    pairs = []
    for left in sorted(folder.glob("*_left.png")):
        right = left.with_name(left.name.replace("_left.png", "_right.png"))
        if right.is_file():
            pairs.append([str(left), str(right)])
    return pairs


class StereoUI:
    """The callbacks, holding the service objects; `build` lays out the Blocks."""

    def __init__(self, service: InferenceService, jobs: JobManager, settings: Settings) -> None:
        self.service, self.jobs, self.settings = service, jobs, settings
        self.downloads = Path(tempfile.gettempdir()) / f"unitt-ui-{os.getpid()}"

    # -- inference tab -----------------------------------------------------------------------
    def run(
        self,
        left: np.ndarray | None,
        right: np.ndarray | None,
        mask_ratio: float,
        seed: float | None,
        refine: bool | None = None,
    ) -> tuple[Any, ...]:
        gr = _gradio()
        if left is None or right is None:
            raise gr.Error("Upload both the left and the right view (or pick a sample pair).")
        try:
            check_pair(left, right)
            if left.shape[0] * left.shape[1] > self.settings.max_pixels:
                raise ServiceError(
                    413,
                    f"the views have {left.shape[0] * left.shape[1]} pixels; the "
                    f"limit is {self.settings.max_pixels}: downscale them",
                )
            predict = PredictOptions(mask_ratio=mask_ratio, seed=int(seed or 0), refine=refine)
            recon = ReconstructOptions(mask_ratio=mask_ratio, seed=int(seed or 0))
            out = self.service.run_sync(
                lambda active: self._compute(active, left, right, predict, recon)
            )
        except ServiceError as exc:
            raise gr.Error(exc.detail) from None
        except ValueError as exc:  # an option outside its range
            raise gr.Error(str(exc)) from None
        return self._present(gr, out)

    def _compute(
        self,
        active: ActiveModel,
        left: np.ndarray,
        right: np.ndarray,
        predict: PredictOptions,
        recon: ReconstructOptions,
    ) -> dict[str, Any]:
        t0 = time.perf_counter()
        pred = self.service.predict(active, left, right, predict)
        t1 = time.perf_counter()
        rec = self.service.reconstruct(active, left, right, recon)
        t2 = time.perf_counter()
        return {
            "model": active.id,
            "pred": pred,
            "rec": rec,
            "mask_ratio": recon.mask_ratio,
            "predict_s": t1 - t0,
            "reconstruct_s": t2 - t1,
        }

    def _present(self, gr: Any, out: dict[str, Any]) -> tuple[Any, ...]:
        from model.visualize import colorize_disparity, colorize_uncertainty, value_range

        pred, rec = out["pred"], out["rec"]
        d_lo, d_hi = value_range(pred.disparity)
        u_lo, u_hi = value_range(pred.uncertainty)
        disparity = colorize_disparity(pred.disparity, d_lo, d_hi)
        uncertainty = colorize_uncertainty(pred.uncertainty, u_lo, u_hi)
        masked = int(np.asarray(rec.token_mask).sum())
        mse = f"{rec.mse:.3f}" if masked and np.isfinite(rec.mse) else "n/a (nothing masked)"
        refined = "" if pred.refined is None else f" ({pred.refined.mean():.0%} px refined)"
        timing = (
            f"**{out['model']}** · disparity {out['predict_s'] * 1000:.0f} ms{refined} · "
            f"reconstruction {out['reconstruct_s'] * 1000:.0f} ms · "
            f"{masked} of {np.asarray(rec.token_mask).size} "
            f"tokens masked (ratio {out['mask_ratio']:.2f}) · masked-patch MSE {mse}"
        )
        return (
            gr.Image(value=disparity, label=f"Disparity: {d_lo:.1f} to {d_hi:.1f} px"),
            gr.Image(value=uncertainty, label=f"Uncertainty: {u_lo:.2f} to {u_hi:.2f} px"),
            rec.masked_left,
            rec.reconstruction,
            (rec.masked_left, rec.reconstruction),
            timing,
            self._write_downloads(pred, rec),
        )

    def _write_downloads(self, pred: Any, rec: Any) -> list[str]:
        """The raw arrays as files Gradio can serve (old ones are pruned)."""
        self._prune()
        folder = self.downloads / uuid.uuid4().hex[:12]
        folder.mkdir(parents=True)
        files = {
            "disparity.npy": npy_bytes(pred.disparity),
            "disparity.pfm": pfm_bytes(pred.disparity),
            "disparity_16bit.png": png16_bytes(pred.disparity),
            "uncertainty.npy": npy_bytes(pred.uncertainty),
            "uncertainty.pfm": pfm_bytes(pred.uncertainty),
            "token_mask.npy": npy_bytes(np.asarray(rec.token_mask, dtype=bool)),
        }
        for name, data in files.items():
            (folder / name).write_bytes(data)
        return [str(folder / name) for name in files]

    def _prune(self) -> None:
        if not self.downloads.is_dir():
            return
        cutoff = time.time() - _DOWNLOAD_TTL_S
        for folder in self.downloads.iterdir():
            if folder.stat().st_mtime < cutoff:
                shutil.rmtree(folder, ignore_errors=True)

    # -- training tab ------------------------------------------------------------------------
    def start_job(
        self, token: str, preset: str, steps: float, batch_size: float, crop: str
    ) -> tuple[Any, ...]:
        gr = _gradio()
        try:
            check_token(self.settings, token.strip() or None)
            job = self.jobs.submit(
                JobRequest(
                    preset=preset,
                    dataset="synthetic",
                    steps=int(steps),
                    batch_size=int(batch_size),
                    crop=CROPS.get(crop),
                    precision="fp32",
                    ckpt_every=max(int(steps) // 4, 1),
                )
            )
        except ServiceError as exc:
            raise gr.Error(exc.detail) from None
        return job.id, self._status_md(job.id), gr.Timer(active=True)

    def poll(self, job_id: str | None) -> tuple[Any, ...]:
        gr = _gradio()
        if not job_id:
            return "No job started yet.", gr.Timer(active=False)
        text = self._status_md(job_id)
        done = self.jobs.get(job_id).state in TERMINAL
        return text, gr.Timer(active=not done)

    def cancel_job(self, token: str, job_id: str | None) -> str:
        gr = _gradio()
        if not job_id:
            raise gr.Error("Start a job first.")
        try:
            check_token(self.settings, token.strip() or None)
            self.jobs.cancel(job_id)
        except ServiceError as exc:
            raise gr.Error(exc.detail) from None
        return self._status_md(job_id)

    def _status_md(self, job_id: str) -> str:
        info = describe(self.jobs, self.jobs.get(job_id))
        loss = info.losses.get("loss")
        loss_text = f" · loss {loss:.4f}" if isinstance(loss, float) else ""
        step = f"step {info.step or 0} of {info.total_steps}" if info.total_steps else "starting"
        extra = f"\n\n`{info.error}`" if info.error else ""
        model = (
            f"\n\nCheckpoint: `{info.model_id}` (activate with POST /jobs/{job_id}/activate)"
            if info.model_id
            else ""
        )
        bar = "█" * round(info.progress * 20) + "░" * (20 - round(info.progress * 20))
        return (
            f"Job `{job_id}`: **{info.state}** · {step} ({info.progress:.0%}){loss_text}\n\n"
            f"`{bar}`{extra}{model}"
        )

    # -- layout ------------------------------------------------------------------------------
    def build(self) -> gr.Blocks:
        gr = _gradio()
        with gr.Blocks(
            title="UniTT-Stereo",
            analytics_enabled=False,
            delete_cache=(_DOWNLOAD_TTL_S, _DOWNLOAD_TTL_S),
        ) as blocks:
            gr.Markdown(
                "# UniTT-Stereo\nDisparity, uncertainty and masked-view reconstruction of a "
                "rectified stereo pair. API: [/docs](/docs) · home: [/](/)"
            )
            with gr.Tab("Inference"):
                self._inference_tab(gr)
            with gr.Tab("Training"):
                self._training_tab(gr)
        return blocks

    def _inference_tab(self, gr: Any) -> None:
        with gr.Row():
            left = gr.Image(
                label="Left view",
                type="numpy",
                image_mode="RGB",
                elem_id="left",
                sources=["upload", "clipboard"],
                buttons=["fullscreen"],
            )
            right = gr.Image(
                label="Right view",
                type="numpy",
                image_mode="RGB",
                elem_id="right",
                sources=["upload", "clipboard"],
                buttons=["fullscreen"],
            )
        pairs = example_pairs(self.settings)
        if pairs:
            gr.Examples(pairs, inputs=[left, right], label="Sample pairs", cache_examples=False)
        with gr.Row():
            mask_ratio = gr.Slider(
                0.0,
                0.9,
                value=0.25,
                step=0.05,
                label="Mask ratio",
                info="share of left tokens masked",
                elem_id="mask-ratio",
            )
            seed = gr.Number(0, precision=0, minimum=0, label="Seed", elem_id="seed")
            refine = gr.Checkbox(
                self.settings.refine,
                label="Refinement",
                info="edge-aware local matching around the network's disparity",
                elem_id="refine",
            )
            run = gr.Button("Run", variant="primary", elem_id="run")
        timing = gr.Markdown(elem_id="timing")
        with gr.Row():
            disparity = gr.Image(label="Disparity", elem_id="disparity", **_OUTPUT)
            uncertainty = gr.Image(label="Uncertainty", elem_id="uncertainty", **_OUTPUT)
        with gr.Row():
            masked = gr.Image(label="Masked left view", elem_id="masked", **_OUTPUT)
            recon = gr.Image(label="Reconstruction", elem_id="reconstruction", **_OUTPUT)
        before_after = gr.ImageSlider(
            label="Before / after: masked left view vs reconstruction",
            elem_id="before-after",
            **_OUTPUT,
        )
        downloads = gr.File(
            label="Raw arrays (.npy, .pfm, 16-bit PNG)",
            file_count="multiple",
            interactive=False,
            elem_id="downloads",
        )
        run.click(
            self.run,
            inputs=[left, right, mask_ratio, seed, refine],
            outputs=[disparity, uncertainty, masked, recon, before_after, timing, downloads],
            api_visibility="private",
            concurrency_limit=self.settings.inference_threads,
        )

    def _training_tab(self, gr: Any) -> None:
        from model import PRESETS

        gr.Markdown(
            "Start a short training run on synthetic scenes. Needs the server's `UNITT_API_TOKEN`."
        )
        with gr.Row():
            token = gr.Textbox(label="API token", type="password", elem_id="token")
            preset = gr.Dropdown(
                sorted(PRESETS),
                value="tiny" if "tiny" in PRESETS else None,
                label="Preset",
                elem_id="preset",
            )
        with gr.Row():
            steps = gr.Slider(1, 500, value=20, step=1, label="Steps", elem_id="steps")
            batch = gr.Slider(1, 8, value=2, step=1, label="Batch size", elem_id="batch")
            crop = gr.Dropdown(list(CROPS), value=next(iter(CROPS)), label="Crop", elem_id="crop")
        with gr.Row():
            start = gr.Button("Start synthetic job", variant="primary", elem_id="start-job")
            cancel = gr.Button("Cancel job", variant="stop", elem_id="cancel-job")
        job_id = gr.State(None)
        status = gr.Markdown("No job started yet.", elem_id="job-status")
        timer = gr.Timer(1.0, active=False)
        start.click(
            self.start_job,
            inputs=[token, preset, steps, batch, crop],
            outputs=[job_id, status, timer],
            api_visibility="private",
        )
        cancel.click(
            self.cancel_job, inputs=[token, job_id], outputs=[status], api_visibility="private"
        )
        timer.tick(self.poll, inputs=[job_id], outputs=[status, timer], api_visibility="private")


def mount_ui(app: Any, service: InferenceService, jobs: JobManager, settings: Settings) -> None:
    """Mount the Blocks at /ui on `app` (same process, same port)."""
    gr = _gradio()
    blocks = StereoUI(service, jobs, settings).build()
    theme = gr.themes.Default(font=list(SYSTEM_FONTS), font_mono=list(MONO_FONTS))
    gr.mount_gradio_app(
        app,
        blocks,
        path="/ui",
        theme=theme,
        footer_links=["api"],
        run_history=False,
        allowed_paths=[str((settings.static_dir / "examples").resolve())],
        max_file_size=settings.max_upload_bytes,
        ssr_mode=False,
        mcp_server=False,
        pwa=False,
        show_error=True,
    )
