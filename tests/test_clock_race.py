"""The firmware's microsecond clock gives a flash confirmed just before the timer overflows its true time (a
confirmation 32.8 ms late read as "did not fire": a false NO_FLASH, seen as a rare re-shot under load)."""
import re
import time

import serial

from dome import paths
from dome.sim import DomeSim


def test_flash_confirmed_across_a_timer_overflow_keeps_its_time():
    elf = paths.domesim_bin().parent / "clock_race.elf"
    with DomeSim(elf=elf) as sim:
        port = serial.Serial(sim.port, 250000, timeout=0.1)
        text, deadline = "", time.monotonic() + 10
        while text.count("\n") < 3 and time.monotonic() < deadline:
            text += port.read(64).decode("ascii", "replace")
        port.close()
        sim.stop()        # (the monitor flags these fires: no sequence runs; that is not what is tested here)
    delays = [int(x) for x in re.findall(r"confirm_us=(\d+)", text)]
    assert len(delays) == 3, text
    # The simulated flash starts 20 us after the fire: across the overflow as mid-period.
    assert all(15 <= d <= 30 for d in delays), delays
