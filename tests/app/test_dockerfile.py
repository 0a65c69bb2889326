"""Static checks of the Dockerfile (no Docker engine here)."""

from __future__ import annotations

import json
import re
import shlex

import pytest
from apphelpers import REPO

DOCKERFILE = REPO / "Dockerfile"


def _instructions() -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) with line continuations joined and comments dropped."""
    text = re.sub(r"\\\n", " ", DOCKERFILE.read_text())
    out = []
    for line in text.splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            word, _, rest = line.partition(" ")
            out.append((word.upper(), rest.strip()))
    return out


@pytest.fixture(scope="module")
def instructions() -> list[tuple[str, str]]:
    return _instructions()


def _args(instructions, name):
    return [rest for word, rest in instructions if word == name]


def test_base_image(instructions):
    assert instructions[0][0] == "FROM"
    assert re.fullmatch(r"python:3\.1[1-9][\w.-]*", _args(instructions, "FROM")[0])


def test_torch_cpu_installed_before_the_project(instructions):
    runs = _args(instructions, "RUN")
    torch_at = next(i for i, r in enumerate(runs) if "torch==2.13.0" in r)
    assert "--index-url https://download.pytorch.org/whl/cpu" in runs[torch_at]
    project_at = next(i for i, r in enumerate(runs) if re.search(r"pip install (\S+ )*\.(\s|$)", r))
    assert torch_at < project_at
    assert "load_model(None)" in runs[project_at]  # the embedded model is inside


def test_non_root_user(instructions):
    users = _args(instructions, "USER")
    assert users and users[-1] not in ("root", "0")
    last_user = max(i for i, (w, _) in enumerate(instructions) if w == "USER")
    cmd_at = max(i for i, (w, _) in enumerate(instructions) if w == "CMD")
    assert last_user < cmd_at


def test_port_volume_healthcheck_and_command(instructions):
    assert "7860" in _args(instructions, "EXPOSE")[0].split()
    assert _args(instructions, "VOLUME")
    env = " ".join(_args(instructions, "ENV"))
    assert "UNITT_HOST=0.0.0.0" in env and "UNITT_PORT=7860" in env
    assert "UNITT_JOBS_DIR=/data/" in env
    health = _args(instructions, "HEALTHCHECK")[0]
    assert "/healthz" in health and "7860" in health
    cmd = _args(instructions, "CMD")[-1]
    argv = json.loads(cmd) if cmd.startswith("[") else shlex.split(cmd)
    assert argv[:2] == ["unitt", "serve"]


def test_copied_paths_exist_and_dockerignore(instructions):
    for copy in _args(instructions, "COPY"):
        for src in copy.split()[:-1]:
            if src != "README.md":  # written by the lead; required by pyproject's readme
                assert (REPO / src).exists(), src
    ignored = (REPO / ".dockerignore").read_text().split()
    for path in (".git", ".venv", "tests", "jobs"):
        assert path in ignored


def test_jemalloc_is_installed_before_it_is_preloaded_for_the_server(instructions):
    runs = [i for i, (w, _) in enumerate(instructions) if w == "RUN"]
    install = next(i for i in runs if "libjemalloc2" in instructions[i][1])
    preload = next(i for i, (w, rest) in enumerate(instructions)
                   if w == "ENV" and "LD_PRELOAD=" in rest)
    link = re.search(r"/usr/local/lib/libjemalloc\.so\.2", instructions[install][1])
    assert link and "LD_PRELOAD=/usr/local/lib/libjemalloc.so.2" in instructions[preload][1]
    # after every pip RUN, so the build steps keep glibc's malloc
    assert all(i < preload for i in runs if "pip install" in instructions[i][1])
    assert "MALLOC_CONF=" in instructions[preload][1]
