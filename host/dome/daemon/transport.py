"""The daemon's JSON-RPC transports: newline-delimited JSON over a Unix socket (access by file permission) and over
TCP on localhost (a token first). One request or reply per line; events pushed to subscribed connections.

Every input is bounded before it can cost anything: a line's length, its nesting depth and its integers' digits
(checked before and while parsing), the connections per transport (unauthenticated ones fewest), the time to log in
and to finish a line begun, and failed logins per address. A refusal is an error reply, then a clean close; nothing
logs a traceback for a client's misbehaviour.
"""
from __future__ import annotations

import asyncio
import collections
import hmac
import json
import logging
import re
import time
from dataclasses import dataclass
from typing import Callable

log = logging.getLogger("domed")

PARSE_ERROR, INVALID_REQUEST, UNAUTHORIZED, BUSY = -32700, -32600, -32003, -32000


@dataclass(frozen=True)
class Limits:
    max_message: int = 1 << 20        # bytes in one line
    max_depth: int = 32               # nesting of arrays and objects (the API's deepest request is 4)
    max_int_digits: int = 100         # digits in one integer literal
    unix_connections: int = 64        # at once, on the Unix socket
    tcp_connections: int = 16         # at once, over TCP, logged in or not
    unauthenticated: int = 4          # TCP connections not logged in yet, at once
    login_s: float = 10.0             # to log in after connecting over TCP
    partial_line_s: float = 30.0      # to finish a line once begun
    failed_logins: int = 5            # per address in failed_login_window_s; then refused without a look
    failed_login_window_s: float = 60.0
    wrong_token_delay_s: float = 0.5  # before a wrong token's reply
    accept_batch: int = 16            # connections accepted per turn of the event loop (the listen backlog): with
                                      # the caps, what bounds the open files while a flood is refused
    log_every_s: float = 10.0         # refusals of connections are logged at most this often, counted


class RequestError(ValueError):
    """A line that is not an acceptable JSON request: code and message for the error reply."""

    def __init__(self, code: int, message: str):
        super().__init__(message)
        self.code = code


_TOKENS = re.compile(rb'"(?:[^"\\]|\\.)*"|[\[\]{}]')   # strings whole (brackets inside them do not count)


def nesting_depth(line: bytes) -> int:
    """The deepest nesting of arrays and objects in a JSON text."""
    depth = deepest = 0
    for m in _TOKENS.finditer(line):
        c = m.group()[:1]
        if c in b"[{":
            depth += 1
            deepest = max(deepest, depth)
        elif c in b"]}":
            depth -= 1
    return deepest


def parse_request(line: bytes, limits: Limits):
    """The JSON value of one line, within the limits; RequestError (-32700) otherwise."""
    if line.count(b"[") + line.count(b"{") > limits.max_depth and nesting_depth(line) > limits.max_depth:
        raise RequestError(PARSE_ERROR, f"not accepted: JSON nested deeper than {limits.max_depth} levels")

    def bounded_int(text: str) -> int:
        if len(text.lstrip("-")) > limits.max_int_digits:
            raise RequestError(PARSE_ERROR, f"not accepted: an integer of more than {limits.max_int_digits} digits")
        return int(text)

    try:
        return json.loads(line, parse_int=bounded_int)
    except RequestError:
        raise
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise RequestError(PARSE_ERROR, f"not JSON: {exc}") from None
    except (RecursionError, ValueError) as exc:     # (belt and braces: the checks above come first)
        raise RequestError(PARSE_ERROR, f"not accepted: {str(exc)[:200]}") from None


def error(rid, code, message, data=None) -> dict:
    err = {"code": code, "message": message}
    if data is not None:
        err["data"] = data
    return {"jsonrpc": "2.0", "id": rid, "error": err}


def encode(obj) -> bytes:
    return (json.dumps(obj) + "\n").encode()


class _Closed(Exception):
    """The connection is to be closed (the client went, or was refused)."""


