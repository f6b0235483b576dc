"""A lab session: scans, light calibration, regions with their fits, previews (Qt-free).

The workstation's model.  It holds state and announces every change through
small pure-Python :class:`Signal` objects; the Qt side subscribes and updates
its views (models emit, widgets listen).  Nothing here imports Qt.

Session folder (format ``"reflectlab.session"``, version 1)::

    NAME/                       (or NAME.zip holding the same tree)
      session.json              manifest, see below
      scans/<scan>/             one scan folder each (core.io.scan_io format)
      regions/<id>.mask.png     region mask (non-zero = in the region)
      regions/<id>.material.json, <id>.material.classes.png
                                the region's fit (core.model.fit_result.save_fit)
      regions/<id>.fit.npz      class map and per-pixel table of the fit (plots)
      light.json                the calibrated light (core.model.light_model), if any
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
     "light_position": {...LightPositionResult.to_dict()...} | null,   # copies of light.json's
     "attenuation_fit": {...AttenuationFit.to_dict()...} | null,       # reports, for older readers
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
import secrets
import shutil
import stat
import tempfile
import zipfile
import zlib
from dataclasses import dataclass, field, replace
from pathlib import Path, PurePosixPath, PureWindowsPath
from typing import Callable, Dict, List, Optional, Union

import numpy as np

from .. import locks
from .. import validate as _v
from ..errors import FormatError, LimitError, ReflectLabError
from ..io.imageio import read_mask, write_mask
from ..io.jsonio import (_fsync_dir, atomic_write_bytes, atomic_write_json, float_vector, make_temp_folder, read_document,
                     read_json, recover_folder, remove_stale_temps, replace_folder, require)
from .light_model import Light
from .light_file import load_light
from ..limits import check_memory
from .material import load_material
from .fit_result import FitSettings, PixelTable, ReflectanceFit, save_fit
from .uncertainty import budget_from_document
from .scan import Scan
from ..io.scan_io import load_npy, load_npz, load_scan, npy_bytes, save_scan

PathLike = Union[str, os.PathLike]

SESSION_FORMAT = "reflectlab.session"
SESSION_VERSION = 1
MANIFEST = "session.json"
#: "chart": a colour chart scanned for the camera calibration (the wizard's camera page).
SCAN_KINDS = ("object", "cylinders", "plate", "chart")
PURPOSES = ("material", "cylinder", "plate")
#: The purpose a new region gets on a scan of each kind.
PURPOSE_OF_KIND = {"object": "material", "cylinders": "cylinder", "plate": "plate", "chart": "material"}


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

    kind : "object" (regions are materials), "cylinders" (light position), "plate" (light colour) or "chart"
        (a colour chart for the camera calibration).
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
        self._light: Optional[Light] = None
        self._camera = None   # CameraCalibration every object scan is linearised through (set_camera)
        self.previews: Dict[str, Preview] = {}
        self.compensations: Dict[str, CompensationRecord] = {}
        self._lock = None  # the lock of the path this process holds open (hold)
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
        if kind == "object":
            _linearised(scan, self._camera)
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
    @property
    def light(self) -> Optional[Light]:
        """The calibrated light in use (set it with :meth:`set_light`, its one writer)."""
        return self._light

    @property
    def light_position(self) -> Optional[dict]:
        """The light-position estimate's report (``LightPositionResult.to_dict()``), from the light's document."""
        doc = self._light.document if self._light is not None else None
        return (doc or {}).get("light_position") or None

    @property
    def attenuation_fit(self) -> Optional[dict]:
        """The fall-off fit's report (``AttenuationFit.to_dict()`` with its binned L(r) samples), from the
        light's document; None while the light has no attenuation."""
        if self._light is None or self._light.attenuation is None:
            return None
        return (self._light.document or {}).get("attenuation") or None

    def set_light(self, light: Optional[Light]) -> None:
        """Set the calibrated light (or None), the one writer of the light; emits ``light_changed``.

        The light carries its reports in its document (``"light_position"``, ``"attenuation"``: what
        :func:`~reflectlab.core.model.calibration.calibrated_light` and :func:`~reflectlab.core.model.light_file.load_light`
        give); :attr:`light_position` and :attr:`attenuation_fit` read them from there, so there is one copy.
        """
        if light is not None and not isinstance(light, Light):
            raise TypeError(f"set_light takes a Light or None, not {type(light).__name__}")
        self._light = light
        self._touch()
        self.light_changed.emit()

    @property
    def camera(self):
        """The camera calibration object scans are linearised through (a loaded calibration's), or None."""
        return self._camera

    def set_camera(self, camera) -> List[str]:
        """Set the camera calibration (a :class:`~reflectlab.core.model.camera.CameraCalibration`, or
        None), the one writer of it; every object scan that carries none of its own is linearised through it.

        The calibration is recorded in those scans' metadata (so a saved session keeps what its numbers rest
        on); a scan that carries its own keeps it.  Cylinder, plate and chart scans are the calibration's
        inputs and stay as taken (the calibration run linearises its plates itself).  Returns the notes of
        what changed; emits ``scans_changed`` when a scan did.
        """
        self._camera = camera
        notes = [note for note in (_linearised(rec.scan, camera) for rec in self.scans.values()
                                   if rec.kind == "object") if note]
        if notes:
            self._touch()
            self.scans_changed.emit()
        return notes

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

    def save(self, path: PathLike, *, remember: bool = True, force: bool = False) -> Path:
        """Save atomically to a session folder, or to a ``.zip`` archive of it.

        With ``remember`` the session takes ``path`` as its own and becomes clean.
        A session another process holds open (:meth:`hold`) is not overwritten
        unless ``force``: the last writer would otherwise silently win.
        """
        path = Path(path)
        other = locks.holder(lock_path(path))
        if other is not None and not force:
            raise FormatError(f"{path} is open in another ReflectLab ({locks.describe(other)}): saving would "
                              "overwrite its work; save under another name, or close it there first")
        recover_folder(path)
        if path.exists() and path.is_dir() and any(path.iterdir()) and not (path / MANIFEST).is_file():
            raise FormatError(f"{path} is a non-empty folder that is not a session; choose another name")
        tmp = make_temp_folder(path)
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

    # -- who has the session open ---------------------------------------------
    def hold(self, path: Optional[PathLike] = None) -> Optional[str]:
        """Hold the lock of ``path`` (default: the session's path) while this process has it open.

        Returns None, or a warning naming the other process that holds it
        (then this one does not: saving there is refused, see :meth:`save`).
        Holding another path releases the previous one.
        """
        path = Path(path) if path is not None else self.path
        self.release()
        if path is None:
            return None
        lock = locks.ProcessLock(lock_path(path))
        try:
            other = lock.acquire()
        except OSError:
            return None  # a read-only medium: nobody can save there either
        if other is not None:
            return (f"{path} is open in another ReflectLab ({locks.describe(other)}); saving it here is refused "
                    "until that one closes it: save under another name to keep this window's changes")
        self._lock = lock
        return None

    def release(self) -> None:
        """Give up the lock taken by :meth:`hold`."""
        lock = getattr(self, "_lock", None)
        if lock is not None:
            lock.release()
            self._lock = None

    @classmethod
    def load(cls, path: PathLike) -> "Session":
        """Read a session folder or ``.zip`` written by :meth:`save`.

        Nothing in the files is trusted: every path must lie inside the session
        (absolute paths, ``..`` and symbolic links are refused), an archive is
        extracted within a size budget, every array is checked on its header
        and every manifest field on its type and range.

        Raises
        ------
        FormatError
            Missing or malformed files (named), or a session from a newer ReflectLab.
        """
        path = Path(path)
        _remove_dead_extractions()
        if path.is_file() and path.suffix.lower() == ".zip":
            tmp = Path(tempfile.mkdtemp(prefix=f"{EXTRACT_PREFIX}{os.getpid()}-"))
            try:
                _extract_archive(path, tmp)
                session = cls._load_checked(tmp, path)
            finally:
                shutil.rmtree(tmp, ignore_errors=True)
        else:
            recover_folder(path)  # a save that a crash interrupted is finished or undone first
            session = cls._load_checked(path, path)
        session.path = path
        session.dirty = False
        return session

    @classmethod
    def _load_checked(cls, folder: Path, shown: Path) -> "Session":
        try:
            return cls._load_tree(folder, shown)
        except ReflectLabError:
            raise
        except RecursionError:
            raise FormatError(f"session {shown}: its data are nested too deeply") from None
        except (KeyError, TypeError, ValueError, AttributeError, IndexError, OverflowError) as exc:
            # a safety net under the explicit checks: a malformed manifest is a FormatError, never a traceback
            raise FormatError(f"session {shown}: the manifest is malformed ({type(exc).__name__}: "
                              f"{str(exc)[:120]})") from None

    @classmethod
    def _load_tree(cls, folder: Path, shown: Path) -> "Session":
        if not folder.is_dir():
            raise FormatError(f"session {shown} does not exist (expected a folder holding {MANIFEST} or a .zip)")
        if not (folder / MANIFEST).is_file():
            raise FormatError(f"{shown} is not a ReflectLab session: it has no {MANIFEST}")
        _refuse_links(folder, shown)
        doc = read_document(folder / MANIFEST, SESSION_FORMAT, SESSION_VERSION, "session file")
        where = f"session {shown}"
        s = cls()
        _check_scans_fit_memory(folder, _list(doc, "scans", where, required=True), where)
        for i, entry in enumerate(_list(doc, "scans", where, required=True)):
            f = f"scans[{i}]"
            entry = _obj(entry, f, where)
            name = _v.text(require(entry, "name", shown, "session file"), f"{f}.name", where, max_len=200)
            if _safe_name(name) != name or name in s.scans:
                raise FormatError(f"{where}: {f}.name {name!r} is not a unique plain scan name")
            kind = entry.get("kind", "object")
            if kind not in SCAN_KINDS:
                raise FormatError(f"{where}: scan {name!r} has unknown kind {kind!r}")
            placement = _v.text(entry.get("placement", "") or "", f"{f}.placement", where, max_len=200)
            scan_dir = _inside(folder, entry.get("folder", f"scans/{name}"), f"{f}.folder", where)
            s.scans[name] = ScanRecord(name, load_scan(scan_dir), kind, placement)
        for i, entry in enumerate(_list(doc, "regions", where)):
            f = f"regions[{i}]"
            entry = _obj(entry, f, where)
            rid = _v.number(require(entry, "id", shown, "session file"), f"{f}.id", where, lo=1, hi=2 ** 31,
                            integer=True)
            if rid in s.regions:
                raise FormatError(f"{where}: {f}.id {rid} repeats another region's id")
            scan_name = entry.get("scan")
            if not isinstance(scan_name, str) or scan_name not in s.scans:
                raise FormatError(f"{where}: region {entry.get('name')!r} refers to scan {scan_name!r}, "
                                  "which the session does not hold")
            shape = s.scans[scan_name].scan.shape
            name = _v.text(entry.get("name", f"region {rid}"), f"{f}.name", where, max_len=200)
            purpose = entry.get("purpose", "material")
            if purpose not in PURPOSES:
                raise FormatError(f"{where}: {f}.purpose {purpose!r} is not one of {', '.join(PURPOSES)}")
            mask = read_mask(_inside(folder, require(entry, "mask", shown, "session file"), f"{f}.mask", where),
                             shape, "region mask")
            endpoints = _endpoints(entry.get("endpoints_px", []), f"{f}.endpoints_px", where)
            settings = FitSettings.from_dict(_obj(entry.get("settings") or {}, f"{f}.settings", where),
                                             f"{where}: {f}.settings")
            fit = None
            if entry.get("fit"):
                fit = _load_fit(_inside(folder, entry["fit"], f"{f}.fit", where),
                                _inside(folder, f"regions/{rid}.fit.npz", f"{f} per-pixel file", where),
                                settings, shape)
            stale = entry.get("fit_stale", False)
            if not isinstance(stale, bool):
                raise FormatError(f"{where}: {f}.fit_stale must be true or false, found {stale!r}")
            s.regions[rid] = Region(rid, name, scan_name, mask, purpose, endpoints, settings, fit, stale)
        for key in ("light_position", "attenuation_fit"):
            value = doc.get(key)
            if value is not None:
                _v.json_tree(_obj(value, key, where), key, where)
        if doc.get("light"):
            light = load_light(_inside(folder, doc["light"], "light", where))
            # sessions written before the light carried its reports kept them in the manifest only
            # (and the fall-off's binned samples only there): what the file lacks is taken from it
            for key, doc_key in (("light_position", "light_position"), ("attenuation_fit", "attenuation")):
                if isinstance(doc.get(key), dict):
                    light.document[doc_key] = {**doc[key], **(light.document.get(doc_key) or {})}
            s._light = light
        for i, entry in enumerate(_list(doc, "previews", where)):
            f = f"previews[{i}]"
            entry = _obj(entry, f, where)
            name = entry.get("scan")
            if not isinstance(name, str) or name not in s.scans:
                raise FormatError(f"{where}: {f} refers to scan {name!r}, which the session does not hold")
            shape = s.scans[name].scan.shape + (3,)
            arrays = load_npz(_inside(folder, require(entry, "file", shown, "session file"), f"{f}.file", where),
                              "preview", {"total": shape, "rgb": shape})
            metrics = _v.json_tree(_obj(entry.get("metrics") or {}, f"{f}.metrics", where), f"{f}.metrics", where)
            s.previews[name] = Preview(name, arrays["total"], arrays["rgb"], dict(metrics))
        for i, entry in enumerate(_list(doc, "compensations", where)):
            f = f"compensations[{i}]"
            entry = _obj(entry, f, where)
            name = entry.get("scan")
            if not isinstance(name, str) or name not in s.scans:
                raise FormatError(f"{where}: a compensation refers to scan {name!r}, which the session "
                                  "does not hold")
            imap = None
            if entry.get("map"):
                imap = load_npy(_inside(folder, entry["map"], f"{f}.map", where), "interreflection map")
                if imap.shape != s.scans[name].scan.shape + (3,):
                    raise FormatError(f"session {shown}: {entry['map']} has shape {imap.shape}, expected "
                                      f"{s.scans[name].scan.shape + (3,)} (the scan's pixels, 3 channels)")
            summary = _v.json_tree(_obj(entry.get("summary") or {}, f"{f}.summary", where), f"{f}.summary", where)
            regions = summary.get("regions")
            if regions is not None and not isinstance(regions, dict):
                raise FormatError(f"{where}: {f}.summary.regions must be an object")
            s.compensations[name] = CompensationRecord(name, dict(summary), imap)
        next_id = _v.number(doc.get("next_region_id", 1), "next_region_id", where, lo=1, hi=2 ** 31, integer=True)
        s._next_region_id = max([next_id] + [r.id + 1 for r in s.regions.values()])
        return s


