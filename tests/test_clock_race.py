"""The firmware's microsecond clock gives a flash confirmed just before the timer overflows its true time (a
confirmation 32.8 ms late read as "did not fire": a false NO_FLASH, seen as a rare re-shot under load); and read with
interrupts on, it never goes backwards or jumps across an overflow or a timer interrupt."""
import re
import time

import pytest
import serial

from dome import paths
from dome.ports import BAUD
from dome.sim import DomeSim


@pytest.fixture(scope="module")
def report() -> str:
    """What the clock-race program says over its UART: three confirmation delays, then the clock-read check."""
    elf = paths.domesim_bin().parent / "clock_race.elf"
    with DomeSim(elf=elf) as sim:
        port = serial.Serial(sim.port, BAUD, timeout=0.1)
        text, deadline = "", time.monotonic() + 10
        while text.count("\n") < 4 and time.monotonic() < deadline:
            text += port.read(64).decode("ascii", "replace")
        port.close()
        sim.stop()        # (the monitor flags these fires: no sequence runs; that is not what is tested here)
    return text


def test_flash_confirmed_across_a_timer_overflow_keeps_its_time(report):
    delays = [int(x) for x in re.findall(r"confirm_us=(\d+)", report)]
    assert len(delays) == 3, report
    # The simulated flash starts 20 us after the fire: across the overflow as mid-period.
    assert all(15 <= d <= 30 for d in delays), delays


def test_the_clock_read_with_interrupts_on_never_goes_back_or_jumps(report):
    m = re.search(r"clock_reads=(\d+) backwards=(\d+) jumps=(\d+)", report)
    assert m, report
    reads, backwards, jumps = map(int, m.groups())
    assert reads > 10000        # 0.2 s of reads across six overflows and 200 timer interrupts, then 64 overflows
    assert (backwards, jumps) == (0, 0), report
