"""A lab session: scans, light calibration, regions with their fits, previews (Qt-free).

The workstation's model.  It holds state and announces every change through
small pure-Python :class:`Signal` objects; the Qt side subscribes and updates
its views (models emit, widgets listen).  Nothing here imports Qt.

Session folder (format ``"reflectlab.session"``, version 1)::

    NAME/                       (or NAME.zip holding the same tree)
      session.json              manifest, see below
      scans/<scan>/             one scan folder each (core.scan_io format)
      regions/<id>.mask.png     region mask (non-zero = in the region)
      regions/<id>.material.json, <id>.material.classes.png
                                the region's fit (core.reflectance.save_fit)
      regions/<id>.fit.npz      class map and per-pixel table of the fit (plots)
      light.json                the calibrated light (core.light_model), if any
      previews/<scan>.npz       rendered preview: linear total (H, W, 3) and codes
      compensation/<scan>.interreflection.npy
                                the interreflection compensation's per-pixel estimate
                                (H, W, 3) float32, linear intensity, NaN outside the regions

``session.json``::

    {"format": "reflectlab.session", "version": 1, "saved_utc": "...",
     "scans": [{"name": "cylinders-1", "kind": "cylinders", "placement": "calib_cylinders",
                "folder": "scans/cylinders-1"}],
     "regions": [{"id": 1, "name": "white", "scan": "paper_pair-1", "purpose": "material",
                  "mask": "regions/1.mask.png", "endpoints_px": [[u, v], ...],
                  "settings": {...FitSettings.to_dict()...},
                  "fit": "regions/1.material.json" | null, "fit_stale": false}],
     "light": "light.json" | null,
     "light_position": {...LightPositionResult.to_dict()...} | null,
     "attenuation_fit": {...AttenuationFit.to_dict()...} | null,
     "previews": [{"scan": "paper_pair-1", "file": "previews/paper_pair-1.npz", "metrics": {...}}],
     "compensations": [{"scan": "corner-1", "map": "compensation/corner-1.interreflection.npy" | null,
                        "summary": {...}}],      # optional (absent in older sessions)
     "next_region_id": 3}

A compensation ``summary`` (see :class:`CompensationRecord`; the regions' compensated
fits are their ``fit`` files)::

    {"region_ids": [1, 2],                   # the regions fitted together, in the loop's order
     "compensation": {...},                  # materials.json's "compensation" (bounces, samples,
                                             # tolerance, iterations, converged, cycle,
                                             # change_per_iteration, history, seconds, limits, ...)
     "surroundings": {...},                  # materials.json's "surroundings"
     "regions": {"1": {"name": "left", "initial": {"Rd": [...], "Rs": [...], "n": 1.0,
                                                   "Rd_sigma": [...], "counts": {...}},
                       "mean_relative": [r, g, b], "remaining_excess_relative": [r, g, b]}}}

A plain fit of a region afterwards drops that region from the summary (its fit is
then no longer the compensated one).

Saving is atomic: the whole tree is written into a temporary sibling and
then renamed over the target, so a crash mid-save leaves the previous save.
:class:`AutosaveStore` keeps the newest ``generations`` (at least two)
autosaves, so that a crash during an autosave still leaves a good one.
A session written by a newer ReflectLab is refused with a message that says so.
"""
from __future__ import annotations

import datetime as _dt
import os
import shutil
import tempfile
import zipfile
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable, Dict, List, Optional, Union

import numpy as np

from .errors import FormatError, ReflectLabError
from .imageio import read_mask, write_mask
from .jsonio import atomic_write_bytes, atomic_write_json, read_document, require
from .light_model import Light, load_light
from .material import load_material
from .reflectance import FitSettings, PixelTable, ReflectanceFit, save_fit
from .uncertainty import budget_from_document
from .scan import Scan
from .scan_io import load_npy, load_scan, npy_bytes, replace_folder, save_scan

PathLike = Union[str, os.PathLike]

SESSION_FORMAT = "reflectlab.session"
SESSION_VERSION = 1
MANIFEST = "session.json"
SCAN_KINDS = ("object", "cylinders", "plate")
PURPOSES = ("material", "cylinder", "plate")
#: The purpose a new region gets on a scan of each kind.
PURPOSE_OF_KIND = {"object": "material", "cylinders": "cylinder", "plate": "plate"}


