"""Reliable command/reply and event delivery to the dome controller over a serial port (pyserial).

One command is outstanding at a time (stop-and-wait): it is retransmitted, byte-identical, after a timeout or
a NAK until its reply arrives, and the firmware answers a repeated sequence number from its cache without
executing it again. Events arrive numbered; they are delivered in order, once each, and acknowledged
cumulatively. See protocol/PROTOCOL.md for the rules this implements.
"""
from __future__ import annotations

import logging
import queue
import threading
import time
from dataclasses import dataclass

from . import codec, messages

log = logging.getLogger(__name__)


class LinkError(Exception):
    """The controller could not be reached or answered nonsense."""


class LinkTimeout(LinkError):
    pass


class PortLost(LinkError):
    """The serial port stopped working under us (unplugged, powered off): reopen it (dome.ports.reopen)."""


class ControllerError(LinkError):
    """The controller refused a command (an ERROR reply). `code` is the error name, e.g. "INTERLOCK_OPEN"."""

    def __init__(self, command: str, code: str, field: str | None, detail: int):
        self.command, self.code, self.field, self.detail = command, code, field, detail
        doc = messages.TABLE["enum"]["error"].get(code, {}).get("doc", "")
        where = f" (field {field})" if field else ""
        super().__init__(f"controller refused {command}{where}: {code}" + (f" — {doc}" if doc else "")
                         + (f" [detail {detail}]" if detail else ""))


@dataclass
class LinkStats:
    commands: int = 0
    retransmissions: int = 0
    naks: int = 0
    bad_frames: int = 0
    events: int = 0
    duplicate_events: int = 0
    resets_seen: int = 0


