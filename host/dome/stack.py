"""Image stacks: one image per lamp, with the lamps' geometry (docs/stack-format.md).

Reads the project's stack folders (`stack.json` manifest) and RTIBuilder/relight `.lp` folders, through
OpenImageIO; every image comes out as float32 **linear** RGB, shape (H, W, 3), 1.0 = full scale. Lamp positions
and directions are in the dome frame: origin at the centre of the baseplate, z up toward the camera, x to image
right, y to image top, millimetres.
"""
from __future__ import annotations

import functools
import hashlib
import json
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import OpenImageIO as oiio

from . import diligent
from .atomic import atomic_write_json, replacing

SCHEMA = "dome-stack/1"
MANIFEST = "stack.json"
LINEAR_SUFFIXES = {".tif", ".tiff", ".exr", ".png"}  # .lp: 16-bit PNG/TIFF are linear, JPEG is sRGB
# Camera raw files, decoded by LibRaw (rawpy) to linear RGB.
RAW_SUFFIXES = {".nef", ".nrw", ".cr2", ".cr3", ".crw", ".arw", ".srf", ".sr2", ".dng", ".raf", ".orf", ".rw2",
                ".pef", ".srw", ".3fr", ".iiq", ".erf", ".kdc", ".mrw", ".x3f"}


class StackError(ValueError):
    """A stack that cannot be read as it claims to be: the message says which file and what is wrong."""


@dataclass
class Lamp:
    """index: the controller's lamp channel. position_mm: (3,) or None (far light). direction: (3,) unit vector
    from the dome centre toward the lamp (for near light, the direction from the origin of the dome frame)."""

    index: int
    direction: np.ndarray
    position_mm: np.ndarray | None = None
    gain: tuple | None = None      # relative (R, G, B) output of the lamp from the calibration; None = 1
    beam: list | None = None       # its beam's falloff over the image, rows x cols cells (1 in the middle), from the
                                   # white-card calibration's grid; None = flat


@dataclass
class StackImage:
    lamp: int
    file: str                      # relative to the stack root
    sha256: str | None = None
    exposure: float = 1.0          # relative exposure (divided out on reading)
    ambient_weights: tuple | None = None  # weights of the stack's ambient frames, subtracted on reading (the room's
                                          # light at this image's time, interpolated between them); None: none


@dataclass
class Stack:
    root: Path
    name: str
    lamps: list[Lamp]
    images: list[StackImage]
    encoding: str = "linear"       # "linear" or "srgb" (8-bit JPEG and the like)
    camera: dict | None = None
    truth: dict = field(default_factory=dict)
    source: str = "stack"          # "stack", "lp" or "diligent"
    warnings: list[str] = field(default_factory=list)
    mask: str | None = None        # an object mask the stack comes with (white = object; relative): the fit's default
    ambient: list[StackImage] = field(default_factory=list)   # frames of the room's light (no lamp), linear
    _ambient_cache: dict = field(default_factory=dict, repr=False)

    @property
    def lamp_indices(self) -> list[int]:
        return [im.lamp for im in self.images]

    def lamp(self, index: int) -> Lamp:
        for lamp in self.lamps:
            if lamp.index == index:
                return lamp
        raise KeyError(f"stack {self.name} has no lamp {index}")

    def directions(self) -> np.ndarray:
        """(N, 3) unit light directions, in image order."""
        return np.array([self.lamp(im.lamp).direction for im in self.images], dtype=np.float64)

    def positions_mm(self) -> np.ndarray | None:
        """(N, 3) lamp positions in mm in image order, or None if the stack only knows directions."""
        pos = [self.lamp(im.lamp).position_mm for im in self.images]
        return None if any(p is None for p in pos) else np.array(pos, dtype=np.float64)

    def shape(self) -> tuple[int, int]:
        """(H, W) of the images (read from the first image's header)."""
        spec = image_spec(self.root / self.images[0].file)
        return spec.height, spec.width

    def read(self, i: int) -> np.ndarray:
        """Image i (image order) as float32 linear RGB, shape (H, W, 3); its ambient light subtracted where it has
        weights (subtract_ambient)."""
        im = self.images[i]
        arr = read_image(self.root / im.file, encoding=self.encoding)
        if im.ambient_weights and self.ambient:
            arr = subtract_ambient(arr, self.ambient_light(im.ambient_weights))
        return arr / np.float32(im.exposure) if im.exposure != 1.0 else arr

    def ambient_light(self, weights) -> np.ndarray:
        """The room's light for an image with these weights of the ambient frames: (H, W, 3) linear."""
        for j, a in enumerate(self.ambient):
            if j not in self._ambient_cache:
                self._ambient_cache[j] = read_image(self.root / a.file, encoding="linear")
        return sum(np.float32(w) * self._ambient_cache[j] for j, w in enumerate(weights) if w)

    def verify_checksums(self) -> list[str]:
        """Names of the images whose sha256 differs from the manifest's (empty when all match or none given)."""
        return [im.file for im in self.images if im.sha256 and sha256_file(self.root / im.file) != im.sha256]


