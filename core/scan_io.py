"""The scan folder on disk (documented in ``docs/formats.md``).

::

    SCAN_DIR/
      scan.json     versioned manifest (format "reflectlab.scan", version 1)
      points.npy    H x W x 3 float32, mm, NaN = not measured
      image.png     RGB, 8 or 16 bit, registered with points.npy
      mask.png      optional: non-zero = valid measurement
      ...           optional extra files named in the manifest's "extra_files"

A folder is written as a whole: into a temporary sibling folder (each file
fsynced), which then replaces the target by rename, so a reader never sees a
half-written scan and an old scan is not lost if writing the new one fails.
Arrays are read with ``allow_pickle=False``.
"""
from __future__ import annotations

import io
import math
import os
import shutil
import tempfile
from pathlib import Path
from typing import Mapping, Optional, Union

import numpy as np

from .errors import FormatError
from .imageio import read_image, read_mask, write_mask, write_png, parse_encoding
from .jsonio import atomic_write_bytes, atomic_write_json, float_vector, read_document, require
from .scan import Scan, ScanMeta, validate_scan_arrays

PathLike = Union[str, os.PathLike]

SCAN_FORMAT = "reflectlab.scan"
SCAN_VERSION = 1
MANIFEST = "scan.json"


def npy_bytes(array: np.ndarray) -> bytes:
    """The ``.npy`` serialisation of ``array`` (never pickled)."""
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(array), allow_pickle=False)
    return buf.getvalue()


def load_npy(path: PathLike, what: str) -> np.ndarray:
    """Load a ``.npy`` file with ``allow_pickle=False`` and a clear error."""
    path = Path(path)
    if not path.is_file():
        raise FormatError(f"{what} {path} does not exist")
    with open(path, "rb") as fh:
        magic = fh.read(6)
    if magic != b"\x93NUMPY":
        raise FormatError(f"{what} {path} is not a readable .npy file (no NumPy header); save it with numpy.save")
    try:
        return np.load(path, allow_pickle=False)
    except ValueError as exc:
        if "pickle" in str(exc).lower():
            raise FormatError(f"{what} {path} is not a plain numeric .npy array: it holds pickled objects, "
                              "which ReflectLab never loads; save it with numpy.save from a float array") from None
        raise FormatError(f"{what} {path} is not a readable .npy file ({exc})") from None
    except (OSError, EOFError) as exc:
        raise FormatError(f"{what} {path} is not a readable .npy file ({exc})") from None


def save_scan(scan: Scan, folder: PathLike, extra_files: Optional[Mapping[str, bytes]] = None) -> Path:
    """Write ``scan`` to ``folder`` atomically; return the folder.

    Parameters
    ----------
    scan : Scan
    folder : path-like
        Target scan folder; replaced as a whole if it exists.
    extra_files : mapping of file name to bytes, optional
        Further files stored in the folder and listed in the manifest (e.g.
        the virtual lab's ground truth).
    """
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise FormatError(f"{folder} exists and is not a folder; choose another output path")
    if folder.is_dir() and any(folder.iterdir()) and not (folder / MANIFEST).is_file():
        raise FormatError(f"{folder} is a non-empty folder that is not a scan; refusing to replace it")
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{folder.name}.", suffix=".tmp", dir=folder.parent))
    try:
        atomic_write_bytes(tmp / "points.npy", npy_bytes(scan.points_mm.astype(np.float32)))
        write_png(tmp / "image.png", scan.image)
        if scan.mask is not None:
            write_mask(tmp / "mask.png", scan.mask)
        names = []
        for name, data in (extra_files or {}).items():
            if Path(name).name != name or name in (MANIFEST, "points.npy", "image.png", "mask.png"):
                raise ValueError(f"invalid extra file name {name!r}")
            atomic_write_bytes(tmp / name, data)
            names.append(name)
        atomic_write_json(tmp / MANIFEST, manifest_of(scan, extra_files=names))
        replace_folder(tmp, folder)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return folder


def replace_folder(new: Path, target: Path) -> None:
    """Put folder ``new`` in place of ``target`` by renames; the old one is restored on failure."""
    if target.exists():
        old = target.with_name(f".{target.name}.old-{os.getpid()}")
        shutil.rmtree(old, ignore_errors=True)
        os.replace(target, old)
        try:
            os.replace(new, target)
        except BaseException:
            os.replace(old, target)
            raise
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(new, target)