class Link:
    """A connection to one controller. `port` is an open pyserial Serial (or anything with read/write)."""

    def __init__(self, port, *, reply_timeout: float = 0.25, retries: int = 12, keepalive: float = 1.0):
        self.port = port
        self.reply_timeout = reply_timeout
        self.retries = retries
        self.keepalive = keepalive
        self.stats = LinkStats()
        self.events: queue.Queue[codec.Frame] = queue.Queue()
        self._decoder = codec.StreamDecoder()
        self._seq = 0
        self._cmd_lock = threading.Lock()
        self._state = threading.Condition()
        self._waiting_seq: int | None = None
        self._reply: codec.Frame | None = None
        self._nak = False
        self._expected_event: int | None = None
        self._boot_id: int | None = None
        self._ack_due: int | None = None
        self._last_tx = time.monotonic()
        self._closed = threading.Event()
        self._lost: str | None = None
        self._threads = [threading.Thread(target=self._reader, name="link-reader", daemon=True),
                         threading.Thread(target=self._housekeeping, name="link-acks", daemon=True)]

    # ------------------------------------------------------------------ lifecycle
    def open(self) -> dict:
        """Start the threads and perform the identity handshake; returns the IDENTITY fields. A controller that
        has only just booted fires no lamp within the re-fire floor of its reset (PROTOCOL.md section 9): open()
        returns once that has passed, so a first TEST_FIRE is not refused."""
        for t in self._threads:
            t.start()
        ident = self.identify()
        # (The clock counts from boot; when it has wrapped, 71 minutes on, this may wait 0.1 s for nothing.)
        floor_us = messages.PROTOCOL["min_refire_floor_ms"] * 1000
        for _ in range(20):
            hold_us = floor_us - self.call("STATUS")["time_us"]
            if hold_us <= 0:
                break
            time.sleep(hold_us / 1e6)
        return ident

    def close(self):
        self._closed.set()
        for t in self._threads:
            if t.is_alive() and t is not threading.current_thread():
                t.join(timeout=2)

    def __enter__(self):
        self.open()
        return self

    def __exit__(self, *exc):
        self.close()

    @property
    def closed(self) -> bool:
        return self._closed.is_set()

    @property
    def lost(self) -> str | None:
        """Why the port stopped working (e.g. the controller was unplugged), or None while it works."""
        return self._lost

    def port_lost(self, during: str) -> PortLost:
        """The error for what was going on (`during`) when the port went away."""
        return PortLost(f"{during}: the controller's port {getattr(self.port, 'port', self.port)} went away "
                        f"({self._lost}): check its USB cable and power")

    @property
    def boot_id(self) -> int | None:
        """The controller's boot counter as last seen (IDENTITY or BOOT); it changes when the controller restarts."""
        return self._boot_id

    # ------------------------------------------------------------------ commands
    def identify(self) -> dict:
        ident = self.call("IDENTIFY")
        if ident["proto"] != messages.PROTOCOL["version"]:
            raise LinkError(f"controller speaks protocol {ident['proto']}, this host speaks "
                            f"{messages.PROTOCOL['version']}: update the firmware or the host software")
        with self._state:
            # A controller we have not synced with (or one that restarted): its pending events come next,
            # from event_seq on. Events are ignored until then; they are retransmitted until acknowledged.
            if ident["boot_id"] != self._boot_id:
                self._boot_id = ident["boot_id"]
                self._expected_event = ident["event_seq"]
        return ident

    def call(self, name: str, **fields) -> dict:
        """Send a command and return its reply's fields; raises ControllerError, LinkTimeout, RangeError."""
        spec = messages.spec(name)
        if spec.kind != "command":
            raise ValueError(f"{name} is not a command")
        codec.encode(0, name, **fields)  # range-checked here, before anything is sent
        with self._cmd_lock:
            if name != "EVENT_ACK":
                # Acknowledge delivered events first: a busy caller must never starve the acknowledgements,
                # or the controller's event queue fills and it stops taking work (EVENTS_FULL).
                with self._state:
                    ack, self._ack_due = self._ack_due, None
                if ack is not None:
                    self._exchange(messages.spec("EVENT_ACK"), {"event_seq": ack})
            return self._exchange(spec, fields)

    def _exchange(self, spec, fields: dict) -> dict:
        """One command, retransmitted until answered; the command lock is held by the caller."""
        name = spec.name
        self._seq = (self._seq + 1) & 0xFF
        seq = self._seq
        wire = codec.encode(seq, name, **fields)
        with self._state:
            self._waiting_seq, self._reply, self._nak = seq, None, False
        self.stats.commands += 1
        for attempt in range(self.retries + 1):
            if self._closed.is_set():
                if self._lost:
                    raise self.port_lost(name)
                raise LinkError(f"{name}: the link to the controller is closed")
            if attempt:
                self.stats.retransmissions += 1
            self._write(wire)
            deadline = time.monotonic() + self.reply_timeout
            with self._state:
                while self._reply is None and not self._nak:
                    left = deadline - time.monotonic()
                    if left <= 0 or self._closed.is_set():
                        break
                    self._state.wait(left)
                if self._closed.is_set() and self._lost and self._reply is None:
                    self._waiting_seq = None
                    raise self.port_lost(name)
                reply, self._nak = self._reply, False
                if reply is not None:
                    self._waiting_seq = None
                    break
        else:
            with self._state:
                self._waiting_seq = None
            raise LinkTimeout(f"the controller did not answer {name} after {self.retries + 1} tries on "
                              f"{getattr(self.port, 'port', self.port)}: check the cable, its power, and "
                              f"that no other program has the port open")
        if reply.name == "ERROR":
            f = reply.fields
            field = spec.field_names[f["field"]] if f["field"] < len(spec.fields) else None
            raise ControllerError(name, messages.ERROR_NAMES.get(f["code"], str(f["code"])), field, f["detail"])
        if reply.fields is None:
            raise LinkError(f"unreadable reply to {name}: {reply.error} (message id 0x{reply.msg_id:02X})")
        return reply.fields

    def next_event(self, timeout: float | None = None) -> codec.Frame | None:
        try:
            return self.events.get(timeout=timeout)
        except queue.Empty:
            return None

    # ------------------------------------------------------------------ internals
    def _write(self, data: bytes):
        self.port.write(data)
        self._last_tx = time.monotonic()

    def _reader(self):
        while not self._closed.is_set():
            try:
                data = self.port.read(max(1, getattr(self.port, "in_waiting", 0) or 1))
            except Exception as exc:  # the port went away: wake the caller, who raises PortLost
                log.error("serial read failed: %s", exc)
                self._lost = str(exc) or type(exc).__name__
                self._closed.set()
                with self._state:
                    self._state.notify_all()
                return
            if data:
                for item in self._decoder.feed(data):
                    self._handle(item)

    def _handle(self, item):
        if isinstance(item, codec.FrameError):
            self.stats.bad_frames += 1
            return
        if item.is_event:
            self._handle_event(item)
            return
        with self._state:
            if item.name == "ERROR" and item.seq == 0 and item.fields and item.fields["cmd"] == 0:
                # The controller received a damaged frame: most likely our command. Resend at once.
                self.stats.naks += 1
                if self._waiting_seq is not None:
                    self._nak = True
                    self._state.notify_all()
                return
            if self._waiting_seq is not None and item.seq == self._waiting_seq and self._reply is None:
                self._reply = item
                self._state.notify_all()

    def _handle_event(self, ev: codec.Frame):
        with self._state:
            if self._boot_id is None:
                return  # not synced yet (identify() has not finished)
            if ev.name == "BOOT" and ev.fields and ev.fields["boot_id"] != self._boot_id:
                self.stats.resets_seen += 1  # the controller restarted: its numbering starts again
                self._boot_id = ev.fields["boot_id"]
                self._expected_event = ev.seq
            behind = (self._expected_event - ev.seq) & 0xFF
            if ev.seq == self._expected_event:
                self._expected_event = (ev.seq + 1) & 0xFF
                self.stats.events += 1
                self.events.put(ev)
            elif 0 < behind <= 128:
                self.stats.duplicate_events += 1  # already delivered; our ack was lost, ack again
            else:
                return  # a gap: an earlier event was lost; it will be retransmitted in order
            self._ack_due = (self._expected_event - 1) & 0xFF
            self._state.notify_all()

    def _housekeeping(self):
        """Acknowledge events, and keep the host-silence watchdog of a running sequence fed."""
        while not self._closed.is_set():
            with self._state:
                if self._ack_due is None:
                    self._state.wait(0.02)
                ack, self._ack_due = self._ack_due, None
            try:
                if ack is not None:
                    with self._cmd_lock:  # (a command in progress may have flushed it meanwhile: harmless)
                        self._exchange(messages.spec("EVENT_ACK"), {"event_seq": ack})
                elif self.keepalive and time.monotonic() - self._last_tx > self.keepalive:
                    self.call("STATUS")
            except LinkError as exc:
                if not self._closed.is_set():
                    log.warning("link housekeeping: %s", exc)
