"""A Modbus TCP view of domed for lab automation (a PLC, a SCADA panel, a robot arm's controller): the daemon's state
in input registers, the next object's name in holding registers, and start / abort coils. pymodbus serves it
inside the daemon's event loop; the register map is documented in docs/modbus.md and below."""
from __future__ import annotations

import asyncio
import logging
import time

from pymodbus.constants import ExcCodes
from pymodbus.server import ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice

from . import api

log = logging.getLogger("domed.modbus")

# Input registers (function 4), read-only.
IR_STATE = 0          # the running session's state (STATE_CODES), 0 when idle
IR_FRAMES_DONE = 1    # frames stored and verified in the running session
IR_FRAMES_TOTAL = 2   # lamps of the running session
IR_QUEUE = 3          # jobs waiting behind it
IR_LAST_STATE = 4     # how the last session ended (STATE_CODES; 0 before the first)
IR_FINISHED = 5       # sessions finished since domed started (wraps at 65536)
IR_FAULTS = 6         # fault events since domed started (wraps)
IR_CONTROLLER = 7     # 1 while the controller's link is up
IR_CALIBRATED = 8     # 1 when a lamp calibration is in force
IR_HEARTBEAT = 9      # seconds since domed started (wraps): a reader sees it move while domed is alive
N_INPUT = 16
# Holding registers (functions 3, 6, 16): the next session's object name, two ASCII characters per register
# (high byte first), NUL-padded.
HR_NAME = 0
NAME_REGISTERS = 32
# Coils (functions 1, 5, 15): write 1 to act; they read back 0.
COIL_START = 0        # start a session for the object named in the holding registers
COIL_ABORT = 1        # abort the running session (and drop the queue)
N_COILS = 2

STATE_CODES = {"idle": 0, "preparing": 1, "capturing": 2, "verifying": 3, "fitting": 4, "done": 5, "failed": 6,
               "aborted": 7, "needs_attention": 8}


def encode_name(name: str) -> list[int]:
    """An object name as NAME_REGISTERS registers (what a client writes to HR_NAME)."""
    raw = name.encode("ascii")[:2 * NAME_REGISTERS].ljust(2 * NAME_REGISTERS, b"\0")
    return [raw[i] << 8 | raw[i + 1] for i in range(0, len(raw), 2)]


def decode_name(regs: list[int]) -> str:
    raw = b"".join(bytes((r >> 8 & 0xFF, r & 0xFF)) for r in regs)
    return raw.split(b"\0", 1)[0].decode("ascii", errors="replace").strip()


class ModbusView:
    """Keeps the register values from the daemon's events and serves them; coil writes call the daemon's methods."""

    def __init__(self, daemon, refused: type[Exception] = Exception):
        """daemon: the running Daemon (its status, queue and session methods); refused: the exception its
        methods raise to refuse a request (answered with Modbus exception ILLEGAL_VALUE)."""
        self.daemon = daemon
        self.refused = refused
        self.started = time.monotonic()
        self.state = "idle"
        self.done = self.total = 0
        self.last_state = 0
        self.finished = 0
        self.faults = 0
        self.names: list[int] = [0] * NAME_REGISTERS
        self.server: ModbusTcpServer | None = None

    # ------------------------------------------------------------------ state from events
    def on_event(self, ev: dict):
        kind = ev.get("ev")
        if kind == "session_started":
            self.state, self.total = "preparing", int(ev.get("lamps") or 0)
            self.done = self.total - int(ev.get("remaining", self.total))    # (a resumed session has some)
        elif kind == "state" and ev.get("state") in STATE_CODES:
            self.state = ev["state"]
        elif kind == "frame_verified":
            self.done, self.total = int(ev.get("done", self.done)), int(ev.get("total", self.total))
        elif kind == "fault":
            self.faults = (self.faults + 1) & 0xFFFF
        elif kind == "session_finished":
            self.last_state = STATE_CODES.get(ev.get("state"), 0)
            self.finished = (self.finished + 1) & 0xFFFF

    def input_registers(self) -> list[int]:
        d = self.daemon
        running = d.current is not None
        link = d.devices.link
        regs = [0] * N_INPUT
        regs[IR_STATE] = STATE_CODES.get(self.state, 0) if running else 0
        regs[IR_FRAMES_DONE] = self.done if running else 0
        regs[IR_FRAMES_TOTAL] = self.total if running else 0
        regs[IR_QUEUE] = min(len(d.pending), 0xFFFF)
        regs[IR_LAST_STATE] = self.last_state
        regs[IR_FINISHED] = self.finished
        regs[IR_FAULTS] = self.faults
        regs[IR_CONTROLLER] = int(link is not None and not link.closed)
        regs[IR_CALIBRATED] = int(d.calibration is not None)
        regs[IR_HEARTBEAT] = int(time.monotonic() - self.started) & 0xFFFF
        return regs

    # ------------------------------------------------------------------ pymodbus's hook
    async def action(self, function_code, start_address, address, count, current_registers, set_values):
        if function_code == 4:                                     # read input registers: fresh values
            regs = self.input_registers()
            for i in range(min(len(current_registers), N_INPUT)):
                current_registers[i] = regs[i]
        elif function_code in (6, 16) and set_values is not None:  # the name being written
            for i, v in enumerate(set_values):
                if 0 <= address - HR_NAME + i < NAME_REGISTERS:
                    self.names[address - HR_NAME + i] = v
        elif function_code in (5, 15) and set_values is not None:  # coils: act, and read back 0
            for i, on in enumerate(set_values):
                if on:
                    err = self._coil(address + i)
                    if err is not None:
                        return err
            set_values[:] = [False] * len(set_values)
        return None

    def _coil(self, coil: int):
        try:
            if coil == COIL_START:
                name = decode_name(self.names)
                if not name:
                    log.warning("modbus: start coil written with no object name in holding registers 0-31")
                    return ExcCodes.ILLEGAL_VALUE
                r = api.call(self.daemon, "session.start", object=name)
                log.info("modbus: session for %r queued (job %s)", name, r["job"])
            elif coil == COIL_ABORT:
                api.call(self.daemon, "session.abort")
                log.info("modbus: abort")
        except self.refused as exc:
            log.warning("modbus: coil %d refused: %s", coil, exc)
            return ExcCodes.ILLEGAL_VALUE
        return None

    # ------------------------------------------------------------------ serving
    async def serve(self, host: str, port: int):
        """Listen on host:port and follow the daemon's events (runs in the daemon's event loop)."""
        device = SimDevice(id=0, action=self.action, simdata=(
            [SimData(0, count=N_COILS, values=False, datatype=DataType.BITS)],
            [SimData(0, count=1, values=False, datatype=DataType.BITS)],
            [SimData(HR_NAME, count=NAME_REGISTERS, values=0, datatype=DataType.REGISTERS)],
            [SimData(0, count=N_INPUT, values=0, datatype=DataType.REGISTERS)]))
        self.server = ModbusTcpServer(device, address=(host, port))
        await self.server.serve_forever(background=True)
        events: asyncio.Queue = asyncio.Queue()
        self.daemon.subscribers.add(events)
        log.info("modbus: serving on %s:%d", host, port)
        try:
            while True:
                msg = await events.get()
                self.on_event(msg["params"])
        finally:
            self.daemon.subscribers.discard(events)
            await self.server.shutdown()
