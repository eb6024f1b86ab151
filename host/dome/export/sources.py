"""What an export reads: a session folder, a stack folder (stack.json) or an .lp folder, or a fit folder (fit.json,
which names its stack); one plain error for anything else."""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from .. import stack as st


class ExportError(ValueError):
    pass


@dataclass(frozen=True)
class ExportSource:
    stack: st.Stack               # the images and lamps
    fit: Path | None              # the fit folder, when the source is one (or a session with SESSION/fit)
    name: str                     # what the object is called (for labels)
    fits: dict = field(default_factory=dict, compare=False, repr=False)     # RTI fits made for its exports
    bases: set = field(default_factory=set, compare=False, repr=False)      # those its exports will want

    def rti_fit(self, basis: str, scratch: Path, progress=None):
        """The stack's RTI fit in `basis` (rtifit.BASES), fitted once for every format that needs it, together
        with the other bases in `bases` not fitted yet (one reading of the stack); the spools in `scratch`,
        removed by close()."""
        from .rtifit import fit_rtis

        if basis not in self.fits:
            todo = sorted(({basis} | self.bases) - set(self.fits))
            self.fits.update(fit_rtis(self.stack, todo, scratch, progress=progress))
        return self.fits[basis]

    def close(self):
        for fit in self.fits.values():
            fit.remove()
        self.fits.clear()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def open_source(path: str | Path) -> ExportSource:
    path = Path(path)
    if not path.is_dir():
        raise ExportError(f"{path}: no such folder (give a session, stack, .lp or fit folder)")
    fit_json = path / "fit.json"
    if fit_json.exists():
        try:
            stack_path = Path(json.loads(fit_json.read_text())["stack"])
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise ExportError(f"{fit_json}: cannot read the fit's manifest ({exc}): fit the stack again") from None
        stack = _open_stack(stack_path, f"the stack {path}/fit.json names")
        return ExportSource(stack, path, stack.name or stack_path.name)
    stack = _open_stack(path, str(path))
    fit = path / "fit" if (path / "fit" / "fit.json").exists() else None
    return ExportSource(stack, fit, stack.name or path.name)


def _open_stack(path: Path, what: str) -> st.Stack:
    try:
        return st.open_stack(path)
    except st.StackError as exc:
        raise ExportError(f"{what}: {exc}") from None


def write_export_manifest(src: ExportSource, fmt: str, out: Path) -> Path:
    """What an export was made from, beside it: `out/export.json` for a folder, `NAME.export.json` beside a file
    (format, the stack and fit read, the project's version, the date, the files written)."""
    import time

    from .. import __version__
    from ..atomic import atomic_write_json

    out = Path(out)
    files = sorted(p.name for p in out.iterdir() if p.is_file() and not p.name.startswith(".")) if out.is_dir() \
        else [out.name]
    doc = {"schema": "dome-export/1", "format": fmt, "stack": str(src.stack.root.resolve()),
           "fit": str(src.fit.resolve()) if src.fit else None, "object": src.name,
           "software": f"dome {__version__}", "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
           "files": [f for f in files if f != "export.json"]}
    path = out / "export.json" if out.is_dir() else out.with_name(out.name + ".export.json")
    atomic_write_json(path, doc)
    return path


class FitMaps:
    """A fit folder's maps (names: "normals", "albedo", ... for NAME.exr, "valid" for valid.png), read rows
    [y0, y1) at a time, each (rows, W, C) float32 with NaN as 0: exports of any size in bounded memory."""

    STRIP_PIXELS = 1 << 18

    def __init__(self, fit: Path, names):
        import OpenImageIO as oiio

        self.inputs = {}
        for name in names:
            path = Path(fit) / (f"{name}.png" if name == "valid" else f"{name}.exr")
            inp = oiio.ImageInput.open(str(path))
            if inp is None:
                self.close()
                raise ExportError(f"{path}: cannot read the fit's map ({oiio.geterror()}): fit the stack again")
            self.inputs[name] = inp
        spec = next(iter(self.inputs.values())).spec()
        self.width, self.height = spec.width, spec.height

    def read(self, y0: int, y1: int) -> dict:
        import numpy as np

        out = {}
        for name, inp in self.inputs.items():
            n = inp.spec().nchannels
            a = inp.read_scanlines(0, 0, y0, y1, 0, 0, n, "float")
            out[name] = np.nan_to_num(np.asarray(a, dtype=np.float32).reshape(y1 - y0, self.width, n))
        return out

    def strips(self):
        """(y0, y1, maps) top down, about STRIP_PIXELS pixels each."""
        rows = max(1, self.STRIP_PIXELS // self.width)
        for y0 in range(0, self.height, rows):
            y1 = min(self.height, y0 + rows)
            yield y0, y1, self.read(y0, y1)

    def close(self):
        for inp in self.inputs.values():
            inp.close()
