"""The JSON-RPC transports' bounds (dome.daemon.transport), on real sockets in this process: parse limits, connection
caps, login and partial-line time-outs, throttled failed logins."""
import asyncio
import json
import logging
import socket

import pytest

from dome.daemon.transport import Limits, RequestError, RpcServer, nesting_depth, parse_request


def test_deep_nesting_and_huge_integers_are_refused_before_they_cost_anything():
    lim = Limits()
    with pytest.raises(RequestError, match="nested deeper than 32") as e:
        parse_request(b"[" * 1000 + b"]" * 1000, lim)
    assert e.value.code == -32700
    with pytest.raises(RequestError, match="more than 100 digits"):
        parse_request(b'{"jsonrpc": "2.0", "id": ' + b"7" * 5000 + b"}", lim)
    with pytest.raises(RequestError, match="more than 100 digits"):
        parse_request(b"-" + b"9" * 101, lim)
    # brackets inside strings are not nesting; legitimate requests pass
    assert nesting_depth(b'{"a": "[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[", "b": [1, {"c": []}]}') == 4
    text = b'{"x": "' + b"{" * 100 + b'\\"' + b"[" * 100 + b'"}'
    assert parse_request(text, lim) == {"x": "{" * 100 + '"' + "[" * 100}
    assert parse_request(b'{"jobs": [{"lamps": [1, 2]}]}', lim) == {"jobs": [{"lamps": [1, 2]}]}
    assert parse_request(b"1" * 100, lim) == int("1" * 100)


