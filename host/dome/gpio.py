"""Optional GPIO lines of the host computer (an SBC such as a Raspberry Pi beside the dome), through libgpiod 2
(python gpiod): a door interlock input checked before every session, and an output wired to the controller's RESET
pin, pulsed when the controller stops answering. Without a [gpio] section nothing here is used."""
from __future__ import annotations

import time
from dataclasses import dataclass


class GpioError(RuntimeError):
    """The configured lines cannot be used; the message says why and what to change."""


@dataclass
class GpioConfig:
    chip: str = "/dev/gpiochip0"
    interlock_line: int | None = None     # input: the dome's door switch (closed dome = active)
    interlock_active_low: bool = True     # a switch to ground with the pull-up on: a closed door reads 0
    reset_line: int | None = None         # output to the controller's RESET pin (through a transistor)
    reset_active_low: bool = False        # the transistor's base: high = reset held
    reset_pulse_s: float = 0.1

    @classmethod
    def from_dict(cls, d: dict) -> "GpioConfig":
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"unknown [gpio] key(s): {', '.join(sorted(unknown))}")
        cfg = cls(**d)
        for name in ("interlock_line", "reset_line"):
            v = getattr(cfg, name)
            if v is not None and (not isinstance(v, int) or v < 0):
                raise ValueError(f"[gpio] {name}: a line offset (0, 1, ...; `gpioinfo` lists them)")
        if cfg.interlock_line is None and cfg.reset_line is None:
            raise ValueError("[gpio] names neither interlock_line nor reset_line: remove the section or set one")
        return cfg


class HostLines:
    """No host lines (the default): no interlock to read, no reset to pulse."""

    def dome_closed(self) -> bool | None:
        """True / False from the interlock line; None when there is none."""
        return None

    def reset_controller(self) -> bool:
        """Pulse the controller's RESET; False when there is no reset line."""
        return False

    def describe(self) -> dict:
        return {}

    def close(self):
        pass


class GpiodLines(HostLines):
    """The lines of `cfg` on a GPIO chip, requested from the kernel for as long as domed runs."""

    def __init__(self, cfg: GpioConfig):
        import gpiod
        from gpiod.line import Bias, Direction, Value

        self.cfg, self._value = cfg, Value
        settings = {}
        if cfg.interlock_line is not None:
            settings[cfg.interlock_line] = gpiod.LineSettings(
                direction=Direction.INPUT, bias=Bias.PULL_UP if cfg.interlock_active_low else Bias.PULL_DOWN)
        if cfg.reset_line is not None:
            settings[cfg.reset_line] = gpiod.LineSettings(direction=Direction.OUTPUT,
                                                          output_value=self._level(False))
        try:
            self.request = gpiod.request_lines(cfg.chip, consumer="domed", config=settings)
        except FileNotFoundError:
            raise GpioError(f"no GPIO chip at {cfg.chip}: this computer has no GPIO lines there (an SBC such as a "
                            "Raspberry Pi has /dev/gpiochip0; `gpiodetect` lists the chips). Remove [gpio] from "
                            "domed.toml, or set [gpio] chip to one that exists") from None
        except PermissionError:
            raise GpioError(f"{cfg.chip}: permission denied: add the user domed runs as to the group that owns "
                            "it (often `gpio`)") from None
        except (OSError, ValueError) as exc:
            raise GpioError(f"{cfg.chip}: cannot take lines {sorted(settings)} ({exc}): is the offset right "
                            "(`gpioinfo`), and is no other program holding the line?") from None

    def _level(self, active: bool):
        high = active != self.cfg.reset_active_low
        return self._value.ACTIVE if high else self._value.INACTIVE

    def dome_closed(self) -> bool | None:
        if self.cfg.interlock_line is None:
            return None
        high = self.request.get_value(self.cfg.interlock_line) == self._value.ACTIVE
        return high != self.cfg.interlock_active_low

    def reset_controller(self) -> bool:
        if self.cfg.reset_line is None:
            return False
        self.request.set_value(self.cfg.reset_line, self._level(True))
        time.sleep(self.cfg.reset_pulse_s)
        self.request.set_value(self.cfg.reset_line, self._level(False))
        return True

    def describe(self) -> dict:
        return {"chip": self.cfg.chip, "interlock_line": self.cfg.interlock_line, "reset_line": self.cfg.reset_line}

    def close(self):
        self.request.release()
