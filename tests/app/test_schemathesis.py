"""Property-based fuzzing of every operation in the OpenAPI schema: never a 500.

Positive (schema-valid) and negative (schema-invalid) cases, through the ASGI app, with the
bearer token so the job routes are exercised too (their jobs run the fake trainer).
"""

from __future__ import annotations

import os
import sys
import time

import pytest
from apphelpers import AUTH, FAKE_TRAINER, make_settings

schemathesis = pytest.importorskip("schemathesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis.errors import Unsatisfiable  # noqa: E402
from schemathesis import GenerationMode  # noqa: E402
from schemathesis.checks import (  # noqa: E402
    content_type_conformance,
    not_a_server_error,
    response_schema_conformance,
    status_code_conformance,
)

from app.main import create_app  # noqa: E402

POSITIVE_CHECKS = [
    not_a_server_error,
    status_code_conformance,
    content_type_conformance,
    response_schema_conformance,
]
EXAMPLES = int(os.environ.get("UNITT_FUZZ_EXAMPLES", "12"))


@pytest.fixture(scope="module")
def schema(tmp_path_factory, tiny_weights):
    os.environ["FAKE_TRAINER_WEIGHTS"] = str(tiny_weights)
    app = create_app(
        make_settings(
            tmp_path_factory.mktemp("fuzz"),
            max_upload_mb=1,
            train_command=f"{sys.executable} {FAKE_TRAINER} --step-s 0.01",
        )
    )
    loaded = schemathesis.openapi.from_asgi("/openapi.json", app)  # starts the lifespan
    deadline = time.monotonic() + 120
    while not app.state.service.ready and time.monotonic() < deadline:
        time.sleep(0.05)
    assert app.state.service.ready
    yield loaded
    schemathesis.python.asgi.shutdown_lifespans()


@pytest.mark.parametrize("mode", [GenerationMode.POSITIVE, GenerationMode.NEGATIVE])
def test_no_server_errors(schema, mode):
    operations = [result.ok() for result in schema.get_all_operations()]
    assert len(operations) >= 10
    checks = POSITIVE_CHECKS if mode == GenerationMode.POSITIVE else [not_a_server_error]
    for operation in operations:

        @given(case=operation.as_strategy(generation_mode=mode))
        @settings(
            max_examples=EXAMPLES,
            deadline=None,
            derandomize=True,
            database=None,
            suppress_health_check=list(HealthCheck),
        )
        def fuzz(case):
            case.call_and_validate(headers=AUTH, checks=checks)

        try:
            fuzz()
        except Unsatisfiable:  # nothing to make invalid (e.g. no parameters at all)
            assert mode == GenerationMode.NEGATIVE
