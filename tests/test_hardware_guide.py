"""docs/hardware.md, run: every command of the bring-up guide against the fakes, so the guide cannot rot.

The convention the guide follows, and this file enforces:

* Commands are the lines `$ CMD` of ```console blocks. The lines after one, up to the next `$ `, are
  the output the guide shows: each must match a line the command printed (stdout and stderr
  together), in order. `…` matches anything within a line, and a line of `…` alone stands for lines
  left out. Blank lines are ignored.
* Every command runs, in document order, in `bash -o pipefail -c CMD` in one fresh working folder,
  with the venv's bin first on PATH (the guide's "venv active"). It must exit 0; a command that is
  meant to fail shows its status with `; echo "exit status $?"`, which is then checked as output.
  `export NAME=VALUE` runs in bash too, and its environment is kept for the commands after it.
* `^C` in a block: the command runs until the lines shown above it have appeared (bounded) and 2 s
  more, then gets SIGINT as from Ctrl-C, and the lines after it must follow. A console block that starts with
  `^C` stops the last `efrs` command before it, which then runs in the background while the commands
  in between (the `curl`s "from another terminal") run against it. A command stopped so must exit
  0 or 130 (128 + SIGINT), never be killed. Before a background `efrs serve` is used, the test waits
  (bounded) until `/readyz` says ready and the estimate has a class, as the reader waits for the
  page to settle; and before it is stopped, the page is checked in chromium for what section 6 says
  it shows (PAGE below), when chromium and playwright are installed (else said loudly).
* `efrs devices` alone runs in-process: pyserial's enumeration reads sysfs, where a pseudo-terminal
  never appears, so it is given the USB port a plugged-in MTi shows (Xsens' vendor ID; the product
  ID is not documented in this project, so a dummy) and a by-id folder. Everything else in it is
  the real command; `efrs devices --probe` talks Xbus to the emulator for real.
* Commands that need root or the real devices are the HOST_ONLY entries below, each with the reason
  it cannot run here and the checks that can be made on it (its file exists, the loader does what
  it assumes); each is reported as skipped with its reason. A `$ ` line that is neither run nor in
  HOST_ONLY, a HOST_ONLY entry the guide no longer has, a `$ ` line outside a console block, an
  indented code line starting with `efrs `, or an inline `efrs SUBCOMMAND` that no console block
  runs, fails `test_every_command_in_the_guide_is_run_or_listed`.
* ```yaml blocks start with `# file: NAME` (written to NAME in the working folder at that point) or
  `# merge into NAME` (merged into that file, mapping by mapping). ```udev blocks equal the repository
  file their first line names. No other kind of fenced block is allowed.
* Placeholders, replaced in commands, in the files written and in the output shown:
  `/dev/efrs-imu` -> the MTi emulator's pseudo-terminal (an emulated MTi-3);
  `/opt/royale/python` -> a folder whose `roypy.py` is the roypy fake (Royale 4.11 flavour) with one
  pico flexx; `/dev/serial/by-id` -> the enumeration's by-id folder; `127.0.0.1:8000` -> the port
  `efrs serve` got: the test's copies of the config files add `service.port: 0`, so nothing here
  takes port 8000 from anyone. The fake camera renders a level floor 0.5 m below a camera pitched
  30 deg down, and the emulator streams that camera's orientation, so calibration and the pipeline
  see one consistent, level scene.

Servers listen on 127.0.0.1 only; every wait is bounded; every process and thread is stopped.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shlex
import signal
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import yaml
from serial.tools import list_ports
from serial.tools.list_ports_common import ListPortInfo

from drivers.royale import loader
from drivers.types import SensorState
from efrs_service.cli import main
from efrs_service.commands import devices
from efrs_service.perception.classes import Terrain
from efrs_service.perception.unknown import UnknownReason
from efrs_service.service.message import Reason
from efrs_service.simulation.walk import TerrainSegment, render_static
from fakes.xsens import MtiEmulator, RecordedMotion

ROOT = Path(__file__).resolve().parents[1]
GUIDE = ROOT / "docs" / "hardware.md"
VENV_BIN = Path(sys.executable).parent
CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--no-first-run", "--disable-background-networking"]

CAMERA_HEIGHT_M, CAMERA_PITCH_DEG = 0.5, 30.0
COMMAND_TIMEOUT_S = 60.0  # calibrate, the slowest, takes ~9 s here
SHOWN_TIMEOUT_S = 30.0  # for the lines a command shows before its ^C
READY_TIMEOUT_S = 20.0
STOP_TIMEOUT_S = 15.0
RUN_BEFORE_CTRL_C_S = 2.0  # a command whose block has a ^C runs this long after the lines shown above it

pytestmark = pytest.mark.timeout(170)

# The roypy of the guide's /opt/royale/python: the fake, one pico flexx on its bus looking at a level floor.
SHIM = f'''"""roypy for tests/test_hardware_guide.py: the roypy fake with one pico flexx looking at a level floor."""
import sys

from efrs_service.perception.classes import Terrain
from efrs_service.simulation.walk import TerrainSegment, render_static
from fakes.roypy_fake import make_roypy

_frame, _ = render_static((TerrainSegment(Terrain.LEVEL_GROUND, 4.0),), {CAMERA_HEIGHT_M}, {CAMERA_PITCH_DEG},
                          noise=False, seed=1)
_roypy = make_roypy("4.11")
_roypy.fake_bus.add_camera(frame_source=lambda i: (_frame.points, _frame.confidence))
_roypy.__file__ = __file__
sys.modules[__name__] = _roypy
'''

# What section 6 says the page shows, by element: (id, text the element shows or contains).
PAGE = (("service-info", "source: live"), ("connection", "live"), ("mode", "Level ground"),
        ("camera-state", "streaming"), ("imu-state", "streaming"))  # fmt: skip
# ... and each sensor's rate at least this (Hz), below the "about 45 Hz" and "about 100 Hz" the
# guide gives, for a loaded test machine.
PAGE_RATES = (("camera-rate", 20.0), ("imu-rate", 50.0))


# -- the guide, parsed ----------------------------------------------------------------------------


@dataclass
class Command:
    text: str
    line: int
    shown: list[str] = field(default_factory=list)  # before a ^C, or all of it
    after_ctrl_c: list[str] | None = None  # None: no ^C in its block
    stopped_by: CtrlC | None = None  # a later block that starts with ^C


@dataclass
class CtrlC:
    line: int
    shown: list[str] = field(default_factory=list)
    command: Command | None = None


@dataclass
class YamlFile:
    name: str
    data: dict
    merge: bool
    line: int


@dataclass
class Guide:
    steps: list[Command | CtrlC | YamlFile] = field(default_factory=list)
    udev: list[tuple[str, str, int]] = field(default_factory=list)  # (path its first line names, text, line)
    problems: list[str] = field(default_factory=list)
    inline_efrs: list[tuple[str, int]] = field(default_factory=list)

    @property
    def commands(self) -> list[Command]:
        return [s for s in self.steps if isinstance(s, Command)]


FENCE = re.compile(r"^(\s*)```(.*)$")


def parse_guide(text: str) -> Guide:
    guide = Guide()
    lines = text.splitlines()
    i = 0
    while i < len(lines):
        opening = FENCE.match(lines[i])
        if not opening:
            line = lines[i]
            if re.match(r"\s*\$ ", line):
                guide.problems.append(f"line {i + 1}: a command outside a console block: {line.strip()!r}")
            if re.match(r"( {4,}|\t)efrs\b", line):
                guide.problems.append(f"line {i + 1}: an indented code line (not a console block): {line.strip()!r}")
            for span in re.findall(r"`(efrs(?: [^`]*)?)`", line):
                guide.inline_efrs.append((span, i + 1))
            i += 1
            continue
        kind, start = opening.group(2).strip(), i + 1
        body: list[str] = []
        i += 1
        while i < len(lines) and not FENCE.match(lines[i]):
            body.append(lines[i])
            i += 1
        i += 1  # the closing fence
        if kind == "console":
            _parse_console(guide, body, start)
        elif kind == "yaml":
            _parse_yaml(guide, body, start)
        elif kind == "udev":
            named = re.match(r"#\s*(\S+):", body[0]) if body else None
            if named is None:
                guide.problems.append(f"line {start}: a udev block must start with '# <repository path>: ...'")
            else:
                guide.udev.append((named.group(1), "\n".join(body) + "\n", start))
        else:
            guide.problems.append(f"line {start}: fenced block of kind {kind!r}: only console, yaml and udev")
    return guide


def _parse_console(guide: Guide, body: list[str], start: int) -> None:
    current: Command | CtrlC | None = None
    for n, line in enumerate(body):
        where = start + 1 + n
        if line.startswith("$ "):
            current = Command(line[2:].strip(), where)
            guide.steps.append(current)
        elif line.strip() == "^C":
            if current is None:
                current = CtrlC(where)
                guide.steps.append(current)
                earlier = [c for c in guide.commands if c.text.startswith("efrs ")]
                if not earlier:
                    guide.problems.append(f"line {where}: ^C with no efrs command before it to stop")
                else:
                    current.command = earlier[-1]
                    if earlier[-1].stopped_by is not None or earlier[-1].after_ctrl_c is not None:
                        guide.problems.append(f"line {where}: ^C for {earlier[-1].text!r}, which is stopped already")
                    earlier[-1].stopped_by = current
            elif isinstance(current, Command) and current.after_ctrl_c is None:
                current.after_ctrl_c = []
            else:
                guide.problems.append(f"line {where}: a second ^C for one command")
        elif current is None:
            if line.strip():
                guide.problems.append(f"line {where}: output before any command in a console block: {line!r}")
        elif isinstance(current, CtrlC):
            current.shown.append(line)
        elif current.after_ctrl_c is not None:
            current.after_ctrl_c.append(line)
        else:
            current.shown.append(line)


def _parse_yaml(guide: Guide, body: list[str], start: int) -> None:
    header = re.match(r"#\s*(file:|merge into)\s*(\S+)\s*$", body[0]) if body else None
    if header is None:
        guide.problems.append(f"line {start}: a yaml block must start with '# file: NAME' or '# merge into NAME'")
        return
    data = yaml.safe_load("\n".join(body))
    if not isinstance(data, dict):
        guide.problems.append(f"line {start}: the yaml block is not a mapping")
        return
    guide.steps.append(YamlFile(header.group(2), data, header.group(1) == "merge into", start))


@pytest.fixture(scope="module")
def guide() -> Guide:
    return parse_guide(GUIDE.read_text(encoding="utf-8"))


def efrs_subcommand(text: str) -> str | None:
    """`efrs [--config X] [-v] SUB ...` -> SUB (None for a bare `efrs`)."""
    if text.split(" ")[0] != "efrs":
        return None
    words = shlex.split(text.split(";")[0].split("|")[0])[1:]
    while words and words[0].startswith("-"):
        words = words[2:] if words[0] == "--config" else words[1:]
    return words[0] if words else None


def _section(text: str, heading_start: str) -> str:
    start = text.index(f"\n## {heading_start}")
    end = text.find("\n## ", start + 1)
    return text[start : end if end >= 0 else len(text)]


# -- host-only commands: what can be checked here, and why the rest cannot run --------------------

RULES_PATH = "docs/udev/99-efrs.rules"
RULE_TOKEN = re.compile(r'^(SUBSYSTEM|KERNEL|DRIVERS|ATTRS?\{\w+\}|ENV\{\w+\}|MODE|GROUP|OWNER|SYMLINK|TAG)'
                        r'(==|!=|\+=|:=|=)"([^"]*)"$')  # fmt: skip


def parse_rules(text: str) -> list[dict[str, tuple[str, str]]]:
    """Each active rule as {key: (operator, value)}; raises on a token udev would not read."""
    rules = []
    for n, line in enumerate(text.splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        rule = {}
        for token in line.split(", "):
            m = RULE_TOKEN.match(token.strip())
            if m is None:
                raise AssertionError(f'{RULES_PATH}:{n}: {token!r} is not a udev KEY op "value" token')
            rule[m.group(1)] = (m.group(2), m.group(3))
        rules.append(rule)
    return rules


def _check_rules_file() -> None:
    assert (ROOT / RULES_PATH).is_file()
    parse_rules((ROOT / RULES_PATH).read_text())


def _check_groups() -> None:
    groups = {rule["GROUP"][1] for rule in parse_rules((ROOT / RULES_PATH).read_text())}
    assert groups == {"plugdev", "dialout"}, groups


def _check_rules_say_it() -> None:
    assert "udevadm info --attribute-walk --name=/dev/ttyUSB0" in (ROOT / RULES_PATH).read_text()


def _check_roypypack_first() -> None:
    assert loader._IMPORTS[0] == ("from roypypack import roypy", "roypypack")  # what the wheel installs


def _check_ld_library_path_hint() -> None:
    assert "LD_LIBRARY_PATH=<site-packages>/roypypack" in loader._guidance([], [])


HOST_ONLY: dict[str, tuple[str, Callable[[], None]]] = {
    "sudo cp docs/udev/99-efrs.rules /etc/udev/rules.d/": (
        "writes /etc/udev/rules.d as root", _check_rules_file),
    "sudo udevadm control --reload-rules": ("needs root and a running udevd", _check_rules_file),
    "sudo udevadm trigger": ("needs root, udevd and the devices plugged in", _check_rules_file),
    'sudo usermod -aG plugdev,dialout "$USER"': ("changes this machine's groups as root", _check_groups),
    "lsusb": ("needs the real USB devices (and usbutils, not installed here)", lambda: None),
    "udevadm info --attribute-walk --name=/dev/ttyUSB0": ("needs the real MTi's tty in sysfs", _check_rules_say_it),
    "pip install /opt/royale/python/packages/roypypack-*.whl": (
        "needs pmd's roypypack wheel (Royale 5), which may not be redistributed", _check_roypypack_first),
    'export LD_LIBRARY_PATH="$(python -c \'import os, roypypack; print(os.path.dirname(roypypack.__file__))\')"': (
        "needs roypypack installed", _check_ld_library_path_hint),
}  # fmt: skip


# -- static checks --------------------------------------------------------------------------------


def test_every_command_in_the_guide_is_run_or_listed(guide: Guide) -> None:
    assert guide.problems == []
    texts = [c.text for c in guide.commands]
    assert len(texts) >= 10, texts
    unlisted = [t for t in texts if not t.startswith(("efrs ", "curl ", "export ")) and t not in HOST_ONLY]
    assert unlisted == [], "commands the test cannot run: run them against the fakes or add them to HOST_ONLY"
    stale = [t for t in HOST_ONLY if t not in texts]
    assert stale == [], "HOST_ONLY lists commands the guide no longer has"
    run = {efrs_subcommand(c.text) for c in guide.commands if c.text.startswith("efrs ")}
    assert {"devices", "calibrate", "record", "serve", "process"} <= run
    untested = [(span, line) for span, line in guide.inline_efrs if efrs_subcommand(span) not in run | {None}]
    assert untested == [], "the prose names efrs subcommands that no console block runs"
    for c in guide.commands:
        if c.text.startswith("curl "):
            assert "127.0.0.1:8000" in c.text, f"line {c.line}: curl must go to the guide's service"
    servers = [c for c in guide.commands if efrs_subcommand(c.text) == "serve"]
    assert servers and all(c.stopped_by is not None or c.after_ctrl_c is not None for c in servers), \
        "every `efrs serve` in the guide must be stopped with a ^C"  # fmt: skip


def test_the_udev_rules_give_the_ids_the_drivers_use_to_the_right_groups(guide: Guide) -> None:
    assert [path for path, _, _ in guide.udev] == [RULES_PATH], "the guide shows the rules file"
    _, shown, _ = guide.udev[0]
    assert shown == (ROOT / RULES_PATH).read_text(), f"the guide's rules differ from {RULES_PATH}"
    rules = parse_rules(shown)
    camera = [r for r in rules if r.get("SUBSYSTEM") == ("==", "usb")]
    imu = [r for r in rules if r.get("SUBSYSTEM") == ("==", "tty")]
    assert len(camera) == 1 and len(imu) == 1 and len(rules) == 2
    vid, pid = camera[0]["ATTRS{idVendor}"][1], camera[0]["ATTRS{idProduct}"][1]
    assert f"USB {vid}:{pid}" in (ROOT / "drivers" / "royale" / "session.py").read_text()  # what the driver says
    assert camera[0]["GROUP"] == ("=", "plugdev") and camera[0]["MODE"] == ("=", "0660")
    assert imu[0]["ATTRS{idVendor}"] == ("==", f"{devices.XSENS_USB_VID:04x}")  # what `efrs devices` flags
    assert "ATTRS{idProduct}" not in imu[0]  # the MTi boards' product IDs are not documented here
    assert imu[0]["GROUP"] == ("=", "dialout") and imu[0]["SYMLINK"] == ("+=", "efrs-imu")
    assert imu[0]["ENV{ID_MM_DEVICE_IGNORE}"] == ("=", "1")
    text = GUIDE.read_text()
    assert "`1c28:c012`" in text and f"vendor `{devices.XSENS_USB_VID:04x}`" in text
    assert "imu_port: /dev/efrs-imu" in text  # the config uses the rule's link


def test_the_state_and_reason_tables_list_what_the_code_has() -> None:
    section = _section(GUIDE.read_text(), "7.")
    tables: dict[str, list[str]] = {}
    header = None
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")] if line.startswith("|") else None
        if cells is None:
            header = None
        elif header is None:
            header = cells[0]
            tables[header] = []
        elif not set(cells[0]) <= {"-", ":"}:
            tables[header].append(cells[0].strip("`"))
    assert tables.get("state") == [s.value for s in SensorState]
    assert sorted(tables.get("reason", [])) == sorted(r.value for r in Reason)
    assert sorted(tables.get("unknown_reason", [])) == sorted(r.value for r in UnknownReason)
    for _, text in PAGE:
        assert f"`{text}`" in _section(GUIDE.read_text(), "6."), f"section 6 does not say the page shows {text!r}"


@pytest.mark.parametrize("command", sorted(HOST_ONLY))
def test_host_only_command(command: str) -> None:
    reason, check = HOST_ONLY[command]
    check()
    pytest.skip(f"not run here: {command!r}: {reason} (checked what can be: see HOST_ONLY)")


# -- running it -----------------------------------------------------------------------------------


def _pattern(shown: str, subs: dict[str, str]) -> re.Pattern[str]:
    """A shown line as a regex: `…` is anything, a placeholder is its value (a regex in `subs`)."""
    keys = sorted(subs, key=len, reverse=True)
    splitter = re.compile("(…|" + "|".join(re.escape(k) for k in keys) + ")") if keys else re.compile("(…)")
    parts = []
    for token in splitter.split(shown.rstrip()):
        parts.append(".*" if token == "…" else subs[token] if token in subs else re.escape(token))
    return re.compile("".join(parts))


def unmatched(shown: list[str], printed: list[str], subs: dict[str, str]) -> str | None:
    """None if every shown line matches a printed one, in order; else the first that does not."""
    at = 0
    for line in shown:
        if line.strip() in ("", "…"):
            continue
        pattern = _pattern(line, subs)
        while at < len(printed) and not pattern.fullmatch(printed[at].rstrip()):
            at += 1
        if at == len(printed):
            return line
        at += 1
    return None


def _replace(text: str, values: dict[str, str]) -> str:
    for key in sorted(values, key=len, reverse=True):
        text = text.replace(key, values[key])
    return text


def _merge(base: dict, extra: dict) -> dict:
    out = dict(base)
    for key, value in extra.items():
        out[key] = _merge(out[key], value) if isinstance(value, dict) and isinstance(out.get(key), dict) else value
    return out


@dataclass
class Background:
    """A command left running until its ^C, its output read by a thread of its own."""

    command: Command
    proc: subprocess.Popen[str]
    lines: list[str] = field(default_factory=list)
    thread: threading.Thread | None = None

    def start_reading(self) -> None:
        def read() -> None:
            assert self.proc.stdout is not None
            for line in self.proc.stdout:
                self.lines.append(line.rstrip("\n"))

        self.thread = threading.Thread(target=read, name="guide-output-reader", daemon=True)
        self.thread.start()

    def stop(self, sig: int = signal.SIGINT) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            code = self.proc.wait(STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5)
            raise AssertionError(f"{self.command.text!r} did not stop within {STOP_TIMEOUT_S} s of SIGINT") from None
        finally:
            if self.thread is not None:
                self.thread.join(5)
            if self.proc.stdout is not None:
                self.proc.stdout.close()
        return code


class Runner:
    def __init__(self, work: Path, emulator: MtiEmulator, roypy_dir: Path, by_id: Path,
                 monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
        self.work, self.emulator, self.monkeypatch, self.capsys = work, emulator, monkeypatch, capsys
        self.values = {"/dev/efrs-imu": emulator.port, "/opt/royale/python": str(roypy_dir),
                       "/dev/serial/by-id": str(by_id)}  # fmt: skip
        self.env = {k: v for k, v in os.environ.items() if k not in ("EFRS_ROYPY_DIR", "EFRS_API_TOKEN")}
        self.env.update(PATH=f"{VENV_BIN}{os.pathsep}{os.environ.get('PATH', '')}", PYTHONUNBUFFERED="1",
                        PYTHONNOUSERSITE="1")  # fmt: skip
        self.files: dict[str, dict] = {}
        self.background: list[Background] = []
        self.ran: list[Command] = []
        self.page_checked: str | None = None

    def subs(self) -> dict[str, str]:
        subs = {k: re.escape(v) for k, v in self.values.items()}
        subs.setdefault("127.0.0.1:8000", re.escape("127.0.0.1:") + r"\d+")
        return subs

    def where(self, step: Command | CtrlC | YamlFile) -> str:
        return f"docs/hardware.md line {step.line}"

    # one step of the guide
    def run(self, step: Command | CtrlC | YamlFile) -> None:
        if isinstance(step, YamlFile):
            self.write_file(step)
        elif isinstance(step, CtrlC):
            self.ctrl_c(step)
        elif step.text in HOST_ONLY:
            return  # test_host_only_command
        elif step.text.startswith("export "):
            self.export(step)
        elif step.text == "efrs devices":
            self.list_devices(step)
        elif step.after_ctrl_c is not None or step.stopped_by is not None:
            self.start_background(step)
        else:
            self.run_to_end(step)

    def write_file(self, step: YamlFile) -> None:
        data = yaml.safe_load(_replace(yaml.safe_dump(step.data), self.values))
        if step.merge:
            assert step.name in self.files, f"{self.where(step)}: merge into {step.name}, which was not written"
            data = _merge(self.files[step.name], data)
        self.files[step.name] = data
        written = _merge(data, {"service": {"port": 0}})  # never port 8000 on a shared machine
        (self.work / step.name).write_text(yaml.safe_dump(written, sort_keys=False))

    def _bash(self, text: str) -> list[str]:
        return ["bash", "-o", "pipefail", "-c", _replace(text, self.values)]

    def export(self, step: Command) -> None:
        result = subprocess.run(self._bash(f"{step.text} && env -0"), cwd=self.work, env=self.env,
                                capture_output=True, text=True, timeout=COMMAND_TIMEOUT_S)  # fmt: skip
        assert result.returncode == 0, f"{self.where(step)}: {step.text!r} failed: {result.stderr}"
        self.env = dict(item.split("=", 1) for item in result.stdout.split("\0") if "=" in item)
        self.ran.append(step)

    def check(self, step: Command | CtrlC, shown: list[str], printed: list[str], what: str = "") -> None:
        missing = unmatched(shown, printed, self.subs())
        assert missing is None, (f"{self.where(step)}: {what or step_text(step)!r} did not print the line the "
                                 f"guide shows: {missing!r}\nit printed:\n" + "\n".join(printed))  # fmt: skip

    def run_to_end(self, step: Command) -> None:
        if "127.0.0.1:8000" in step.text:
            assert "127.0.0.1:8000" in self.values, f"{self.where(step)}: {step.text!r} before the service runs"
        try:
            result = subprocess.run(self._bash(step.text), cwd=self.work, env=self.env, stdout=subprocess.PIPE,
                                    stderr=subprocess.STDOUT, text=True, timeout=COMMAND_TIMEOUT_S)  # fmt: skip
        except subprocess.TimeoutExpired as exc:
            raise AssertionError(f"{self.where(step)}: {step.text!r} still running after {exc.timeout} s") from None
        printed = result.stdout.splitlines()
        assert result.returncode == 0, f"{self.where(step)}: {step.text!r} exited {result.returncode}:\n{result.stdout}"
        self.check(step, step.shown, printed)
        self.ran.append(step)

    def list_devices(self, step: Command) -> None:
        """pyserial's enumeration given what a plugged-in MTi shows; the rest of `efrs devices` is real."""
        by_id = Path(self.values["/dev/serial/by-id"])
        port = ListPortInfo("/dev/ttyUSB0", skip_link_detection=True)
        port.vid, port.pid = devices.XSENS_USB_VID, 0x0000  # the product ID: not documented here, a dummy
        port.serial_number, port.location, port.description = "EMU0001", "1-1:1.0", "emulated MTi (test stand-in)"
        port.hwid = port.usb_info()
        (by_id / "usb-Xsens_emulated_EMU0001-if00-port0").symlink_to("/dev/ttyUSB0")
        self.monkeypatch.setattr(list_ports, "comports", lambda: [port])
        self.monkeypatch.setattr(devices, "BY_ID", by_id)
        self.capsys.readouterr()
        code = main(["devices"])
        captured = self.capsys.readouterr()
        assert code == 0, f"{self.where(step)}: efrs devices exited {code}: {captured.err}"
        self.check(step, step.shown, (captured.out + captured.err).splitlines())
        self.ran.append(step)

    def start_background(self, step: Command) -> None:
        proc = subprocess.Popen(self._bash("exec " + step.text), cwd=self.work, env=self.env, text=True,
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT)  # fmt: skip
        job = Background(step, proc)
        self.background.append(job)
        job.start_reading()
        deadline = time.monotonic() + SHOWN_TIMEOUT_S
        while unmatched(step.shown, job.lines, self.subs()) is not None:
            if proc.poll() is not None or time.monotonic() > deadline:
                job.stop()
                self.check(step, step.shown, job.lines, f"{step.text} (before its ^C)")
            time.sleep(0.05)
        url = next((m.group(0) for line in job.lines if (m := re.search(r"http://127\.0\.0\.1:\d+/", line))), None)
        if efrs_subcommand(step.text) == "serve":
            assert url is not None, f"{self.where(step)}: efrs serve printed no URL"
            self.values["127.0.0.1:8000"] = url.removeprefix("http://").rstrip("/")
            wait_until_settled(url)
        if step.after_ctrl_c is not None:
            time.sleep(RUN_BEFORE_CTRL_C_S)  # the reader's "walk a few steps"
            self.stop(job, step, step.after_ctrl_c)

    def ctrl_c(self, step: CtrlC) -> None:
        job = next(j for j in self.background if j.command is step.command)
        if efrs_subcommand(job.command.text) == "serve":
            self.page_checked = check_page("http://" + self.values["127.0.0.1:8000"] + "/")
        self.stop(job, step, step.shown)

    def stop(self, job: Background, step: Command | CtrlC, after: list[str]) -> None:
        code = job.stop(signal.SIGINT)
        self.background.remove(job)
        assert code in (0, 130), f"{self.where(step)}: {job.command.text!r} exited {code} on Ctrl-C:\n" + \
            "\n".join(job.lines)  # fmt: skip
        self.check(step, job.command.shown + after, job.lines, job.command.text)
        self.ran.append(job.command)

    def close(self) -> None:
        for job in self.background:
            with contextlib.suppress(AssertionError):
                job.stop(signal.SIGINT)
        self.background.clear()


