"""Configuration checking and the CLI's exit codes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from efrs_service.cli import main
from efrs_service.config import ConfigError, load_config, parse_config

ROOT = Path(__file__).resolve().parent.parent


def test_shipped_config_loads_with_paper_parameters() -> None:
    config = load_config(ROOT / "config.yaml")
    g = config.pipeline.geometry
    assert (g.slab_half_width_m, g.window_m, g.pixel_m, g.image_size) == (0.1, 1.0, 0.01, 100)
    assert config.pipeline.filter.median_window_indoor == 7
    assert config.pipeline.filter.median_window_outdoor == 11


def test_unknown_key_names_the_key_and_the_allowed_ones() -> None:
    with pytest.raises(ConfigError) as err:
        parse_config({"pipeline": {"geometry": {"slab_width": 0.2}}})
    assert "pipeline.geometry.slab_width" in str(err.value)
    assert "slab_half_width_m" in str(err.value)


@pytest.mark.parametrize(
    ("data", "fragments"),
    [
        ({"pipeline": {"geometry": {"pixel_m": 0}}}, ["pipeline.geometry.pixel_m", "greater than 0.001"]),
        ({"pipeline": {"filter": {"median_window_indoor": 8}}}, ["median_window_indoor", "odd"]),
        ({"pipeline": {"stairs": {"inlier_distance_m": 0.5}}}, ["inlier_distance_m", "less than or equal to 0.1"]),
        ({"source": {"kind": "usb"}}, ["source", "simulated", "replay", "live"]),
        ({"pipeline": {"mount": {"camera_to_imu": [[1, 0, 0], [0, 1, 0], [0, 0, -1]]}}}, ["camera_to_imu", "rotation"]),
    ],
)
def test_bad_values_name_key_and_range(data, fragments) -> None:
    with pytest.raises(ConfigError) as err:
        parse_config(data)
    for fragment in fragments:
        assert fragment in str(err.value)


def test_unreadable_and_non_mapping_config(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "missing.yaml")
    bad = tmp_path / "list.yaml"
    bad.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="top level must be a mapping"):
        load_config(bad)
    broken = tmp_path / "broken.yaml"
    broken.write_text("pipeline: [unclosed\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(broken)


def test_cli_exits_2_on_bad_config(tmp_path: Path, capsys) -> None:
    bad = tmp_path / "c.yaml"
    bad.write_text("pipeline:\n  geometry:\n    window_m: -3\n")
    assert main(["--config", str(bad), "simulate", "paper", "--out", str(tmp_path / "o"), "--per-class", "1"]) == 2
    assert "pipeline.geometry.window_m" in capsys.readouterr().err


def test_cli_exits_2_on_missing_input(tmp_path: Path, capsys) -> None:
    assert main(["process", str(tmp_path / "nope.mcap")]) == 2
    assert "no such file" in capsys.readouterr().err
    other = tmp_path / "x.txt"
    other.write_text("hello")
    assert main(["process", str(other)]) == 2
    assert "unknown input type" in capsys.readouterr().err


def test_python_dash_m_works() -> None:
    out = subprocess.run([sys.executable, "-m", "efrs_service", "--version"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.startswith("efrs ")


def test_simulate_paper_writes_database_and_errors(tmp_path: Path, capsys) -> None:
    assert main(["simulate", "paper", "--out", str(tmp_path), "--per-class", "20"]) == 0
    db = np.load(tmp_path / "paper_db.npz")
    assert db["images"].shape == (100, 100, 100) and db["images"].dtype == np.uint8
    assert list(db["class_names"]) == ["level_ground", "up_stairs", "down_stairs", "up_ramp", "down_ramp"]
    assert db["point_offsets"][-1] == db["points_xz"].shape[0]
    errors = json.loads((tmp_path / "feature_errors.json").read_text())
    assert errors["slope_up_ramp"]["max_pct"] < 2.0
    assert errors["width_down_stairs"]["max_pct"] < 2.0
    assert errors["height_up_stairs"]["max_pct"] < 5.0
    assert "slope_up_ramp" in capsys.readouterr().out


def test_help_says_what_the_tool_does(capsys) -> None:
    """`efrs --help` opens with what the tool is for, not with the code's layout."""
    with pytest.raises(SystemExit) as exited:
        main(["--help"])
    assert exited.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    description = text.split("positional arguments:")[0]
    assert "prosthesis" in description and "depth camera" in description and "IMU" in description
    assert "lives in" not in description and "efrs_service/" not in description
    assert description.rstrip().endswith("offline.")