def manifest_of(scan: Scan, extra_files: Optional[list] = None) -> dict:
    """The ``scan.json`` manifest document of ``scan``."""
    h, w = scan.shape
    bits = 8 if scan.image.dtype == np.uint8 else 16
    m = scan.meta
    return {
        "format": SCAN_FORMAT,
        "version": SCAN_VERSION,
        "scan_id": m.scan_id,
        "device": {"model": m.device, "serial_number": m.serial_number},
        "acquired_utc": m.acquired_utc,
        "units": "mm",
        "width_px": w,
        "height_px": h,
        "viewpoint_mm": scan.viewpoint_mm.tolist(),
        "points": {"file": "points.npy", "dtype": "float32", "shape": [h, w, 3]},
        "image": {
            "file": "image.png",
            "bits": bits,
            "encoding": m.encoding,
            "saturation_level": int(m.saturation_level),
            "exposure": float(m.exposure),
        },
        "mask": {"file": "mask.png"} if scan.mask is not None else None,
        "extra_files": list(extra_files or []),
        "extra": m.extra,
    }


def validate_scan_metadata(fields: Mapping, max_code: int, source: str) -> ScanMeta:
    """A :class:`ScanMeta` from raw metadata values, checked by the rules every scan source applies.

    The scan loader and the digitizer driver (a device's scan payload) both
    call this, so a scan the loader would refuse is refused where it enters,
    not saved and then refused by every later command.

    Parameters
    ----------
    fields : mapping
        Keys of :class:`ScanMeta`; a missing key takes its default (the
        saturation level: ``max_code``).
    max_code : int
        255 for an 8-bit image, 65535 for 16 bit.
    source : str
        What the values came from, for the messages.

    Raises
    ------
    FormatError
        Naming the source and the field: a saturation level that is not a
        whole code in 1..max_code, an exposure that is not a finite positive
        number, an unknown encoding, ``extra`` not an object.
    """
    saturation = fields.get("saturation_level", max_code)
    if (isinstance(saturation, bool) or not isinstance(saturation, (int, float)) or not math.isfinite(saturation)
            or saturation != int(saturation) or not (0 < saturation <= max_code)):
        raise FormatError(f"{source}: saturation_level must be a code in 1..{max_code}, found {saturation!r}")
    exposure = fields.get("exposure", 1.0)
    if (isinstance(exposure, bool) or not isinstance(exposure, (int, float)) or not math.isfinite(exposure)
            or not exposure > 0):
        raise FormatError(f"{source}: exposure must be a finite positive number, found {exposure!r}")
    encoding = fields.get("encoding", "linear")
    if not isinstance(encoding, str):
        raise FormatError(f"{source}: encoding must be text (linear, srgb or gamma:G), found {encoding!r}")
    extra = fields.get("extra") or {}
    if not isinstance(extra, dict):
        raise FormatError(f"{source}: extra must be an object, found {type(extra).__name__}")
    base = ScanMeta()
    return ScanMeta(device=str(fields.get("device", base.device)), serial_number=str(fields.get("serial_number", "")),
                    acquired_utc=str(fields.get("acquired_utc", base.acquired_utc)),
                    encoding=parse_encoding(encoding), saturation_level=int(saturation), exposure=float(exposure),
                    scan_id=str(fields.get("scan_id", "")) or base.scan_id, extra=extra)