def step_text(step: Command | CtrlC) -> str:
    return step.text if isinstance(step, Command) else "^C"


def _get_json(url: str) -> tuple[int, dict]:
    try:
        with urllib.request.urlopen(url, timeout=2) as response:
            return response.status, json.loads(response.read())
    except urllib.error.HTTPError as exc:
        return exc.code, json.loads(exc.read() or b"{}")


def wait_until_settled(url: str) -> None:
    """Until /readyz is 200 and the estimate names a class with both sensors streaming: what the reader
    waits for on the page. (The first valid messages can still carry the camera as `connecting`.)"""
    deadline = time.monotonic() + READY_TIMEOUT_S
    last: object = None
    while time.monotonic() < deadline:
        with contextlib.suppress(OSError, ValueError):
            status, _ = _get_json(url + "readyz")
            _, last = _get_json(url + "api/v1/estimate")
            if (
                status == 200
                and isinstance(last, dict)
                and last.get("valid")
                and last.get("mode") != "unknown"
                and all(last["sensors"][name]["state"] == "streaming" for name in ("camera", "imu"))
            ):
                return
        time.sleep(0.1)
    raise AssertionError(f"the service did not settle within {READY_TIMEOUT_S} s; last estimate {last}")


def check_page(url: str) -> str | None:
    """The page in chromium shows what section 6 says (PAGE). None when checked, else why not."""
    if not CHROMIUM.is_file():
        return f"{CHROMIUM} not found"
    try:
        from playwright.sync_api import sync_playwright
    except ImportError as exc:
        return f"playwright cannot be imported ({exc})"
    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS, timeout=30_000)
        try:
            page = browser.new_page()
            page.goto(url, wait_until="load", timeout=15_000)
            checks = " && ".join([f"(document.getElementById({element!r}).textContent || '').includes({text!r})"
                                  for element, text in PAGE]
                                 + [f"parseFloat(document.getElementById({element!r}).textContent) >= {least}"
                                    for element, least in PAGE_RATES])  # fmt: skip
            try:
                page.wait_for_function(f"() => {checks} && document.getElementById('banner').hidden",
                                       timeout=15_000)  # fmt: skip
            except Exception as exc:
                shown = {element: page.text_content(f"#{element}") for element, _ in (*PAGE, *PAGE_RATES)}
                raise AssertionError(f"the page does not show what the guide says: {shown}; "
                                     f"banner hidden: {page.is_hidden('#banner')}") from exc  # fmt: skip
        finally:
            browser.close()
    return None