class _Server:
    """An RpcServer on a Unix socket and a TCP port of this machine, in a loop of its own thread."""

    def __init__(self, tmp_path, limits: Limits, token="a-token-of-twenty-chars"):
        import threading

        self.path = str(tmp_path / "t.sock")
        self.loop = asyncio.new_event_loop()
        self.rpc = RpcServer(lambda msg: {"jsonrpc": "2.0", "id": msg.get("id"), "result": "pong"}, set(), limits)
        ready = threading.Event()

        async def start():
            self.unix = await self.rpc.serve_unix(self.path)
            self.tcp = await self.rpc.serve_tcp("127.0.0.1", 0, token)
            self.port = self.tcp.sockets[0].getsockname()[1]
            ready.set()

        self.thread = threading.Thread(target=lambda: (self.loop.run_until_complete(start()), self.loop.run_forever()),
                                       daemon=True)
        self.thread.start()
        assert ready.wait(10)

    def close(self):
        async def shut():
            self.unix.close()
            self.tcp.close()
            tasks = [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            await asyncio.sleep(0.05)       # (the connections' closes run)
            self.loop.stop()

        asyncio.run_coroutine_threadsafe(shut(), self.loop)
        self.thread.join(5)
        self.loop.close()

    def unix_conn(self):
        s = socket.socket(socket.AF_UNIX)
        s.settimeout(5)
        s.connect(self.path)
        return s

    def tcp_conn(self):
        return socket.create_connection(("127.0.0.1", self.port), timeout=5)


def _reply(s) -> dict:
    buf = b""
    while not buf.endswith(b"\n"):
        chunk = s.recv(65536)
        if not chunk:
            break
        buf += chunk
    return json.loads(buf.splitlines()[0]) if buf else {}


def _closed(s) -> bool:
    try:
        return s.recv(1) == b""
    except (ConnectionResetError, socket.timeout):
        return False


@pytest.fixture
def server(tmp_path):
    srv = _Server(tmp_path, Limits(unix_connections=5, tcp_connections=4, unauthenticated=2, login_s=0.5,
                                   partial_line_s=0.5, failed_logins=3, wrong_token_delay_s=0.05))
    yield srv
    srv.close()


def test_a_parse_error_keeps_the_connection_and_a_good_request_is_answered(server):
    s = server.unix_conn()
    s.sendall(b"[" * 5000 + b"\n")
    assert _reply(s)["error"]["code"] == -32700
    s.sendall(b'{"jsonrpc": "2.0", "id": 1, "method": "status", "params": {"n": ' + b"9" * 5000 + b"}}\n")
    assert _reply(s)["error"]["code"] == -32700
    s.sendall(b'{"jsonrpc": "2.0", "id": 2, "method": "status"}\n')
    assert _reply(s)["result"] == "pong"


def test_connections_over_the_cap_are_refused_and_served_again_once_closed(server):
    held = [server.unix_conn() for _ in range(5)]
    for s in held:          # (each accepted and served: the count is of open connections)
        s.sendall(b'{"jsonrpc": "2.0", "id": 1, "method": "status"}\n')
        assert _reply(s)["result"] == "pong"
    extra = server.unix_conn()
    r = _reply(extra)
    assert r["error"]["code"] == -32000 and "too many connections to domed (5 at most on unix)" in r["error"]["message"]
    assert _closed(extra)
    held.pop().close()
    import time
    time.sleep(0.2)
    again = server.unix_conn()
    again.sendall(b'{"jsonrpc": "2.0", "id": 1, "method": "status"}\n')
    assert _reply(again)["result"] == "pong"


def test_an_idle_subscriber_stays_but_a_line_left_unfinished_is_closed(server):
    import time
    idle = server.unix_conn()
    idle.sendall(b'{"jsonrpc": "2.0", "id": 1, "method": "subscribe"}\n')
    assert _reply(idle)["result"] == {"subscribed": True}
    slow = server.unix_conn()
    slow.sendall(b'{"jsonrpc": "2.0", "id": 1, "meth')
    time.sleep(1.0)
    r = _reply(slow)
    assert "too slow finishing a line" in r["error"]["message"] and _closed(slow)
    idle.sendall(b'{"jsonrpc": "2.0", "id": 2, "method": "status"}\n')   # (idle 1 s, past the partial-line limit)
    assert _reply(idle)["result"] == "pong"


def test_tcp_must_log_in_in_time_and_unauthenticated_connections_are_capped(server):
    a, b = server.tcp_conn(), server.tcp_conn()
    import time
    time.sleep(0.1)
    c = server.tcp_conn()             # a third not logged in: over the cap of 2
    assert "too many connections" in _reply(c)["error"]["message"]
    r = _reply(a)                     # after login_s: closed, saying why
    assert "too slow logging in" in r["error"]["message"] and _closed(a)
    b.close()
    d = server.tcp_conn()
    d.sendall(b'{"jsonrpc": "2.0", "id": 1, "method": "auth", "params": {"token": "a-token-of-twenty-chars"}}\n')
    assert _reply(d)["result"] == {"authenticated": True}
    time.sleep(0.7)                   # logged in: no login deadline any more
    d.sendall(b'{"jsonrpc": "2.0", "id": 2, "method": "status"}\n')
    assert _reply(d)["result"] == "pong"


def test_failed_logins_are_logged_and_throttled(server, caplog):
    caplog.set_level(logging.WARNING, logger="domed")
    for _ in range(3):
        s = server.tcp_conn()
        s.sendall(b'{"jsonrpc": "2.0", "id": 1, "method": "auth", "params": {"token": "guess-guess-guess"}}\n')
        assert _reply(s)["error"]["message"] == "wrong token" and _closed(s)
    s = server.tcp_conn()             # the right token, but too many failures from this address just now
    s.sendall(b'{"jsonrpc": "2.0", "id": 1, "method": "auth", "params": {"token": "a-token-of-twenty-chars"}}\n')
    assert "too many failed logins" in _reply(s)["error"]["message"]
    failed = [r.getMessage() for r in caplog.records if "failed login from 127.0.0.1" in r.getMessage()]
    assert len(failed) == 3 and not any(r.exc_info for r in caplog.records)


def test_an_oversized_line_is_refused_and_closed(server):
    s = server.unix_conn()
    try:
        s.sendall(b"x" * (2 << 20))
    except (BrokenPipeError, ConnectionResetError):
        pass
    r = _reply(s)
    assert r["error"]["code"] == -32600 and "longer than" in r["error"]["message"]
