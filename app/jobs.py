"""The job manager: validates job requests, runs each job as a trainer subprocess, persists state.

Each job is `<train command> --config CONFIG.json --out JOB_DIR [--resume]` in its own process
group (so cancel = SIGTERM to the group reaches torchrun's workers too). A supervisor thread
starts queued jobs, watches running ones and records how they end; SQLite keeps the state.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path
from typing import Any

from app import jobfiles
from app.errors import ServiceError
from app.jobconfig import trainer_config
from app.jobstore import JobRecord, JobStore, utcnow
from app.schemas import JobInfo, JobRequest
from app.settings import Settings

log = logging.getLogger(__name__)
TERMINAL = ("succeeded", "failed", "cancelled", "interrupted")
_POLL_S = 0.5


def _proc_start_time(pid: int) -> str | None:
    """Kernel start time of a live `pid` (Linux), to tell our trainer from a recycled pid."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = stat.rsplit(")", 1)[1].split()  # the command name may contain spaces
    return None if fields[0] in ("Z", "X") else fields[19]


def _signal_group(pid: int, sig: int) -> None:
    try:
        os.killpg(pid, sig)  # pid == pgid: the trainer leads its own session
    except (ProcessLookupError, PermissionError):
        pass


class JobManager:
    def __init__(self, settings: Settings, store: JobStore) -> None:
        self.settings = settings
        self.store = store
        self._procs: dict[str, tuple[subprocess.Popen[bytes], Any]] = {}
        self._cancel_at: dict[str, float] = {}
        self._lock = threading.RLock()
        self._wake = threading.Event()
        self._stopping = threading.Event()
        self._thread: threading.Thread | None = None

    def job_dir(self, job_id: str) -> Path:
        return self.settings.jobs_dir / job_id

    # -- lifecycle ---------------------------------------------------------------------------
    def start(self) -> None:
        self._stopping.clear()
        self.recover()
        self._thread = threading.Thread(target=self._supervise, name="unitt-jobs", daemon=True)
        self._thread.start()

    def recover(self) -> None:
        """Jobs that were running when the service died: stop leftovers, mark them interrupted."""
        for job in self.store.list(state="running"):
            if job.pid and job.pid_start and _proc_start_time(job.pid) == job.pid_start:
                log.warning(
                    "job %s: stopping trainer pid %d left from a previous run", job.id, job.pid
                )
                _signal_group(job.pid, signal.SIGTERM)
                self._wait_gone(job.pid, job.pid_start, self.settings.cancel_grace_s)
            self._mark_interrupted(job.id)

    def _wait_gone(self, pid: int, start: str, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while _proc_start_time(pid) == start and time.monotonic() < deadline:
            time.sleep(0.1)
        if _proc_start_time(pid) == start:
            _signal_group(pid, signal.SIGKILL)

    def _mark_interrupted(self, job_id: str) -> None:
        self.store.update(
            job_id,
            state="interrupted",
            finished_at=utcnow(),
            pid=None,
            pid_start=None,
            error="the service stopped while this job was running; POST "
            f"/jobs/{job_id}/resume continues from its last checkpoint",
        )

    def stop(self) -> None:
        """Service shutdown: SIGTERM running trainers (they checkpoint), mark them interrupted."""
        self._stopping.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        with self._lock:
            procs = dict(self._procs)
        for proc, _ in procs.values():
            _signal_group(proc.pid, signal.SIGTERM)
        deadline = time.monotonic() + self.settings.cancel_grace_s
        for job_id, (proc, out) in procs.items():
            try:
                proc.wait(timeout=max(deadline - time.monotonic(), 0.1))
            except subprocess.TimeoutExpired:
                _signal_group(proc.pid, signal.SIGKILL)
                proc.wait()
            out.close()
            self._mark_interrupted(job_id)
        with self._lock:
            self._procs.clear()

    # -- requests ----------------------------------------------------------------------------
    def submit(self, request: JobRequest) -> JobRecord:
        job_id = uuid.uuid4().hex[:12]
        job_dir = self.job_dir(job_id)
        config = trainer_config(self.settings, request, job_dir)
        job_dir.mkdir(parents=True)
        (job_dir / jobfiles.CONFIG).write_text(json.dumps(config, indent=2))
        job = JobRecord(
            id=job_id, state="queued", request=request.model_dump(mode="json"), created_at=utcnow()
        )
        self.store.insert(job)
        self._wake.set()
        return job

    def get(self, job_id: str) -> JobRecord:
        job = self.store.get(job_id) if _valid_id(job_id) else None
        if job is None:
            raise ServiceError(404, f"no job {job_id!r}; GET /jobs lists the jobs")
        return job

    def list(self, state: str | None = None) -> list[JobRecord]:
        return self.store.list(state)

    def cancel(self, job_id: str) -> JobRecord:
        with self._lock:
            job = self.get(job_id)
            if job.state == "queued":
                self.store.update(
                    job_id, state="cancelled", cancel_requested=1, finished_at=utcnow()
                )
            elif job.state == "running":
                self.store.update(job_id, cancel_requested=1)
                entry = self._procs.get(job_id)
                if entry is not None:
                    _signal_group(entry[0].pid, signal.SIGTERM)
                    self._cancel_at.setdefault(job_id, time.monotonic())
            elif job.state == "interrupted":
                self.store.update(job_id, state="cancelled", cancel_requested=1)
            elif job.state != "cancelled":
                raise ServiceError(
                    409,
                    f"job {job_id} already {job.state}; only queued, running or "
                    "interrupted jobs can be cancelled",
                )
            return self.get(job_id)

    def resume(self, job_id: str) -> JobRecord:
        with self._lock:
            job = self.get(job_id)
            if job.state not in ("interrupted", "failed", "cancelled"):
                raise ServiceError(
                    409,
                    f"job {job_id} is {job.state}; only interrupted, failed or "
                    "cancelled jobs can be resumed",
                )
            if not self.resumable(job):
                raise ServiceError(
                    409, f"job {job_id} has no checkpoint to resume from; submit it again"
                )
            self.store.update(
                job_id,
                state="queued",
                resume=1,
                cancel_requested=0,
                error=None,
                exit_code=None,
                finished_at=None,
            )
        self._wake.set()
        return self.get(job_id)

    def resumable(self, job: JobRecord) -> bool:
        return (
            job.state in ("interrupted", "failed", "cancelled")
            and (self.job_dir(job.id) / jobfiles.CHECKPOINT).is_file()
        )

    # -- supervision -------------------------------------------------------------------------
    def _supervise(self) -> None:
        while not self._stopping.is_set():
            try:
                self._tick()
            except Exception:  # keep supervising whatever one job does
                log.exception("job supervisor tick failed")
            self._wake.wait(_POLL_S)
            self._wake.clear()

    def _tick(self) -> None:
        with self._lock:
            for job_id, (proc, out) in list(self._procs.items()):
                code = proc.poll()
                if code is None:
                    started = self._cancel_at.get(job_id)
                    if (
                        started is not None
                        and time.monotonic() - started > self.settings.cancel_grace_s
                    ):
                        _signal_group(proc.pid, signal.SIGKILL)
                    continue
                out.close()
                del self._procs[job_id]
                self._cancel_at.pop(job_id, None)
                self._finish(job_id, code)
            if self._stopping.is_set():
                return
            free = self.settings.max_running_jobs - len(self._procs)
            for job in self.store.list(state="queued")[: max(free, 0)]:
                self._launch(job)

    def _command(self, job: JobRecord) -> list[str]:
        if self.settings.train_command:
            return self.settings.train_argv()
        gpus = int(job.request.get("gpus", 1))
        if gpus > 1:
            return [
                sys.executable,
                "-m",
                "torch.distributed.run",
                "--standalone",
                f"--nproc-per-node={gpus}",
                "-m",
                "model.cli",
                "train",
            ]
        return [sys.executable, "-m", "model.cli", "train"]

    def _launch(self, job: JobRecord) -> None:
        job_dir = self.job_dir(job.id)
        argv = [
            *self._command(job),
            "--config",
            str(job_dir / jobfiles.CONFIG),
            "--out",
            str(job_dir),
        ]
        if job.resume:
            argv.append("--resume")
        out = (job_dir / jobfiles.OUTPUT).open("ab")
        out.write(f"$ {' '.join(argv)}\n".encode())
        out.flush()
        try:
            proc = subprocess.Popen(
                argv,
                stdout=out,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                cwd=job_dir,
                env=_trainer_env(),
                start_new_session=True,
            )
        except OSError as exc:
            out.close()
            self.store.update(
                job.id,
                state="failed",
                finished_at=utcnow(),
                error=f"could not start the trainer ({exc}); check UNITT_TRAIN_COMMAND",
            )
            return
        self._procs[job.id] = (proc, out)
        self.store.update(
            job.id,
            state="running",
            started_at=job.started_at or utcnow(),
            pid=proc.pid,
            pid_start=_proc_start_time(proc.pid),
            attempts=job.attempts + 1,
        )
        log.info("job %s started: pid %d", job.id, proc.pid)

    def _finish(self, job_id: str, code: int) -> None:
        job = self.get(job_id)
        job_dir = self.job_dir(job_id)
        done = {"finished_at": utcnow(), "exit_code": code, "pid": None, "pid_start": None}
        if job.cancel_requested:
            self.store.update(job_id, state="cancelled", error=None, **done)
        elif self._stopping.is_set():
            self._mark_interrupted(job_id)
            self.store.update(job_id, exit_code=code)
        elif code == 0 and (job_dir / jobfiles.WEIGHTS).is_file():
            self.store.update(job_id, state="succeeded", error=None, **done)
        else:
            why = jobfiles.error_summary(job_dir) or f"the trainer exited with code {code}"
            if code == 0:
                why = f"the trainer exited 0 but wrote no {jobfiles.WEIGHTS}\n{why}"
            self.store.update(job_id, state="failed", error=why, **done)
        log.info("job %s ended with code %d", job_id, code)


def _valid_id(job_id: str) -> bool:
    return len(job_id) == 12 and all(c in "0123456789abcdef" for c in job_id)


def _trainer_env() -> dict[str, str]:
    """The service's environment, with the `model` package importable from the job dir."""
    import model

    env = dict(os.environ)
    package_parent = str(Path(model.__file__).resolve().parents[1])
    env["PYTHONPATH"] = os.pathsep.join(p for p in (package_parent, env.get("PYTHONPATH")) if p)
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env


def describe(manager: JobManager, job: JobRecord) -> JobInfo:
    """The API view of a job: its record plus the trainer's latest logged step."""
    job_dir = manager.job_dir(job.id)
    entry = jobfiles.last_entry(job_dir)
    losses, metrics, validation = jobfiles.split_entry(entry)
    step = entry.get("step")
    total = entry.get("total_steps") or job.request.get("steps")
    progress = (
        1.0
        if job.state == "succeeded"
        else (min(max(step / total, 0.0), 1.0) if isinstance(step, (int, float)) and total else 0.0)
    )
    weights = job_dir / jobfiles.WEIGHTS
    return JobInfo(
        id=job.id,
        state=job.state,
        config=job.request,
        step=step,
        total_steps=total,
        progress=progress,
        losses=losses,
        metrics=metrics,
        validation=validation,
        validation_ema=val_ema if isinstance(val_ema := entry.get("val_ema"), dict) else None,
        lr=entry.get("lr"),
        pairs_per_s=entry.get("pairs_per_s"),
        created_at=job.created_at,
        started_at=job.started_at,
        finished_at=job.finished_at,
        error=job.error,
        exit_code=job.exit_code,
        attempts=job.attempts,
        cancel_requested=job.cancel_requested,
        resumable=manager.resumable(job),
        model_id=f"job:{job.id}" if job.state == "succeeded" and weights.is_file() else None,
    )
