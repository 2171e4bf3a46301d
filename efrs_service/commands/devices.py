"""`efrs devices`: list serial ports; `--probe PORT` identifies an Xsens MTi on one."""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

from serial.tools import list_ports

from drivers.xsens import messages as xm
from drivers.xsens.errors import XsensConnectionError, XsensError
from drivers.xsens.mtdata2 import item_name
from drivers.xsens.session import EVERY_PACKET_HZ, XbusSession
from efrs_service.errors import UsageError

log = logging.getLogger(__name__)
XSENS_USB_VID = 0x2639
BY_ID = Path("/dev/serial/by-id")


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("devices", help="list serial ports; --probe PORT identifies an Xsens MTi")
    p.add_argument("--probe", metavar="PORT", help="pyserial URL or path of a port to identify an MTi on")
    p.add_argument("--baudrate", type=int, default=115200, help="for --probe (default 115200)")
    p.add_argument("--timeout", type=float, default=3.0, help="seconds to wait for GoToConfigAck (default 3)")
    p.set_defaults(func=run)


def _by_id_links() -> dict[str, str]:
    links: dict[str, str] = {}
    if BY_ID.is_dir():
        for link in sorted(BY_ID.iterdir()):
            links[str(link.resolve())] = str(link)
    return links


def list_serial_ports() -> list[str]:
    lines = []
    links = _by_id_links()
    for port in sorted(list_ports.comports(), key=lambda p: p.device):
        line = f"{port.device}  {port.description}  [{port.hwid}]"
        if port.vid == XSENS_USB_VID:
            line += "  (Xsens USB device)"
        if port.device in links:
            line += f"\n    stable path: {links[port.device]}"
        lines.append(line)
    return lines


def probe(url: str, baudrate: int, timeout_s: float) -> list[str]:
    """Handshake only: GoToConfig, ReqDID, ReqProductCode, ReqFWRev, ReqOutputConfiguration (read, never
    set). Restores Measurement if it was on."""
    session = XbusSession(url, baudrate)
    session.open()
    try:
        # Listen first: GoToConfig is usually acknowledged before the next MTData2 would have come.
        deadline = time.monotonic() + 0.15
        streaming = False
        while time.monotonic() < deadline and not streaming:
            streaming = any(f.mid == xm.MTDATA2 for f in session.read_frames())
        was_measuring = session.goto_config(timeout_s=timeout_s) or streaming
        did, code, fw = session.identify()
        lines = [f"{url}: Xsens {code}", f"  device id  {did:08X}", f"  firmware   {fw}"]
        lines += _output_lines(session)
        if was_measuring:
            session.transact("GoToMeasurement", xm.GOTO_MEASUREMENT)
            lines.append("  state      was measuring; put back into Measurement")
        else:
            lines.append("  state      left in Config (the service's start-up configures it)")
        return lines
    finally:
        session.close()


def _output_lines(session: XbusSession) -> list[str]:
    """The stored output configuration, read only (a Set would write the MT's non-volatile memory)."""
    try:
        stored = xm.decode_output_configuration(session.transact("ReqOutputConfiguration", xm.OUTPUT_CONFIGURATION).data)
    except XsensError as exc:
        return [f"  outputs    not read: {exc}"]
    lines = []
    for i, (xdi, hz) in enumerate(stored):
        rate = "every packet" if hz == EVERY_PACKET_HZ else f"{hz} Hz"
        lines.append(f"  {'outputs' if i == 0 else '':<10} {item_name(xdi)}: {rate}")
    return lines or ["  outputs    none"]


def run(args: argparse.Namespace) -> int:
    if args.probe:

        try:
            lines = probe(args.probe, args.baudrate, args.timeout)
        except XsensConnectionError as exc:
            raise UsageError(str(exc)) from None
        except XsensError as exc:
            print(f"no MTi identified: {exc}")
            return 1
        print("\n".join(lines))
        return 0
    lines = list_serial_ports()
    print("\n".join(lines) if lines else "no serial ports found")
    return 0
