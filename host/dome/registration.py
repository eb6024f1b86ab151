"""Sub-pixel camera-motion estimates between frames lit by different lamps: the coarse gradient phase correlation,
and a refinement against a reference whose lighting is predicted from the frames already verified; and between two
shots under the same lamp (check shots), where the lighting drops out altogether.

Plain functions over arrays. Images are float32 linear RGB (H, W, 3) or monochrome (H, W); light directions are
unit 3-vectors in the dome frame. Shifts are returned as (dx, dy) in pixels, x toward image right, y toward image
top: how far the moving frame's content is displaced from the reference's.

Why a predicted reference: between two lamps the shading of a relief changes, and any registration of one frame
directly onto another reads part of that change as motion (docs/verification.md has the figures). Locally the log-image is close to linear in the light direction, so the
frames of the verified lamps around the new lamp predict its image, and what is left between the prediction and the
frame is mostly the camera's motion. The refinement is Lucas-Kanade (Gauss-Newton on the warp) with a free gain and
offset and the model's two direction-derivative images as free terms (they absorb a lamp slightly off its nominal
place), with Cauchy weights that set aside highlights and cast-shadow edges the model cannot predict.
"""
from __future__ import annotations

import functools

import numpy as np
from scipy import ndimage
from scipy import fft as sp_fft
from skimage.filters import window

LOG_FLOOR = 0.01  # added before the log: keeps shadows (and the sensor's noise floor) from dominating


def channel_mean(img: np.ndarray) -> np.ndarray:
    """(H, W) float64 mean of an (H, W, C) image's channels: the value of img.mean(axis=-1) in float64, summed
    plane by plane (numpy reduces a 3-long inner axis slowly: 2 ms for 320x240, against 0.3 ms)."""
    img = np.asarray(img)
    out = img[..., 0].astype(np.float64)
    for c in range(1, img.shape[-1]):
        out += img[..., c]
    out /= img.shape[-1]
    return out


