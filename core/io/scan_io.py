"""The scan folder on disk (documented in ``docs/formats.md``).

::

    SCAN_DIR/
      scan.json     versioned manifest (format "reflectlab.scan", version 1 or 2)
      points.npy    H x W x 3 float32, mm, NaN = not measured
      image.png     RGB, 8 or 16 bit, registered with points.npy
      image.npy     (version 2, instead of image.png) H x W x 3 float32 linear
                    intensity: a merged multi-exposure (HDR) scan
      noise.npy     (version 2, optional) H x W x 3 float32 per-pixel noise sigma
      mask.png      optional: non-zero = valid measurement
      ...           optional extra files named in the manifest's "extra_files"

A scan with 8/16-bit codes and no noise file is written as version 1, byte
for byte as before version 2 existed; version 2 is written only for what
version 1 cannot hold (a float image, a noise file).  Both load.

A folder is written as a whole: into a temporary sibling folder (each file
fsynced), which then replaces the target by rename, so a reader never sees a
half-written scan and an old scan is not lost if writing the new one fails.
Arrays are read with ``allow_pickle=False``.
"""
from __future__ import annotations

import io
import os
import shutil
import zipfile
import zlib
from pathlib import Path
from typing import Mapping, Optional, Union

import numpy as np

from ..errors import FormatError, LimitError
from ..limits import MAX_PIXELS, check_memory
from .imageio import read_image, read_mask, write_mask, write_png, parse_encoding
from .jsonio import (atomic_write_bytes, atomic_write_json, float_vector, make_temp_folder, read_document,  # noqa: F401
                     recover_folder, replace_folder, require)
from ..model.scan import FLOAT_MAX_CODE, Scan, ScanMeta, max_code_of, validate_scan_arrays
from .. import validate as _v

PathLike = Union[str, os.PathLike]

SCAN_FORMAT = "reflectlab.scan"
#: Newest manifest version read and written.  Version 2 adds a float32 linear image (``image.npy``),
#: a per-pixel noise sigma (``noise.npy``) and ``image.camera_calibration`` (the camera calibration
#: the codes are linearised through).
SCAN_VERSION = 2
#: The version a scan of 8/16-bit codes without noise sigma or camera calibration is written as, so
#: older ReflectLabs read every scan whose meaning they know and refuse the others.
SCAN_VERSION_CODES = 1
MANIFEST = "scan.json"
#: Files of the scan itself (an extra file may not take these names).
_OWN_FILES = (MANIFEST, "points.npy", "image.png", "image.npy", "noise.npy", "mask.png")


def npy_bytes(array: np.ndarray) -> bytes:
    """The ``.npy`` serialisation of ``array`` (never pickled)."""
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(array), allow_pickle=False)
    return buf.getvalue()


#: Most elements an array file may declare (a 64 Mpx plane of 4 values).
MAX_ARRAY_ELEMENTS = 4 * MAX_PIXELS


