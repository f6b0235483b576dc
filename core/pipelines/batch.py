"""Batch runs: the measure and export procedures over the scans a manifest lists.

``reflectlab batch MANIFEST`` reads a manifest (TOML or JSON, format
``"reflectlab.batch"`` v1, documented in ``docs/formats.md``, "Batch manifest"):
the light (or calibration) file, the fit and compensation settings, the exports,
the output folder, and one item per scan with its regions (mask files, a value of
a label image, or pixel boxes).  Each item runs :func:`~reflectlab.core.pipelines.measure.measure`
and :func:`~reflectlab.core.pipelines.export.export_parts` and writes its folder
``OUTPUT/<item>/``::

    OUTPUT/<item>/materials.json           (reflectlab.materials, without wall-clock times)
    OUTPUT/<item>/materials.<region>.classes.png, materials.interreflection.npy (compensated)
    OUTPUT/<item>/<item>.glb, ...          one file per export format
    OUTPUT/<item>/done.json                the item's record, written last (format reflectlab.batch_item)
    OUTPUT/batch_summary.json              the run's table, rewritten at the end of every run

An item's folder is built in a temporary sibling and renamed into place when
complete, ``done.json`` last inside it, so an interrupted run leaves finished items
whole and nothing of the unfinished ones.  A rerun skips the items whose
``done.json`` records the same item digest (the item's settings and the SHA-256 of
every input file); it never replaces an item folder -- finished with other inputs
or settings, or not written by a batch -- without ``force``.

Where the items run: in this process (``workers=0``), in a local process pool
(``concurrent.futures``, ``workers=N``), or on a Dask distributed cluster
(``scheduler="tcp://host:8786"``: the scheduler and its workers are the user's,
started with ``dask scheduler`` / ``dask worker``; they must see the same file
paths).  An item's numbers depend only on its inputs (the budget's bootstrap and
the compensation's Monte Carlo have fixed seeds) and its files hold no time, so
its outputs are the same bit for bit wherever it ran; ``done.json`` lists their
SHA-256.
"""
from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np

from ..errors import Cancelled, FormatError, ReflectLabError
from ..io.jsonio import atomic_write_json, make_temp_folder, parse_json, recover_folder, replace_folder
from ..io.textio import read_bounded_bytes

PathLike = Union[str, os.PathLike]
BATCH_FORMAT = "reflectlab.batch"
BATCH_VERSION = 1
ITEM_FORMAT = "reflectlab.batch_item"
ITEM_VERSION = 1
SUMMARY_FORMAT = "reflectlab.batch_summary"
DONE = "done.json"
SUMMARY = "batch_summary.json"
#: Bounds of a manifest: its size, the items, the regions of an item, the exports, the workers.
MAX_MANIFEST_BYTES = 4 * 1024 ** 2
MAX_ITEMS = 10_000
MAX_REGIONS = 64
MAX_NAME = 100
MAX_WORKERS = 256
#: The exports a batch writes (every export format but the report, which records its date and
#: so is not the same between two runs: write reports with ``reflectlab report``).
BATCH_EXPORTS = ("mtl", "gltf", "mtlx", "usda", "vtk", "light")
#: The compensation settings a manifest may set (the rest keep their defaults).
COMPENSATION_KEYS = {"bounces": (int, 1, 3), "samples": (int, 1, 65536), "tolerance": (float, 1e-12, 1.0),
                     "max_iterations": (int, 1, 100), "detection_iterations": (int, 0, 100),
                     "full_budget": (bool, None, None), "seed": (int, 0, 2 ** 31 - 1),
                     "surroundings": (str, None, None)}
_TOP_KEYS = {"format", "version", "light", "output", "settings", "compensation", "compensate", "export", "items"}
_ITEM_KEYS = {"name", "scan", "light", "regions", "settings", "compensate", "export"}
_REGION_KEYS = {"name", "mask", "labels", "label", "box", "matte", "erode_px"}