class RpcServer:
    """Serves `dispatch(request) -> reply | None` (run in a thread) on any number of listeners. Subscribed
    connections get every message put on their queue by the daemon (subscribers)."""

    def __init__(self, dispatch: Callable[[dict], dict | None], subscribers: set, limits: Limits = Limits()):
        self.dispatch, self.subscribers, self.limits = dispatch, subscribers, limits
        self.connections = collections.Counter()       # transport -> open connections
        self.unauthenticated = 0
        self._failures: dict[str, collections.deque] = collections.defaultdict(collections.deque)
        self._refused = 0                          # connections refused since the last line logged about it
        self._refused_logged = -1e9

    async def serve_unix(self, path: str):
        return await asyncio.start_unix_server(lambda r, w: self._connection(r, w, "unix", None), path=path,
                                               limit=self.limits.max_message, backlog=self.limits.accept_batch)

    async def serve_tcp(self, host: str, port: int, token: str):
        return await asyncio.start_server(lambda r, w: self._connection(r, w, "tcp", token), host, port,
                                          limit=self.limits.max_message, backlog=self.limits.accept_batch)

    # ------------------------------------------------------------------ one connection
    async def _connection(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, transport: str,
                          token: str | None):
        lim = self.limits
        cap = lim.unix_connections if transport == "unix" else lim.tcp_connections
        peer = _peer(writer)
        authed = token is None
        if self.connections[transport] >= cap or (not authed and self.unauthenticated >= lim.unauthenticated):
            self._refused += 1
            if time.monotonic() - self._refused_logged >= lim.log_every_s:
                log.warning("refused %d connection(s) (the last a %s one from %s): %d open already", self._refused,
                            transport, peer, self.connections[transport])
                self._refused, self._refused_logged = 0, time.monotonic()
            await _say_and_close(writer, error(None, BUSY, f"too many connections to domed ({cap} at most on "
                                                           f"{transport}): close some, then connect again"))
            return
        self.connections[transport] += 1
        self.unauthenticated += not authed
        events: asyncio.Queue | None = None
        pump = None
        buffer = bytearray()
        login_by = time.monotonic() + lim.login_s
        try:
            while True:
                line = await self._next_line(reader, writer, buffer, None if authed else login_by)
                try:
                    msg = parse_request(line, lim)
                except RequestError as exc:
                    await _send(writer, error(None, exc.code, str(exc)))
                    continue
                if not authed:
                    authed = await self._login(writer, msg, token, peer)
                    if authed:
                        self.unauthenticated -= 1
                    continue
                if isinstance(msg, dict) and msg.get("method") == "subscribe":
                    if events is None:
                        events = asyncio.Queue(maxsize=10000)
                        self.subscribers.add(events)
                        pump = asyncio.create_task(_pump(events, writer))
                    if "id" in msg:
                        await _send(writer, {"jsonrpc": "2.0", "id": msg["id"], "result": {"subscribed": True}})
                    continue
                reply = await asyncio.get_running_loop().run_in_executor(None, self.dispatch, msg)
                if reply is not None:
                    await _send(writer, reply)
        except (_Closed, ConnectionError):
            pass
        finally:
            self.connections[transport] -= 1
            self.unauthenticated -= not authed
            if events is not None:
                self.subscribers.discard(events)
            if pump:
                pump.cancel()
            writer.close()

    async def _next_line(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, buffer: bytearray,
                         login_by: float | None) -> bytes:
        """The next whole line (without its newline). A line begun must end within partial_line_s; before login
        everything must come by login_by. Raises _Closed when the client goes or overstays."""
        lim = self.limits
        while (end := buffer.find(b"\n")) < 0:
            if len(buffer) > lim.max_message:
                raise await self._refuse(writer, f"message longer than {lim.max_message} bytes", INVALID_REQUEST)
            timeout = lim.partial_line_s if buffer else None
            if login_by is not None:
                timeout = min(timeout or 1e9, login_by - time.monotonic())
            try:
                chunk = await asyncio.wait_for(reader.read(1 << 16), timeout)
            except asyncio.TimeoutError:
                what = "logging in" if login_by is not None and time.monotonic() >= login_by else "finishing a line"
                raise await self._refuse(writer, f"too slow {what}: closed", INVALID_REQUEST) from None
            if not chunk:
                raise _Closed()
            buffer += chunk
        line = bytes(buffer[:end])
        del buffer[:end + 1]
        if len(line) > lim.max_message:
            raise await self._refuse(writer, f"message longer than {lim.max_message} bytes", INVALID_REQUEST)
        return line

    @staticmethod
    async def _refuse(writer, message: str, code: int) -> _Closed:
        await _say_and_close(writer, error(None, code, message))
        return _Closed(message)

    async def _login(self, writer, msg, token: str, peer: str) -> bool:
        """The first request over TCP: {"method": "auth", "params": {"token": …}}. A wrong token is logged, answered
        after a pause and closes the connection; an address with too many recent failures is not even checked."""
        lim = self.limits
        rid = msg.get("id") if isinstance(msg, dict) else None
        if not (isinstance(msg, dict) and msg.get("method") == "auth"):
            await _send(writer, error(rid, UNAUTHORIZED, 'authenticate first: {"jsonrpc": "2.0", "method": "auth", '
                                                         '"params": {"token": "…"}, "id": 1}'))
            return False
        host = peer.rsplit(":", 1)[0]
        recent = self._failures[host]
        while recent and recent[0] < time.monotonic() - lim.failed_login_window_s:
            recent.popleft()
        if len(recent) >= lim.failed_logins:
            log.warning("login from %s refused: %d failed logins in %.0f s", peer, len(recent),
                        lim.failed_login_window_s)
            await _say_and_close(writer, error(rid, UNAUTHORIZED, "too many failed logins from this address: "
                                                                  "wait a minute"))
            raise _Closed()
        params = msg.get("params")
        given = params.get("token") if isinstance(params, dict) else None
        if isinstance(given, str) and hmac.compare_digest(given.encode(), token.encode()):
            await _send(writer, {"jsonrpc": "2.0", "id": rid, "result": {"authenticated": True}})
            return True
        recent.append(time.monotonic())
        log.warning("failed login from %s (%d in the last %.0f s)", peer, len(recent), lim.failed_login_window_s)
        await asyncio.sleep(lim.wrong_token_delay_s)
        await _say_and_close(writer, error(rid, UNAUTHORIZED, "wrong token"))
        raise _Closed()