def load_scan(folder: PathLike) -> Scan:
    """Read a scan folder written by :func:`save_scan` (or by hand to the format).

    Raises
    ------
    FormatError
        For a missing, malformed or inconsistent file, naming it.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise FormatError(f"scan folder {folder} does not exist (expected a folder holding {MANIFEST})")
    path = folder / MANIFEST
    if not path.is_file():
        raise FormatError(f"{folder} is not a scan folder: it has no {MANIFEST}")
    doc = read_document(path, SCAN_FORMAT, SCAN_VERSION, "scan manifest")
    if doc.get("units", "mm") != "mm":
        raise FormatError(f"{path}: units are {doc.get('units')!r}; ReflectLab scans are in mm")
    viewpoint = float_vector(require(doc, "viewpoint_mm", path, "scan manifest"), 3, "viewpoint_mm", path)
    points_spec = require(doc, "points", path, "scan manifest")
    image_spec = require(doc, "image", path, "scan manifest")
    if not isinstance(points_spec, dict) or not isinstance(image_spec, dict):
        raise FormatError(f"{path}: 'points' and 'image' must be objects naming their files")
    points = load_npy(folder / _file_name(points_spec, "points", path), "point grid")
    if points.dtype not in (np.float32, np.float64):
        raise FormatError(f"point grid of {folder} has dtype {points.dtype}; expected float32")
    image = read_image(folder / _file_name(image_spec, "image", path), "colour image")
    if image.ndim != 3:
        raise FormatError(f"colour image of {folder} is grey; a scan needs an RGB image")
    bits = image_spec.get("bits")
    actual_bits = 8 if image.dtype == np.uint8 else 16
    if bits is not None and bits != actual_bits:
        raise FormatError(f"{path} says the image is {bits} bit but image.png is {actual_bits} bit")
    mask = None
    mask_spec = doc.get("mask")
    if mask_spec:
        if not isinstance(mask_spec, dict):
            raise FormatError(f"{path}: 'mask' must be null or an object naming its file")
        mask = read_mask(folder / _file_name(mask_spec, "mask", path), points.shape[:2], "scan mask")
    validate_scan_arrays(points, image, viewpoint, mask, source=str(folder))
    if doc.get("width_px", points.shape[1]) != points.shape[1] or doc.get("height_px", points.shape[0]) != points.shape[0]:
        raise FormatError(f"{path}: width_px/height_px disagree with the point grid {points.shape[1]}x{points.shape[0]}")
    max_code = 255 if image.dtype == np.uint8 else 65535
    device = doc.get("device") or {}
    meta = validate_scan_metadata({
        "device": str(device.get("model", "unknown")) if isinstance(device, dict) else "unknown",
        "serial_number": str(device.get("serial_number", "")) if isinstance(device, dict) else "",
        "acquired_utc": str(doc.get("acquired_utc", "")),
        "encoding": image_spec.get("encoding", "linear"),
        "saturation_level": image_spec.get("saturation_level", max_code),
        "exposure": image_spec.get("exposure", 1.0),
        "scan_id": str(doc.get("scan_id", "")) or folder.name,
        "extra": doc.get("extra") if isinstance(doc.get("extra"), dict) else {},
    }, max_code, str(path))
    return Scan(points_mm=points.astype(np.float32), image=image, viewpoint_mm=viewpoint, meta=meta, mask=mask)


def _file_name(spec: dict, what: str, path: Path) -> str:
    name = spec.get("file")
    if not isinstance(name, str) or not name or Path(name).name != name:
        raise FormatError(f"{path}: '{what}.file' must be a plain file name inside the scan folder")
    return name


def import_scan(xyz_path: PathLike, image_path: PathLike, viewpoint_mm, mask_path: Optional[PathLike] = None,
                saturation_level: Optional[int] = None, encoding: str = "linear", exposure: float = 1.0,
                device: str = "imported") -> Scan:
    """Make a :class:`Scan` from plain arrays: an ``.npy`` point grid and an RGB image.

    Parameters
    ----------
    xyz_path : path-like
        H x W x 3 float32 ``.npy`` in mm, NaN where not measured.
    image_path : path-like
        RGB PNG (8 or 16 bit) registered with the grid.
    viewpoint_mm : sequence of 3 floats
        The viewpoint E in the grid's frame.
    mask_path : path-like, optional
        Valid-measurement mask (non-zero = valid).
    saturation_level : int, optional
        Saturation code; defaults to the image's largest code.
    encoding : str
        ``linear``, ``srgb`` or ``gamma:G``.
    exposure : float
        Relative exposure of the image.
    """
    points = load_npy(xyz_path, "point grid")
    if points.dtype.kind != "f":
        raise FormatError(f"point grid {xyz_path} has dtype {points.dtype}; expected float32 (mm)")
    if points.ndim != 3 or points.shape[-1] != 3:
        raise FormatError(f"point grid {xyz_path} has shape {points.shape}; expected H x W x 3")
    image = read_image(image_path, "colour image")
    if image.ndim != 3:
        raise FormatError(f"colour image {image_path} is grey; the scan needs an RGB image")
    mask = read_mask(mask_path, points.shape[:2], "mask") if mask_path is not None else None
    max_code = 255 if image.dtype == np.uint8 else 65535
    if saturation_level is None:
        saturation_level = max_code
    if not (0 < saturation_level <= max_code):
        raise FormatError(f"saturation level {saturation_level} is outside 1..{max_code} for a "
                          f"{8 if max_code == 255 else 16}-bit image")
    if not (exposure > 0):
        raise FormatError(f"exposure must be positive, found {exposure}")
    meta = ScanMeta(device=device, encoding=parse_encoding(encoding), saturation_level=int(saturation_level),
                    exposure=float(exposure))
    return Scan(points_mm=points.astype(np.float32), image=image, viewpoint_mm=np.asarray(viewpoint_mm, float),
                meta=meta, mask=mask)
