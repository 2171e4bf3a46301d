"""`efrs devices`: port listing and `--probe` against the MTi emulator."""

from __future__ import annotations

import os
import time
import tty

from serial.tools import list_ports
from serial.tools.list_ports_common import ListPortInfo

from efrs_service.cli import main
from fakes.xsens import MtiEmulator


def test_lists_ports_and_flags_xsens_usb_devices(monkeypatch, capsys):
    xsens = ListPortInfo("/dev/ttyUSB7")
    xsens.vid, xsens.pid, xsens.description, xsens.hwid = 0x2639, 0x0301, "MTi-USB", "USB VID:PID=2639:0301"
    other = ListPortInfo("/dev/ttyS9")
    monkeypatch.setattr(list_ports, "comports", lambda: [other, xsens])
    assert main(["devices"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("/dev/ttyS9") and "Xsens" not in out[0]
    assert out[1].startswith("/dev/ttyUSB7  MTi-USB  [USB VID:PID=2639:0301]") and "(Xsens USB device)" in out[1]
    monkeypatch.setattr(list_ports, "comports", lambda: [])
    assert main(["devices"]) == 0
    assert "no serial ports found" in capsys.readouterr().out


def test_probe_identifies_the_mti_and_restores_measurement(capsys):
    with MtiEmulator() as emu:
        time.sleep(0.7)  # no WakeUpAck: the emulated MTi is measuring by now
        assert emu.state == "measurement"
        assert main(["devices", "--probe", emu.port]) == 0
        out = capsys.readouterr().out
        assert "Xsens MTi-3-8A7G6" in out and "03880001" in out and "1.8.2" in out
        assert "put back into Measurement" in out and emu.state == "measurement"


def test_probe_of_a_missing_port_exits_2(capsys):
    assert main(["devices", "--probe", "/dev/ttyNOSUCHMTI"]) == 2
    assert "cannot open IMU port '/dev/ttyNOSUCHMTI'" in capsys.readouterr().err


def test_probe_of_a_silent_port_reports_the_timeout(capsys):
    master, slave = os.openpty()
    tty.setraw(slave)
    try:
        assert main(["devices", "--probe", os.ttyname(slave), "--timeout", "0.3"]) == 1
        out = capsys.readouterr().out
        assert "no MTi identified" in out and "no GoToConfigAck" in out
    finally:
        os.close(master)
        os.close(slave)
