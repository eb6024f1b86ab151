"""Notifications from domed, to real local receivers: an SMTP server (aiosmtpd), an HTTP server taking apprise's
JSON posts, and a command hook."""
import json
import socket
import sys
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import pytest
from aiosmtpd.controller import Controller

from dome.client import DomeClient
from dome.sim import synth
from domed_proc import start_domed, stop_domed

HOOK = "import sys\nopen(sys.argv[1], 'a').write(sys.stdin.read() + '\\n')\n"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _Mailbox:
    def __init__(self):
        self.messages = []

    async def handle_DATA(self, server, session, envelope):
        self.messages.append((envelope.rcpt_tos, envelope.content.decode("utf-8", "replace")))
        return "250 OK"


def test_the_operator_is_told_when_sessions_finish_or_need_attention(tmp_path):
    stack = synth.generate(tmp_path / "stack", synth.Scene(camera=synth.CameraModel(80, 60)))
    mailbox = _Mailbox()
    smtp = Controller(mailbox, hostname="127.0.0.1", port=_free_port())
    smtp.start()
    posts = []

    class Hook(BaseHTTPRequestHandler):
        def do_POST(self):
            posts.append(json.loads(self.rfile.read(int(self.headers["Content-Length"]))))
            self.send_response(200)
            self.end_headers()

        def log_message(self, *args):
            pass

    http = ThreadingHTTPServer(("127.0.0.1", 0), Hook)
    threading.Thread(target=http.serve_forever, daemon=True).start()
    hook, told = tmp_path / "hook.py", tmp_path / "told.jsonl"
    hook.write_text(HOOK)
    config = tmp_path / "domed.toml"
    config.write_text(f"""[notify]
command = [{json.dumps(sys.executable)}, {json.dumps(str(hook))}, {json.dumps(str(told))}]
urls = ["mailto://127.0.0.1:{smtp.port}?from=dome@lab.example&to=operator@lab.example",
        "json://127.0.0.1:{http.server_address[1]}/dome"]
""")
    sock, _, proc = start_domed(tmp_path, stack.root, "--no-fit", "--config", str(config))
    try:
        with DomeClient(str(sock)) as c:
            c.subscribe()
            c.call("session.start", object="coin 17", lamps=[0, 1, 2])
            c.call("session.start", object="coin 18")
            for ev in c.events(timeout=120):
                if ev["ev"] == "frame_verified" and ev["done"] >= 3 and ev["total"] == 64:
                    c.call("session.abort")
                if ev["ev"] == "session_finished" and ev["object"] == "coin 18":
                    break
        deadline = time.monotonic() + 30
        while not (len(mailbox.messages) >= 2 and len(posts) >= 2 and told.exists()
                   and len(told.read_text().splitlines()) >= 2):
            assert time.monotonic() < deadline, (mailbox.messages, posts)
            time.sleep(0.1)
        hooked = [json.loads(x) for x in told.read_text().splitlines()]
        assert [(n["kind"], n["title"]) for n in hooked] == [
            ("session_done", "dome: coin 17 captured"),
            ("session_needs_attention", "dome: coin 18 needs attention (aborted)")]
        assert "aborted by request" in hooked[1]["body"]
        assert sorted(p["title"] for p in posts) == ["dome: coin 17 captured",
                                                     "dome: coin 18 needs attention (aborted)"]
        assert all(rcpt == ["operator@lab.example"] for rcpt, _ in mailbox.messages)
        subjects = sorted(line for _, text in mailbox.messages for line in text.splitlines()
                          if line.startswith("Subject:"))
        assert subjects == ["Subject: dome: coin 17 captured", "Subject: dome: coin 18 needs attention (aborted)"]
    finally:
        stop_domed(proc)
        smtp.stop()
        http.shutdown()


@pytest.mark.parametrize("body, message", [
    ('command = "notify-send"', "command must be a list of strings"),
    ('on = ["sometimes"]', "on: ['sometimes']: the kinds are session_done"),
    ('mail = "x"', "unknown keys ['mail']"),
])
def test_a_bad_notify_section_is_refused(tmp_path, body, message):
    from dome.daemon import DaemonConfig

    bad = tmp_path / "domed.toml"
    bad.write_text(f"[notify]\n{body}\n")
    with pytest.raises(ValueError, match=r"\[notify\]: " + message.replace("[", r"\[").replace("]", r"\]")):
        DaemonConfig.load(bad)
