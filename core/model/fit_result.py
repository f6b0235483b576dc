"""A reflectance fit's settings and result: what the session, material files and reports hold.

The fit itself -- separation, detection, the estimators and the uncertainty budget -- is a
step of the method (:mod:`reflectlab.core.method.reflectance`,
:mod:`reflectlab.core.method.separation`); this module holds only what it is given and what
it returns, so that the model (the session, its files) needs nothing of the method:

* the pixel class codes of a fit's class map (:data:`CLASS_NAMES`),
* :class:`FitSettings` (``to_dict`` / ``from_dict``: the one reader of fit settings),
* :class:`PixelTable` and :class:`ReflectanceFit`,
* ``material.json`` with its class map (:func:`save_fit`, :func:`read_class_map`), the
  format described in :mod:`reflectlab.core.method.reflectance`.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Union

import numpy as np

from ..errors import FormatError
from ..io.imageio import write_png
from .material import Material
from .plausibility import plausibility
from .uncertainty import UncertaintyBudget

PathLike = Union[str, os.PathLike]

#: class codes of a fit's class map (uint8), and their names in documents
OUTSIDE, DIFFUSE, HIGHLIGHT, INTERREFLECTION, SATURATED, UNUSABLE = 0, 1, 2, 3, 4, 5
CLASS_NAMES = {OUTSIDE: "outside", DIFFUSE: "diffuse_only", HIGHLIGHT: "highlight",
               INTERREFLECTION: "interreflection", SATURATED: "saturated", UNUSABLE: "unusable"}

ESTIMATORS = ("default", "paper")
#: Saturated-pixel treatments of :class:`FitSettings` ``saturated``.
SATURATED_TREATMENTS = ("censored", "drop")


@dataclass
class FitSettings:
    """Settings of a reflectance fit (all recorded in the result).

    Attributes
    ----------
    beta_threshold_deg : float, beta_t of the separation (0 < beta_t < 90).
    estimator : "default" or "paper".
    interreflection_detection : bool
    tolerance_sigma : float, k of the k-sigma detection rule.
    scales_px : window radii of the spatial detection test.
    min_cos_alpha, min_cos_view : grazing limits (pixels beyond are unusable).
    min_diffuse, min_highlight : fewest pixels the fit accepts.
    highlight : bool, fit n and Rs from the highlight (default).  False takes the
        region as matte (Rs = 0, n = 1 recorded, n_sigma NaN): every usable pixel
        is diffuse-only whatever its beta, for regions that show no highlight.
    min_relative_excess : the spatial detection test's model tolerance (0.5 %, see
        :func:`~reflectlab.core.method.separation.detect_interreflection`).
    saturated : how the default estimator's highlight fit treats saturated highlight
        pixels: ``"censored"`` (default: each clipped channel says only "the truth is at
        least the clip level", a Tobit term of :func:`censored_highlight`; its unclipped
        channels are ordinary observations) or ``"drop"`` (left out, as before).  The
        paper's estimator always drops them (the paper does).
    """

    beta_threshold_deg: float = 20.0
    estimator: str = "default"
    interreflection_detection: bool = True
    tolerance_sigma: float = 3.0
    scales_px: tuple = (8,)
    min_cos_alpha: float = 0.15
    min_cos_view: float = 0.6
    min_diffuse: int = 30
    min_highlight: int = 10
    highlight: bool = True
    min_relative_excess: float = 0.005
    saturated: str = "censored"

    def to_dict(self) -> dict:
        """Every field, JSON-ready; :meth:`from_dict` gives the same settings back (nothing dropped)."""
        return {"beta_threshold_deg": float(self.beta_threshold_deg), "estimator": str(self.estimator),
                "interreflection_detection": bool(self.interreflection_detection),
                "tolerance_sigma": float(self.tolerance_sigma), "scales_px": [int(s) for s in self.scales_px],
                "min_cos_alpha": float(self.min_cos_alpha), "min_cos_view": float(self.min_cos_view),
                "min_diffuse": int(self.min_diffuse), "min_highlight": int(self.min_highlight),
                "highlight": bool(self.highlight), "min_relative_excess": float(self.min_relative_excess),
                "saturated": str(self.saturated)}

    @classmethod
    def from_dict(cls, d: dict, source: str = "fit settings") -> "FitSettings":
        """The settings of a :meth:`to_dict` document, each value checked (FormatError naming it).

        Keys an older document lacks take the defaults; an unknown key is refused (a misspelt
        setting would otherwise be silently ignored).  The one reader of the settings in session
        files, material documents, batch manifests and the CLI.
        """
        from .. import validate as _v

        base = cls()
        if not isinstance(d, dict):
            raise FormatError(f"{source} must be an object")
        unknown = sorted(set(d) - set(base.to_dict()))
        if unknown:
            raise FormatError(f"{source}: unknown setting {unknown[0]!r}; the settings are "
                              f"{', '.join(base.to_dict())}")

        def num(key, lo=None, hi=None, integer=False):
            return _v.number(d.get(key, getattr(base, key)), key, source, lo=lo, hi=hi, integer=integer)

        def flag(key):
            value = d.get(key, getattr(base, key))
            if not isinstance(value, bool):
                raise FormatError(f"{source}: {key} must be true or false, found {value!r}")
            return value

        scales = d.get("scales_px", base.scales_px)
        if not isinstance(scales, (list, tuple)) or not 1 <= len(scales) <= 16:
            raise FormatError(f"{source}: scales_px must be a list of 1..16 pixel counts")
        estimator = _v.text(d.get("estimator", base.estimator), "estimator", source, max_len=64)
        if estimator not in ESTIMATORS:
            raise FormatError(f"{source}: estimator must be one of {', '.join(ESTIMATORS)}, found {estimator!r}")
        saturated = d.get("saturated", base.saturated)
        if saturated not in SATURATED_TREATMENTS:
            raise FormatError(f"{source}: saturated must be one of {', '.join(SATURATED_TREATMENTS)}, "
                              f"found {saturated!r}")
        return cls(
            beta_threshold_deg=float(num("beta_threshold_deg", 0.0, 90.0)),
            estimator=estimator,
            interreflection_detection=flag("interreflection_detection"),
            tolerance_sigma=float(num("tolerance_sigma", 0.0, 1e3)),
            scales_px=tuple(int(_v.number(x, "scales_px", source, lo=1, hi=4096, integer=True)) for x in scales),
            min_cos_alpha=float(num("min_cos_alpha", -1.0, 1.0)),
            min_cos_view=float(num("min_cos_view", -1.0, 1.0)),
            min_diffuse=int(num("min_diffuse", 1, 10 ** 9, integer=True)),
            min_highlight=int(num("min_highlight", 1, 10 ** 9, integer=True)),
            highlight=flag("highlight"),
            min_relative_excess=float(num("min_relative_excess", 0.0, 10.0)),
            saturated=saturated)


@dataclass
class PixelTable:
    """Per-pixel values of the region for plots (flat arrays over the region's pixels).

    v, u : pixel row/column; cls : class code; cos_alpha, beta_deg, r_mm : geometry;
    I_over_L : (N, 3) I / L(r); Is_over_L : (N, 3) I_s / L(r) on highlight pixels (NaN elsewhere).
    """

    v: np.ndarray
    u: np.ndarray
    cls: np.ndarray
    cos_alpha: np.ndarray
    beta_deg: np.ndarray
    r_mm: np.ndarray
    I_over_L: np.ndarray
    Is_over_L: np.ndarray


@dataclass
class ReflectanceFit:
    """The result of a reflectance fit (see the module docstring for the counts).

    Attributes
    ----------
    Rd, Rs : (3,) ; n : float
    Rd_sigma, Rs_sigma : (3,) ; n_sigma : float  (1-sigma: the statistical term; once
        :func:`fit_reflectance` has measured the budget, the combined 1-sigma)
    budget : UncertaintyBudget or None, per source (``docs/uncertainty.md``)
    counts : dict
    residuals : dict
    settings : FitSettings
    class_map : (H, W) uint8
    pixels : PixelTable
    r_range_mm : (2,) r of the used pixels
    scan_id : str
    light_position_mm : (3,)
    """

    Rd: np.ndarray
    Rs: np.ndarray
    n: float
    Rd_sigma: np.ndarray
    Rs_sigma: np.ndarray
    n_sigma: float
    counts: dict
    residuals: dict
    settings: FitSettings
    class_map: np.ndarray = field(repr=False)
    pixels: PixelTable = field(repr=False)
    r_range_mm: np.ndarray = None
    scan_id: str = ""
    light_position_mm: np.ndarray = None
    undetermined: Optional[dict] = None
    budget: Optional[UncertaintyBudget] = field(default=None, repr=False)

    @property
    def lobe_determined(self) -> bool:
        """False when the highlight did not determine Rs and n (see :attr:`undetermined`)."""
        return self.undetermined is None

    def lit_incidence_deg(self) -> Optional[np.ndarray]:
        """Angles of incidence alpha (degrees) of the pixels the fit used (None without a pixel table)."""
        p = self.pixels
        if p is None or p.cls is None:
            return None
        used = (np.asarray(p.cls) == DIFFUSE) | (np.asarray(p.cls) == HIGHLIGHT)
        return np.degrees(np.arccos(np.clip(np.asarray(p.cos_alpha, float)[used], -1.0, 1.0)))

    def apply_budget(self, budget: UncertaintyBudget) -> None:
        """Attach ``budget``: its corrections are added to the values (``budget.corrections``, e.g. the
        normals' errors-in-variables bias) and the sigmas become its combined 1-sigma (where it
        determines them)."""
        self.budget = budget
        for name, attr in (("Rd", "Rd"), ("Rs", "Rs"), ("n", "n")):
            for amount in budget.corrections.get(name, {}).values():
                val = np.asarray(getattr(self, attr), float) + amount
                setattr(self, attr, float(val) if name == "n" else val)
        for name, attr in (("Rd", "Rd_sigma"), ("Rs", "Rs_sigma"), ("n", "n_sigma")):
            if name in budget:
                comb = budget.combined(name)
                old = np.asarray(getattr(self, attr), float)
                new = np.where(np.isfinite(comb), comb, old)
                setattr(self, attr, float(new) if np.ndim(old) == 0 else new)

    def to_dict(self) -> dict:
        d = self._to_dict()
        if self.budget is not None:
            d["uncertainty_budget"] = self.budget.to_dict(values={"Rd": self.Rd, "Rs": self.Rs, "n": self.n})
        d["plausibility"] = plausibility(self.Rd, self.Rs, self.n, self.lit_incidence_deg(),
                                         determined=self.undetermined is None and self.settings.highlight)
        if self.undetermined is not None:
            d["undetermined"] = dict(self.undetermined)
            d["uncertainty"]["Rs"] = None
            d["uncertainty"]["n"] = None
        return d

    def _to_dict(self) -> dict:
        return {
            "Rd": np.asarray(self.Rd).tolist(), "Rs": np.asarray(self.Rs).tolist(), "n": float(self.n),
            "uncertainty": {"Rd": np.asarray(self.Rd_sigma).tolist(), "Rs": np.asarray(self.Rs_sigma).tolist(),
                            "n": float(self.n_sigma)},
            "counts": dict(self.counts),
            "residuals": {k: (v if isinstance(v, dict) else np.asarray(v).tolist()) for k, v in self.residuals.items()},
            "settings": self.settings.to_dict(),
            "r_range_mm": np.asarray(self.r_range_mm).tolist() if self.r_range_mm is not None else None,
            "scan_id": self.scan_id,
            "light_position_mm": (np.asarray(self.light_position_mm).tolist()
                                  if self.light_position_mm is not None else None),
            "class_codes": {str(k): v for k, v in CLASS_NAMES.items()},
        }

    def material(self, name: str = "") -> Material:
        """The fit as a :class:`Material` whose document holds the fit details."""
        return Material(self.Rd, self.Rs, self.n, name, self.to_dict())


def class_map_path(material_path: PathLike) -> Path:
    """``material.json`` -> ``material.classes.png`` (beside it)."""
    p = Path(material_path)
    stem = p.name[:-5] if p.name.endswith(".json") else p.name
    return p.with_name(f"{stem}.classes.png")


def save_fit(fit: ReflectanceFit, path: PathLike, name: str = "") -> Material:
    """Write ``material.json`` and its class map PNG (uint8 codes) beside it, as one unit.

    Two files cannot be replaced by one rename: the class map is written
    first and ``material.json`` (written last) records its SHA-256
    (``class_map_sha256``), so a crash between the two leaves a pair that
    :func:`read_class_map` refuses, never a material beside another fit's map.
    """
    import hashlib

    png = class_map_path(path)
    data = write_png(png, fit.class_map)
    mat = fit.material(name)
    mat.document["class_map"] = png.name
    mat.document["class_map_sha256"] = hashlib.sha256(data).hexdigest()
    mat.save(path)
    return mat


def read_class_map(material_path: PathLike, document: dict, what: str = "class map") -> Optional[np.ndarray]:
    """The class map a material (or materials) document names, checked against its recorded SHA-256.

    Returns None when the document names none; raises :class:`FormatError` if
    the named file is missing, or is not the one written with the document.
    """
    import hashlib

    from ..io.imageio import read_image

    name = document.get("class_map")
    if not name:
        return None
    if not isinstance(name, str) or Path(name).name != name:
        raise FormatError(f"{material_path}: class_map must be a file name beside it, found {name!r}")
    path = Path(material_path).with_name(name)
    if not path.is_file():
        raise FormatError(f"{material_path} names the {what} {name}, which does not exist beside it")
    digest = document.get("class_map_sha256")
    if digest is not None and hashlib.sha256(path.read_bytes()).hexdigest() != digest:
        raise FormatError(f"{path} is not the {what} written with {material_path} (another fit wrote it, or "
                          "writing them was interrupted): fit again")
    return read_image(path, what)
