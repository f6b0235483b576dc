"""What the calibration wizard has done so far: plain data, kept by the main window.

:class:`CalibrationState` holds the cylinder scan with its segments, detected
observations, the user's endpoint picks and the light-position result, and the
plate scans with their distances, coverage and the attenuation fit.  The main
window keeps it (``window.calibration_state``), so that going back in the wizard
keeps what was done and a wizard opened again resumes.  No Qt here.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, List, Optional

import numpy as np

from ..core.errors import ReflectLabError


@dataclass
class PlateScan:
    """One white-plate scan of the wizard: its session name and its usable pixels' distances r (mm)."""

    name: str
    scan: object
    r_mm: np.ndarray
    error: str = ""
    r_bins_mm: np.ndarray = field(default_factory=lambda: np.zeros(0))
    L_bins: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))

    def summary(self) -> tuple:
        if self.r_mm.size == 0:
            return float("nan"), (float("nan"), float("nan")), 0
        return (float(np.median(self.r_mm)), (float(np.percentile(self.r_mm, 1)), float(np.percentile(self.r_mm, 99))),
                int(self.r_mm.size))


@dataclass
class CalibrationState:
    """What the wizard has done so far (kept by the main window; a reopened wizard resumes)."""

    cylinder_scan_name: Optional[str] = None
    cylinder_scan: object = None
    segments: list = field(default_factory=list)
    observations: list = field(default_factory=list)   # CylinderObservation or None, per segment
    problems: Dict[int, str] = field(default_factory=dict)  # segment index -> what is wrong
    picks: Dict[int, list] = field(default_factory=dict)    # segment index -> [[u, v], [u, v]] (the user's)
    picked_mm: Dict[int, np.ndarray] = field(default_factory=dict)  # the picks' surface points (2, 3), mm
    region_ids: Dict[int, int] = field(default_factory=dict)  # segment index -> session region id
    mesh: object = None
    light_result: object = None
    light_error: str = ""
    plates: List[PlateScan] = field(default_factory=list)
    plates_light_mm: Optional[np.ndarray] = None  # the P the plates' distances were computed for
    working_range_mm: Optional[tuple] = None
    coverage: object = None
    attenuation: object = None
    attenuation_error: str = ""
    saved_path: Optional[str] = None
    saved_revision: int = -1

    @property
    def light_position_mm(self) -> Optional[np.ndarray]:
        return None if self.light_result is None else np.asarray(self.light_result.position_mm, float)


def plate_scan(name: str, scan, light_position_mm) -> PlateScan:
    """A plate scan's usable pixels and its L(r) samples (:func:`~reflectlab.core.calibration.plate_samples`).

    A scan without usable plate pixels comes back with the reason instead (the page lists it).
    """
    from ..core.calibration import plate_samples

    try:
        smp = plate_samples(scan, light_position_mm)
    except ReflectLabError as exc:
        return PlateScan(name, scan, np.zeros(0), str(exc))
    return PlateScan(name, scan, smp.r_mm, "", smp.r_bins_mm, smp.L_bins)
