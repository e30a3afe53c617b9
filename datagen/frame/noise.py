"""Silhouette noise: make rendered masks look like background-subtraction output.

Real silhouettes have ragged boundaries, are a little too fat or too thin, miss patches where the person
matches the background (holes) and pick up shadows / clutter next to the body (blobs). Each effect is
one field of :class:`NoiseConfig`, all off by default so ``apply_noise(mask, NoiseConfig(), rng)`` is the
identity. Randomness comes only from the ``rng`` argument, so a task seed reproduces the same masks.
Effects apply in a fixed order: erosion/dilation, boundary jitter, holes, blobs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage


@dataclass(frozen=True)
class NoiseConfig:
    """Silhouette noise parameters (pixels unless stated). Zero disables an effect.

    dilation_radius / erosion_radius: morphological grow / shrink by a disk of this radius (int px);
        if both are set only the net radius (dilation - erosion) is applied.
    jitter_px: standard deviation (px) of a smooth random displacement of the boundary.
    jitter_scale_px: correlation length (px) of that displacement (Gaussian smoothing sigma).
    holes: expected number of holes per mask (Poisson); hole_radius_px: (min, max) disk radius.
    blobs: expected number of blobs per mask (Poisson), centred on random boundary pixels;
        blob_radius_px: (min, max) disk radius.
    """

    dilation_radius: int = 0
    erosion_radius: int = 0
    jitter_px: float = 0.0
    jitter_scale_px: float = 4.0
    holes: float = 0.0
    hole_radius_px: tuple[float, float] = (1.0, 4.0)
    blobs: float = 0.0
    blob_radius_px: tuple[float, float] = (2.0, 6.0)

    def __post_init__(self):
        for name in ("dilation_radius", "erosion_radius", "jitter_px", "holes", "blobs"):
            if getattr(self, name) < 0:
                raise ValueError(f"NoiseConfig: field {name!r} must be >= 0, got {getattr(self, name)}")
        if self.jitter_scale_px <= 0:
            raise ValueError(f"NoiseConfig: field 'jitter_scale_px' must be > 0, got {self.jitter_scale_px}")
        for name in ("hole_radius_px", "blob_radius_px"):
            lo, hi = getattr(self, name)
            if not 0 < lo <= hi:
                raise ValueError(f"NoiseConfig: field {name!r} must be (min, max) with 0 < min <= max, "
                                 f"got {(lo, hi)}")

    @property
    def enabled(self) -> bool:
        return bool(self.dilation_radius or self.erosion_radius or self.jitter_px or self.holes or self.blobs)


def _disk(radius: int) -> np.ndarray:
    r = int(radius)
    y, x = np.mgrid[-r:r + 1, -r:r + 1]
    return x * x + y * y <= r * r + r  # "+ r" rounds the disk so radius 1 is a plus, not a point


def _paint_disks(shape, centres: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """(H, W) bool union of disks with centres (N, 2) as (row, col) and radii (N,) px."""
    out = np.zeros(shape, dtype=bool)
    for (r0, c0), rad in zip(centres, radii, strict=True):
        R = int(np.ceil(rad))
        r_lo, r_hi = max(int(r0) - R, 0), min(int(r0) + R + 1, shape[0])
        c_lo, c_hi = max(int(c0) - R, 0), min(int(c0) + R + 1, shape[1])
        if r_lo >= r_hi or c_lo >= c_hi:
            continue
        yy, xx = np.mgrid[r_lo:r_hi, c_lo:c_hi]
        out[r_lo:r_hi, c_lo:c_hi] |= (yy - r0) ** 2 + (xx - c0) ** 2 <= rad * rad
    return out


def _gaussian_weights(sigma: float) -> np.ndarray:
    """scipy's own kernel for ``gaussian_filter(..., sigma)`` (truncate 4): a unit impulse smoothed by it,
    which is exact (every other term of each sum is a zero)."""
    r = int(4.0 * float(sigma) + 0.5)
    impulse = np.zeros(4 * r + 3)
    impulse[2 * r + 1] = 1.0
    return ndimage.gaussian_filter1d(impulse, sigma, mode="constant")[r + 1:3 * r + 2][::-1].copy()


#: scratch images of the last (image size, kernel radius) filtered: the noise, the row pass, its transpose,
#: the column pass (transposed), the field and the two mirror-extended copies. Fresh arrays of this size
#: cost more in page faults than the filter itself (0.6 of 1.3 ms at 320 x 240).
_SCRATCH: list = [None, None]


def _scratch(shape, r: int) -> list:
    if _SCRATCH[0] != (shape, r):
        (h, w), t = shape, shape[::-1]
        _SCRATCH[:] = [(shape, r), [np.empty(shape), np.empty(shape), np.empty(t), np.empty(t), np.empty(shape),
                                    np.empty((h + 2 * r, w)), np.empty((w + 2 * r, h))]]
    return _SCRATCH[1]


def _compiled_kernel(shape, sigma: float):
    """scipy's kernel for ``sigma`` when the compiled filter can take it on this image size, else None."""
    w = _gaussian_weights(sigma)
    return w if len(w) // 2 < min(shape) and np.array_equal(w, w[::-1]) else None


