"""WS /api/v1/stream: every message to every client, the newest one to a slow client.

One task per client writes (messages and pong replies), one reads. A client may send
`{"type": "ping"}` (answered with `{"type": "pong"}`); anything else is a protocol violation and
closes that client with 1008. A client that cannot take a message within `SEND_TIMEOUT_S` is
closed with 1013; neither ever touches the loop or another client.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
from collections.abc import Callable

from starlette.websockets import WebSocket, WebSocketDisconnect, WebSocketState
from websockets.frames import Frame, Opcode

from efrs_service.service.hub import Client, Hub
from efrs_service.service.message import EstimateMessage

log = logging.getLogger(__name__)

SEND_TIMEOUT_S = 2.0
# The scope extension under which the server offers to write a prepared frame (service.server).
WRITE_FRAME = "efrs.websocket.write_frame"
PONG = json.dumps({"type": "pong"})
MAX_CLIENT_MESSAGE = 256
MAX_CLIENT_MESSAGES_PER_S = 50
MAX_HZ_LIMIT = 1000.0


def _max_hz(websocket: WebSocket) -> float | None:
    """`?max_hz=N`: the client's own rate cap, for a client that reads slower than the stream."""
    raw = websocket.query_params.get("max_hz")
    if raw is None:
        return None
    try:
        value = float(raw)
    except ValueError:
        value = float("nan")
    if not 0.0 < value <= MAX_HZ_LIMIT:  # NaN fails too
        raise ProtocolViolation(f"max_hz={raw[:20]!r}: a number of messages a second in (0, {MAX_HZ_LIMIT:g}]")
    return value


def text_frame(text: str) -> bytes:
    """`text` as one unmasked WebSocket text frame, the bytes a server sends with no extension."""
    return Frame(Opcode.TEXT, text.encode()).serialize(mask=False)


class ProtocolViolation(Exception):
    pass


async def _send(websocket: WebSocket, client: Client, render: Callable[[EstimateMessage], str]) -> None:
    while True:
        replies, message = await client.next()
        # asyncio.timeout, not wait_for: no extra task per send
        async with asyncio.timeout(SEND_TIMEOUT_S):
            for text in replies:
                await websocket.send_text(text)
            if message is not None:
                try:
                    await websocket.send_text(render(message))
                finally:
                    client.sending = False
                client.sent += 1


async def _receive(websocket: WebSocket, client: Client) -> None:
    window_start, in_window = 0.0, 0
    loop = asyncio.get_running_loop()
    while True:
        event = await websocket.receive()
        # A ping now and then keeps a link alive; a flood of them is an attack on the other clients.
        now = loop.time()
        if now - window_start >= 1.0:
            window_start, in_window = now, 0
        in_window += 1
        if in_window > MAX_CLIENT_MESSAGES_PER_S:
            raise ProtocolViolation(f"more than {MAX_CLIENT_MESSAGES_PER_S} messages in a second")
        await asyncio.sleep(0)  # let the senders run between a flooding client's frames
        if event["type"] == "websocket.disconnect":
            return
        text = event.get("text")
        if text is None or len(text) > MAX_CLIENT_MESSAGE:
            raise ProtocolViolation("only short JSON text messages are accepted")
        try:
            data = json.loads(text)
        except ValueError:
            raise ProtocolViolation("not JSON") from None
        if data != {"type": "ping"}:
            raise ProtocolViolation('the only message a client may send is {"type": "ping"}')
        client.reply(PONG)


async def serve_stream(websocket: WebSocket, hub: Hub, render: Callable[[EstimateMessage], str]) -> None:
    """`render` turns a message into the JSON text sent, with its age at send time. Where the
    server offers direct writes, the hub sends most messages itself; this task sends the rest."""
    await websocket.accept()
    try:
        max_hz = _max_hz(websocket)
    except ProtocolViolation as exc:
        hub.rejected_total += 1
        await websocket.close(code=1008, reason=str(exc)[:120])
        return
    name = f"{websocket.client.host}:{websocket.client.port}" if websocket.client else "?"
    client = Client(name, websocket.scope.get("extensions", {}).get(WRITE_FRAME), max_hz)
    hub.add(client)
    sender = asyncio.create_task(_send(websocket, client, render), name=f"ws-send-{client.name}")
    receiver = asyncio.create_task(_receive(websocket, client), name=f"ws-recv-{client.name}")
    close: tuple[int, str] | None = None
    try:
        done, _ = await asyncio.wait({sender, receiver}, return_when=asyncio.FIRST_COMPLETED)
        for task in done:
            exc = task.exception()
            if isinstance(exc, ProtocolViolation):
                close = (1008, str(exc))
            elif isinstance(exc, TimeoutError):
                close = (1013, f"client too slow: no message taken within {SEND_TIMEOUT_S:g} s")
            elif exc is not None and not isinstance(exc, WebSocketDisconnect | RuntimeError | OSError):
                log.warning("websocket %s: %s", client.name, exc)
                close = (1011, "internal error")
    finally:
        for task in (sender, receiver):
            task.cancel()
        await asyncio.gather(sender, receiver, return_exceptions=True)
        hub.remove(client)
        if close is not None:
            hub.rejected_total += 1
            if websocket.client_state is WebSocketState.CONNECTED:
                with contextlib.suppress(RuntimeError, OSError, WebSocketDisconnect, TimeoutError):  # gone already
                    async with asyncio.timeout(SEND_TIMEOUT_S):  # never held up by a peer that reads nothing
                        await websocket.close(code=close[0], reason=close[1][:120])
