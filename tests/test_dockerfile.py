"""The Dockerfile cannot be built here (no Docker engine); these checks keep it honest."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
TEXT = (ROOT / "Dockerfile").read_text()
INSTRUCTIONS = [line.split(None, 1) for line in TEXT.splitlines() if line.strip() and not line.lstrip().startswith("#")]


def test_base_image_is_pinned_python_311() -> None:
    first = INSTRUCTIONS[0]
    assert first[0] == "FROM" and re.fullmatch(r"python:3\.11-[a-z0-9.-]+", first[1].strip())


def test_runs_as_non_root_in_device_groups() -> None:
    users = [arg.strip() for op, arg in INSTRUCTIONS if op == "USER"]
    assert users and users[-1] not in ("root", "0")
    assert "dialout" in TEXT and "plugdev" in TEXT


def test_copies_only_what_exists_and_installs_the_project() -> None:
    for op, arg in INSTRUCTIONS:
        if op == "COPY":
            *sources, _dest = arg.split()
            for source in sources:
                assert (ROOT / source).exists(), f"COPY of missing {source}"
    assert any(op == "RUN" and "pip install" in arg and "." in arg.split() for op, arg in INSTRUCTIONS)


def test_no_privileged_and_no_bundled_roypy() -> None:
    code = "\n".join(f"{op} {arg}" for op, arg in INSTRUCTIONS)
    assert "--privileged" not in code
    assert "roypy" not in code.lower().replace("efrs_roypy_dir", "")


def test_every_instruction_is_known() -> None:
    known = {"FROM", "ENV", "RUN", "WORKDIR", "COPY", "USER", "CMD", "EXPOSE", "HEALTHCHECK", "LABEL", "ARG", "ENTRYPOINT"}
    assert {op for op, _ in INSTRUCTIONS} <= known