#: Most members a session archive may hold.
MAX_ARCHIVE_MEMBERS = 100_000
#: Largest expansion of a session archive as a whole (uncompressed / archive size) ...
MAX_ARCHIVE_RATIO = 200
#: ... except that an archive may always expand to this much.
ARCHIVE_FLOOR_BYTES = 64 * 1024 ** 2
#: Largest extracted session, whatever the archive's size.
MAX_SESSION_BYTES = 32 * 1024 ** 3
#: Prefix of the temporary folders archives are extracted into (with the extracting process's pid).
EXTRACT_PREFIX = "reflectlab-session-"


#: Bytes a loaded scan takes per pixel (points float32 x 3, 16-bit RGB, mask) and its session
#: data (region masks, fits, previews, normals computed later): a generous round figure.
SESSION_BYTES_PER_PIXEL = 64


def _check_scans_fit_memory(folder: Path, entries: list, where: str) -> None:
    """Refuse a session whose scans together (from their manifests' sizes) would not fit in memory."""
    total = 0
    for i, entry in enumerate(entries):
        if not isinstance(entry, dict):
            continue  # refused with its field named when it is loaded
        name = entry.get("name")
        rel = entry.get("folder", f"scans/{name}")
        try:
            manifest = _inside(folder, rel, f"scans[{i}].folder", where) / "scan.json"
            doc = read_json(manifest, "scan manifest") if manifest.is_file() else {}
        except FormatError:
            continue
        w, h = (doc.get("width_px"), doc.get("height_px")) if isinstance(doc, dict) else (None, None)
        if isinstance(w, int) and isinstance(h, int) and w > 0 and h > 0:
            total += w * h * SESSION_BYTES_PER_PIXEL
    check_memory(total, f"its {len(entries)} scans", where, "open it on a machine with more memory, or split it")