class Signal:
    """A minimal event: ``connect(fn)``, ``disconnect(fn)``, ``emit(*args)``.

    Slots are called synchronously, in connection order, on the emitting thread
    (the session is only changed on the GUI thread).
    """

    def __init__(self) -> None:
        self._slots: List[Callable] = []

    def connect(self, fn: Callable) -> None:
        if fn not in self._slots:
            self._slots.append(fn)

    def disconnect(self, fn: Optional[Callable] = None) -> None:
        if fn is None:
            self._slots.clear()
        elif fn in self._slots:
            self._slots.remove(fn)

    def emit(self, *args) -> None:
        for fn in list(self._slots):
            fn(*args)


@dataclass
class ScanRecord:
    """A scan in the session.

    kind : "object" (regions are materials), "cylinders" (light position) or "plate" (light colour).
    placement : what the virtual lab had placed (empty for a real device).
    """

    name: str
    scan: Scan
    kind: str = "object"
    placement: str = ""


@dataclass
class Region:
    """A selected region of one scan.

    Attributes
    ----------
    id : int, unique in the session.
    name : str
    scan_name : str
    mask : (H, W) bool
    purpose : "material" (fit Rd, Rs, n), "cylinder" (light position) or "plate" (light colour).
    endpoints_px : the user's highlight endpoint picks [[u, v], ...] (at most two; cylinders).
    settings : FitSettings of the region's fit.
    fit : ReflectanceFit or None.
    fit_stale : bool, the mask or settings changed since the fit.
    """

    id: int
    name: str
    scan_name: str
    mask: np.ndarray
    purpose: str = "material"
    endpoints_px: list = field(default_factory=list)
    settings: FitSettings = field(default_factory=FitSettings)
    fit: Optional[ReflectanceFit] = None
    fit_stale: bool = False

    @property
    def pixel_count(self) -> int:
        return int(np.count_nonzero(self.mask))


@dataclass
class Preview:
    """A render of a scan with the fitted materials.

    total : (H, W, 3) float32 linear intensity; rgb : (H, W, 3) uint8 codes as the
    scan encodes them; metrics : {"rmse_linear", "max_linear", "rmse_codes", "max_codes", "pixels"}.
    """

    scan_name: str
    total: np.ndarray
    rgb: np.ndarray
    metrics: dict = field(default_factory=dict)


@dataclass
class CompensationRecord:
    """What the interreflection compensation of one scan's regions left (beside their compensated fits).

    summary : JSON-ready dict (see the module docstring); interreflection_map : (H, W, 3) float32
    modelled interreflected intensity (linear, as ``Scan.intensity()``), NaN outside the regions.
    """

    scan_name: str
    summary: dict
    interreflection_map: Optional[np.ndarray] = None

    def region_entry(self, region_id: int) -> Optional[dict]:
        return (self.summary.get("regions") or {}).get(str(region_id))


def _utc_now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


def _safe_name(text: str) -> str:
    keep = "".join(c if c.isalnum() or c in "-_." else "_" for c in text.strip())
    return keep.strip(".") or "scan"