@pytest.fixture
def emulator() -> Iterator[MtiEmulator]:
    _, imu = render_static((TerrainSegment(Terrain.LEVEL_GROUND, 4.0),), CAMERA_HEIGHT_M, CAMERA_PITCH_DEG,
                           noise=False, seed=1)  # fmt: skip
    emu = MtiEmulator(motion=RecordedMotion([imu.quaternion], 100.0))
    emu.start()
    try:
        deadline = time.monotonic() + 5
        while emu.state != "measurement":  # a freshly powered MTi measures after its WakeUp window
            assert time.monotonic() < deadline, f"the emulator is still in {emu.state}"
            time.sleep(0.05)
        yield emu
    finally:
        emu.stop()


def test_the_guide_runs_against_the_fakes(guide: Guide, emulator: MtiEmulator, tmp_path: Path,
                                          monkeypatch: pytest.MonkeyPatch,
                                          capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    assert guide.problems == []
    assert (VENV_BIN / "efrs").is_file(), f"no efrs next to {sys.executable}: install the project in this venv"
    # The guide's "roypy not found" step assumes no real roypy in the venv (EFRS_ROYPY_DIR is unset for it).
    work, roypy_dir, by_id = tmp_path / "work", tmp_path / "royale-python", tmp_path / "by-id"
    for folder in (work, roypy_dir, by_id):
        folder.mkdir()
    (roypy_dir / "roypy.py").write_text(SHIM)
    runner = Runner(work, emulator, roypy_dir, by_id, monkeypatch, capsys)
    try:
        for step in guide.steps:
            runner.run(step)
        assert runner.background == [], [j.command.text for j in runner.background]
    finally:
        runner.close()
    expected = [c for c in guide.commands if c.text not in HOST_ONLY]
    assert sorted(c.line for c in runner.ran) == [c.line for c in expected]  # a stopped one counts at its ^C
    # What the guide's commands left behind, as the guide says.
    assert (work / "calibration.yaml").is_file() and (work / "first.mcap").stat().st_size > 0
    assert (work / "first.jsonl").read_text().count("\n") > 10
    if runner.page_checked is not None:
        with capsys.disabled():
            print(f"\n{'!' * 10} the page was not checked in a browser: {runner.page_checked} {'!' * 10}")