def lock_path(path: PathLike) -> Path:
    """The lock file of a session at ``path`` (beside it: the session folder itself is replaced on save)."""
    path = Path(path)
    return path.with_name(f".{path.name}.lock")


def _extract_archive(path: Path, dest: Path) -> None:
    """Extract a session archive into ``dest``: every member a plain file inside, the total within budget."""
    try:
        with zipfile.ZipFile(path) as z:
            infos = z.infolist()
            if len(infos) > MAX_ARCHIVE_MEMBERS:
                raise LimitError(f"session archive {path} holds {len(infos)} members, more than "
                                 f"{MAX_ARCHIVE_MEMBERS}")
            total = sum(i.file_size for i in infos)
            try:
                free = shutil.disk_usage(dest).free
            except OSError:
                free = MAX_SESSION_BYTES * 2
            allowed = min(MAX_SESSION_BYTES, max(ARCHIVE_FLOOR_BYTES, MAX_ARCHIVE_RATIO * path.stat().st_size),
                          free // 2)
            if total > allowed:
                raise LimitError(f"session archive {path} ({path.stat().st_size} bytes) declares {total} bytes "
                                 f"of content, more than the {allowed} it may expand to (a zip bomb, or too little "
                                 "free space for it): refused before extracting")
            root = dest.resolve()
            written = 0
            for info in infos:
                target = _archive_target(root, info, path)
                if target is None:
                    continue
                target.parent.mkdir(parents=True, exist_ok=True)
                with z.open(info) as src, open(target, "wb") as dst:
                    while True:
                        chunk = src.read(1 << 20)
                        if not chunk:
                            break
                        written += len(chunk)
                        if written > allowed:
                            raise LimitError(f"session archive {path} expands past {allowed} bytes")
                        dst.write(chunk)
    except zipfile.BadZipFile as exc:
        raise FormatError(f"session archive {path} is not a readable zip file ({str(exc)[:80]})") from None
    except (zlib.error, EOFError, NotImplementedError, RuntimeError) as exc:
        raise FormatError(f"session archive {path} has a member that cannot be extracted "
                          f"({type(exc).__name__}: {str(exc)[:80]})") from None


def _archive_target(root: Path, info: zipfile.ZipInfo, path: Path) -> Optional[Path]:
    name = info.filename
    mode = (info.external_attr >> 16) & 0o170000
    if mode == stat.S_IFLNK:
        raise FormatError(f"session archive {path} holds a symbolic link ({name}); sessions hold plain files only")
    parts = PurePosixPath(name.replace("\\", "/")).parts
    if (not parts or name.startswith(("/", "\\")) or ".." in parts or PureWindowsPath(name).drive
            or any(p in ("", ".") for p in parts)):
        raise FormatError(f"session archive {path} holds a path outside itself: {name}")
    target = root.joinpath(*parts)
    if not str(target.resolve()).startswith(str(root) + os.sep):
        raise FormatError(f"session archive {path} holds a path outside itself: {name}")
    if info.is_dir():
        target.mkdir(parents=True, exist_ok=True)
        return None
    if target.exists():
        raise FormatError(f"session archive {path} holds {name} twice")
    return target


def _remove_dead_extractions() -> None:
    # Extractions of processes killed mid-load stay in the temp folder: remove those of dead processes.
    from ..io.jsonio import _pid_alive

    base = Path(tempfile.gettempdir())
    try:
        entries = list(base.glob(f"{EXTRACT_PREFIX}*"))
    except OSError:
        return
    for p in entries:
        pid = p.name[len(EXTRACT_PREFIX):].split("-", 1)[0]
        if pid.isdigit() and not _pid_alive(int(pid)) and p.is_dir() and not p.is_symlink():
            shutil.rmtree(p, ignore_errors=True)


def _refuse_links(folder: Path, shown: Path) -> None:
    """Refuse a session tree holding a symbolic link anywhere (it could reach files outside the session)."""
    for root, dirs, files in os.walk(folder, followlinks=False):
        for name in dirs + files:
            p = Path(root) / name
            if p.is_symlink():
                raise FormatError(f"session {shown} holds a symbolic link ({p.relative_to(folder)}); a session "
                                  "holds plain files only, so that opening it never reads files outside it")


def _inside(folder: Path, rel, field: str, where: str) -> Path:
    """``folder / rel`` for a manifest path ``rel`` that stays inside the session (no absolute, ``..``, link)."""
    if not isinstance(rel, str) or not rel or len(rel) > 1000:
        raise FormatError(f"{where}: {field} must be a relative path inside the session, found {rel!r}")
    parts = PurePosixPath(rel).parts
    if (rel.startswith(("/", "\\")) or "\\" in rel or PureWindowsPath(rel).drive or ".." in parts
            or "\x00" in rel or not parts):
        raise FormatError(f"{where}: {field} {rel!r} is not a path inside the session (absolute paths and '..' "
                          "are refused: a session never reads files outside itself)")
    target = folder.joinpath(*parts)
    probe = folder
    for part in parts:
        probe = probe / part
        if probe.is_symlink():
            raise FormatError(f"{where}: {field} {rel!r} goes through a symbolic link; refused")
    return target


def _list(doc: dict, key: str, where: str, required: bool = False) -> list:
    value = doc.get(key)
    if value is None:
        if required:
            raise FormatError(f"{where} lacks the required key {key!r}")
        return []
    if not isinstance(value, list):
        raise FormatError(f"{where}: {key!r} must be a list, found {type(value).__name__}")
    return value


def _obj(value, field: str, where: str) -> dict:
    if not isinstance(value, dict):
        raise FormatError(f"{where}: {field} must be an object, found {type(value).__name__}")
    return value


def _endpoints(value, field: str, where: str) -> list:
    if not isinstance(value, list) or len(value) > 2:
        raise FormatError(f"{where}: {field} must be a list of at most two [u, v] pixel positions")
    out = []
    for k, p in enumerate(value):
        if not isinstance(p, list) or len(p) != 2:
            raise FormatError(f"{where}: {field}[{k}] must be [u, v]")
        out.append([_v.number(x, f"{field}[{k}]", where, lo=-1e6, hi=1e6) for x in p])
    return out


def _linearised(scan, camera) -> Optional[str]:
    """Record ``camera`` in ``scan`` unless it carries one (model.camera.linearise_scan); the note."""
    if camera is None:
        return None
    from .camera import linearise_scan

    return linearise_scan(scan, camera, "the loaded calibration")


_PIXEL_FIELDS = ("v", "u", "cls", "cos_alpha", "beta_deg", "r_mm", "I_over_L", "Is_over_L")


def _load_fit(material_path: Path, npz_path: Path, settings: FitSettings, shape: tuple) -> ReflectanceFit:
    mat = load_material(material_path)
    doc = mat.document
    unc = doc.get("uncertainty") or {}
    if not isinstance(unc, dict):
        raise FormatError(f"{material_path}: 'uncertainty' must be an object")
    if not npz_path.is_file():
        raise FormatError(f"the fit {material_path} has no per-pixel file {npz_path.name}")
    arrays = load_npz(npz_path, "per-pixel fit file", {"class_map": tuple(shape), **{k: None for k in _PIXEL_FIELDS}})
    n = arrays["v"].shape
    ok = len(n) == 1 and n[0] <= shape[0] * shape[1]
    for k in _PIXEL_FIELDS:
        want = n + (3,) if k in ("I_over_L", "Is_over_L") else n
        ok = ok and arrays[k].shape == want
    if not ok:
        raise FormatError(f"{npz_path}: the per-pixel arrays must have one length N (at most the scan's pixels): "
                          "N values, or N x 3 for I_over_L and Is_over_L")
    pixels = PixelTable(*(arrays[k] for k in _PIXEL_FIELDS))
    class_map = arrays["class_map"]
    rr = doc.get("r_range_mm")
    lp = doc.get("light_position_mm")

    def vec(value, length, name):
        return float_vector(value, length, name, material_path)

    def sigma(key):
        value = unc.get(key)
        if value is None:
            return np.full(3, np.nan)
        arr = np.asarray([np.nan if x is None else x for x in value], float) if isinstance(value, list) else None
        if arr is None or arr.shape != (3,):
            raise FormatError(f"{material_path}: uncertainty.{key} must be three numbers (or null)")
        return arr

    n_sigma = unc.get("n")
    if n_sigma is not None:
        n_sigma = _v.number(n_sigma, "uncertainty.n", str(material_path), lo=0.0)
    counts = _v.json_tree(_obj(doc.get("counts", {}) or {}, "counts", str(material_path)), "counts",
                          str(material_path))
    residuals = _v.json_tree(_obj(doc.get("residuals", {}) or {}, "residuals", str(material_path)), "residuals",
                             str(material_path))
    fit = ReflectanceFit(np.asarray(mat.Rd, float), np.asarray(mat.Rs, float), float(mat.n),
                         sigma("Rd"), sigma("Rs"), float(np.nan if n_sigma is None else n_sigma),
                         dict(counts), dict(residuals), settings, class_map, pixels,
                         vec(rr, 2, "r_range_mm") if rr is not None else None,
                         _v.text(doc.get("scan_id", "") or "", "scan_id", str(material_path), max_len=256),
                         vec(lp, 3, "light_position_mm") if lp is not None else None)
    fit.undetermined = doc.get("undetermined") if isinstance(doc.get("undetermined"), dict) else None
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
    """Rotating autosaves of one process's session: ``FOLDER/slot-<pid>-<id>/autosave-1`` (newest) .. ``-G``.

    Each process (each workstation window) autosaves into its own slot and
    holds the slot's lock while it lives, so two windows never overwrite or
    clear each other's autosaves; a slot whose lock nobody holds belongs to a
    process that ended without a clean exit, and its autosaves are offered
    for recovery (:meth:`available`, :meth:`recover`).

    A new autosave is written completely (atomic session save into the slot's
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
        self.slot = self.folder / f"slot-{os.getpid()}-{secrets.token_hex(3)}"
        self._lock = locks.ProcessLock(self.slot / ".lock")
        self._adopted: List[Path] = []
        self.clean_orphans()

    def clean_orphans(self) -> None:
        """Remove what processes that ended left unfinished: half-written autosaves, empty slots, extractions."""
        _remove_dead_extractions()
        for slot in self.orphan_slots():
            shutil.rmtree(slot / "autosave-new", ignore_errors=True)  # incomplete by definition
            remove_stale_temps(slot / "autosave-new")
            if slot != self.folder and not any(self._gen(k, slot).is_dir() for k in range(1, self.generations + 1)):
                shutil.rmtree(slot, ignore_errors=True)

    def _gen(self, k: int, slot: Optional[Path] = None) -> Path:
        return (slot or self.slot) / f"autosave-{k}"

    def _claim(self) -> None:
        if not self._lock.held:
            self.slot.mkdir(parents=True, exist_ok=True)
            if self._lock.acquire() is not None:  # pragma: no cover - the slot name is this process's own
                raise ReflectLabError(f"the autosave slot {self.slot} is held by another process")

    def save(self, session: Session) -> Path:
        """Autosave ``session`` (it stays dirty and keeps its own path)."""
        self._claim()
        new = self.slot / "autosave-new"
        if new.exists():
            shutil.rmtree(new, ignore_errors=True)
        session.save(new, remember=False, force=True)
        # the session's own path is recorded so a recovery can offer to save there
        _patch_manifest(new, {"autosave_of": str(session.path) if session.path else None})
        last = self._gen(self.generations)
        if last.exists():
            shutil.rmtree(last)
        for k in range(self.generations - 1, 0, -1):
            if self._gen(k).exists():
                os.replace(self._gen(k), self._gen(k + 1))
        os.replace(new, self._gen(1))
        _fsync_dir(self.slot)
        return self._gen(1)

    def orphan_slots(self) -> List[Path]:
        """Slots of processes that ended without a clean exit (nobody holds their lock), newest first."""
        out = []
        try:
            entries = [p for p in self.folder.iterdir() if p.name.startswith("slot-") and p.is_dir()]
        except OSError:
            return out
        for p in entries:
            if p == self.slot or p.is_symlink() or locks.is_held(p / ".lock"):
                continue
            out.append(p)
        if self._gen(1, self.folder).is_dir():
            out.append(self.folder)  # autosaves of ReflectLab before slots (autosave-1 in the folder itself)
        return sorted(out, key=_newest_mtime, reverse=True)

    def others_running(self) -> List[dict]:
        """What is known of the other live processes autosaving into this folder."""
        out = []
        try:
            entries = [p for p in self.folder.iterdir() if p.name.startswith("slot-") and p != self.slot]
        except OSError:
            return out
        for p in entries:
            owner = locks.holder(p / ".lock")
            if owner is not None:
                out.append(owner)
        return out

    def available(self) -> List[Path]:
        """Complete autosaves, newest first: this process's, then those of ended processes.

        A generation whose manifest is unreadable is skipped; another live
        window's autosaves are never listed.
        """
        out = []
        for slot in [self.slot] + self.orphan_slots():
            for k in range(1, self.generations + 1):
                p = self._gen(k, slot)
                if not (p / MANIFEST).is_file():
                    continue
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
            of = doc.get("autosave_of")
            s.path = Path(of) if isinstance(of, str) and of else None
            s.dirty = True
            if p.parent != self.slot and p.parent not in self._adopted:
                self._adopted.append(p.parent)  # cleared with this process's own autosaves
            return s
        raise FormatError("no autosave could be recovered" + (": " + "; ".join(errors) if errors else ""))

    def clear(self) -> None:
        """Remove this process's autosaves and those it recovered (after a clean exit or an explicit save)."""
        for slot in [self.slot] + self._adopted:
            for p in [self._gen(k, slot) for k in range(1, self.generations + 1)] + [slot / "autosave-new"]:
                shutil.rmtree(p, ignore_errors=True)
            remove_stale_temps(slot / "autosave-new")
            if slot != self.folder and slot != self.slot:
                shutil.rmtree(slot, ignore_errors=True)
        self._adopted = []

    def close(self) -> None:
        """Release the slot (its autosaves stay, for a later recovery, unless :meth:`clear` removed them)."""
        self._lock.release()
        if self.slot.is_dir() and not any(p.name != ".lock" for p in self.slot.iterdir()):
            shutil.rmtree(self.slot, ignore_errors=True)


def _newest_mtime(p: Path) -> float:
    try:
        return max([p.stat().st_mtime] + [c.stat().st_mtime for c in p.iterdir()])
    except OSError:
        return 0.0


def _patch_manifest(folder: Path, extra: dict) -> None:
    path = folder / MANIFEST
    doc = read_json(path, "session file")
    doc.update(extra)
    atomic_write_json(path, doc)


__all__ = ["Signal", "ScanRecord", "Region", "Preview", "CompensationRecord", "Session", "AutosaveStore",
           "lock_path", "SESSION_FORMAT", "SESSION_VERSION", "SCAN_KINDS", "PURPOSES"]