def _peer(writer) -> str:
    name = writer.get_extra_info("peername")
    if isinstance(name, tuple) and len(name) >= 2:
        return f"{name[0]}:{name[1]}"
    return "the Unix socket"


async def _send(writer: asyncio.StreamWriter, obj):
    writer.write(encode(obj))
    await writer.drain()


async def _say_and_close(writer: asyncio.StreamWriter, obj):
    try:
        await _send(writer, obj)
    except ConnectionError:
        pass
    writer.close()


async def _pump(events: asyncio.Queue, writer: asyncio.StreamWriter):
    try:
        while True:
            await _send(writer, await events.get())
    except (ConnectionError, asyncio.CancelledError):
        return


def quiet_accept_errors(loop: asyncio.AbstractEventLoop, every_s: float = 10.0):
    """The loop's exception handler: a failed accept (out of file descriptors, …) is logged in one line at most
    every `every_s` seconds, with no traceback; anything else as asyncio would."""
    last: dict[str, float] = {}

    def handler(loop, context):
        message = context.get("message", "")
        exc = context.get("exception")
        if "accept" in message or isinstance(exc, OSError):
            key = f"{message}: {exc}"
            if time.monotonic() - last.get(key, -1e9) >= every_s:
                last[key] = time.monotonic()
                log.warning("%s (%s); repeats are not logged for %.0f s", message, exc, every_s)
            return
        loop.default_exception_handler(context)

    loop.set_exception_handler(handler)
