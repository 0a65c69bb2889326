"""bench/load.py runs end to end (a short smoke run; the real figures come from the CLI)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from apphelpers import REPO

pytestmark = [pytest.mark.e2e, pytest.mark.slow]


def test_bench_smoke(tmp_path):
    flags = "--checkpoint random:tiny --clients 3 --duration 2 --repeats 1 --queue-size 0"
    flags += f" --tile-size 256 512 --workdir {tmp_path} --json"
    cmd = [sys.executable, str(REPO / "bench" / "load.py"), *flags.split()]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=REPO)
    assert out.returncode == 0, out.stderr[-3000:]
    report = json.loads(out.stdout)
    assert report["load"]["all_200_or_503_retry_after"]
    assert report["load"]["status_counts"].get("200", 0) >= 1
    assert report["overhead"]["e2e_ms"] > 0 and report["overhead"]["predict_ms"] > 0
