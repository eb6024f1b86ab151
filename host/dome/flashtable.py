"""Each lamp's flash ratios learnt over sessions: what its short bracket pulse gave against its long one (hdr.py).
A bracket whose measured ratio is far from its lamp's history tells of a flash unit that changed."""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .atomic import atomic_write_json

KEEP = 20            # readings kept per lamp and pulse pair (the newest)
MIN_READINGS = 3     # a history of fewer readings is not compared with
TOLERANCE = 0.10     # a reading this far (relative) from its history's median is reported


def _key(lamp: int, long_us: int, short_us: int) -> str:
    return f"{lamp}:{long_us}>{short_us}"


@dataclass
class FlashTable:
    path: Path | None
    readings: dict[str, list[float]] = field(default_factory=dict)
    problem: str = ""        # why the file could not be read (it is then started afresh)

    @classmethod
    def load(cls, path: Path | None) -> "FlashTable":
        if path is None or not Path(path).exists():
            return cls(path)
        try:
            data = json.loads(Path(path).read_text())
            readings = {str(k): [float(x) for x in v] for k, v in data["readings"].items()}
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
            return cls(Path(path), problem=f"{path} could not be read ({exc}): the flash ratios are learnt afresh")
        return cls(Path(path), readings)

    def expected(self, lamp: int, long_us: int, short_us: int) -> float | None:
        """The median of the lamp's readings for this pulse pair, None with fewer than MIN_READINGS."""
        got = self.readings.get(_key(lamp, long_us, short_us), [])
        return float(np.median(got)) if len(got) >= MIN_READINGS else None

    def check(self, lamp: int, long_us: int, short_us: int, ratio: float) -> str | None:
        """What to tell the operator when `ratio` is more than TOLERANCE off the lamp's history; None when not."""
        want = self.expected(lamp, long_us, short_us)
        if want is None or abs(ratio / want - 1) <= TOLERANCE:
            return None
        return (f"lamp {lamp}'s {short_us} us flash gave 1/{ratio:.2f} of its {long_us} us flash's light, "
                f"{100 * abs(ratio / want - 1):.0f} % off the 1/{want:.2f} it gave before: the merge used the "
                "measured ratio; if it persists, check the flash unit (a failing tube or capacitor)")

    def add(self, lamp: int, long_us: int, short_us: int, ratio: float):
        got = self.readings.setdefault(_key(lamp, long_us, short_us), [])
        got.append(round(float(ratio), 5))
        del got[:-KEEP]

    def save(self):
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            atomic_write_json(self.path, {"schema": "dome-flash-ratios/1", "readings": self.readings})
