"""The Dockerfile cannot be built here (no Docker engine); these checks keep it honest."""

from __future__ import annotations

import json
import re
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parent.parent
TEXT = (ROOT / "Dockerfile").read_text()
_CODE = re.sub(r"\\\n", " ", "\n".join(line for line in TEXT.splitlines() if not line.lstrip().startswith("#")))
INSTRUCTIONS = [line.split(None, 1) for line in _CODE.splitlines() if line.strip()]


def _only(op: str) -> str:
    args = [arg for name, arg in INSTRUCTIONS if name == op]
    assert len(args) == 1, f"expected one {op}, found {len(args)}"
    return args[0]


def _cmd() -> list[str]:
    # Exec form: shell form would run under /bin/sh, which does not forward SIGTERM to the service.
    return json.loads(_only("CMD"))


def _option(argv: list[str], name: str) -> str:
    assert name in argv, f"CMD {argv} lacks {name}"
    return argv[argv.index(name) + 1]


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


def test_a_compiler_is_there_for_the_c_extension_and_gone_after() -> None:
    """setup.py builds `efrs_service/perception/_edges.c`; the slim base image has no gcc."""
    assert "ext_modules" in (ROOT / "setup.py").read_text()
    install = next(arg for op, arg in INSTRUCTIONS if op == "RUN" and "pip install" in arg)
    assert install.index("apt-get install") < install.index("gcc") < install.index("pip install")
    assert install.index("pip install") < install.index("apt-get purge")


def test_no_privileged_and_no_bundled_roypy() -> None:
    code = "\n".join(f"{op} {arg}" for op, arg in INSTRUCTIONS)
    assert "--privileged" not in code
    assert "roypy" not in code.lower().replace("efrs_roypy_dir", "")


def test_every_instruction_is_known() -> None:
    known = {"FROM", "ENV", "RUN", "WORKDIR", "COPY", "USER", "CMD", "EXPOSE", "HEALTHCHECK", "LABEL", "ARG", "ENTRYPOINT"}
    assert {op for op, _ in INSTRUCTIONS} <= known


def test_cmd_serves_on_all_interfaces_explicitly() -> None:
    argv = _cmd()
    assert argv[:2] == ["efrs", "serve"]
    assert _option(argv, "--host") == "0.0.0.0"
    assert _option(argv, "--port").isdigit()


def test_exposes_the_served_port() -> None:
    exposed = {port.split("/")[0] for port in _only("EXPOSE").split()}
    assert _option(_cmd(), "--port") in exposed


def test_healthcheck_polls_healthz_with_python() -> None:
    check = _only("HEALTHCHECK")
    assert f"http://127.0.0.1:{_option(_cmd(), '--port')}/healthz" in check
    assert "urllib" in check and "python" in check
    assert "curl" not in check and "wget" not in check


def test_non_root_user_is_set_before_cmd() -> None:
    ops = [op for op, _ in INSTRUCTIONS]
    users = [(i, arg.strip()) for i, (op, arg) in enumerate(INSTRUCTIONS) if op == "USER"]
    assert users and users[-1][0] < ops.index("CMD")
    assert users[-1][1].split(":")[0] not in ("root", "0")


def test_default_config_replays_a_bundled_recording_in_a_loop() -> None:
    # The image reads the config bundled from this checkout's config.yaml (setup.py), so that
    # is the one that has to work without hardware.
    assert "--config" not in _cmd()
    copied = [src for op, arg in INSTRUCTIONS if op == "COPY" for src in arg.split()[:-1]]
    assert "setup.py" in copied and "config.yaml" in copied
    source = yaml.safe_load((ROOT / "config.yaml").read_text())["source"]
    assert source["kind"] == "replay"
    assert source.get("loop") is True, "a replay that ends leaves the served page stale"
    path = Path(source["path"])
    assert not path.is_absolute() and path.parent == Path("fakes/recordings") and path.suffix == ".mcap"
    assert (ROOT / path).is_file()