class Session:
    """The state of one lab session; see the module docstring.

    Events (all :class:`Signal`): ``scans_changed()``, ``regions_changed()``
    (added/removed/renamed), ``region_changed(region_id)`` (mask, endpoints,
    settings), ``fit_changed(region_id)``, ``light_changed()``,
    ``preview_changed(scan_name)``, ``compensation_changed(scan_name)``, ``dirty_changed(bool)``,
    ``path_changed(path)``.
    """

    def __init__(self) -> None:
        self.scans: Dict[str, ScanRecord] = {}
        self.regions: Dict[int, Region] = {}
        self.light: Optional[Light] = None
        self.light_position: Optional[dict] = None
        self.attenuation_fit: Optional[dict] = None
        self.previews: Dict[str, Preview] = {}
        self.compensations: Dict[str, CompensationRecord] = {}
        self.path: Optional[Path] = None
        self.dirty = False
        self._next_region_id = 1
        self.scans_changed = Signal()
        self.regions_changed = Signal()
        self.region_changed = Signal()
        self.fit_changed = Signal()
        self.light_changed = Signal()
        self.preview_changed = Signal()
        self.compensation_changed = Signal()
        self.dirty_changed = Signal()
        self.path_changed = Signal()

    # -- state ----------------------------------------------------------------
    def _touch(self) -> None:
        if not self.dirty:
            self.dirty = True
            self.dirty_changed.emit(True)

    def mark_clean(self) -> None:
        if self.dirty:
            self.dirty = False
            self.dirty_changed.emit(False)

    # -- scans ----------------------------------------------------------------
    def unique_scan_name(self, base: str) -> str:
        base = _safe_name(base)
        k = 1
        while f"{base}-{k}" in self.scans:
            k += 1
        return f"{base}-{k}"

    def add_scan(self, scan: Scan, kind: str = "object", placement: str = "", name: Optional[str] = None) -> str:
        """Add a scan; return its (unique) name."""
        if kind not in SCAN_KINDS:
            raise ReflectLabError(f"unknown scan kind {kind!r}: use one of {', '.join(SCAN_KINDS)}")
        name = _safe_name(name) if name else self.unique_scan_name(placement or kind)
        if name in self.scans:
            raise ReflectLabError(f"the session already has a scan called {name!r}")
        self.scans[name] = ScanRecord(name, scan, kind, placement)
        self._touch()
        self.scans_changed.emit()
        return name

    def remove_scan(self, name: str) -> None:
        """Remove a scan with its regions and preview."""
        self.scans.pop(name)
        for rid in [r.id for r in self.regions.values() if r.scan_name == name]:
            del self.regions[rid]
        self.previews.pop(name, None)
        self.compensations.pop(name, None)
        self._touch()
        self.scans_changed.emit()
        self.regions_changed.emit()

    def scans_of(self, kind: str) -> List[ScanRecord]:
        return [s for s in self.scans.values() if s.kind == kind]

    # -- regions --------------------------------------------------------------
    def new_region(self, scan_name: str, purpose: Optional[str] = None, name: Optional[str] = None,
                   mask: Optional[np.ndarray] = None) -> Region:
        """A new region object (not yet in the session: see :meth:`insert_region`)."""
        rec = self.scans[scan_name]
        purpose = purpose or PURPOSE_OF_KIND[rec.kind]
        if purpose not in PURPOSES:
            raise ReflectLabError(f"unknown region purpose {purpose!r}: use one of {', '.join(PURPOSES)}")
        rid = self._next_region_id
        self._next_region_id += 1
        if name is None:
            k = 1 + sum(1 for r in self.regions.values() if r.scan_name == scan_name)
            name = f"{'cylinder' if purpose == 'cylinder' else 'region'} {k}"
        m = np.zeros(rec.scan.shape, bool) if mask is None else np.asarray(mask, bool).copy()
        if m.shape != rec.scan.shape:
            raise ReflectLabError(f"region mask is {m.shape[1]}x{m.shape[0]} but scan {scan_name} is "
                                  f"{rec.scan.shape[1]}x{rec.scan.shape[0]}")
        return Region(rid, name, scan_name, m, purpose)

    def insert_region(self, region: Region) -> None:
        """Put a region (new, or removed earlier) into the session."""
        if region.scan_name not in self.scans:
            raise ReflectLabError(f"region {region.name!r} belongs to scan {region.scan_name!r}, "
                                  "which is not in the session")
        self.regions[region.id] = region
        self._next_region_id = max(self._next_region_id, region.id + 1)
        self._touch()
        self.regions_changed.emit()

    def add_region(self, scan_name: str, purpose: Optional[str] = None, name: Optional[str] = None,
                   mask: Optional[np.ndarray] = None) -> Region:
        region = self.new_region(scan_name, purpose, name, mask)
        self.insert_region(region)
        return region

    def remove_region(self, region_id: int) -> Region:
        region = self.regions.pop(region_id)
        self._touch()
        self.regions_changed.emit()
        return region

    def rename_region(self, region_id: int, name: str) -> None:
        self.regions[region_id].name = str(name)
        self._touch()
        self.regions_changed.emit()

    def set_region_mask(self, region_id: int, mask: np.ndarray) -> None:
        region = self.regions[region_id]
        mask = np.asarray(mask, bool)
        if mask.shape != region.mask.shape:
            raise ReflectLabError(f"mask shape {mask.shape} does not match region {region.name!r} {region.mask.shape}")
        region.mask = mask.copy()
        if region.fit is not None:
            region.fit_stale = True
        self._touch()
        self.region_changed.emit(region_id)

    def set_endpoints(self, region_id: int, endpoints_px: list) -> None:
        """Set the highlight endpoint picks [[u, v], ...] (at most two) of a cylinder region."""
        pts = [[float(u), float(v)] for u, v in endpoints_px]
        if len(pts) > 2:
            raise ReflectLabError("a cylinder's highlight has two endpoints; pick at most two")
        self.regions[region_id].endpoints_px = pts
        self._touch()
        self.region_changed.emit(region_id)

    def set_settings(self, region_id: int, settings: FitSettings) -> None:
        region = self.regions[region_id]
        region.settings = replace(settings)
        if region.fit is not None:
            region.fit_stale = True
        self._touch()
        self.region_changed.emit(region_id)

    def set_fit(self, region_id: int, fit: Optional[ReflectanceFit]) -> None:
        """Set a region's (plain) fit; it replaces a compensated one (dropped from the scan's record)."""
        region = self.regions[region_id]
        region.fit = fit
        region.fit_stale = False
        rec = self.compensations.get(region.scan_name)
        if rec is not None and rec.region_entry(region_id) is not None:
            rec.summary["regions"].pop(str(region_id))
            self.compensation_changed.emit(region.scan_name)
        self._touch()
        self.fit_changed.emit(region_id)

    def set_compensation(self, record: CompensationRecord, fits: Dict[int, ReflectanceFit]) -> None:
        """Set the compensated fits of a scan's regions and the record of the compensation, together."""
        for rid, fit in fits.items():
            self.regions[rid].fit = fit
            self.regions[rid].fit_stale = False
        self.compensations[record.scan_name] = record
        self._touch()
        for rid in fits:
            self.fit_changed.emit(rid)
        self.compensation_changed.emit(record.scan_name)

    def compensation_of(self, region_id: int) -> Optional[dict]:
        """The compensation summary's entry of a region whose fit is compensated, else None."""
        region = self.regions.get(region_id)
        rec = self.compensations.get(region.scan_name) if region is not None else None
        return rec.region_entry(region_id) if rec is not None else None

    def regions_of(self, scan_name: str, purpose: Optional[str] = None) -> List[Region]:
        return [r for r in self.regions.values()
                if r.scan_name == scan_name and (purpose is None or r.purpose == purpose)]

    def fitted_regions(self, scan_name: str) -> List[Region]:
        return [r for r in self.regions_of(scan_name, "material") if r.fit is not None]

    # -- light ----------------------------------------------------------------
    def set_light(self, light: Optional[Light], light_position: Optional[dict] = None,
                  attenuation_fit: Optional[dict] = None) -> None:
        """Set the calibrated light; ``light_position`` / ``attenuation_fit`` keep the estimates' reports."""
        self.light = light
        if light_position is not None:
            self.light_position = light_position
        if attenuation_fit is not None:
            self.attenuation_fit = attenuation_fit
        if light is None:
            self.light_position = self.attenuation_fit = None
        self._touch()
        self.light_changed.emit()

    def cylinder_geometry(self) -> list:
        """[(axis_point_mm, axis_dir, radius_mm, length_mm)] of the light-position fit's cylinders."""
        out = []
        for c in (self.light_position or {}).get("cylinders", []):
            ext = (c.get("cylinder_fit") or {}).get("axial_extent_mm") or [-60.0, 60.0]
            out.append((np.asarray(c["axis_point_mm"], float), np.asarray(c["axis_direction"], float),
                        float(c["radius_mm"]), float(abs(ext[1] - ext[0])) or 120.0))
        return out

    # -- previews -------------------------------------------------------------
    def set_preview(self, preview: Preview) -> None:
        self.previews[preview.scan_name] = preview
        self._touch()
        self.preview_changed.emit(preview.scan_name)

    # -- persistence ----------------------------------------------------------
    def to_manifest(self) -> dict:
        regions = []
        for r in self.regions.values():
            regions.append({"id": r.id, "name": r.name, "scan": r.scan_name, "purpose": r.purpose,
                            "mask": f"regions/{r.id}.mask.png", "endpoints_px": r.endpoints_px,
                            "settings": r.settings.to_dict(),
                            "fit": f"regions/{r.id}.material.json" if r.fit is not None else None,
                            "fit_stale": bool(r.fit_stale)})
        return {
            "format": SESSION_FORMAT, "version": SESSION_VERSION, "saved_utc": _utc_now(),
            "scans": [{"name": s.name, "kind": s.kind, "placement": s.placement, "folder": f"scans/{s.name}"}
                      for s in self.scans.values()],
            "regions": regions,
            "light": "light.json" if self.light is not None else None,
            "light_position": self.light_position,
            "attenuation_fit": self.attenuation_fit,
            "previews": [{"scan": p.scan_name, "file": f"previews/{_safe_name(p.scan_name)}.npz",
                          "metrics": p.metrics} for p in self.previews.values()],
            "compensations": [{"scan": c.scan_name, "summary": c.summary,
                               "map": (f"compensation/{_safe_name(c.scan_name)}.interreflection.npy"
                                       if c.interreflection_map is not None else None)}
                              for c in self.compensations.values()],
            "next_region_id": self._next_region_id,
        }

    def write_tree(self, folder: PathLike) -> None:
        """Write the session tree into the (new, empty) ``folder``."""
        folder = Path(folder)
        for s in self.scans.values():
            save_scan(s.scan, folder / "scans" / s.name)
        for r in self.regions.values():
            write_mask(folder / "regions" / f"{r.id}.mask.png", r.mask)
            if r.fit is not None:
                save_fit(r.fit, folder / "regions" / f"{r.id}.material.json", name=r.name)
                p = r.fit.pixels
                arrays = {"class_map": r.fit.class_map, "v": p.v, "u": p.u, "cls": p.cls,
                          "cos_alpha": p.cos_alpha, "beta_deg": p.beta_deg, "r_mm": p.r_mm,
                          "I_over_L": p.I_over_L, "Is_over_L": p.Is_over_L}
                atomic_write_bytes(folder / "regions" / f"{r.id}.fit.npz", _npz_bytes(arrays))
        if self.light is not None:
            self.light.save(folder / "light.json")
        for p in self.previews.values():
            atomic_write_bytes(folder / "previews" / f"{_safe_name(p.scan_name)}.npz",
                               _npz_bytes({"total": p.total.astype(np.float32), "rgb": p.rgb}))
        for c in self.compensations.values():
            if c.interreflection_map is not None:
                atomic_write_bytes(folder / "compensation" / f"{_safe_name(c.scan_name)}.interreflection.npy",
                                   npy_bytes(np.asarray(c.interreflection_map, np.float32)))
        atomic_write_json(folder / MANIFEST, self.to_manifest())

    def save(self, path: PathLike, *, remember: bool = True) -> Path:
        """Save atomically to a session folder, or to a ``.zip`` archive of it.

        With ``remember`` the session takes ``path`` as its own and becomes clean.
        """
        path = Path(path)
        if path.exists() and path.is_dir() and any(path.iterdir()) and not (path / MANIFEST).is_file():
            raise FormatError(f"{path} is a non-empty folder that is not a session; choose another name")
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
        try:
            self.write_tree(tmp)
            if path.suffix.lower() == ".zip":
                atomic_write_bytes(path, _zip_bytes(tmp))
                shutil.rmtree(tmp, ignore_errors=True)
            else:
                replace_folder(tmp, path)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        if remember:
            self.path = path
            self.mark_clean()
            self.path_changed.emit(path)
        return path

    @classmethod
    def load(cls, path: PathLike) -> "Session":
        """Read a session folder or ``.zip`` written by :meth:`save`.

        Raises
        ------
        FormatError
            Missing or malformed files (named), or a session from a newer ReflectLab.
        """
        path = Path(path)
        if path.is_file() and path.suffix.lower() == ".zip":
            with tempfile.TemporaryDirectory(prefix="reflectlab-session-") as tmp:
                try:
                    with zipfile.ZipFile(path) as z:
                        for member in z.namelist():
                            target = (Path(tmp) / member).resolve()
                            if not str(target).startswith(str(Path(tmp).resolve())):
                                raise FormatError(f"session archive {path} holds a path outside itself: {member}")
                        z.extractall(tmp)
                except zipfile.BadZipFile:
                    raise FormatError(f"session archive {path} is not a readable zip file") from None
                session = cls._load_tree(Path(tmp), path)
        else:
            session = cls._load_tree(path, path)
        session.path = path
        session.dirty = False
        return session

    @classmethod
    def _load_tree(cls, folder: Path, shown: Path) -> "Session":
        if not folder.is_dir():
            raise FormatError(f"session {shown} does not exist (expected a folder holding {MANIFEST} or a .zip)")
        if not (folder / MANIFEST).is_file():
            raise FormatError(f"{shown} is not a ReflectLab session: it has no {MANIFEST}")
        doc = read_document(folder / MANIFEST, SESSION_FORMAT, SESSION_VERSION, "session file")
        s = cls()
        for entry in require(doc, "scans", shown, "session file"):
            name = str(entry["name"])
            kind = entry.get("kind", "object")
            if kind not in SCAN_KINDS:
                raise FormatError(f"session {shown}: scan {name!r} has unknown kind {kind!r}")
            s.scans[name] = ScanRecord(name, load_scan(folder / entry.get("folder", f"scans/{name}")), kind,
                                       str(entry.get("placement", "")))
        for entry in doc.get("regions", []):
            scan_name = str(entry["scan"])
            if scan_name not in s.scans:
                raise FormatError(f"session {shown}: region {entry.get('name')!r} refers to scan {scan_name!r}, "
                                  "which the session does not hold")
            shape = s.scans[scan_name].scan.shape
            mask = read_mask(folder / entry["mask"], shape, "region mask")
            settings = settings_from_dict(entry.get("settings") or {})
            fit = None
            if entry.get("fit"):
                fit = _load_fit(folder / entry["fit"], folder / "regions" / f"{entry['id']}.fit.npz", settings)
            r = Region(int(entry["id"]), str(entry["name"]), scan_name, mask, entry.get("purpose", "material"),
                       [list(map(float, p)) for p in entry.get("endpoints_px", [])], settings, fit,
                       bool(entry.get("fit_stale", False)))
            s.regions[r.id] = r
        if doc.get("light"):
            s.light = load_light(folder / doc["light"])
        s.light_position = doc.get("light_position")
        s.attenuation_fit = doc.get("attenuation_fit")
        for entry in doc.get("previews", []):
            with np.load(folder / entry["file"], allow_pickle=False) as z:
                s.previews[entry["scan"]] = Preview(entry["scan"], z["total"], z["rgb"], dict(entry.get("metrics", {})))
        for entry in doc.get("compensations", []) or []:
            name = str(entry.get("scan"))
            if name not in s.scans:
                raise FormatError(f"session {shown}: a compensation refers to scan {name!r}, which the session "
                                  "does not hold")
            imap = None
            if entry.get("map"):
                imap = load_npy(folder / entry["map"], "interreflection map")
                if imap.shape != s.scans[name].scan.shape + (3,):
                    raise FormatError(f"session {shown}: {entry['map']} has shape {imap.shape}, expected "
                                      f"{s.scans[name].scan.shape + (3,)} (the scan's pixels, 3 channels)")
            s.compensations[name] = CompensationRecord(name, dict(entry.get("summary") or {}), imap)
        s._next_region_id = max([int(doc.get("next_region_id", 1))] + [r.id + 1 for r in s.regions.values()])
        return s


