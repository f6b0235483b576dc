"""Workstation preferences in QSettings, with defaults and a reset.

Keys (all optional; missing keys read as their default)::

    recent_sessions    list of paths, newest first (at most MAX_RECENT)
    device/port        the last real digitizer's port or URL ("" = the virtual one);  device/baud
    device/serial      its serial number (the port is reused only if it still identifies so)
    fit/beta_t_deg, fit/estimator, fit/detection
    view/brush_radius_px, view/layout ("side": photo | 3D side by side, "tabs": one at a time)
    preview/bounces, preview/samples (first frame), preview/max_samples (last frame)
    autosave/interval_s   (0 = off)
    window/geometry, window/state
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, List, Optional

from PySide6.QtCore import QSettings

MAX_RECENT = 8
DEFAULTS = {
    "device/port": "",
    "device/serial": "",
    "device/baud": 921600,
    "fit/beta_t_deg": 20.0,
    "fit/estimator": "default",
    "fit/detection": True,
    "view/brush_radius_px": 6,
    "view/layout": "side",
    "preview/bounces": 3,
    "preview/samples": 64,
    "preview/max_samples": 1024,
    "autosave/interval_s": 60,
    "calibration/path": "",
    "calibration/lamp": "",
    "calibration/max_age_days": 30.0,
}


class AppSettings:
    """Typed access to the workstation's QSettings.

    Parameters
    ----------
    path : optional ini file (tests, portable installs); default: the user's
        ``ReflectLab/workstation`` settings.
    """

    def __init__(self, path: Optional[str] = None) -> None:
        self.path = Path(path) if path else None
        if path:
            self.qs = QSettings(str(path), QSettings.IniFormat)
        else:
            self.qs = QSettings("ReflectLab", "workstation")

    def data_dir(self) -> Path:
        """Where the workstation keeps its files (autosaves): beside an ini file given explicitly,
        else the per-user application-data folder QStandardPaths names for this system
        (``~/.local/share/ReflectLab/...`` on Linux, ``%LOCALAPPDATA%\\ReflectLab\\...`` on Windows).
        Never derived from QSettings.fileName(), which on Windows is a registry key."""
        if self.path is not None:
            return self.path.resolve().parent
        from PySide6.QtCore import QStandardPaths

        base = QStandardPaths.writableLocation(QStandardPaths.AppLocalDataLocation)
        if not base:
            base = str(Path.home() / ".reflectlab")
        return Path(base)

    def get(self, key: str) -> Any:
        default = DEFAULTS.get(key)
        value = self.qs.value(key, default)
        if isinstance(default, bool):
            return value in (True, "true", "1", 1)
        if isinstance(default, int):
            try:
                return int(value)
            except (TypeError, ValueError):
                return default
        if isinstance(default, float):
            try:
                return float(value)
            except (TypeError, ValueError):
                return default
        return value

    def set(self, key: str, value: Any) -> None:
        self.qs.setValue(key, value)

    def recent_sessions(self) -> List[str]:
        value = self.qs.value("recent_sessions", [])
        if isinstance(value, str):
            value = [value]
        return [str(v) for v in (value or [])]

    def add_recent(self, path) -> List[str]:
        p = str(Path(path))
        items = [p] + [r for r in self.recent_sessions() if r != p]
        items = items[:MAX_RECENT]
        self.qs.setValue("recent_sessions", items)
        return items

    def remove_recent(self, path) -> None:
        self.qs.setValue("recent_sessions", [r for r in self.recent_sessions() if r != str(path)])

    def reset(self) -> None:
        """Forget every preference (recent sessions, window layout, defaults come back)."""
        self.qs.clear()
        self.qs.sync()

    def sync(self) -> None:
        self.qs.sync()
