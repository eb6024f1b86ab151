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
    write: Callable[[ExportSource, Path, Options], Path]      # (source, out, options) -> what was written
    needs_fit: bool = False
    tiles: bool = False                                         # takes --tiles
    basis: str | None = None                                    # the RTI fit it writes (rtifit.BASES)


@dataclass(frozen=True)
class Options:
    progress: Callable | None = None        # progress(done, total)
    tiles: bool = False                     # Deep Zoom pyramids beside the images
    height_method: str = "poisson"          # the height map's integration (height.METHODS)


def _lp(src: ExportSource, out: Path, opt: Options) -> Path:
    from .lpfolder import write_lp_folder

    return write_lp_folder(src.stack, out, progress=opt.progress)


def _dome(src: ExportSource, out: Path, opt: Options) -> Path:
    from ..atomic import atomic_write_bytes
    from .lpfolder import stack_dome_json

    text = stack_dome_json(src.stack, src.name)
    if text is None:
        raise ExportError(f"{src.stack.root}: the stack has light directions only, no lamp positions: a .dome file "
                          "needs positions (calibrate the lamps, or export --format lp)")
    out = _file(out, ".dome", "lights.dome")
    atomic_write_bytes(out, text.encode())
    return out


def _file(out: Path, suffix: str, default: str) -> Path:
    """`out` itself when it names a file of the format, else the format's default name inside the folder `out`."""
    out = out if out.suffix == suffix else out / default
    out.parent.mkdir(parents=True, exist_ok=True)
    return out


def _ptm(src: ExportSource, out: Path, opt: Options) -> Path:
    from .ptm import write_ptm

    out = _file(out, ".ptm", "object.ptm")
    return write_ptm(src.rti_fit("ptm", out.parent, opt.progress), out)


def _rti(src: ExportSource, out: Path, opt: Options) -> Path:
    from .rtifile import write_hsh_rti

    out = _file(out, ".rti", "object.rti")
    return write_hsh_rti(src.rti_fit("hsh", out.parent, opt.progress), out)


def _relight(basis: str):
    def write(src: ExportSource, out: Path, opt: Options) -> Path:
        from .relightweb import write_relight_web

        return write_relight_web(src.rti_fit(basis, out, opt.progress), out, fit_dir=src.fit, tiles=opt.tiles)
    return write


def _brdf(src: ExportSource, out: Path, opt: Options) -> Path:
    from .brdf import write_brdf

    return write_brdf(src.fit, out, tiles=opt.tiles, progress=opt.progress)


def _height(src: ExportSource, out: Path, opt: Options) -> Path:
    from .height import write_height_export

    write_height_export(src.fit, out, method=opt.height_method)
    return out


FORMATS: dict[str, Format] = {
    "lp": Format("an RTIBuilder/relight image folder: lampNN.jpg (sRGB) with dirs.lp and lights.dome beside them", _lp),
    "dome": Format("relight's dome file alone (lamp positions in mm, relight's frame; LED adjustment when measured)",
                   _dome),
    "relight": Format("relight's web format (info.json, plane_N.jpg, normals.jpg) of the HSH fitted here: OpenLIME, "
                      "relight", _relight("hsh"), tiles=True, basis="hsh"),
    "relight-ptm": Format("relight's web format of the LRGB PTM fitted here", _relight("ptm"), tiles=True,
                          basis="ptm"),
    "ptm": Format("an LRGB polynomial texture map (.ptm, PTM_1.2) fitted here, for RTIViewer and relight", _ptm,
                  basis="ptm"),
    "rti": Format("an HSH reflectance transformation image (.rti) fitted here, for RTIViewer and relight", _rti,
                  basis="hsh"),
    "brdf": Format("the fit as OpenLIME's BRDF layer takes it (kd, ks, normals, gloss) and our lobe (lobe.png), "
                   "with brdf.json", _brdf, needs_fit=True, tiles=True),
    "height": Format("shape from the fitted normals: height.tif (float mm), a 16-bit PNG preview, PLY (albedo "
                     "colours), STL", _height, needs_fit=True),
}


def plan(source: ExportSource, formats: list[str]) -> ExportSource:
    """Tell the source which formats are coming, so that their RTI fits are made in one reading of the stack."""
    source.bases.update(FORMATS[f].basis for f in formats if f in FORMATS and FORMATS[f].basis)
    return source


def export(source: str | Path | ExportSource, fmt: str, out: Path, progress=None, tiles: bool = False,
           height_method: str = "poisson") -> Path:
    """Write `fmt` of `source` (a session, stack, .lp or fit folder) to `out`, with its manifest; returns what was
    written (a folder, or the file for `dome`, `ptm` and `rti` given a file name). ExportError (a ValueError) when
    the source cannot give the format. Given an ExportSource, its RTI fits are kept for the next format (close it
    after); given a path, they are removed when done."""
    if fmt not in FORMATS:
        raise ExportError(f"unknown export format {fmt!r}: one of {', '.join(FORMATS)}")
    if not isinstance(source, ExportSource):
        with open_source(source) as src:
            return export(src, fmt, out, progress, tiles, height_method)
    if FORMATS[fmt].needs_fit and source.fit is None:
        raise ExportError(f"{source.stack.root}: no fit to take the normals from: `dome fit {source.stack.root}` "
                          "first")
    written = FORMATS[fmt].write(source, Path(out), Options(progress, tiles and FORMATS[fmt].tiles, height_method))
    write_export_manifest(source, fmt, written)
    return written
