"""The export formats, declared once: what each writes and what it needs; `export()` runs one on a source and writes
its manifest. The `dome export` command and the daemon's `[export] formats` both come from here."""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from .sources import ExportError, ExportSource, open_source, write_export_manifest


@dataclass(frozen=True)
class Format:
    doc: str
    write: Callable[[ExportSource, Path, Callable | None], Path]    # (source, out, progress) -> what was written
    needs_fit: bool = False


def _lp(src: ExportSource, out: Path, progress) -> Path:
    from .lpfolder import write_lp_folder

    return write_lp_folder(src.stack, out, progress=progress)


def _dome(src: ExportSource, out: Path, progress) -> Path:
    from ..atomic import atomic_write_bytes
    from .lpfolder import stack_dome_json

    text = stack_dome_json(src.stack, src.name)
    if text is None:
        raise ExportError(f"{src.stack.root}: the stack has light directions only, no lamp positions: a .dome file "
                          "needs positions (calibrate the lamps, or export --format lp)")
    out = out if out.suffix == ".dome" else out / "lights.dome"
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out, text.encode())
    return out


def _ptm(src: ExportSource, out: Path, progress) -> Path:
    from .ptm import fit_ptm, write_ptm

    out = out if out.suffix == ".ptm" else out / "object.ptm"
    out.parent.mkdir(parents=True, exist_ok=True)
    return write_ptm(fit_ptm(src.stack, progress=progress), out)


def _relight(src: ExportSource, out: Path, progress) -> Path:
    from .lpfolder import export_directions
    from .ptm import fit_ptm
    from .relightweb import write_relight_web

    normals = None
    if src.fit is not None:
        from ..fit.pipeline import read_map

        normals = read_map(src.fit, "normals.exr")
    return write_relight_web(fit_ptm(src.stack, progress=progress), out, lights=export_directions(src.stack),
                             normals=normals)


def _height(src: ExportSource, out: Path, progress) -> Path:
    from .height import write_height_export

    write_height_export(src.fit, out)
    return out


FORMATS: dict[str, Format] = {
    "lp": Format("an RTIBuilder/relight image folder: lampNN.jpg (sRGB) with dirs.lp and lights.dome beside them", _lp),
    "dome": Format("relight's dome file alone (lamp positions in mm, relight's frame; LED adjustment when measured)",
                   _dome),
    "relight": Format("relight's web format (info.json, plane_N.jpg, normals.jpg) of the PTM fitted here: OpenLIME, "
                      "relight", _relight),
    "ptm": Format("an LRGB polynomial texture map (.ptm, PTM_1.2) fitted here, for RTIViewer and relight", _ptm),
    "height": Format("shape from the fitted normals: height.tif (float mm), a 16-bit PNG preview, PLY (albedo "
                     "colours), STL", _height, needs_fit=True),
}


def export(source: str | Path | ExportSource, fmt: str, out: Path, progress=None) -> Path:
    """Write `fmt` of `source` (a session, stack, .lp or fit folder) to `out`, with its manifest; returns what was
    written (a folder, or the file for `dome` and `ptm` given a file name). ExportError (a ValueError) when the
    source cannot give the format."""
    if fmt not in FORMATS:
        raise ExportError(f"unknown export format {fmt!r}: one of {', '.join(FORMATS)}")
    src = source if isinstance(source, ExportSource) else open_source(source)
    if FORMATS[fmt].needs_fit and src.fit is None:
        raise ExportError(f"{src.stack.root}: no fit to take the normals from: `dome fit {src.stack.root}` first")
    written = FORMATS[fmt].write(src, Path(out), progress)
    write_export_manifest(src, fmt, written)
    return written