def read_npy_header(fh, source: str, available: int, expected: Optional[tuple] = None) -> tuple[tuple, np.dtype, bool]:
    """(shape, dtype, fortran_order) of the ``.npy`` stream ``fh`` (positioned at its start), checked before any data is read.

    Refused: no NumPy header, a malformed or oversized header, object (pickled)
    arrays, more elements than :data:`MAX_ARRAY_ELEMENTS`, more bytes than the
    ``available`` ones that follow the header, or more than the memory budget.
    """
    from numpy.lib import format as npformat

    try:
        version = npformat.read_magic(fh)
        if version == (1, 0):
            shape, fortran, dtype = npformat.read_array_header_1_0(fh)
        elif version == (2, 0):
            shape, fortran, dtype = npformat.read_array_header_2_0(fh)
        else:
            raise ValueError(f"unsupported .npy version {version}")
    except Exception as exc:  # numpy's header parser raises ValueError, SyntaxError, tokenize errors, ...
        if "pickle" in str(exc).lower() or "object" in str(exc).lower():
            raise FormatError(f"{source} is not a plain numeric .npy array: it holds pickled objects, "
                              "which ReflectLab never loads; save it with numpy.save from a float array") from None
        raise FormatError(f"{source} is not a readable .npy file ({str(exc)[:120]}); save it with numpy.save") from None
    if dtype.hasobject:
        raise FormatError(f"{source} is not a plain numeric .npy array: it holds pickled objects, "
                          "which ReflectLab never loads; save it with numpy.save from a float array")
    if not all(isinstance(n, int) and n >= 0 for n in shape):
        raise FormatError(f"{source}: the .npy header declares the shape {shape}")
    if expected is not None and (len(expected) != len(shape)
                                 or any(e is not None and e != n for e, n in zip(expected, shape))):
        raise FormatError(f"{source} has shape {tuple(shape)}, expected {tuple(expected)}")
    count = 1
    for n in shape:
        count *= n
    if count > MAX_ARRAY_ELEMENTS:
        raise LimitError(f"{source} declares an array of shape {shape} ({count} elements), more than the limit "
                         f"of {MAX_ARRAY_ELEMENTS}: refused before reading")
    nbytes = count * dtype.itemsize
    left = available - fh.tell()
    if nbytes > left:
        raise FormatError(f"{source} declares an array of shape {shape} ({nbytes} bytes) but holds only "
                          f"{max(left, 0)} bytes of data: the file is cut off or its header is wrong")
    check_memory(2 * nbytes, f"the array of shape {shape}", source)
    return tuple(shape), dtype, bool(fortran)


def load_npy(path: PathLike, what: str, expected: Optional[tuple] = None) -> np.ndarray:
    """Load a ``.npy`` file with ``allow_pickle=False``, its header checked first (:func:`read_npy_header`).

    ``expected``: the required shape (``None`` entries free), checked on the header before any data is read.
    """
    path = Path(path)
    if not path.is_file():
        raise FormatError(f"{what} {path} does not exist")
    source = f"{what} {path}"
    with open(path, "rb") as fh:
        if fh.read(6) != b"\x93NUMPY":
            raise FormatError(f"{source} is not a readable .npy file (no NumPy header); save it with numpy.save")
        fh.seek(0)
        read_npy_header(fh, source, os.fstat(fh.fileno()).st_size, expected)
    try:
        return np.load(path, allow_pickle=False)
    except ValueError as exc:
        if "pickle" in str(exc).lower():
            raise FormatError(f"{source} is not a plain numeric .npy array: it holds pickled objects, "
                              "which ReflectLab never loads; save it with numpy.save from a float array") from None
        raise FormatError(f"{source} is not a readable .npy file ({exc})") from None
    except (OSError, EOFError) as exc:
        raise FormatError(f"{source} is not a readable .npy file ({exc})") from None


def load_npz(path: PathLike, what: str, expected: Mapping[str, Optional[tuple]],
             max_bytes: Optional[int] = None) -> dict:
    """Arrays ``expected`` (name -> required shape, ``None`` entries free) of an ``.npz`` archive.

    Each member's header is checked (:func:`read_npy_header`, and the shape
    against ``expected``) before its data are decompressed, so a small archive
    declaring a huge array is refused rather than inflated; a missing member
    is an error naming it; members not asked for are never read.
    """
    path = Path(path)
    source = f"{what} {path}"
    if not path.is_file():
        raise FormatError(f"{source} does not exist")
    out = {}
    try:
        with zipfile.ZipFile(path) as z:
            names = set(z.namelist())
            for name, shape in expected.items():
                member = f"{name}.npy"
                if member not in names:
                    raise FormatError(f"{source} lacks the array {name!r}")
                info = z.getinfo(member)
                with z.open(info) as fh:
                    got, dtype, fortran = read_npy_header(fh, f"{source}: array {name!r}", info.file_size, shape)
                    count = int(np.prod(got)) if got else 1
                    data = fh.read(count * dtype.itemsize)
                    if len(data) != count * dtype.itemsize:
                        raise FormatError(f"{source}: array {name!r} is cut off")
                    flat = np.frombuffer(data, dtype=dtype)
                    out[name] = (flat.reshape(got[::-1]).T if fortran else flat.reshape(got)).copy()
    except zipfile.BadZipFile:
        raise FormatError(f"{source} is not a readable .npz archive") from None
    except (OSError, EOFError, zlib.error) as exc:
        raise FormatError(f"{source} is not a readable .npz archive ({str(exc)[:100]})") from None
    return out