# ----------------------------------------------------------------------------- the manifest
@dataclass(frozen=True)
class RegionSpec:
    """One region of an item: exactly one of ``mask`` (file), ``labels`` + ``label``, ``box``.

    ``box`` is ``(u0, v0, u1, v1)`` in pixels, half-open (columns u0..u1-1, rows v0..v1-1);
    ``erode_px`` shrinks the region by that many pixels (off the silhouette, as a brush stays).
    """

    name: str
    mask: Optional[str] = None
    labels: Optional[str] = None
    label: Optional[int] = None
    box: Optional[Tuple[int, int, int, int]] = None
    matte: bool = False
    erode_px: int = 0

    def input_files(self) -> List[str]:
        return [p for p in (self.mask, self.labels) if p]

    def resolve(self, shape) -> np.ndarray:
        """The (H, W) bool mask of this region on a scan of ``shape``."""
        from ..io.imageio import read_image, read_mask

        h, w = shape
        if self.mask is not None:
            m = read_mask(self.mask, shape, f"region mask {self.mask}")
        elif self.labels is not None:
            img = read_image(self.labels, f"label image {self.labels}")
            if img.ndim != 2:
                raise FormatError(f"label image {self.labels} must be single-channel (one label per pixel)")
            if img.shape != (h, w):
                raise FormatError(f"label image {self.labels} is {img.shape[1]}x{img.shape[0]} pixels but the scan "
                                  f"is {w}x{h}: it must match the scan pixel for pixel")
            m = img.astype(np.int64) == int(self.label)
            if not m.any():
                raise FormatError(f"label image {self.labels} holds no pixel of label {self.label} (region "
                                  f"{self.name!r}): check the label value")
        else:
            u0, v0, u1, v1 = self.box
            if not (0 <= u0 < u1 <= w and 0 <= v0 < v1 <= h):
                raise FormatError(f"region {self.name!r}: box {list(self.box)} does not lie in the scan's {w}x{h} "
                                  "pixels: give u0 < u1 <= width and v0 < v1 <= height")
            m = np.zeros((h, w), dtype=bool)
            m[v0:v1, u0:u1] = True
        if self.erode_px:
            from scipy import ndimage

            m = ndimage.binary_erosion(m, iterations=int(self.erode_px))
        return m


@dataclass(frozen=True)
class BatchItem:
    """One scan to measure: everything a worker needs, as plain data (picklable)."""

    name: str
    scan: str
    light: str
    regions: Tuple[RegionSpec, ...]
    settings: str                     # FitSettings.to_dict() as canonical JSON
    compensate: bool
    compensation: str                 # the manifest's compensation table as canonical JSON
    exports: Tuple[str, ...]
    output: str                       # the item's folder

    def input_files(self) -> List[Path]:
        """Every file the item reads: the scan folder's files, the light, masks, label images."""
        files = sorted(p for p in Path(self.scan).rglob("*") if p.is_file())
        files.append(Path(self.light))
        for r in self.regions:
            files += [Path(p) for p in r.input_files()]
        sur = json.loads(self.compensation).get("surroundings")
        if self.compensate and sur not in (None, "fitted", "none"):
            files.append(Path(sur))
        return files

    def digest(self) -> str:
        """SHA-256 of the item's settings and of every input file's contents (what its outputs depend on)."""
        h = hashlib.sha256()
        spec = {"scan": Path(self.scan).name, "regions": [asdict(r) | {"mask": None, "labels": None}
                                                          for r in self.regions],
                "settings": self.settings, "compensate": self.compensate,
                "compensation": self.compensation if self.compensate else None, "exports": list(self.exports)}
        h.update(json.dumps(spec, sort_keys=True).encode())
        for p in self.input_files():
            h.update(b"\0" + _file_sha256(p).encode())
        return h.hexdigest()


@dataclass
class BatchPlan:
    """A checked manifest: its items and where they go."""

    manifest: Path
    output: Path
    items: List[BatchItem]