def _filter_into(x: np.ndarray, w: np.ndarray, scratch: list) -> np.ndarray:
    """The compiled Gaussian of x (H, W) into ``scratch``'s field image (axis 0, then axis 1 as axis 0 of
    the transposed rows), which it returns."""
    from datagen.frame._noise_kernels import correlate_axis0

    _, rows, cols, out, field, ext0, ext1 = scratch
    correlate_axis0(x, w, ext0, rows)
    cols[...] = rows.T
    correlate_axis0(cols, w, ext1, out)
    field[...] = out.T  # C order: field.std() sums in memory order, as on scipy's output
    return field


def _smooth(x: np.ndarray, sigma: float) -> np.ndarray:
    """``ndimage.gaussian_filter(x, sigma, mode="reflect")`` of a (H, W) float64 image, bit for bit."""
    w = _compiled_kernel(x.shape, sigma)
    if w is None:
        return ndimage.gaussian_filter(x, sigma, mode="reflect")
    return _filter_into(np.ascontiguousarray(x, dtype=np.float64), w, _scratch(x.shape, len(w) // 2)).copy()


def _jitter_field(rng: np.random.Generator, shape, sigma: float, reference: bool = False) -> np.ndarray:
    """``ndimage.gaussian_filter(rng.standard_normal(shape), sigma, mode="reflect")``: the same draws and
    the same numbers, compiled into this module's scratch images (valid until the next call) unless
    ``reference`` or the kernel does not fit the image."""
    w = None if reference else _compiled_kernel(shape, sigma)
    if w is None:
        return ndimage.gaussian_filter(rng.standard_normal(shape), sigma, mode="reflect")
    scratch = _scratch(tuple(shape), len(w) // 2)
    rng.standard_normal(out=scratch[0])
    return _filter_into(scratch[0], w, scratch)


def _jitter(m: np.ndarray, field: np.ndarray) -> np.ndarray:
    """sdf + field > 0 (sdf: signed distance to the boundary, > 0 inside), the distance transforms taken
    on the mask's bounding box grown by max|field| + 2 px only, which is exact: inside pixels' nearest
    background is within the box (clamping a point into a box containing p brings it closer to p and
    the box rim is background), and a pixel outside the box is farther than max|field| from the mask, so
    it stays background. sdf is >= 1 inside and <= -1 outside, so a zero field is the identity."""
    pad = int(np.ceil(np.abs(field).max())) + 2
    rows, cols = np.flatnonzero(m.any(axis=1)), np.flatnonzero(m.any(axis=0))
    r0, r1 = max(rows[0] - pad, 0), min(rows[-1] + pad + 1, m.shape[0])
    c0, c1 = max(cols[0] - pad, 0), min(cols[-1] + pad + 1, m.shape[1])
    sub = m[r0:r1, c0:c1]
    sdf = ndimage.distance_transform_edt(sub) - ndimage.distance_transform_edt(~sub)
    out = np.zeros_like(m)
    out[r0:r1, c0:c1] = sdf + field[r0:r1, c0:c1] > 0
    return out


def _jitter_reference(m: np.ndarray, field: np.ndarray) -> np.ndarray:
    """`_jitter` on the whole image (the definition; kept for the tests and the benchmark)."""
    return ndimage.distance_transform_edt(m) - ndimage.distance_transform_edt(~m) + field > 0


def _box(m: np.ndarray, pad: int = 0):
    """(r0, r1, c0, c1) bounding box of the True pixels grown by ``pad`` (clipped), or None if none."""
    rows, cols = np.flatnonzero(m.any(axis=1)), np.flatnonzero(m.any(axis=0))
    if not len(rows):
        return None
    return (max(rows[0] - pad, 0), min(rows[-1] + pad + 1, m.shape[0]),
            max(cols[0] - pad, 0), min(cols[-1] + pad + 1, m.shape[1]))


def _argwhere_boxed(m: np.ndarray) -> np.ndarray:
    """``np.argwhere(m)`` (same rows, same row-major order) scanning only the mask's bounding box."""
    b = _box(m)
    if b is None:
        return np.zeros((0, 2), dtype=np.intp)
    return np.argwhere(m[b[0]:b[1], b[2]:b[3]]) + [b[0], b[2]]


def _edge_pixels(m: np.ndarray) -> np.ndarray:
    """``np.argwhere(m & ~binary_erosion(m))`` on the bounding box grown by one pixel: erosion outside
    the image counts as background (border_value 0), as the one-pixel rim of background does here."""
    b = _box(m, pad=1)
    if b is None:
        return np.zeros((0, 2), dtype=np.intp)
    sub = m[b[0]:b[1], b[2]:b[3]]
    return np.argwhere(sub & ~ndimage.binary_erosion(sub)) + [b[0], b[2]]


def apply_noise(mask: np.ndarray, cfg: NoiseConfig, rng: np.random.Generator, reference: bool = False) -> np.ndarray:
    """Noisy copy of ``mask`` ((H, W) bool) under ``cfg``; the input is not modified. ``reference``: scipy's
    Gaussian filter, the jitter's distance transforms and the hole / blob pixel scans on the whole image
    (same result; the benchmark's and the tests' comparison path)."""
    m = np.array(mask, dtype=bool)  # a copy: the in-place steps below must not touch the input
    if m.ndim != 2:
        raise ValueError(f"apply_noise: mask must be (H, W), got {m.shape}")
    if not cfg.enabled or not m.any():
        return m.copy()
    net = int(cfg.dilation_radius) - int(cfg.erosion_radius)
    if net > 0:
        m = ndimage.binary_dilation(m, structure=_disk(net))
    elif net < 0:
        m = ndimage.binary_erosion(m, structure=_disk(-net), border_value=0)
    if cfg.jitter_px > 0:
        # Signed distance to the boundary (px, > 0 inside) plus a smooth random field, thresholded at 0:
        # the boundary moves by the field's value, locally coherent over ~jitter_scale_px.
        field = _jitter_field(rng, m.shape, cfg.jitter_scale_px, reference)
        std = field.std()
        if std > 0:
            field *= cfg.jitter_px / std
        m = _jitter_reference(m, field) if reference else _jitter(m, field)
    if cfg.holes > 0:
        n = rng.poisson(cfg.holes)
        inside = np.argwhere(m) if reference else _argwhere_boxed(m)
        if n and len(inside):
            centres = inside[rng.integers(0, len(inside), size=n)].astype(np.float64)
            radii = rng.uniform(*cfg.hole_radius_px, size=n)
            m &= ~_paint_disks(m.shape, centres, radii)
    if cfg.blobs > 0:
        n = rng.poisson(cfg.blobs)
        edge = np.argwhere(m & ~ndimage.binary_erosion(m)) if reference else _edge_pixels(m)
        if n and len(edge):
            centres = edge[rng.integers(0, len(edge), size=n)].astype(np.float64)
            radii = rng.uniform(*cfg.blob_radius_px, size=n)
            centres += rng.normal(scale=radii[:, None] * 0.5, size=(n, 2))
            m |= _paint_disks(m.shape, centres, radii)
    return m