#: Range of a scan's relative exposure (gain x time); the virtual digitizer's is 1/16 .. 16.
EXPOSURE_RANGE = (1e-6, 1e6)
#: Farthest viewpoint coordinate accepted (mm).
MAX_COORDINATE_MM = 1e7
#: Largest saturation level of a float (linear) image: far beyond any exposure ratio's clip.
MAX_FLOAT_SATURATION = 1e30
#: Longest device, serial number, scan id or time text accepted.
MAX_META_TEXT = 256


def validate_scan_metadata(fields: Mapping, max_code: int, source: str) -> ScanMeta:
    """A :class:`ScanMeta` from raw metadata values, each checked; the rules every scan source applies.

    The scan loader, the importers and the digitizer driver (a device's reply)
    call this, so a scan is refused where it enters rather than saved and then
    refused by every later command.

    Parameters
    ----------
    fields : mapping
        Keys of :class:`ScanMeta`: ``device``, ``serial_number``, ``acquired_utc``,
        ``encoding``, ``saturation_level``, ``exposure``, ``scan_id``, ``extra``;
        a missing key takes the default (saturation level: ``max_code``).
    max_code : int or float
        255 for an 8-bit image, 65535 for 16 bit, ``FLOAT_MAX_CODE`` (1.0) for a
        float32 linear image (its saturation level is then a positive linear
        value, its encoding must be ``linear``).
    source : str
        What the values came from, for the messages ("scan manifest X/scan.json").

    Raises
    ------
    FormatError
        Naming the source and the field: exposure not a finite number in
        ``EXPOSURE_RANGE``, saturation level not a whole code in 1..max_code, an
        unknown encoding, text fields not text (or too long, or not valid
        Unicode), ``extra`` not a JSON object of bounded depth.
    """
    is_float = not isinstance(max_code, bool) and max_code == FLOAT_MAX_CODE
    if max_code not in (255, 65535) and not is_float:
        raise FormatError(f"{source}: the image must be 8 or 16 bit, or float32 linear")
    if not isinstance(fields, Mapping):
        raise FormatError(f"{source}: the scan metadata must be an object, found {type(fields).__name__}")
    base = ScanMeta()
    texts = {}
    for key in ("device", "serial_number", "acquired_utc", "scan_id"):
        value = fields.get(key, getattr(base, key) if key != "scan_id" else "")
        texts[key] = _v.text("" if value is None else value, key, source, max_len=MAX_META_TEXT)
    encoding = fields.get("encoding", "linear")
    if not isinstance(encoding, str):
        raise FormatError(f"{source}: encoding must be text (linear, srgb or gamma:G), found {encoding!r}")
    try:
        encoding = parse_encoding(encoding)
    except FormatError as exc:
        raise FormatError(f"{source}: {exc}") from None
    if is_float:
        if encoding != "linear":
            raise FormatError(f"{source}: a float32 image holds linear intensity; its encoding must be 'linear', "
                              f"found {encoding!r}")
        saturation = _v.number(fields.get("saturation_level", MAX_FLOAT_SATURATION), "saturation_level", source,
                               lo=0.0, lo_open=True, hi=MAX_FLOAT_SATURATION)
    else:
        saturation = _v.number(fields.get("saturation_level", max_code), "saturation_level", source,
                               lo=1, hi=max_code, integer=True)
    exposure = _v.number(fields.get("exposure", 1.0), "exposure", source,
                         lo=EXPOSURE_RANGE[0], hi=EXPOSURE_RANGE[1])
    extra = fields.get("extra")
    extra = {} if extra is None else extra
    if not isinstance(extra, dict):
        raise FormatError(f"{source}: extra must be an object, found {type(extra).__name__}")
    _v.json_tree(extra, "extra", source)
    camera = fields.get("camera_calibration")
    if camera is not None and is_float:
        raise FormatError(f"{source}: a camera calibration linearises codes; this float image is linear already "
                          "(drop the camera calibration)")
    if camera is not None:
        from ..model.camera import camera_from_document

        cal = camera_from_document(camera, f"{source}: camera_calibration")
        if cal.max_code != max_code:
            raise FormatError(f"{source}: the camera calibration is for {8 if cal.max_code == 255 else 16}-bit "
                              f"images, the image is {8 if max_code == 255 else 16}-bit")
    return ScanMeta(device=texts["device"], serial_number=texts["serial_number"],
                    acquired_utc=texts["acquired_utc"], encoding=encoding,
                    saturation_level=float(saturation) if is_float else int(saturation),
                    exposure=float(exposure), scan_id=texts["scan_id"] or base.scan_id, extra=extra,
                    camera_calibration=camera)