def test_efrs_runs_numpy_with_one_blas_thread() -> None:
    """OpenBLAS's workers spin after every call (measured: `efrs serve` at 38 % of a core with two
    of them, 15 % with one), so `efrs` sets one thread before any subcommand imports numpy. The
    check: a BLAS-heavy loop in a process that went through `efrs`'s entry point uses at most
    one core, where two threads would take about two."""
    script = (
        "import os, sys, time\n"
        "from efrs_service import cli\n"
        "assert 'numpy' not in sys.modules, 'numpy came in before the entry point'\n"
        "try:\n"
        "    cli.main(['--version'])\n"
        "except SystemExit:\n"
        "    pass\n"
        "import numpy as np\n"
        "print(' '.join(os.environ[v] for v in cli.BLAS_THREADS))\n"
        "a = np.random.default_rng(0).random((400, 400))\n"
        "wall, cpu = time.perf_counter(), time.process_time()\n"
        "for _ in range(40):\n"
        "    a = a @ a / 400.0\n"
        "print(round((time.process_time() - cpu) / (time.perf_counter() - wall), 2))\n"
    )
    from efrs_service.cli import BLAS_THREADS

    env = {k: v for k, v in os.environ.items() if k not in BLAS_THREADS}
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=120, check=True)
    threads, cores = out.stdout.splitlines()[-2:]
    assert threads == "1 1 1", out.stdout
    assert float(cores) <= 1.3, f"{cores} cores busy for a one-thread loop"


def _raise(exc: BaseException):
    def build_parser():
        raise exc

    return build_parser


def test_ctrl_c_while_the_subcommands_load_exits_130_without_a_traceback(monkeypatch) -> None:
    from efrs_service import cli

    def exit_code() -> int:
        try:
            return cli.main(["demo"])
        except (KeyboardInterrupt, ImportError) as exc:  # escaping would stop the test session
            pytest.fail(f"Ctrl-C while the subcommands load escaped efrs's main: {exc!r}")

    monkeypatch.setattr(cli, "build_parser", _raise(KeyboardInterrupt()))
    assert exit_code() == 130
    # An extension module interrupted while it loads raises ImportError from the KeyboardInterrupt.
    interrupted = ImportError("initialization failed")
    interrupted.__cause__ = KeyboardInterrupt()
    monkeypatch.setattr(cli, "build_parser", _raise(interrupted))
    assert exit_code() == 130
    # Any other import error is a real one, and says so.
    monkeypatch.setattr(cli, "build_parser", _raise(ImportError("No module named 'uvicorn'")))
    with pytest.raises(ImportError, match="uvicorn"):
        cli.main(["demo"])


def test_efrs_serve_stopped_by_ctrl_c_at_any_moment_of_start_up_says_no_traceback(tmp_path) -> None:
    """SIGINT from the first imports to the running server: exit 130 (or the interpreter's own
    SIGINT death before Python handles signals), never a traceback."""
    import signal
    import time

    for delay_s in (0.3, 0.7, 1.5):
        proc = subprocess.Popen(
            [sys.executable, "-m", "efrs_service", "serve", "--host", "127.0.0.1", "--port", "0"], cwd=tmp_path,
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),  # a shell's background job ignores it
        )  # fmt: skip
        try:
            time.sleep(delay_s)
            proc.send_signal(signal.SIGINT)
            out, _ = proc.communicate(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
        assert "Traceback" not in out, (delay_s, out[-2000:])
        assert proc.returncode in (130, -signal.SIGINT), (delay_s, proc.returncode, out[-2000:])
