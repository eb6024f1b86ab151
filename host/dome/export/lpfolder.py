"""An RTIBuilder/relight image folder: the images as 8-bit sRGB JPEGs with the `.lp` and the relight `.dome` beside
them, as relight-cli's folder mode and RelightLab open a capture.

relight pairs lights with images by the images' sorted file names (not by the names the `.lp` gives), reads only
`*.jpg` there, and takes an image without an ICC profile as sRGB: so the files are named lampNN.jpg (zero-padded,
sorting as the lamps do), listed in that order, and encoded sRGB."""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from .. import stack as st
from ..atomic import atomic_write_bytes
from ..lightfiles import dome_json, image_centre_mm, lp_text

LP_NAME, DOME_NAME = "dirs.lp", "lights.dome"


def image_name(lamp: int, lamps: int) -> str:
    return f"lamp{lamp:0{max(2, len(str(lamps - 1)))}d}.jpg"


def export_directions(stack: st.Stack) -> np.ndarray:
    """(K, 3) unit light directions in image order, as the exports give them: from the image centre on the
    baseplate (relight's origin) to each lamp, or the stack's own directions where it has no positions."""
    centre = image_centre_mm(stack.camera)
    out = []
    for im in stack.images:
        lamp = stack.lamp(im.lamp)
        d = (np.asarray(lamp.position_mm, dtype=float) - centre if lamp.position_mm is not None
             else np.asarray(lamp.direction, dtype=float))
        out.append(d / np.linalg.norm(d))
    return np.array(out)


def display_image(stack: st.Stack, i: int, tables: dict | None = None) -> np.ndarray:
    """Image i as (H, W, 3) float32 sRGB-encoded display values in [0, 1]. A 16-bit linear image (a session's) goes
    through a table of its 65536 codes (kept in `tables` by exposure): the power law over every pixel took most of
    an export's time."""
    import OpenImageIO as oiio

    im = stack.images[i]
    path = stack.root / im.file
    if stack.encoding == "linear":
        inp = oiio.ImageInput.open(str(path))
        if inp is not None:
            try:
                spec = inp.spec()
                if spec.format == oiio.UINT16:
                    codes = inp.read_image(0, 0, 0, min(spec.nchannels, 3), "uint16")
                    if codes is not None:
                        tables = {} if tables is None else tables
                        table = tables.get(im.exposure)
                        if table is None:
                            table = tables[im.exposure] = st.display_table(1.0 / (65535.0 * im.exposure))
                        out = table[np.asarray(codes).reshape(spec.height, spec.width, -1)]
                        return out if out.shape[-1] == 3 else np.repeat(out[..., :1], 3, axis=-1)
            finally:
                inp.close()
    return st.linear_to_srgb(np.clip(stack.read(i), 0, 1))


def stack_dome_json(stack: st.Stack, label: str) -> str | None:
    """relight's dome file of the stack's lamps (in lamp order), or None when a lamp has no position."""
    lamps = [stack.lamp(im.lamp) for im in sorted(stack.images, key=lambda im: im.lamp)]
    if any(lamp.position_mm is None for lamp in lamps):
        return None
    gains = [lamp.gain for lamp in lamps]
    return dome_json([lamp.position_mm for lamp in lamps], camera=stack.camera,
                     gains=gains if any(g is not None for g in gains) else None, label=label)


def write_lp_folder(stack: st.Stack, out: Path, *, quality: int = 95, progress=None) -> Path:
    """`out` holding the stack's images (lampNN.jpg), dirs.lp (unit directions from the image centre, relight's
    origin) and, when the lamps have positions, lights.dome. Each file is written atomically; the .lp last."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    order = sorted(range(len(stack.images)), key=lambda i: stack.images[i].lamp)
    dirs = export_directions(stack)
    count = max(im.lamp for im in stack.images) + 1
    tables: dict = {}
    names = {i: image_name(stack.images[i].lamp, count) for i in order}

    def write(i: int):
        st.write_image(out / names[i], display_image(stack, i, tables), "uint8",
                       attributes={"Compression": f"jpeg:{quality}"})
    # (two images at a time: OpenImageIO decodes and encodes without the GIL)
    with ThreadPoolExecutor(2) as pool:
        for n, _ in enumerate(pool.map(write, order)):
            if progress:
                progress(n + 1, len(order))
    entries = [(names[i], dirs[i]) for i in order]
    dome = stack_dome_json(stack, stack.name or out.name)
    if dome is not None:
        atomic_write_bytes(out / DOME_NAME, dome.encode())
    atomic_write_bytes(out / LP_NAME, lp_text(entries).encode())
    return out