# ---------------------------------------------------------------------------------------------- image I/O
def srgb_to_linear(v: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1 sRGB decoding of values in [0, 1]."""
    v = np.asarray(v, dtype=np.float32)
    return np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4).astype(np.float32)


def linear_to_srgb(v: np.ndarray) -> np.ndarray:
    v = np.clip(np.asarray(v, dtype=np.float32), 0.0, 1.0)
    return np.where(v <= 0.0031308, v * 12.92, 1.055 * v ** (1 / 2.4) - 0.055).astype(np.float32)


def display_table(scale: float) -> np.ndarray:
    """(65536,) float32 sRGB-encoded display values of the 16-bit codes of a linear image whose linear value is
    code * scale (1/65535 and its exposure): one gather instead of the power law over every pixel."""
    return linear_to_srgb(np.arange(65536, dtype=np.float64) * scale)


def image_spec(path: Path):
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise StackError(f"cannot read {path}: {oiio.geterror() or 'not an image OpenImageIO knows'}")
    spec = inp.spec()
    inp.close()
    return spec


def read_image(path: Path, encoding: str = "auto") -> np.ndarray:
    """Read an image as float32 (H, W, 3) linear RGB. encoding: "linear", "srgb" or "auto" (by file type:
    JPEG is sRGB, TIFF/PNG/EXR are linear). Grey images are repeated to 3 channels. Camera raw files (NEF, CR2,
    DNG, ...: RAW_SUFFIXES) are always linear: see read_raw."""
    path = Path(path)
    if path.suffix.lower() in RAW_SUFFIXES:
        return read_raw(path)
    if encoding == "auto":
        encoding = "linear" if path.suffix.lower() in LINEAR_SUFFIXES else "srgb"
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise StackError(f"cannot read {path}: {oiio.geterror() or 'not an image OpenImageIO knows'}")
    try:
        spec = inp.spec()
        # sRGB 8- or 16-bit (a camera's JPEG): its own integers through a table of srgb_to_linear, the very values
        # of decoding to float first (OpenImageIO scales by the float 1/255), at 0.31 s for 24 MP against 0.81.
        native = str(spec.format) if encoding == "srgb" and str(spec.format) in _SRGB_TABLE_BITS else "float"
        arr = inp.read_image(0, 0, 0, min(spec.nchannels, 3), native)
    finally:
        inp.close()
    if arr is None:
        raise StackError(f"cannot decode {path}: {oiio.geterror()}")
    arr = _srgb_table(native)[arr] if native != "float" else np.asarray(arr, dtype=np.float32)
    if arr.ndim == 2:
        arr = arr[..., None]
    if arr.shape[2] == 1:
        arr = np.repeat(arr, 3, axis=2)
    return srgb_to_linear(arr) if encoding == "srgb" and native == "float" else arr


_SRGB_TABLE_BITS = {"uint8": 8, "uint16": 16}


@functools.cache
def _srgb_table(fmt: str) -> np.ndarray:
    """srgb_to_linear of every value of an integer type, as OpenImageIO converts them to float (times the float
    reciprocal of the largest)."""
    top = (1 << _SRGB_TABLE_BITS[fmt]) - 1
    return srgb_to_linear(np.arange(top + 1, dtype=np.float32) * np.float32(1.0 / top))


# Where read_image_bytes puts a file for its decoder: memory where the machine has it
_SCRATCH = "/dev/shm" if os.access("/dev/shm", os.W_OK) else None


def read_image_bytes(data: bytes, suffix: str, encoding: str = "auto") -> np.ndarray:
    """read_image of a file held in memory (as downloaded from a camera), `suffix` its type (".jpg", ".tif",
    ".nef", ...): decoded from a scratch copy in memory (/dev/shm), since OpenImageIO's Python binding reads files
    only."""
    with tempfile.NamedTemporaryFile(dir=_SCRATCH, prefix="dome-", suffix=suffix.lower()) as f:
        f.write(data)
        f.flush()
        return read_image(Path(f.name), encoding)


def read_raw(path: Path) -> np.ndarray:
    """A camera raw file as float32 (H, W, 3) linear RGB (sRGB primaries), by LibRaw through rawpy: demosaiced,
    the camera's white balance, no brightening, no tone curve, scaled so that the sensor's white level is 1 (the
    same scale in every frame: photometry compares frames), in the sensor's orientation (no EXIF rotation: every
    frame of a dome stays in pixel register however the camera was tagged)."""
    import rawpy

    try:
        with rawpy.imread(str(path)) as raw:
            rgb = raw.postprocess(gamma=(1, 1), no_auto_bright=True, output_bps=16, use_camera_wb=True,
                                  output_color=rawpy.ColorSpace.sRGB, user_flip=0, user_sat=int(raw.white_level))
    except (rawpy.LibRawError, OSError, ValueError) as exc:
        raise StackError(f"cannot decode the raw file {path}: {exc}") from None
    return rgb.astype(np.float32) / np.float32(65535)


def write_image(path: Path, arr: np.ndarray, dtype: str = "uint16", attributes: dict | None = None,
                durable: bool = True):
    """Write float (H, W, C) data atomically (atomic.replacing). dtype: "uint16" (TIFF/PNG, values in [0, 1]
    scaled to 65535), "uint8" (JPEG: give sRGB-encoded values) or "float"/"half" (EXR). durable=False: no fsync,
    for a scratch file read back at once."""
    path = Path(path)
    arr = np.ascontiguousarray(arr, dtype=np.float32)
    if arr.ndim == 2:
        arr = arr[..., None]
    h, w, c = arr.shape
    fmt = {"uint16": oiio.UINT16, "uint8": oiio.UINT8, "float": oiio.FLOAT, "half": oiio.HALF}[dtype]
    spec = oiio.ImageSpec(w, h, c, fmt)
    for k, v in (attributes or {}).items():
        spec.attribute(k, v)
    with replacing(path, durable) as tmp:
        out = oiio.ImageOutput.create(str(tmp))
        if out is None or not out.open(str(tmp), spec):
            raise StackError(f"cannot write {path}: {oiio.geterror()}")
        ok = out.write_image(arr)   # (to integers OpenImageIO clamps to [0, 1], NaN to 0: no copy clipped first)
        ok = out.close() and ok
        if not ok:
            _raise_if_disk_full(path, arr.nbytes)
            raise StackError(f"cannot write {path}: {oiio.geterror() or 'the write failed'}")


def _raise_if_disk_full(path: Path, needed: int):
    """OpenImageIO reports a failed write without the reason; a full disk is the usual one, and the caller (and
    the operator) should see it as such: OSError ENOSPC, "No space left on device"."""
    import errno
    import shutil

    try:
        free = shutil.disk_usage(path.parent).free
    except OSError:
        return
    if free < max(needed, 1 << 20):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


# ---------------------------------------------------------------------------------------------- stacks
def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    n = np.linalg.norm(v)
    if not np.isfinite(n) or n == 0:
        raise StackError(f"light vector {v.tolist()} has no direction")
    return v / n


def read_lp(folder: Path) -> Stack:
    """An RTIBuilder/relight folder: one `.lp` file (count, then `filename x y z` per image, unit directions)."""
    folder = Path(folder)
    lps = sorted(folder.glob("*.lp"))
    if not lps:
        raise StackError(f"{folder}: no .lp file")
    lines = [ln.split() for ln in lps[0].read_text().splitlines() if ln.strip()]
    try:
        count = int(lines[0][0])
    except (IndexError, ValueError):
        raise StackError(f"{lps[0]}: the first line must be the number of images") from None
    rows = lines[1:]
    warnings = []
    if len(rows) < count:
        raise StackError(f"{lps[0]}: says {count} images but lists {len(rows)}")
    if len(rows) > count:
        # RTIBuilder and relight read exactly `count` entries; so do we, and say so.
        warnings.append(f"{lps[0].name}: says {count} images but lists {len(rows)}; the first {count} are used")
        rows = rows[:count]
    lamps, images = [], []
    for i, row in enumerate(rows):
        if len(row) < 4:
            raise StackError(f"{lps[0]} line {i + 2}: expected `filename x y z`")
        name = Path(row[0]).name
        if not (folder / name).exists():
            raise StackError(f"{lps[0]} line {i + 2}: {name} is missing")
        lamps.append(Lamp(index=i, direction=_unit([float(x) for x in row[1:4]])))
        images.append(StackImage(lamp=i, file=name))
    suffix = Path(images[0].file).suffix.lower()
    return Stack(root=folder, name=folder.name, lamps=lamps, images=images,
                 encoding="linear" if suffix in LINEAR_SUFFIXES else "srgb", source="lp", warnings=warnings)


SATURATED = 0.98        # a stored value at or above this is clipped (fit.params.saturation): kept as it is


def subtract_ambient(img: np.ndarray, ambient: np.ndarray, saturated: float = SATURATED) -> np.ndarray:
    """img (H, W, 3) less the room's light `ambient` (same shape), except in channel values at full scale: a clipped
    sample stays clipped, so the fit still leaves it out."""
    return np.where(img >= saturated, img, img - ambient).astype(np.float32)


def read_manifest(folder: Path) -> Stack:
    folder = Path(folder)
    try:
        m = json.loads((folder / MANIFEST).read_text())
    except json.JSONDecodeError as exc:
        raise StackError(f"{folder / MANIFEST}: not valid JSON ({exc})") from None
    if m.get("schema") != SCHEMA:
        raise StackError(f"{folder / MANIFEST}: schema {m.get('schema')!r}, this software reads {SCHEMA!r}")
    lamps = []
    for entry in m["lamps"]:
        pos = entry.get("position_mm")
        direction = entry.get("direction") or pos
        if direction is None:
            raise StackError(f"{folder / MANIFEST}: lamp {entry.get('index')} has neither position_mm nor direction")
        gain = entry.get("gain")
        if gain is not None and (len(gain) != 3 or not all(float(g) > 0 for g in gain)):
            raise StackError(f"{folder / MANIFEST}: lamp {entry.get('index')} gain {gain}: three positive numbers")
        beam = entry.get("beam")
        if beam is not None and (not isinstance(beam, list) or not beam or not all(
                isinstance(row, list) and len(row) == len(beam[0]) for row in beam)):
            raise StackError(f"{folder / MANIFEST}: lamp {entry.get('index')} beam: rows of equal length")
        lamps.append(Lamp(index=int(entry["index"]), direction=_unit(direction),
                          position_mm=None if pos is None else np.asarray(pos, dtype=np.float64),
                          gain=None if gain is None else tuple(float(g) for g in gain), beam=beam))
    ambient = [StackImage(lamp=-1, file=e["file"], sha256=e.get("sha256")) for e in m.get("ambient", [])]
    images = [StackImage(lamp=int(e["lamp"]), file=e["file"], sha256=e.get("sha256"),
                         exposure=float(e.get("exposure", 1.0)),
                         ambient_weights=tuple(e["ambient_weights"]) if e.get("ambient_weights") else None)
              for e in m["images"]]
    for im in images + ambient:
        if not (folder / im.file).exists():
            raise StackError(f"{folder / MANIFEST}: image {im.file} is missing")
    for im in images:
        if im.ambient_weights and len(im.ambient_weights) != len(ambient):
            raise StackError(f"{folder / MANIFEST}: image {im.file} has {len(im.ambient_weights)} ambient weights "
                             f"for {len(ambient)} ambient frames")
    return Stack(root=folder, name=m.get("name", folder.name), lamps=lamps, images=images,
                 encoding=m.get("encoding", "linear"), camera=m.get("camera"), truth=m.get("truth", {}),
                 ambient=ambient)


def open_stack(path: str | Path) -> Stack:
    """A stack folder (stack.json), an .lp folder or a DiLiGenT benchmark object's folder (filenames.txt)."""
    path = Path(path)
    if not path.is_dir():
        raise StackError(f"{path} is not a folder")
    if (path / MANIFEST).exists():
        return read_manifest(path)
    if diligent.is_diligent(path):
        return read_diligent(path)
    return read_lp(path)