def validate_scan_meta(meta: ScanMeta, max_code: int, source: str) -> ScanMeta:
    """:func:`validate_scan_metadata` of a :class:`ScanMeta` (e.g. before it is written)."""
    return validate_scan_metadata({k: getattr(meta, k) for k in ("device", "serial_number", "acquired_utc",
                                                                  "encoding", "saturation_level", "exposure",
                                                                  "scan_id", "extra", "camera_calibration")},
                                  max_code, source)


def points_behind_viewpoint(points_mm: np.ndarray, viewpoint_mm: np.ndarray) -> int:
    """How many measured points lie behind the viewpoint (a sensor at E cannot see them).

    "In front" is the half-space around the mean viewing direction (E to the
    points); a digitizer's field of view is well under 180 degrees, so every
    point it measured lies in front.  A viewpoint given in another frame, or
    a sign flipped, puts many points behind it.
    """
    pts = np.asarray(points_mm).reshape(-1, 3)
    eye = np.asarray(viewpoint_mm, np.float64)
    # the mean viewing direction from a subsample (the axis needs no more), then one product over all
    # points (a NaN row compares False: unmeasured pixels are not counted)
    sample = pts[::max(1, len(pts) // 4096)].astype(np.float64)
    sample = sample[np.isfinite(sample).all(axis=1)] - eye
    if not len(sample):
        return 0
    with np.errstate(over="ignore", invalid="ignore"):
        norms = np.linalg.norm(sample, axis=1)
        ok = norms > 0
        if not ok.any():
            return int(np.count_nonzero(~np.isnan(pts).any(axis=1)))
        axis = (sample[ok] / norms[ok, None]).mean(axis=0)
        length = float(np.linalg.norm(axis))
        if not length > 1e-9:
            return int(np.count_nonzero(~np.isnan(pts).any(axis=1)))
        axis = axis / length
        depth = pts @ axis.astype(pts.dtype) if pts.dtype.kind == "f" else pts.astype(np.float64) @ axis
        return int(np.count_nonzero(depth <= float(eye @ axis)))


def validate_scan(scan: Scan, source: str) -> Scan:
    """Check a whole scan (arrays, metadata, viewpoint in front of the points); return it.

    A scan whose ``extra`` says ``"panoramic": true`` (a terrestrial scanner's
    360-degree grid, as the E57 importer marks one) has points all around its
    viewpoint by nature and is exempt from the "behind the viewpoint" test.

    Raises
    ------
    FormatError
        Naming the problem and the source.
    """
    validate_scan_arrays(scan.points_mm, scan.image, scan.viewpoint_mm, scan.mask, source=source,
                         noise_sigma=scan.noise_sigma)
    if scan.points_mm.dtype != np.float32:
        raise FormatError(f"{source}: the point grid must be float32 (mm), found {scan.points_mm.dtype}")
    validate_scan_meta(scan.meta, scan.max_code, source)
    if np.any(np.abs(scan.viewpoint_mm) > MAX_COORDINATE_MM):
        raise FormatError(f"{source}: the viewpoint {scan.viewpoint_mm.tolist()} lies more than "
                          f"{MAX_COORDINATE_MM:g} mm away; not a digitizer's position in mm")
    behind = 0 if scan.meta.extra.get("panoramic") is True else points_behind_viewpoint(scan.points_mm,
                                                                                         scan.viewpoint_mm)
    if behind:
        raise FormatError(f"{source}: {behind} measured points lie behind the viewpoint "
                          f"{np.round(scan.viewpoint_mm, 3).tolist()} mm, which a sensor there cannot see: "
                          "give the digitizer's position in the points' own frame (mm)")
    return scan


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
    validate_scan(scan, f"scan to be saved in {folder}")
    recover_folder(folder)
    if folder.exists() and not folder.is_dir():
        raise FormatError(f"{folder} exists and is not a folder; choose another output path")
    if folder.is_dir() and any(folder.iterdir()) and not (folder / MANIFEST).is_file():
        raise FormatError(f"{folder} is a non-empty folder that is not a scan; refusing to replace it")
    tmp = make_temp_folder(folder)
    try:
        atomic_write_bytes(tmp / "points.npy", npy_bytes(scan.points_mm.astype(np.float32)))
        if scan.is_float:
            atomic_write_bytes(tmp / "image.npy", npy_bytes(scan.image.astype(np.float32)))
        else:
            write_png(tmp / "image.png", scan.image)
        if scan.noise_sigma is not None:
            atomic_write_bytes(tmp / "noise.npy", npy_bytes(scan.noise_sigma.astype(np.float32)))
        if scan.mask is not None:
            write_mask(tmp / "mask.png", scan.mask)
        names = []
        for name, data in (extra_files or {}).items():
            if Path(name).name != name or name in _OWN_FILES:
                raise ValueError(f"invalid extra file name {name!r}")
            atomic_write_bytes(tmp / name, data)
            names.append(name)
        atomic_write_json(tmp / MANIFEST, manifest_of(scan, extra_files=names))
        replace_folder(tmp, folder)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return folder


def manifest_of(scan: Scan, extra_files: Optional[list] = None) -> dict:
    """The ``scan.json`` manifest document of ``scan``."""
    h, w = scan.shape
    m = scan.meta
    version2 = scan.is_float or scan.noise_sigma is not None or m.camera_calibration is not None
    if scan.is_float:
        image = {"file": "image.npy", "dtype": "float32", "encoding": m.encoding,
                 "saturation_level": float(m.saturation_level), "exposure": float(m.exposure)}
    else:
        image = {"file": "image.png", "bits": 8 if scan.image.dtype == np.uint8 else 16, "encoding": m.encoding,
                 "saturation_level": int(m.saturation_level), "exposure": float(m.exposure)}
    if scan.noise_sigma is not None:
        image["noise"] = {"file": "noise.npy", "dtype": "float32", "quantity": "1-sigma, image units"}
    if m.camera_calibration is not None:
        image["camera_calibration"] = {"document": m.camera_calibration, "sha256": m.camera().sha256()}
    return {
        "format": SCAN_FORMAT,
        "version": SCAN_VERSION if version2 else SCAN_VERSION_CODES,
        "scan_id": m.scan_id,
        "device": {"model": m.device, "serial_number": m.serial_number},
        "acquired_utc": m.acquired_utc,
        "units": "mm",
        "width_px": w,
        "height_px": h,
        "viewpoint_mm": scan.viewpoint_mm.tolist(),
        "points": {"file": "points.npy", "dtype": "float32", "shape": [h, w, 3]},
        "image": image,
        "mask": {"file": "mask.png"} if scan.mask is not None else None,
        "extra_files": list(extra_files or []),
        "extra": m.extra,
    }


def load_scan(folder: PathLike) -> Scan:
    """Read a scan folder written by :func:`save_scan` (or by hand to the format).

    Raises
    ------
    FormatError
        For a missing, malformed or inconsistent file, naming it.
    """
    folder = Path(folder)
    recover_folder(folder)  # a save that a crash interrupted is finished or undone first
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
    if points.ndim != 3 or points.shape[2] != 3:
        raise FormatError(f"point grid of {folder} has shape {points.shape}; expected H x W x 3")
    float_image = image_spec.get("dtype") == "float32"
    if float_image and doc["version"] < 2:
        raise FormatError(f"{path}: a float32 image needs manifest version 2 (this one says {doc['version']})")
    if "dtype" in image_spec and not float_image:
        raise FormatError(f"{path}: image.dtype must be 'float32' (or absent for a PNG image), found "
                          f"{image_spec['dtype']!r}")
    if float_image:
        image = _float_plane(folder / _file_name(image_spec, "image", path), points.shape[:2],
                             "float colour image")
    else:
        image = read_image(folder / _file_name(image_spec, "image", path), "colour image")
    if image.ndim != 3:
        raise FormatError(f"colour image of {folder} is grey; a scan needs an RGB image")
    noise = None
    noise_spec = image_spec.get("noise")
    if noise_spec is not None:
        if doc["version"] < 2 or not isinstance(noise_spec, dict):
            raise FormatError(f"{path}: image.noise must be an object naming its file (manifest version 2)")
        noise = _float_plane(folder / _file_name(noise_spec, "image.noise", path), points.shape[:2],
                             "noise sigma")
    bits = image_spec.get("bits")
    actual_bits = 8 if image.dtype == np.uint8 else 16
    if float_image and bits is not None:
        raise FormatError(f"{path}: a float32 image has no 'bits'")
    if bits is not None:
        if isinstance(bits, bool) or not isinstance(bits, int) or bits not in (8, 16):
            raise FormatError(f"{path}: image.bits must be the number 8 or 16, found {bits!r}")
        if bits != actual_bits:
            raise FormatError(f"{path} says the image is {bits} bit but image.png is {actual_bits} bit")
    mask = None
    mask_spec = doc.get("mask")
    if mask_spec:
        if not isinstance(mask_spec, dict):
            raise FormatError(f"{path}: 'mask' must be null or an object naming its file")
        mask = read_mask(folder / _file_name(mask_spec, "mask", path), points.shape[:2], "scan mask")
    validate_scan_arrays(points, image, viewpoint, mask, source=str(folder), noise_sigma=noise)
    for key, n in (("width_px", points.shape[1]), ("height_px", points.shape[0])):
        if key in doc and (isinstance(doc[key], bool) or doc[key] != n):
            raise FormatError(f"{path}: width_px/height_px disagree with the point grid "
                              f"{points.shape[1]}x{points.shape[0]}")
    max_code = max_code_of(image)
    device = doc.get("device")
    if device is not None and not isinstance(device, dict):
        raise FormatError(f"{path}: 'device' must be an object with model and serial_number")
    device = device or {}
    fields = {"device": device.get("model", "unknown"), "serial_number": device.get("serial_number", ""),
              "acquired_utc": doc.get("acquired_utc", ""), "scan_id": doc.get("scan_id", "") or folder.name,
              "extra": doc.get("extra")}
    for key in ("encoding", "saturation_level", "exposure"):
        if key in image_spec:
            fields[key] = image_spec[key]
    camera = image_spec.get("camera_calibration")
    if camera is not None:
        fields["camera_calibration"] = _camera_of_manifest(camera, path)
    meta = validate_scan_metadata(fields, max_code, str(path))
    scan = Scan(points_mm=points.astype(np.float32), image=image, viewpoint_mm=viewpoint, meta=meta, mask=mask,
                noise_sigma=noise)
    return validate_scan(scan, str(folder))


def _float_plane(path: Path, shape_hw: tuple, what: str) -> np.ndarray:
    """An H x W x 3 float32 ``.npy`` (the float image or its noise sigma), header checked before reading.

    The shape must match the point grid and the dtype be float32 (little or big
    endian); :func:`load_npy` bounds it by the pixel limit and the memory
    budget first.  Finiteness and sign are checked by ``validate_scan_arrays``.
    """
    arr = load_npy(path, what, expected=(shape_hw[0], shape_hw[1], 3))
    if arr.dtype.kind != "f" or arr.dtype.itemsize != 4:
        raise FormatError(f"{what} {path} has dtype {arr.dtype}; expected float32")
    if arr.shape != (shape_hw[0], shape_hw[1], 3):
        raise FormatError(f"{what} {path} has shape {arr.shape}; the point grid needs "
                          f"{(shape_hw[0], shape_hw[1], 3)}")
    return np.ascontiguousarray(arr, dtype=np.float32)


def _camera_of_manifest(spec, path: Path) -> dict:
    """The camera calibration document of a manifest's ``image.camera_calibration``, its hash checked."""
    from ..model.camera import camera_from_document

    if not isinstance(spec, dict) or not isinstance(spec.get("document"), dict):
        raise FormatError(f"{path}: image.camera_calibration must be an object with 'document' and 'sha256'")
    cal = camera_from_document(spec["document"], f"{path}: image.camera_calibration")
    if spec.get("sha256") != cal.sha256():
        raise FormatError(f"{path}: image.camera_calibration's sha256 does not match its document: the manifest "
                          "was edited or damaged; re-import the scan with --camera")
    return spec["document"]


def _file_name(spec: dict, what: str, path: Path) -> str:
    name = spec.get("file")
    if not isinstance(name, str) or not name or Path(name).name != name:
        raise FormatError(f"{path}: '{what}.file' must be a plain file name inside the scan folder")
    return name


def import_scan(xyz_path: PathLike, image_path: PathLike, viewpoint_mm, mask_path: Optional[PathLike] = None,
                saturation_level: Optional[int] = None, encoding: str = "linear", exposure: float = 1.0,
                device: str = "imported", camera_calibration: Optional[dict] = None) -> Scan:
    """Make a :class:`Scan` from plain arrays: an ``.npy`` point grid and an RGB image.

    Parameters
    ----------
    xyz_path : path-like
        H x W x 3 float32 ``.npy`` in mm, NaN where not measured.
    image_path : path-like
        RGB PNG/TIFF (8 or 16 bit codes) or EXR (linear floats: a float scan) registered with the grid.
    viewpoint_mm : sequence of 3 floats
        The viewpoint E in the grid's frame.
    mask_path : path-like, optional
        Valid-measurement mask (non-zero = valid).
    saturation_level : int or float, optional
        Saturation code; defaults to the image's largest code.  For an EXR the linear clip
        value (default: none); its non-finite or negative pixels are left out of the mask.
    encoding : str
        ``linear``, ``srgb`` or ``gamma:G``.
    exposure : float
        Relative exposure of the image.
    camera_calibration : dict, optional
        A camera calibration document (``camera.json``) the codes are linearised through.
    """
    points = load_npy(xyz_path, "point grid")
    if points.dtype not in (np.float32, np.float64):
        raise FormatError(f"point grid {xyz_path} has dtype {points.dtype}; expected float32 (mm) "
                          "(float64 is accepted; float16 is too coarse for mm coordinates)")
    if points.ndim != 3 or points.shape[-1] != 3:
        raise FormatError(f"point grid {xyz_path} has shape {points.shape}; expected H x W x 3")
    from .importers.images import scan_image

    image, unusable, float_level = scan_image(image_path, saturation_level, "colour image")
    if image.ndim != 3:
        raise FormatError(f"colour image {image_path} is grey; the scan needs an RGB image")
    mask = read_mask(mask_path, points.shape[:2], "mask") if mask_path is not None else None
    if float_level is not None:
        # an EXR holds linear floats: a float scan (manifest version 2), its clip level the given one
        if encoding != "linear":
            raise FormatError(f"colour image {image_path} is an EXR, linear already: the encoding "
                              f"{encoding!r} applies to integer codes (drop --encoding)")
        saturation_level = float_level
        if unusable is not None and unusable.shape == points.shape[:2]:
            mask = ~unusable if mask is None else (mask & ~unusable)
    max_code = max_code_of(image)
    fields = {"device": device, "encoding": encoding, "exposure": exposure, "camera_calibration": camera_calibration}
    if saturation_level is not None:
        fields["saturation_level"] = saturation_level
    try:
        meta = validate_scan_metadata(fields, max_code, "the imported scan")
    except FormatError as exc:
        if saturation_level is not None and "saturation_level" in str(exc):
            raise FormatError(f"saturation level {saturation_level} is outside 1..{max_code} for a "
                              f"{8 if max_code == 255 else 16}-bit image") from None
        raise
    viewpoint = np.asarray(viewpoint_mm, float).reshape(-1)
    scan = Scan(points_mm=points.astype(np.float32), image=image, viewpoint_mm=viewpoint, meta=meta, mask=mask)
    return validate_scan(scan, f"point grid {xyz_path}")
