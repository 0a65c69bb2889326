"""Training jobs: submit, list, inspect, cancel, resume, read the log, activate the result."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Query, Response

from app.deps import AuthDep, JobsDep, ServiceDep, StoreDep
from app.errors import ServiceError
from app.jobfiles import log_entries, output_tail
from app.jobs import describe
from app.routes.models import activate
from app.schemas import (
    ErrorResponse,
    JobCreated,
    JobInfo,
    JobList,
    JobLog,
    JobRequest,
    JobState,
    ModelInfo,
)

_E = {"model": ErrorResponse}
router = APIRouter(
    prefix="/jobs", tags=["jobs"], dependencies=[AuthDep], responses={401: _E, 403: _E}
)
_ONE: dict[int | str, dict[str, Any]] = {404: _E}


@router.post("", status_code=202, response_model=JobCreated, responses={422: _E})
def create_job(body: JobRequest, jobs: JobsDep, response: Response) -> JobCreated:
    """Queue a training run; poll `Location` for its progress."""
    job = jobs.submit(body)
    response.headers["Location"] = f"/jobs/{job.id}"
    return JobCreated(id=job.id)


@router.get("", response_model=JobList)
def list_jobs(jobs: JobsDep, state: JobState | None = None) -> JobList:
    return JobList(jobs=[describe(jobs, j) for j in jobs.list(state)])


@router.get("/{job_id}", response_model=JobInfo, responses=_ONE)
def get_job(job_id: str, jobs: JobsDep) -> JobInfo:
    return describe(jobs, jobs.get(job_id))


@router.delete("/{job_id}", status_code=202, response_model=JobInfo, responses={**_ONE, 409: _E})
def cancel_job(job_id: str, jobs: JobsDep) -> JobInfo:
    """Cancel: a queued job at once, a running one by SIGTERM (it checkpoints, then stops)."""
    return describe(jobs, jobs.cancel(job_id))


@router.post(
    "/{job_id}/resume", status_code=202, response_model=JobInfo, responses={**_ONE, 409: _E}
)
def resume_job(job_id: str, jobs: JobsDep) -> JobInfo:
    """Queue an interrupted, failed or cancelled job again, from its last checkpoint."""
    return describe(jobs, jobs.resume(job_id))


@router.get("/{job_id}/log", response_model=JobLog, responses=_ONE)
def job_log(
    job_id: str,
    jobs: JobsDep,
    tail: Annotated[int, Query(ge=1, le=10000, description="How many log entries.")] = 200,
) -> JobLog:
    job = jobs.get(job_id)
    job_dir = jobs.job_dir(job.id)
    return JobLog(id=job.id, entries=log_entries(job_dir, tail), output=output_tail(job_dir))


@router.post("/{job_id}/activate", response_model=ModelInfo, responses={**_ONE, 409: _E})
async def activate_job(
    job_id: str, jobs: JobsDep, service: ServiceDep, store: StoreDep
) -> ModelInfo:
    """Serve the checkpoint a succeeded job wrote."""
    info = describe(jobs, jobs.get(job_id))
    if info.model_id is None:
        raise ServiceError(
            409, f"job {job_id} is {info.state}; only a succeeded job's model can be activated"
        )
    return await activate(service, store, info.model_id)