def settings_from_dict(d: dict) -> FitSettings:
    """FitSettings from its ``to_dict()`` (missing keys take the defaults)."""
    base = FitSettings()
    return FitSettings(
        beta_threshold_deg=float(d.get("beta_threshold_deg", base.beta_threshold_deg)),
        estimator=str(d.get("estimator", base.estimator)),
        interreflection_detection=bool(d.get("interreflection_detection", base.interreflection_detection)),
        tolerance_sigma=float(d.get("tolerance_sigma", base.tolerance_sigma)),
        scales_px=tuple(int(x) for x in d.get("scales_px", base.scales_px)),
        min_cos_alpha=float(d.get("min_cos_alpha", base.min_cos_alpha)),
        min_cos_view=float(d.get("min_cos_view", base.min_cos_view)),
        highlight=bool(d.get("highlight", base.highlight)),
        min_relative_excess=float(d.get("min_relative_excess", base.min_relative_excess)))


def _load_fit(material_path: Path, npz_path: Path, settings: FitSettings) -> ReflectanceFit:
    mat = load_material(material_path)
    doc = mat.document
    unc = doc.get("uncertainty") or {}
    if not npz_path.is_file():
        raise FormatError(f"the fit {material_path} has no per-pixel file {npz_path.name}")
    with np.load(npz_path, allow_pickle=False) as z:
        pixels = PixelTable(z["v"], z["u"], z["cls"], z["cos_alpha"], z["beta_deg"], z["r_mm"], z["I_over_L"],
                            z["Is_over_L"])
        class_map = z["class_map"]
    rr = doc.get("r_range_mm")
    lp = doc.get("light_position_mm")
    fit = ReflectanceFit(np.asarray(mat.Rd, float), np.asarray(mat.Rs, float), float(mat.n),
                         np.asarray(unc.get("Rd", [np.nan] * 3), float), np.asarray(unc.get("Rs", [np.nan] * 3), float),
                         float(unc.get("n", np.nan) if unc.get("n") is not None else np.nan),
                         dict(doc.get("counts", {})), dict(doc.get("residuals", {})), settings, class_map, pixels,
                         np.asarray(rr, float) if rr is not None else None, str(doc.get("scan_id", "")),
                         np.asarray(lp, float) if lp is not None else None)
    budget = budget_from_document(doc)          # fits saved before budgets existed have none
    fit.budget = budget if budget.parameters else None
    return fit


