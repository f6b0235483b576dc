"""An independent analytic scan generator for tests.

Written apart from ``core/lab/synth.py`` on purpose: exact ray-primitive
intersections (infinite/finite cylinders, planes) and eq. (1) evaluated in
closed form, direct light only (plus, optionally, a known additive term that
stands for interreflection).  Tests of the estimators use it so that they do
not check the core against itself.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from reflectlab.core.model.scan import Scan, ScanMeta


@dataclass
class Cyl:
    base: tuple
    axis: tuple
    radius: float
    height: float
    Rd: tuple = (0.5, 0.5, 0.5)
    Rs: tuple = (0.8, 0.8, 0.8)
    n: float = 100.0


@dataclass
class Plane:
    center: tuple
    normal: tuple
    half_size: float          # square half-extent, mm
    Rd: tuple = (1.0, 1.0, 1.0)
    Rs: tuple = (0.0, 0.0, 0.0)
    n: float = 30.0


@dataclass
class Lab:
    eye: tuple = (0.0, 0.0, 20.0)
    look_at: tuple = (0.0, 0.0, -600.0)
    width: int = 160
    height: int = 120
    fov_y_deg: float = 20.0
    light: tuple = (-131.8, -41.4, -112.8)
    kq: tuple = (4e-7, 6e-7, 7e-7)
    kl: tuple = (1.8e-3, 1.9e-3, 2.1e-3)
    kc: tuple = (2.3, 1.8, 1.8)
    exposure: float = 1.0
    range_noise_mm: float = 0.0
    intensity_noise: float = 0.0
    bits: int = 8
    seed: int = 0
    objects: list = field(default_factory=list)
    up: tuple = (0.0, 1.0, 0.0)        # camera "up" hint (any direction not along the view)
    encoding: str = "linear"           # how codes store intensity: linear | srgb | gamma:G

    def L(self, r):
        r = np.asarray(r, float)[..., None]
        return 1.0 / (np.asarray(self.kq) * r * r + np.asarray(self.kl) * r + np.asarray(self.kc))


def white_cylinder_lab(width: int, height: int, seed: int) -> Lab:
    """The paper's white cylinder alone, upright 600 mm in front of the digitizer, with sensor and range noise.

    The scene of the fit's speed benchmark (benchmarks/bench_fit.py) and of the GUI tests that need a large
    region to fit (tests/gui/test_close_mid_fit.py, test_scan_geometry_gui.py).
    """
    return Lab(width=width, height=height, fov_y_deg=20.0,
               objects=[Cyl((0, -110, -600), (0, 1, 0), 80, 220, Rd=(0.81, 0.84, 0.88),
                            Rs=(0.084, 0.192, 0.112), n=103)],
               exposure=2.5, range_noise_mm=0.05, intensity_noise=0.002, seed=seed)


def _norm(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def camera_rays(lab: Lab):
    eye = np.asarray(lab.eye, float)
    fwd = _norm(np.asarray(lab.look_at, float) - eye)
    up0 = _norm(np.asarray(lab.up, float))
    right = _norm(np.cross(fwd, up0))
    up = np.cross(right, fwd)
    f = 0.5 * lab.height / np.tan(np.radians(lab.fov_y_deg) / 2)
    u = np.arange(lab.width) + 0.5 - lab.width / 2
    v = np.arange(lab.height) + 0.5 - lab.height / 2
    uu, vv = np.meshgrid(u, v)
    d = fwd * f + right * uu[..., None] - up * vv[..., None]
    return eye, _norm(d)


def _hit_cylinder(eye, d, c: Cyl):
    a = _norm(np.asarray(c.axis, float))
    b = np.asarray(c.base, float)
    oc = eye - b
    dp = d - (d @ a)[..., None] * a
    op = oc - (oc @ a)[..., None] * a
    A = (dp * dp).sum(-1)
    B = 2 * (dp * op).sum(-1)
    C = (op * op).sum(-1) - c.radius ** 2
    disc = B * B - 4 * A * C
    t = np.where(disc >= 0, (-B - np.sqrt(np.maximum(disc, 0))) / (2 * A), np.inf)
    x = eye + t[..., None] * d
    s = (x - b) @ a
    t = np.where((t > 0) & (s >= 0) & (s <= c.height), t, np.inf)
    radial = (x - b) - s[..., None] * a
    return t, _norm(radial)


def _hit_plane(eye, d, p: Plane):
    nrm = _norm(np.asarray(p.normal, float))
    ctr = np.asarray(p.center, float)
    denom = d @ nrm
    with np.errstate(divide="ignore", invalid="ignore"):
        t = ((ctr - eye) @ nrm) / denom
        t = np.where(np.abs(denom) > 1e-12, t, np.inf)
    x = eye + t[..., None] * d
    e1 = _norm(np.cross(nrm, [0.0, 1.0, 0.0] if abs(nrm[1]) < 0.9 else [1.0, 0.0, 0.0]))
    e2 = np.cross(nrm, e1)
    q = x - ctr
    inside = (np.abs(q @ e1) <= p.half_size) & (np.abs(q @ e2) <= p.half_size)
    t = np.where((t > 0) & inside, t, np.inf)
    facing = np.where((d @ nrm)[..., None] < 0, nrm, -nrm)
    n = np.broadcast_to(facing, x.shape)
    return t, n


def encode(linear, encoding: str = "linear"):
    """Linear intensity 0..1 -> normalised code value 0..1 (written here, not taken from the core)."""
    x = np.clip(np.asarray(linear, float), 0.0, 1.0)
    if encoding == "linear":
        return x
    if encoding == "srgb":
        return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
    if encoding.startswith("gamma:"):
        return np.power(x, 1.0 / float(encoding.split(":", 1)[1]))
    raise ValueError(encoding)


def rigid(R, t):
    """x -> R x + t, for moving a whole lab (points, eye, light) into another digitizer frame."""
    R = np.asarray(R, float)
    t = np.asarray(t, float)
    return lambda x: np.asarray(x, float) @ R.T + t


def rotation(axis, angle_deg):
    """Rotation matrix about ``axis`` by ``angle_deg`` (Rodrigues)."""
    k = _norm(np.asarray(axis, float))
    a = np.radians(angle_deg)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K


@np.errstate(invalid="ignore", divide="ignore")
def render(lab: Lab, extra=None):
    """Return (scan, labels, normals, linear_intensity) of ``lab``.

    ``extra``: optional callable(points, normals, labels) -> (H, W, 3) linear
    intensity added to the direct light (a stand-in for interreflection).
    Shadows are cast between the lab's objects.
    """
    eye, d = camera_rays(lab)
    H, W = lab.height, lab.width
    best = np.full((H, W), np.inf)
    labels = np.zeros((H, W), int)
    normals = np.zeros((H, W, 3))
    for i, obj in enumerate(lab.objects):
        t, n = (_hit_cylinder if isinstance(obj, Cyl) else _hit_plane)(eye, d, obj)
        closer = t < best
        best[closer] = t[closer]
        labels[closer] = i + 1
        normals[closer] = n[closer]
    hit = np.isfinite(best)
    x = eye + np.where(hit, best, 0)[..., None] * d
    P = np.asarray(lab.light, float)
    to_l = P - x
    r = np.linalg.norm(to_l, axis=-1)
    l = to_l / r[..., None]
    v = _norm(eye - x)
    h = _norm(l + v)
    ca = (normals * l).sum(-1)
    cb = (normals * h).sum(-1)
    # shadows: segment from x to P against every object
    lit = hit & (ca > 0)
    origin = x + normals * 1e-3
    for obj in lab.objects:
        t, _ = (_hit_cylinder if isinstance(obj, Cyl) else _hit_plane)(origin, l, obj)
        lit &= ~(t < r)
    img = np.zeros((H, W, 3))
    for i, obj in enumerate(lab.objects):
        m = (labels == i + 1) & lit
        lobe = np.clip(cb[m], 0, 1) ** obj.n
        img[m] = lab.L(r[m]) * (np.asarray(obj.Rd) * ca[m][:, None] + np.asarray(obj.Rs) * lobe[:, None])
    if extra is not None:
        img = img + np.where(hit[..., None], extra(x, normals, labels), 0.0)
    rng = np.random.default_rng(lab.seed)
    meas = img * lab.exposure
    if lab.intensity_noise:
        meas = meas + rng.normal(0, lab.intensity_noise, meas.shape)
    max_code = 255 if lab.bits == 8 else 65535
    codes = np.clip(np.rint(encode(np.clip(meas, 0, 1), lab.encoding) * max_code), 0,
                    max_code).astype(np.uint8 if lab.bits == 8 else np.uint16)
    pts = x.copy()
    if lab.range_noise_mm:
        pts = pts + rng.normal(0, lab.range_noise_mm, (H, W))[..., None] * d
    pts[~hit] = np.nan
    scan = Scan(pts.astype(np.float32), codes, np.asarray(lab.eye, float),
                ScanMeta(device="analytic-test", saturation_level=max_code, exposure=lab.exposure,
                         encoding=lab.encoding))
    return scan, labels, normals, img