def _file_sha256(path: PathLike) -> str:
    h = hashlib.sha256()
    try:
        with open(path, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)
    except FileNotFoundError:
        raise FormatError(f"{path} does not exist (named by the batch manifest)") from None
    return h.hexdigest()


def read_manifest(path: PathLike) -> BatchPlan:
    """Read and check a batch manifest (``.toml`` or ``.json``); FormatError says what to fix.

    Relative paths in the manifest are taken from the manifest's folder.  Every
    scan folder, mask, label image and light file is checked to exist here, before
    anything runs.
    """
    path = Path(path)
    raw = read_bounded_bytes(path, "batch manifest", MAX_MANIFEST_BYTES,
                             ", at most that many are read: split it into several manifests")
    where = str(path)
    if path.suffix.lower() == ".toml":
        try:
            import tomllib
        except ImportError:     # Python 3.10
            raise FormatError(f"{where}: reading TOML needs Python 3.11 or later; write the manifest as JSON "
                              "(the same keys)") from None
        try:
            doc = tomllib.loads(raw.decode("utf-8"))
        except (UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
            raise FormatError(f"{where} is not valid TOML: {exc}") from None
    elif path.suffix.lower() == ".json":
        doc = parse_json(raw, where, MAX_MANIFEST_BYTES)
    else:
        raise FormatError(f"batch manifest {path.name}: name it MANIFEST.toml or MANIFEST.json (the suffix says "
                          "how it is read)")
    return plan_from_dict(doc, path)


def _unknown(d: dict, allowed: set, where: str) -> None:
    extra = sorted(set(d) - allowed)
    if extra:
        raise FormatError(f"{where}: unknown key {extra[0]!r}; the keys are {', '.join(sorted(allowed))}")


def _name(value, where: str) -> str:
    from .export import safe_file_stem

    if not isinstance(value, str) or not value or len(value) > MAX_NAME or safe_file_stem(value, "") != value:
        raise FormatError(f"{where}: name must be 1-{MAX_NAME} characters of letters, digits, '-', '_' or '.' "
                          f"(it names files), found {value!r}")
    return value


def _path(value, base: Path, where: str, kind: str) -> str:
    if not isinstance(value, str) or not value or len(value) > 4096:
        raise FormatError(f"{where} must be a path (text)")
    p = (base / value) if not Path(value).is_absolute() else Path(value)
    if kind == "folder" and not p.is_dir():
        raise FormatError(f"{where}: {p} is not a folder")
    if kind == "file" and not p.is_file():
        raise FormatError(f"{where}: {p} does not exist")
    return str(p)


def _int(value, where: str, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise FormatError(f"{where} must be a whole number from {lo} to {hi}, found {value!r}")
    return value


def _bool(value, where: str) -> bool:
    if not isinstance(value, bool):
        raise FormatError(f"{where} must be true or false, found {value!r}")
    return value


def _settings(d, base: dict, where: str) -> dict:
    from ..model.fit_result import FitSettings

    if d is None:
        return dict(base)
    if not isinstance(d, dict):
        raise FormatError(f"{where} must be a table of fit settings")
    return FitSettings.from_dict({**base, **d}, where).to_dict()


def _compensation(d, base: Path, where: str) -> dict:
    if d is None:
        return {}
    if not isinstance(d, dict):
        raise FormatError(f"{where} must be a table of compensation settings")
    _unknown(d, set(COMPENSATION_KEYS), where)
    out = {}
    for k, v in d.items():
        kind, lo, hi = COMPENSATION_KEYS[k]
        if kind is bool:
            out[k] = _bool(v, f"{where}.{k}")
        elif kind is int:
            out[k] = _int(v, f"{where}.{k}", lo, hi)
        elif kind is float:
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not lo <= float(v) <= hi:
                raise FormatError(f"{where}.{k} must be a number from {lo:g} to {hi:g}, found {v!r}")
            out[k] = float(v)
        else:
            out[k] = v if v in ("fitted", "none") else _path(v, base, f"{where}.{k}", "file")
    return out


def _exports(value, where: str) -> Tuple[str, ...]:
    if value is None:
        return ()
    if not isinstance(value, list) or len(value) > len(BATCH_EXPORTS):
        raise FormatError(f"{where} must be a list of export formats ({', '.join(BATCH_EXPORTS)})")
    for v in value:
        if v == "report":
            raise FormatError(f"{where}: a report records the date it was written, so it is not reproducible bit "
                              "for bit; write reports with reflectlab report from the batch's materials.json")
        if v not in BATCH_EXPORTS:
            raise FormatError(f"{where}: unknown export format {v!r}; choose from {', '.join(BATCH_EXPORTS)}")
    if len(set(value)) != len(value):
        raise FormatError(f"{where} names a format twice")
    return tuple(value)


def _region(d, base: Path, where: str, k: int) -> RegionSpec:
    if not isinstance(d, dict):
        raise FormatError(f"{where} must be a table (mask = FILE, labels = FILE with label = N, or box = "
                          "[u0, v0, u1, v1])")
    _unknown(d, _REGION_KEYS, where)
    given = [key for key in ("mask", "labels", "box") if key in d]
    if len(given) != 1:
        raise FormatError(f"{where}: give exactly one of mask, labels (with label) or box, found "
                          f"{', '.join(given) or 'none'}")
    kw: dict = {"matte": _bool(d.get("matte", False), f"{where}.matte"),
                "erode_px": _int(d.get("erode_px", 0), f"{where}.erode_px", 0, 64)}
    if "mask" in d:
        kw["mask"] = _path(d["mask"], base, f"{where}.mask", "file")
        default = Path(kw["mask"]).stem
    elif "labels" in d:
        kw["labels"] = _path(d["labels"], base, f"{where}.labels", "file")
        if "label" not in d:
            raise FormatError(f"{where}: labels needs label = N, the value of the region's pixels")
        kw["label"] = _int(d["label"], f"{where}.label", 1, 65535)
        default = f"label_{kw['label']}"
    else:
        box = d["box"]
        if not isinstance(box, list) or len(box) != 4:
            raise FormatError(f"{where}.box must be [u0, v0, u1, v1] (pixels, the ends excluded)")
        kw["box"] = tuple(_int(x, f"{where}.box[{i}]", 0, 65535) for i, x in enumerate(box))
        default = f"box_{k + 1}"
    if "label" in d and "labels" not in d:
        raise FormatError(f"{where}: label is only used with labels = FILE")
    return RegionSpec(_name(d.get("name", default), f"{where}.name"), **kw)


def plan_from_dict(doc, manifest: PathLike) -> BatchPlan:
    """A :class:`BatchPlan` from a parsed manifest (see the module docstring and docs/formats.md)."""
    from ..model.fit_result import FitSettings

    manifest = Path(manifest)
    base = manifest.resolve().parent
    where = manifest.name
    if not isinstance(doc, dict):
        raise FormatError(f"{where}: the manifest must be a table (TOML) or an object (JSON)")
    if doc.get("format") != BATCH_FORMAT:
        raise FormatError(f"{where}: format must be {BATCH_FORMAT!r} (found {doc.get('format')!r})")
    _unknown(doc, _TOP_KEYS, where)
    version = doc.get("version")
    if isinstance(version, bool) or not isinstance(version, int) or version < 1:
        raise FormatError(f"{where}: version must be a whole number (1)")
    if version > BATCH_VERSION:
        raise FormatError(f"{where}: version {version} is newer than this ReflectLab reads ({BATCH_VERSION}): "
                          "update ReflectLab")
    if "light" not in doc:
        raise FormatError(f"{where}: light = FILE is missing (the light or calibration file of the scans)")
    light = _path(doc["light"], base, f"{where}: light", "file")
    if "output" not in doc:
        raise FormatError(f"{where}: output = FOLDER is missing (where the results go)")
    output = Path(_path(doc["output"], base, f"{where}: output", "any"))
    settings = _settings(doc.get("settings"), FitSettings().to_dict(), f"{where}: settings")
    comp = _compensation(doc.get("compensation"), base, f"{where}: compensation")
    compensate = _bool(doc.get("compensate", False), f"{where}: compensate")
    exports = _exports(doc.get("export"), f"{where}: export")
    items = doc.get("items")
    if not isinstance(items, list) or not items:
        raise FormatError(f"{where}: items must list the scans ([[items]] tables in TOML, a list in JSON)")
    if len(items) > MAX_ITEMS:
        raise FormatError(f"{where}: {len(items)} items; at most {MAX_ITEMS} per manifest")
    out: List[BatchItem] = []
    seen = set()
    for i, it in enumerate(items):
        w = f"{where}: items[{i}]"
        if not isinstance(it, dict):
            raise FormatError(f"{w} must be a table with scan and regions")
        _unknown(it, _ITEM_KEYS, w)
        if "scan" not in it:
            raise FormatError(f"{w}: scan = FOLDER is missing")
        scan = _path(it["scan"], base, f"{w}.scan", "folder")
        name = _name(it.get("name", Path(scan).name), f"{w}.name")
        if name.lower() in seen:
            raise FormatError(f"{w}: the name {name!r} is used twice (items are named after their folders): "
                              "give each item its own name")
        seen.add(name.lower())
        regions = it.get("regions")
        if not isinstance(regions, list) or not regions or len(regions) > MAX_REGIONS:
            raise FormatError(f"{w}.regions must list 1-{MAX_REGIONS} regions")
        specs = tuple(_region(r, base, f"{w}.regions[{k}]", k) for k, r in enumerate(regions))
        if len({s.name for s in specs}) != len(specs):
            raise FormatError(f"{w}: two regions have the same name: name them (name = ...)")
        item_light = _path(it["light"], base, f"{w}.light", "file") if "light" in it else light
        out.append(BatchItem(
            name=name, scan=scan, light=item_light, regions=specs,
            settings=json.dumps(_settings(it.get("settings"), settings, f"{w}.settings"), sort_keys=True),
            compensate=_bool(it.get("compensate", compensate), f"{w}.compensate"),
            compensation=json.dumps(comp, sort_keys=True),
            exports=_exports(it["export"], f"{w}.export") if "export" in it else exports,
            output=str(output / name)))
    return BatchPlan(manifest, output, out)


# ----------------------------------------------------------------------------- one item
@dataclass
class ItemResult:
    """What became of one item (picklable: it comes back from a worker)."""

    name: str
    status: str                      # "done", "skipped", "failed", "cancelled"
    seconds: float = 0.0
    files: Dict[str, str] = field(default_factory=dict)     # file name in the item folder -> SHA-256
    regions: List[dict] = field(default_factory=list)       # name, Rd, Rs, n per region
    compensation: str = ""                                  # the loop's status in words
    message: str = ""


def _compensation_settings(item: BatchItem):
    from ..method.compensation import CompensationSettings
    from ..model.material import load_material

    d = dict(json.loads(item.compensation))
    sur = d.pop("surroundings", "fitted")
    if sur not in ("fitted", "none"):
        mat = load_material(sur)
        mat.name = mat.name or Path(sur).stem
        sur = mat
    return CompensationSettings(surroundings=sur, **d)


def run_item(item: BatchItem, progress: Optional[Callable] = None, cancel=None) -> ItemResult:
    """Measure and export one item into its folder (built aside, renamed into place when complete).

    Runs in whatever process or Dask worker the batch chose; the caller has decided that the
    item is to run (:func:`item_state`).  A :class:`ReflectLabError` becomes a failed result with
    its message; a cancel becomes a cancelled one (nothing of the item is left).
    """
    from ..model.camera import camera_of_light_file, linearise_scan
    from ..model.light_file import load_light
    from ..progress import check, sub_progress
    from ..model.fit_result import FitSettings
    from ..io.scan_io import load_scan
    from .export import export_format, export_parts, region_part
    from .measure import RegionInput, measure

    t0 = time.perf_counter()
    target = Path(item.output)
    tmp = None
    try:
        digest = item.digest()
        light = load_light(item.light)
        light.require_attenuation(item.light)
        scan = load_scan(item.scan)
        # a calibration file made with a camera calibration linearises a scan that carries none of
        # its own, as `reflectlab fit --light` does
        linearise_scan(scan, camera_of_light_file(item.light), str(item.light))
        st = FitSettings.from_dict(json.loads(item.settings), f"{item.name}: settings")
        inputs = []
        for r in item.regions:
            mask = r.resolve(scan.shape)
            inputs.append(RegionInput(r.name, mask, FitSettings.from_dict({**st.to_dict(), "highlight": not r.matte}),
                                      Path(r.mask).name if r.mask else None))
        m = measure(scan, inputs, light, compensate=item.compensate,
                    compensation=_compensation_settings(item) if item.compensate else None,
                    scan_name=item.name, progress=sub_progress(progress, 0.0, 0.9), cancel=cancel)
        check(cancel)
        tmp = make_temp_folder(target)
        m.save(tmp / "materials.json", single=False, timings=False)
        for fmt in item.exports:
            check(cancel)
            with_mesh = export_format(fmt).mesh != "no"
            parts = [region_part(r.name, mr.fit, scan, ri.mask, with_mesh) for r, mr, ri in
                     zip(item.regions, m.regions, inputs)]
            for p, mr in zip(parts, m.regions):
                p.material = mr.material()      # compensated: with the loop's budget
            export_parts(fmt, tmp, parts, combine=True, scene_name=item.name, light=light,
                         light_source=Path(item.light).name)
        files = {p.relative_to(tmp).as_posix(): _file_sha256(p) for p in sorted(tmp.rglob("*")) if p.is_file()}
        regions = [{"name": mr.name, "Rd": np.asarray(mr.fit.Rd).tolist(), "Rs": np.asarray(mr.fit.Rs).tolist(),
                    "n": float(mr.fit.n), "Rd_sigma": np.asarray(mr.sigma("Rd")).tolist()} for mr in m.regions]
        seconds = time.perf_counter() - t0
        done = {"format": ITEM_FORMAT, "version": ITEM_VERSION, "name": item.name, "item_digest": digest,
                "scan": item.scan, "light": item.light, "compensated": m.compensated, "status": m.status(),
                "files": files, "regions": regions, "seconds": seconds,
                "finished_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        atomic_write_json(tmp / DONE, done)          # last: the marker of a finished item
        check(cancel)
        replace_folder(tmp, target)
        tmp = None
        return ItemResult(item.name, "done", seconds, files, regions, m.status())
    except Cancelled:
        return ItemResult(item.name, "cancelled", time.perf_counter() - t0, message="cancelled")
    except ReflectLabError as exc:
        return ItemResult(item.name, "failed", time.perf_counter() - t0, message=str(exc))
    except OSError as exc:       # a full disk, no permission: the system refused
        return ItemResult(item.name, "failed", time.perf_counter() - t0,
                          message=f"{exc.strerror or type(exc).__name__}: {exc.filename or exc}")
    except Exception as exc:     # a bug: this item fails in words, the others run on
        return ItemResult(item.name, "failed", time.perf_counter() - t0,
                          message=f"internal error: {type(exc).__name__}: {exc}")
    finally:
        if tmp is not None:
            import shutil

            shutil.rmtree(tmp, ignore_errors=True)


def item_state(item: BatchItem) -> Tuple[str, str]:
    """("todo" | "done" | "stale" | "foreign", why) of an item's folder.

    ``done``: finished with the same digest (skipped); ``stale``: finished with other inputs or
    settings; ``foreign``: the folder exists without a batch's ``done.json``.  The last two are
    replaced only with ``force``.
    """
    target = Path(item.output)
    recover_folder(target)
    if not target.exists():
        return "todo", ""
    marker = target / DONE
    if not marker.is_file():
        return "foreign", f"{target} exists and was not written by a batch run (no {DONE})"
    try:
        doc = parse_json(marker.read_bytes(), str(marker), 16 * 1024 ** 2)
    except (FormatError, OSError) as exc:
        return "foreign", f"{marker} is unreadable ({exc})"
    if not isinstance(doc, dict) or doc.get("format") != ITEM_FORMAT:
        return "foreign", f"{marker} is not a batch item record"
    if doc.get("item_digest") != item.digest():
        return "stale", f"{item.name} was finished with other inputs or settings"
    return "done", ""


def _skipped(item: BatchItem) -> ItemResult:
    doc = json.loads((Path(item.output) / DONE).read_text())
    return ItemResult(item.name, "skipped", 0.0, dict(doc.get("files") or {}), list(doc.get("regions") or []),
                      str(doc.get("status", "")), "finished before")


# ----------------------------------------------------------------------------- the run
@dataclass
class BatchReport:
    """The results of a batch run, in the manifest's order."""

    results: List[ItemResult]
    seconds: float
    where: str

    @property
    def failed(self) -> List[ItemResult]:
        return [r for r in self.results if r.status == "failed"]

    def counts(self) -> Dict[str, int]:
        out: Dict[str, int] = {}
        for r in self.results:
            out[r.status] = out.get(r.status, 0) + 1
        return out

    def table(self) -> str:
        """The summary table: item, status, seconds, each region's Rd (and n), or the message."""
        w = max([4] + [len(r.name) for r in self.results])
        lines = [f"{'item':<{w}}  {'status':<9} {'s':>6}  regions"]
        for r in self.results:
            if r.regions:
                what = "; ".join(f"{g['name']} Rd {', '.join(f'{x:.3f}' for x in g['Rd'])}"
                                 + (f" n {g['n']:.0f}" if g.get("n", 1.0) != 1.0 else "") for g in r.regions)
            else:
                what = r.message
            if r.compensation and r.compensation != "not compensated":
                what += (" [compensated, converged]" if r.compensation.startswith("converged") else
                         " [compensated, not converged: see its materials.json]")
            lines.append(f"{r.name:<{w}}  {r.status:<9} {r.seconds:6.1f}  {what}")
        c = self.counts()
        lines.append(", ".join(f"{v} {k}" for k, v in c.items()) + f"; {self.seconds:.1f} s ({self.where})")
        return "\n".join(lines)

    def to_dict(self) -> dict:
        return {"format": SUMMARY_FORMAT, "version": 1, "where": self.where, "seconds": self.seconds,
                "counts": self.counts(), "items": [asdict(r) for r in self.results]}


def check_plan(plan: BatchPlan, force: bool = False) -> Tuple[List[BatchItem], List[ItemResult]]:
    """(items to run, results of the items skipped); FormatError if an item would be replaced
    without ``force`` (naming every such item and why)."""
    todo, skipped, refused = [], [], []
    for item in plan.items:
        state, why = item_state(item)
        if state == "done" and not force:
            skipped.append(_skipped(item))
        elif state in ("stale", "foreign") and not force:
            refused.append(why)
        else:
            todo.append(item)
    if refused:
        more = f" (and {len(refused) - 3} more)" if len(refused) > 3 else ""
        raise FormatError("not overwriting finished results: " + "; ".join(refused[:3]) + more
                          + ". Rerun with --force to replace them, or choose another output folder")
    return todo, skipped


def run_batch(plan: BatchPlan, *, workers: int = 0, scheduler: Optional[str] = None, force: bool = False,
              progress: Optional[Callable] = None, on_item: Optional[Callable[[ItemResult], None]] = None,
              cancel=None) -> BatchReport:
    """Run every item of ``plan`` that is not finished; see the module docstring.

    Parameters
    ----------
    workers : 0 runs the items one after the other in this process; N >= 1 in a local
        process pool of N processes.
    scheduler : a Dask distributed scheduler's address (``tcp://host:8786``); then
        ``workers`` is ignored and the cluster's workers run the items.
    force : replace finished items (and folders a batch did not write) instead of refusing.
    progress : ``progress(fraction, message)`` after each item.
    on_item : called with each item's :class:`ItemResult` as it finishes (in completion order).
    cancel : a CancelToken; items not yet started are left (cancelled), running ones in this
        process stop at their next check, running ones elsewhere finish.
    """
    if not 0 <= int(workers) <= MAX_WORKERS:
        raise FormatError(f"--workers must be from 0 to {MAX_WORKERS}, got {workers}")
    t0 = time.perf_counter()
    todo, skipped = check_plan(plan, force)
    done: Dict[str, ItemResult] = {r.name: r for r in skipped}
    total = len(plan.items)

    def finished(r: ItemResult) -> None:
        done[r.name] = r
        if on_item is not None:
            on_item(r)
        if progress is not None:
            progress(len(done) / total, f"{r.name}: {r.status}")

    if progress is not None and skipped:
        progress(len(done) / total, f"{len(skipped)} finished before, skipped")
    if scheduler:
        where = f"dask scheduler {scheduler}"
        _run_dask(todo, scheduler, finished, cancel)
    elif workers == 0 or len(todo) <= 0:
        where = "this process"
        for item in todo:
            if cancel is not None and cancel.cancelled:
                break
            finished(run_item(item, cancel=cancel))
    else:
        where = f"{workers} local process{'es' if workers != 1 else ''}"
        _run_pool(todo, int(workers), finished, cancel)
    for item in plan.items:
        if item.name not in done:
            done[item.name] = ItemResult(item.name, "cancelled", message="not started (cancelled)")
    report = BatchReport([done[i.name] for i in plan.items], time.perf_counter() - t0, where)
    plan.output.mkdir(parents=True, exist_ok=True)
    atomic_write_json(plan.output / SUMMARY, report.to_dict())
    return report


def _run_pool(items: Sequence[BatchItem], workers: int, finished: Callable, cancel) -> None:
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    # spawn: a fresh interpreter per worker (no inherited threads or locks; the same on every system)
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=min(workers, max(len(items), 1)), mp_context=ctx) as pool:
        pending = {pool.submit(run_item, it): it for it in items}
        try:
            while pending:
                ready, _ = wait(list(pending), timeout=0.2, return_when=FIRST_COMPLETED)
                for fut in ready:
                    pending.pop(fut)
                    if not fut.cancelled():
                        finished(fut.result())
                if cancel is not None and cancel.cancelled:
                    for fut in list(pending):
                        if fut.cancel():
                            pending.pop(fut)
        except BaseException:
            for fut in pending:
                fut.cancel()
            raise


def _run_dask(items: Sequence[BatchItem], address: str, finished: Callable, cancel) -> None:
    try:
        from dask.distributed import Client, as_completed
    except ImportError:
        raise ReflectLabError("--scheduler needs Dask distributed: pip install 'reflectlab[batch]'") from None
    try:
        client = Client(address, timeout=30, set_as_default=False)
    except (OSError, TimeoutError) as exc:
        raise ReflectLabError(f"cannot reach the Dask scheduler at {address}: {exc} (start it with `dask "
                              "scheduler` and its workers with `dask worker ADDRESS`)") from None
    try:
        # pure=False: every item runs (a rerun after --force must not be served from the cluster's memory)
        futures = client.map(run_item, list(items), pure=False, key=[f"reflectlab-batch-{it.name}-{os.getpid()}-"
                                                                      f"{time.time_ns()}" for it in items])
        seq = as_completed(futures, loop=client.loop)
        for fut in seq:
            finished(fut.result())
            if cancel is not None and cancel.cancelled:
                rest = [f for f in futures if not f.done()]
                client.cancel(rest)
                break
    finally:
        client.close()