def _npz_bytes(arrays: dict) -> bytes:
    import io

    buf = io.BytesIO()
    np.savez_compressed(buf, **{k: np.ascontiguousarray(v) for k, v in arrays.items()})
    return buf.getvalue()


def _zip_bytes(folder: Path) -> bytes:
    import io

    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        for p in sorted(folder.rglob("*")):
            if p.is_file():
                z.write(p, p.relative_to(folder).as_posix())
    return buf.getvalue()


class AutosaveStore:
    """Rotating autosaves of a session in ``folder``: ``autosave-1`` (newest) .. ``autosave-G``.

    A new autosave is written completely (atomic session save into
    ``autosave-new``) before the generations shift, so at every moment at
    least ``generations - 1`` complete autosaves exist, and a crash while
    writing never touches them.

    Parameters
    ----------
    folder : path-like
    generations : int, at least 2.
    """

    def __init__(self, folder: PathLike, generations: int = 2) -> None:
        if generations < 2:
            raise ReflectLabError("autosave keeps at least two generations")
        self.folder = Path(folder)
        self.generations = int(generations)

    def _gen(self, k: int) -> Path:
        return self.folder / f"autosave-{k}"

    def save(self, session: Session) -> Path:
        """Autosave ``session`` (it stays dirty and keeps its own path)."""
        self.folder.mkdir(parents=True, exist_ok=True)
        new = self.folder / "autosave-new"
        if new.exists():
            shutil.rmtree(new, ignore_errors=True)
        session.save(new, remember=False)
        # the session's own path is recorded so a recovery can offer to save there
        _patch_manifest(new, {"autosave_of": str(session.path) if session.path else None})
        last = self._gen(self.generations)
        if last.exists():
            shutil.rmtree(last)
        for k in range(self.generations - 1, 0, -1):
            if self._gen(k).exists():
                os.replace(self._gen(k), self._gen(k + 1))
        os.replace(new, self._gen(1))
        return self._gen(1)

    def available(self) -> List[Path]:
        """Complete autosaves, newest first (a generation whose manifest is unreadable is skipped)."""
        out = []
        for k in range(1, self.generations + 1):
            p = self._gen(k)
            try:
                read_document(p / MANIFEST, SESSION_FORMAT, SESSION_VERSION, "autosave")
            except FormatError:
                continue
            out.append(p)
        return out

    def recover(self) -> Session:
        """The newest autosave that loads; raise FormatError if none does."""
        errors = []
        for p in self.available():
            try:
                s = Session.load(p)
            except FormatError as exc:
                errors.append(str(exc))
                continue
            doc = read_document(p / MANIFEST, SESSION_FORMAT, SESSION_VERSION, "autosave")
            s.path = Path(doc["autosave_of"]) if doc.get("autosave_of") else None
            s.dirty = True
            return s
        raise FormatError("no autosave could be recovered" + (": " + "; ".join(errors) if errors else ""))

    def clear(self) -> None:
        """Remove every autosave (after a clean exit or an explicit save)."""
        for p in [self._gen(k) for k in range(1, self.generations + 1)] + [self.folder / "autosave-new"]:
            shutil.rmtree(p, ignore_errors=True)


def _patch_manifest(folder: Path, extra: dict) -> None:
    import json

    path = folder / MANIFEST
    doc = json.loads(path.read_text("utf-8"))
    doc.update(extra)
    atomic_write_json(path, doc)


__all__ = ["Signal", "ScanRecord", "Region", "Preview", "CompensationRecord", "Session", "AutosaveStore", "settings_from_dict",
           "SESSION_FORMAT", "SESSION_VERSION", "SCAN_KINDS", "PURPOSES"]