def read_diligent(folder: Path) -> Stack:
    """A DiLiGenT object folder (dome.diligent): lamps 0..N-1 in image order, far, their light intensities as
    gains; linear images; its mask as the fit's default; truth: its normals and mask when present."""
    try:
        lay = diligent.read_layout(folder)
    except diligent.LayoutError as exc:
        raise StackError(str(exc)) from None
    lamps = [Lamp(index=i, direction=lay.directions[i], gain=tuple(float(g) for g in lay.intensities[i]))
             for i in range(len(lay.files))]
    truth = {k: v for k, v in (("mask", lay.mask), ("normals", lay.normals)) if v}
    return Stack(root=Path(folder), name=Path(folder).name, lamps=lamps,
                 images=[StackImage(lamp=i, file=f) for i, f in enumerate(lay.files)], encoding="linear",
                 truth=truth, source="diligent", mask=lay.mask)


def write_manifest(root: Path, name: str, lamps: list[Lamp], images: list[StackImage], *, encoding="linear",
                   camera: dict | None = None, truth: dict | None = None, extra: dict | None = None,
                   ambient: list[StackImage] = ()) -> Path:
    """Write stack.json atomically, computing missing checksums. ambient: frames of the room's light, which the
    images' ambient_weights refer to."""
    root = Path(root)
    for im in list(images) + list(ambient):
        if im.sha256 is None:
            im.sha256 = sha256_file(root / im.file)
    m = {"schema": SCHEMA, "name": name,
         "frame": "dome: origin at the baseplate centre, z up toward the camera, x image right, y image top; mm",
         "encoding": encoding, "camera": camera,
         "lamps": [{"index": lp.index, "direction": [round(float(x), 9) for x in lp.direction],
                    **({"position_mm": [round(float(x), 6) for x in lp.position_mm]}
                       if lp.position_mm is not None else {}),
                    **({"gain": [round(float(g), 6) for g in lp.gain]} if lp.gain is not None else {}),
                    **({"beam": lp.beam} if lp.beam is not None else {})}
                   for lp in lamps],
         "images": [{"lamp": im.lamp, "file": im.file, "sha256": im.sha256,
                     **({"exposure": im.exposure} if im.exposure != 1.0 else {}),
                     **({"ambient_weights": [round(float(w), 6) for w in im.ambient_weights]}
                        if im.ambient_weights else {})} for im in images],
         "truth": truth or {}}
    if ambient:
        m["ambient"] = [{"file": a.file, "sha256": a.sha256} for a in ambient]
    if extra:
        m.update(extra)
    path = root / MANIFEST
    atomic_write_json(path, m)
    return path
