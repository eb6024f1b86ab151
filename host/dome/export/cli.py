"""`dome export SOURCE --format F [--out DIR]` (added to the `dome` CLI's parser): docs/exports.md."""
from __future__ import annotations

import sys
from pathlib import Path

from ..console import bar

FORMATS = {
    "lp": "an RTIBuilder/relight image folder: lampNN.jpg (sRGB) with dirs.lp and lights.dome beside them",
    "dome": "relight's dome file alone (lamp positions in mm, relight's frame; LED adjustment when measured)",
    "relight": "relight's web format (info.json, plane_N.jpg, normals.jpg) of the PTM fitted here: OpenLIME, relight",
    "ptm": "an LRGB polynomial texture map (.ptm, PTM_1.2) fitted here, for RTIViewer and relight",
    "height": "shape from the fitted normals: height.tif (float mm), a 16-bit PNG preview, PLY (albedo colours), STL",
}


def _bar(label: str, quiet: bool):
    def progress(done, total):
        if not quiet:
            print(f"\r{label} {bar(done, total)}", end="" if done < total else "\n", file=sys.stderr, flush=True)
    return progress


def cmd_export(args) -> int:
    from ..atomic import atomic_write_bytes
    from ..fit.strips import FitError
    from ..lightfiles import dome_json
    from ..stack import StackError
    from .lpfolder import write_lp_folder
    from .sources import ExportError, open_source

    try:
        src = open_source(args.source)
        out = Path(args.out) if args.out else Path(f"export-{Path(args.source).resolve().name}-{args.format}")
        if args.format == "lp":
            write_lp_folder(src.stack, out, progress=_bar("exporting", args.quiet))
        elif args.format == "dome":
            lamps = [src.stack.lamp(im.lamp) for im in sorted(src.stack.images, key=lambda im: im.lamp)]
            if any(lamp.position_mm is None for lamp in lamps):
                raise ExportError(f"{args.source}: the stack has light directions only, no lamp positions: a .dome "
                                  "file needs positions (calibrate the lamps, or export --format lp)")
            gains = [lamp.gain for lamp in lamps]
            out = out if out.suffix == ".dome" else out / "lights.dome"
            out.parent.mkdir(parents=True, exist_ok=True)
            atomic_write_bytes(out, dome_json([lamp.position_mm for lamp in lamps], camera=src.stack.camera,
                                              gains=gains if any(g is not None for g in gains) else None,
                                              label=src.name).encode())
        elif args.format == "ptm":
            from .ptm import fit_ptm, write_ptm

            out = out if out.suffix == ".ptm" else out / "object.ptm"
            out.parent.mkdir(parents=True, exist_ok=True)
            write_ptm(fit_ptm(src.stack, progress=_bar("fitting the PTM", args.quiet)), out)
        elif args.format == "relight":
            from .lpfolder import export_directions
            from .ptm import fit_ptm
            from .relightweb import write_relight_web

            normals = None
            if src.fit is not None:
                from ..fit.pipeline import read_map

                normals = read_map(src.fit, "normals.exr")
            write_relight_web(fit_ptm(src.stack, progress=_bar("fitting the PTM", args.quiet)), out,
                              lights=export_directions(src.stack), normals=normals)
        elif args.format == "height":
            from .height import write_height_export

            if src.fit is None:
                raise ExportError(f"{args.source}: no fit to take the normals from: `dome fit {args.source}` first")
            info = write_height_export(src.fit, out)
            print(f"height: {info['height_range_mm'][0]:.3f} .. {info['height_range_mm'][1]:.3f} mm at "
                  f"{info['pixel_mm']:.4f} mm a pixel" + ("" if info["camera"] else " (no camera model: pixels)"),
                  file=sys.stderr)
    except (ExportError, FitError, StackError, OSError, ValueError) as exc:
        print(f"dome export: {exc}", file=sys.stderr)
        return 2
    print(out)
    return 0


def add_commands(sub):
    c = sub.add_parser("export", help="a session, stack or fit in another RTI tool's format (docs/exports.md)")
    c.add_argument("source", help="session folder, stack folder, .lp folder, or fit folder")
    c.add_argument("--format", required=True, choices=sorted(FORMATS),
                   help="; ".join(f"{k}: {v}" for k, v in FORMATS.items()))
    c.add_argument("--out", help="where it goes (default ./export-SOURCE-FORMAT)")
    c.add_argument("--quiet", action="store_true", help="no progress bar")
    c.set_defaults(func=cmd_export)