def binned_mono(img: np.ndarray, size: int | None = None) -> tuple[np.ndarray, int]:
    """(monochrome image (H', W') float64, binning factor): the channel mean, box-binned to at most `size` wide."""
    img = np.asarray(img)
    if not size or img.shape[1] <= size:
        return (channel_mean(img) if img.ndim == 3 else img.astype(np.float64)), 1
    f = int(np.ceil(img.shape[1] / size))
    h, w = img.shape[0] // f * f, img.shape[1] // f * f
    planes = img[:h, :w].reshape(h // f, f, w, -1)
    # The f rows of each bin added in float32 (float64 for a float64 image; a few ULP), then each bin's f columns and
    # the channels at once in float64: a 24 MP float32 frame takes 0.03 s, against 0.23 s for a float64 copy of it
    # reduced over the axes.
    rows = planes[:, 0].astype(np.float64 if img.dtype == np.float64 else np.float32)   # (integers would wrap)
    for k in range(1, f):
        rows += planes[:, k]
    per_bin = rows.shape[-1] * f * f
    return rows.reshape(h // f, w // f, -1).sum(axis=2, dtype=np.float64) / per_bin, f


def log_of(mono: np.ndarray) -> np.ndarray:
    """log(x + LOG_FLOOR) of a linear image, negatives taken as 0."""
    return np.log(np.clip(mono, 0, None) + LOG_FLOOR)


def gradient_of_log(log_img: np.ndarray) -> np.ndarray:
    """(H, W) gradient magnitude of a log image, normalised to mean 1."""
    gy, gx = np.gradient(log_img)
    g = np.sqrt(gx * gx + gy * gy)  # (not np.hypot, which guards against overflow: 4x as long, 1.2 ms for 320x240)
    g /= max(float(g.mean()), 1e-12)
    return g


def _cubic_bspline(t: np.ndarray) -> np.ndarray:
    """The cubic B-spline kernel at offsets t (pixels)."""
    t = np.abs(t)
    return np.where(t < 1, 2 / 3 - t ** 2 + t ** 3 / 2, np.where(t < 2, (2 - t) ** 3 / 6, 0.0))


class CubicShifter:
    """An (H, W) image displaced by sub-pixel amounts with cubic-spline interpolation, as
    ndimage.shift(image, d, order=3, mode="nearest") does, for many shifts of the same image: the spline
    coefficients are computed once, and a translation is then two 1-D four-tap filters (one per axis: its weights
    are the same for every pixel). 3 ms against ndimage.shift's 15 ms for 320x240. The image is padded as
    ndimage.shift pads it before its spline filter (PAD pixels, edge values), so the two agree to rounding over the
    whole image for shifts of up to PAD - 2 pixels."""

    PAD = 12

    def __init__(self, image: np.ndarray):
        padded = np.pad(np.asarray(image, dtype=np.float64), self.PAD, mode="edge")
        self.coeffs = ndimage.spline_filter(padded, order=3, mode="mirror")

    def __call__(self, d) -> np.ndarray:
        """The image displaced by d = (rows down, columns right), as ndimage.shift's `shift`."""
        out = self.coeffs
        for axis, s in enumerate(d):      # (a whole-pixel shift too: the coefficients are not the image)
            # out[i] = image(i - s) = sum over k = -1..2 of coeffs[floor(i - s) + k] * B(i - s - floor(i - s) - k)
            base = np.floor(-s)
            weights = _cubic_bspline(-s - base - np.arange(-1, 3))
            offsets = base + np.arange(-1, 3)                     # of the four taps, relative to the output pixel
            half = int(np.abs(offsets).max())
            kernel = np.zeros(2 * half + 1)
            kernel[(offsets + half).astype(int)] = weights
            out = ndimage.correlate1d(out, kernel, axis=axis, mode="nearest")
        p = self.PAD
        return out[p:-p, p:-p]


@functools.lru_cache(maxsize=8)
def apodisation(name, shape: tuple[int, int]) -> np.ndarray:
    """skimage's window `name` (e.g. "hann") of `shape`, read-only: made once per shape (4 ms for 320x240, on every
    frame's registration before)."""
    win = window(name, shape)
    win.setflags(write=False)
    return win


def _full_spectrum(half: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """The (H, W) spectrum that the half spectrum (H, W // 2 + 1, rfft2's) of a real image stands for:
    F[-k] = conj(F[k])."""
    h, w = shape
    full = np.empty((h, w), dtype=half.dtype)
    full[:, :half.shape[1]] = half
    rest = w - half.shape[1]                      # the columns after those mirror columns rest .. 1
    if rest:
        full[:, half.shape[1]:] = np.conj(half[(-np.arange(h)) % h, 1:rest + 1][:, ::-1])
    return full


def phase_correlation(reference: np.ndarray, moving: np.ndarray, upsample: int = 100,
                      normalization: str | None = "phase") -> tuple[float, float]:
    """(rows, cols) shift that registers `moving` onto `reference` (two real (H, W) images), to 1/`upsample` px:
    the peak of their cross-correlation (of its phase only, with normalization "phase"), whole pixels by FFT, then
    sampled on finer grids around it by matrix DFTs (Guizar-Sicairos, Thurman & Fienup 2008).

    The same estimate as scikit-image's phase_cross_correlation (its sign convention, its grid), reached in
    stages: at 1/100 px it samples 150x150 points over 1.5 px at once, 8 ms for 320x240 beside every frame's
    capture; here 15x15 at 1/10 px, then 31x31 at 1/100 px around that peak (under 2 ms for both). The two agree
    wherever the correlation peak is single within a tenth of a pixel, as it is for images that register at all."""
    return half_cross_power_peak(sp_fft.rfft2(reference), sp_fft.rfft2(moving), reference.shape, upsample,
                                 normalization)


def half_cross_power_peak(reference: np.ndarray, moving: np.ndarray, shape: tuple[int, int], upsample: int = 100,
                          normalization: str | None = "phase") -> tuple[float, float]:
    """phase_correlation's reading from the half spectra (rfft2) of two real images of `shape`, for images
    compared many times, whose spectra are made once: a reading is then one inverse real FFT (the whole pixels)
    and the matrix DFTs, against three complex FFTs from the images."""
    product = reference * np.conj(moving)
    if normalization == "phase":
        magnitude = np.abs(product)
        product /= np.maximum(magnitude, 100 * np.finfo(product.real.dtype).eps, out=magnitude)
    elif normalization is not None:
        raise ValueError("normalization must be 'phase' or None")
    shape = tuple(shape)
    correlation = np.abs(sp_fft.irfft2(product, s=shape))
    peak = np.array(np.unravel_index(np.argmax(correlation), shape), dtype=np.float64)
    dims = np.array(shape)
    peak[peak > dims // 2] -= dims[peak > dims // 2]
    if upsample <= 1:
        return float(peak[0]), float(peak[1])
    product = _full_spectrum(product, shape)
    stages = [(10, 15), (upsample, 31)] if upsample > 10 and upsample % 10 == 0 else \
        [(upsample, int(np.ceil(1.5 * upsample)))]
    freq_rows, freq_cols = sp_fft.fftfreq(product.shape[0]), sp_fft.fftfreq(product.shape[1])
    for factor, size in stages:
        offsets = (np.arange(size) - size // 2) / factor
        rows = np.exp(2j * np.pi * np.outer(peak[0] + offsets, freq_rows))      # (size, H)
        cols = np.exp(2j * np.pi * np.outer(freq_cols, peak[1] + offsets))      # (W, size)
        best = np.unravel_index(np.argmax(np.abs(rows @ product @ cols)), (size, size))
        peak = peak + offsets[list(best)]
    return float(peak[0]), float(peak[1])


def shift_spectrum(gradient: np.ndarray) -> np.ndarray:
    """What estimate_shift compares a gradient image (H, W) by: its Hann-windowed half spectrum (shift_between),
    made once for an image compared with many."""
    return sp_fft.rfft2(gradient * apodisation("hann", gradient.shape))


def estimate_shift(reference: np.ndarray, moving: np.ndarray, upsample: int = 100) -> tuple[float, float]:
    """(dx, dy) in pixels that `moving` is displaced from `reference`, from two gradient images of the same shape
    (phase correlation upsampled to 1/`upsample` px). Robust to large shifts, but biased: shading moves it, and the
    phase normalisation pulls sub-pixel estimates toward whole pixels (0.3 px reads as about 0.22)."""
    return shift_between(shift_spectrum(reference), shift_spectrum(moving), reference.shape, upsample)


def shift_between(reference: np.ndarray, moving: np.ndarray, shape: tuple[int, int], upsample: int = 100
                  ) -> tuple[float, float]:
    """estimate_shift from the two gradient images' shift_spectrum, of images of `shape`."""
    rows, cols = half_cross_power_peak(reference, moving, shape, upsample)
    # phase_correlation gives the shift that registers moving onto reference: the displacement negated.
    return -cols, rows


def _tangent_axes(light: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors spanning the plane perpendicular to `light`."""
    a = np.array([1.0, 0.0, 0.0]) if abs(light[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(light, a)
    u /= np.linalg.norm(u)
    return u, np.cross(light, u)


def local_lighting_model(directions: np.ndarray, log_images: np.ndarray, light: np.ndarray
                         ) -> tuple[np.ndarray, list[np.ndarray], float]:
    """Predict the log image under `light` from frames under nearby lamps.

    directions: (M, 3) unit lamp directions, M >= 3; log_images: (M, H, W); light: (3,) unit.
    Fits, per pixel, log I = a + b_u (l - light)·u + b_v (l - light)·v over the M frames (u, v span the plane
    perpendicular to `light`; the design is the same for every pixel, so it is one pseudo-inverse).
    Returns (prediction a (H, W), [b_u, b_v] (H, W) each, extrapolation): extrapolation is the sum of the absolute
    weights the prediction gives the M frames — 1 when the lamp lies among its neighbours, larger the further the
    prediction reaches beyond them (its error grows with it)."""
    pinv = _lighting_model_pinv(directions, light)                 # (3, M)
    coeffs = np.tensordot(pinv, log_images, axes=1)                 # (3, H, W)
    return coeffs[0], [coeffs[1], coeffs[2]], float(np.abs(pinv[0]).sum())


def lighting_model_weights(directions: np.ndarray, light: np.ndarray) -> np.ndarray:
    """(M,) the weights local_lighting_model's prediction gives each of the M frames (they sum to 1): a camera
    motion p_j of each frame moves the prediction by about sum_j w_j p_j."""
    return _lighting_model_pinv(directions, light)[0]


def _lighting_model_pinv(directions: np.ndarray, light: np.ndarray) -> np.ndarray:
    u, v = _tangent_axes(light)
    rel = directions - light
    design = np.stack([np.ones(len(directions)), rel @ u, rel @ v], axis=1)
    return np.linalg.pinv(design)


def refine_shift(frame: np.ndarray, reference: np.ndarray, extra: list[np.ndarray] = (),
                 start: tuple[float, float] = (0.0, 0.0), *, iterations: int = 20, border: int = 4,
                 robust_scale: float = 3.0, tolerance_px: float = 1e-3, max_step_px: float = 0.5,
                 shifter: CubicShifter | None = None) -> tuple[float, float]:
    """(dx, dy) that `frame` is displaced from `reference` (both (H, W), the same units, e.g. log images), refined
    from `start` by Lucas-Kanade: frame(x) ≈ g·reference(x − d) + o + Σ c_k extra_k(x − d), solved for the shift d,
    gain g, offset o and the c_k by Gauss-Newton with Cauchy weights (scale `robust_scale` × the residuals' robust
    sigma), at most `max_step_px` per iteration, until a step is under `tolerance_px`. shifter: the reference's
    CubicShifter, when the caller keeps one (a reference compared with many frames)."""
    d = np.array([-start[1], start[0]], dtype=np.float64)           # (rows down, cols right)
    h, w = frame.shape
    b = border + int(np.ceil(np.abs(d).max())) + 2
    if h <= 2 * b + 4 or w <= 2 * b + 4:
        return float(start[0]), float(start[1])
    inner = (slice(b, h - b), slice(b, w - b))
    target = frame[inner].ravel()
    weights = np.ones_like(target)
    shifted = shifter or CubicShifter(reference)
    # The robust sigma from every k-th residual: a median of 16k samples or more is within a percent of the whole
    # one's (the weights hardly move), at a quarter of the cost for 320x240 (np.median partitions a copy).
    every = max(1, target.size // 16384)
    # The design matrix's rows (k, N), filled in place each iteration (a list of whole images stacked cost a
    # millisecond an iteration for 320x240): the warped reference, ones (the offset), its negated gradients, the
    # extra images warped.
    a = np.empty((4 + len(extra), target.size))
    a[1] = 1.0
    rows = a.reshape(len(a), h - 2 * b, w - 2 * b)
    aw = np.empty_like(a)
    for it in range(iterations):
        warped = shifted(d)
        gy, gx = np.gradient(warped)
        rows[0] = warped[inner]
        np.negative(gy[inner], out=rows[2])
        np.negative(gx[inner], out=rows[3])
        for k, x in enumerate(extra):
            rows[4 + k] = ndimage.shift(x, d, order=1, mode="nearest")[inner]
        np.multiply(a, weights, out=aw)
        try:
            sol = np.linalg.solve(aw @ a.T, aw @ target)
        except np.linalg.LinAlgError:
            break
        resid = target - sol @ a
        sigma = 1.4826 * float(np.median(np.abs(resid[::every]))) + 1e-12
        resid *= 1.0 / (robust_scale * sigma)
        resid *= resid
        resid += 1.0
        weights = np.reciprocal(resid, out=resid)
        if abs(sol[0]) < 1e-9:
            break
        step = np.clip(sol[2:4] / sol[0], -max_step_px, max_step_px)
        d += step
        if np.abs(step).max() < tolerance_px and it >= 1:
            break
    return float(d[1]), float(-d[0])


TEXTURE_SMOOTHING_PX = 1.0  # alignment_quality's standard error: on the reference smoothed by this much


class RepeatReference:
    """The frame check shots are compared with (a monochrome linear image (H, W), e.g. binned_mono's), with what
    every comparison needs of it made once: its log-gradient image (the coarse step), its spline coefficients (the
    refinement) and its gradients (the standard error). A session compares every check shot with the same frame."""

    def __init__(self, mono: np.ndarray):
        self.mono = np.asarray(mono, dtype=np.float64)
        self.log_gradient = gradient_of_log(log_of(self.mono))
        self.shifter = CubicShifter(self.mono)
        # (for the standard error, of the reference smoothed by a pixel: its own noise's gradients are no texture
        # to register on, and on a white card they alone read as a few thousandths of a pixel)
        self.gy, self.gx = np.gradient(ndimage.gaussian_filter(self.mono, TEXTURE_SMOOTHING_PX))

    @classmethod
    def of(cls, reference) -> "RepeatReference":
        return reference if isinstance(reference, cls) else cls(reference)


def repeat_shift(reference: np.ndarray | RepeatReference, frame: np.ndarray) -> tuple[float, float]:
    """(dx, dy) in pixels that `frame` is displaced from `reference`, two monochrome linear images (H, W) (e.g.
    binned_mono's) shot under the same lamp: with the lighting the same, nothing but the camera's motion (and noise) is
    left between them, so the coarse phase correlation refined by Lucas-Kanade reads it to about 0.01 px. The
    refinement works on linear intensity, where a motion of the scene is a
    shift of the image (on log images sharp edges read about 10 % short); gain and offset absorb a flash's
    energy varying from shot to shot; the coarse step is on log gradients, as between lamps."""
    # (the coarse reading to 1/10 px: it only starts the refinement)
    ref = RepeatReference.of(reference)
    coarse = estimate_shift(ref.log_gradient, gradient_of_log(log_of(frame)), upsample=10)
    dx, dy = refine_shift(frame, ref.mono, [], coarse, shifter=ref.shifter)
    if np.hypot(dx - coarse[0], dy - coarse[1]) > 1.0:  # diverged: keep the coarse reading
        return coarse
    return dx, dy


# A reading refined from no motion is taken as it is when it is under TRUSTED_SHIFT_PX and the two shots correlate
# this well once aligned by it. The same scene under the same lamp gives >= 0.992 (the real captures with fresh noise
# and JPEG coding), another lamp's picture <= 0.925. An alignment off the true one by a pixel correlates 0.94
# (item9), 0.73 (the synthetic relief), but 0.983 on item12 (a smooth face): the correlation alone does not tell
# a reading a pixel out. Within a pixel of no motion, Lucas-Kanade from zero reads the true shift on all three (and
# up to 3 px); a reading beyond it is checked against the coarse step's.
TRUSTED_CORRELATION = 0.98
TRUSTED_SHIFT_PX = 1.0


def register_repeat(reference: np.ndarray | RepeatReference, frame: np.ndarray
                    ) -> tuple[float, float, float, float, float]:
    """(dx, dy, correlation, standard error px, lighting change) of `frame` against `reference`, two monochrome
    linear images (H, W) shot under the same lamp (repeat_shift's reading, with alignment_quality's figures).

    First refined from no motion at all, a check shot's usual case: a reading under TRUSTED_SHIFT_PX by which the
    two correlate as two shots of the same scene do (TRUSTED_CORRELATION) is taken, without the coarse phase
    correlation (6-7 ms of a 16 ms comparison, 320x240). Otherwise the coarse step as well (repeat_shift), and of
    the two readings the one the images agree with better: a motion of pixels, which Lucas-Kanade from zero can
    miss, is still read."""
    ref = RepeatReference.of(reference)
    dx, dy = refine_shift(frame, ref.mono, [], (0.0, 0.0), shifter=ref.shifter)
    if np.isfinite(dx) and np.isfinite(dy) and max(abs(dx), abs(dy)) < CubicShifter.PAD - 2:
        quality = alignment_quality(ref, frame, dx, dy)
        if quality[0] >= TRUSTED_CORRELATION and np.hypot(dx, dy) < TRUSTED_SHIFT_PX:
            return (dx, dy, *quality)
    else:
        quality = (-np.inf, np.inf, np.inf)
    cdx, cdy = repeat_shift(ref, frame)
    coarse = alignment_quality(ref, frame, cdx, cdy)
    return (cdx, cdy, *coarse) if coarse[0] >= quality[0] else (dx, dy, *quality)


def alignment_quality(reference: np.ndarray | RepeatReference, frame: np.ndarray, dx: float, dy: float
                      ) -> tuple[float, float, float]:
    """(correlation, standard error in px, lighting change) of a repeat_shift reading (dx, dy) on the same two
    monochrome images; the lighting change (see lighting_change) once the two are aligned, so motion does not
    count.

    correlation: of the monochrome images once aligned (the reference moved by (dx, dy)): close to 1 for two shots
    of the same scene under the same lamp, lower for another lamp's image. standard error: of the shift, from the residual noise left after
    alignment (gain and offset fitted) and the reference's gradients once smoothed by TEXTURE_SMOOTHING_PX (the
    Cramér-Rao bound of a translation, its worse axis): large where the scene has too little texture to register
    (a white card; unsmoothed, the reference's noise in the gradients made it look better than it is)."""
    prepared = RepeatReference.of(reference)
    # The reference moved onto the frame (its spline coefficients are made once per session), rather than the
    # frame moved back (its own coefficients, on every check shot): the same comparison for 1.4 ms less.
    ref = prepared.shifter((-dy, dx))  # rows down, cols right
    b = 2 + int(np.ceil(max(abs(dx), abs(dy))))
    inner = (slice(b, -b), slice(b, -b))
    a, c = ref[inner].ravel(), np.asarray(frame, dtype=np.float64)[inner].ravel()
    change = lighting_change(block_means(ref[inner]), block_means(frame[inner]))
    if a.std() == 0 or c.std() == 0:
        return 0.0, float("inf"), change
    corr = float(np.corrcoef(a, c)[0, 1])
    ma, mc = a.mean(), c.mean()
    gain = float(((a - ma) @ (c - mc)) / ((a - ma) @ (a - ma)))  # least squares c = gain a + offset
    offset = mc - gain * ma
    resid = (c - (gain * a + offset))[::max(1, c.size // 16384)]  # (the robust sigma from 16k samples or more:
    sigma = 1.4826 * float(np.median(np.abs(resid - np.median(resid))))  # as refine_shift's, within a percent)
    gx, gy = gain * prepared.gx[inner].ravel(), gain * prepared.gy[inner].ravel()
    info = np.array([[gx @ gx, gx @ gy], [gx @ gy, gy @ gy]]) / max(sigma, 1e-12) ** 2
    smallest = float(np.linalg.eigvalsh(info)[0])
    return corr, (1.0 / np.sqrt(smallest) if smallest > 0 else float("inf")), change


def block_means(img: np.ndarray, blocks: int = 8) -> np.ndarray:
    """(blocks, blocks) means of the monochrome image over a regular grid (the remainder rows and columns dropped);
    empty when the image is smaller than the grid."""
    mono, _ = binned_mono(img)
    h, w = mono.shape
    fy, fx = h // blocks, w // blocks
    if fy < 1 or fx < 1:
        return np.empty((0, 0))
    return mono[:fy * blocks, :fx * blocks].reshape(blocks, fy, blocks, fx).mean(axis=(1, 3))


def lighting_change(reference: np.ndarray, frame: np.ndarray, floor: float = 0.01) -> float:
    """How differently two images are lit, from their block_means (two arrays of one shape): the spread (standard
    deviation) of the log ratio of the block means, over blocks where both exceed `floor` (linear) and a quarter of
    their image's median block. Large blocks average the noise away and ignore sub-pixel motion; a constant ratio
    (another flash energy) drops out. NaN with fewer than 16 usable blocks. (What two shots under one lamp and
    under neighbouring lamps measure: docs/verification.md.)"""
    a, b = reference, frame
    if a.shape != b.shape or a.size == 0:
        return float("nan")
    # Dark blocks (shadow, the plate's edge) are left out: there a little interpolation or clipping error is a
    # large ratio.
    ok = (a > max(floor, 0.25 * float(np.median(a)))) & (b > max(floor, 0.25 * float(np.median(b))))
    if ok.sum() < 16:
        return float("nan")
    return float(np.std(np.log(b[ok] / a[ok])))
