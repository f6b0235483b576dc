"""The measurement report: one HTML page and a PDF a person files in a lab notebook.

:func:`write_report` writes into a folder::

    report.html     one self-contained page (figures embedded as SVG), prints on A4
    report.pdf      the same content on A4 pages (matplotlib, vector)
    report.json     format "reflectlab.report", version 2: every number of the page
    classes.csv     u,v,region,class_code,class_name for every region pixel (row-major)
    figures/*.svg   each figure alone (vector), as embedded in the page

The page holds: the material(s) with 1-sigma uncertainties (and the per-source
budget when the material file has an ``uncertainty_budget``), the calibration
used (P, L(r) with its curve and samples, age at the scan, digitizer, lamp,
warnings), the pixel class map, the fit plots (I/L(r) against cos(alpha) with
the flagged pixels; I_s/L(r) against beta), photo against a render of the
fitted materials with their difference, and the provenance (SHA-256 of every
input, ReflectLab, Python and dependency versions, the command line or "GUI
session", the date).  Its contents are listed in ``docs/formats.md``.

Two ways in, one code path:

* the CLI (``reflectlab report`` and ``reflectlab export --format report``)
  builds :class:`ReportInputs` with :func:`inputs_from_files` or
  :func:`inputs_from_session`;
* the GUI calls :func:`inputs_from_session` with its session and
  ``invocation="GUI session"``, then :func:`write_report` in a worker (it takes
  ``progress`` and ``cancel``).

Both call it through :func:`reflectlab.core.pipelines.report.write_report`, which
gives it the preview procedure as its ``renderer`` (a format writer runs no procedure).

``report.json`` (version 2)::

    {"format": "reflectlab.report", "version": 2, "created_utc": "...", "title": "...",
     "warnings": ["..."],                     # about the inputs (a material fitted on another scan ...)
     "scan": {"name", "scan_id", "device", "serial_number", "acquired_utc", "shape_px",
              "encoding", "exposure"} | null,
     "materials": [{"name", "Rd", "Rs", "n", "uncertainty", "uncertainty_budget", "estimator",
                    "settings", "counts", "residuals", "r_range_mm", "material_file",
                    "region": {"pixels", "bbox_px": [u0, v0, u1, v1]} | null,
                    "compensation": {...} | null, "plots": bool, "plots_note",
                    "reference": "Rd and Rs are relative to the white plate ...",
                    "plausibility": {...} | null, "undetermined": {...} | null}],
     "calibration": {"source": "calibration file" | "light file" | "session", "position_mm",
                     "position_uncertainty_mm", "position_method", "attenuation": {"kq", "kl", "kc",
                     "uncertainty", "range_mm", "residual_rms_relative"} | null, "working_range_mm",
                     "created_utc", "age_days_at_scan", "digitizer", "lamp", "warnings"} | null,
     "comparison": {"render", "bounces", "samples", "pixels", "rms_relative_pct",
                    "mean_relative_pct": [r, g, b]} | {"omitted": "why"},
     "provenance": {... core.io.export.provenance.provenance() ...},
     "files": {"html", "pdf", "json", "classes_csv", "figures": [...]}}
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, List, Optional, Sequence, Tuple, Union

import numpy as np

from ...errors import FormatError, ReflectLabError
from ..jsonio import atomic_write_bytes, atomic_write_json, to_jsonable
from ...model.material import Material
from ...model.plausibility import REFERENCE_NOTE
from ...render.preview_settings import PREVIEW_BOUNCES, PREVIEW_SAMPLES
from ...progress import CancelToken, ProgressFn, check, report, sub_progress
from ...model.fit_result import CLASS_NAMES, OUTSIDE
from . import report_figures as rf
from .provenance import array_digest, provenance, utc_now

PathLike = Union[str, os.PathLike]
REPORT_FORMAT = "reflectlab.report"
REPORT_VERSION = 2
FORMATS = ("html", "pdf")
#: pixels whose photo luminance is below this share of the regions' median are left out of the
#: relative difference (a shadowed pixel's ratio is noise)
DARK_SHARE = 0.05


# ------------------------------------------------------------------------------------------ inputs
@dataclass
class ReportRegion:
    """One measured region: its material and what the plots need.

    Attributes
    ----------
    name : str
    material : Material, with the fit's ``document`` (uncertainty, counts, settings, budget).
    mask : (H, W) bool, optional; the region's pixels (class map, render, difference).
    class_map : (H, W) uint8 class codes, optional (``*.classes.png``, or the fit's).
    pixels : :class:`~reflectlab.core.model.fit_result.PixelTable`, optional; without it no fit plots.
    material_file : str, optional, the file the material was read from.
    compensation : dict, optional, the session's compensation entry of the region.
    plots_note : why there are no fit plots, when ``pixels`` is None (default: what they need).
    """

    name: str
    material: Material
    mask: Optional[np.ndarray] = None
    class_map: Optional[np.ndarray] = None
    pixels: object = None
    material_file: Optional[str] = None
    compensation: Optional[dict] = None
    plots_note: str = ""


@dataclass
class ReportInputs:
    """Everything a report shows (see :func:`write_report`).

    Attributes
    ----------
    regions : list of ReportRegion (at least one).
    scan, scan_name : the scan the regions belong to (optional: without it, no photo or render).
    light : Light used by the fits (position and attenuation), optional.
    calibration : Calibration, optional; gives the L(r) samples, age, digitizer and lamp.
    calibration_path : the calibration file, optional (hashed into the provenance).
    light_source : "calibration file" | "light file" | "session": where the light came from.
    render_linear : (H, W, 3) linear intensity of a render (as ``Scan.intensity()``, exposure
        divided out), optional; ``render_origin`` says where it came from.
    render_bounces, render_samples : used to render one when none is given and the scan and
        light allow (``render_samples=0``: no render).
    inputs : (role, path) of every file or folder read, hashed into the provenance.
    memory_digests : role -> digest of in-memory data without a file (an unsaved GUI session).
    invocation : the command line, or "GUI session".
    title : the page's title (default from the material names).
    warnings : what a reader must know about the inputs (shown at the top of the page).
    """

    regions: List[ReportRegion]
    scan: object = None
    scan_name: str = ""
    light: object = None
    calibration: object = None
    calibration_path: Optional[PathLike] = None
    light_source: str = ""
    render_linear: Optional[np.ndarray] = None
    render_origin: str = ""
    render_bounces: int = PREVIEW_BOUNCES
    render_samples: int = PREVIEW_SAMPLES
    inputs: List[Tuple[str, PathLike]] = field(default_factory=list)
    memory_digests: dict = field(default_factory=dict)
    invocation: str = ""
    title: str = ""
    warnings: List[str] = field(default_factory=list)


@dataclass
class ReportResult:
    """What :func:`write_report` wrote: the folder, the file names (relative) and the JSON document."""

    folder: Path
    files: dict
    document: dict

    @property
    def html_path(self) -> Optional[Path]:
        return self.folder / self.files["html"] if self.files.get("html") else None

    @property
    def pdf_path(self) -> Optional[Path]:
        return self.folder / self.files["pdf"] if self.files.get("pdf") else None


def fit_settings_of(material: Material):
    """The FitSettings recorded in a material document (defaults for missing keys)."""
    from ...model.fit_result import FitSettings

    return FitSettings.from_dict((material.document or {}).get("settings") or {}, "the material's settings")


def refit_pixels(scan, mask: np.ndarray, light, material: Material):
    """Re-run the fit with the material file's recorded settings for its per-pixel table and class map.

    A material file keeps the numbers, not the pixels the plots need; the fit is
    deterministic, so the same scan, region, light and settings give them back.  The
    uncertainty budget is not measured again (the file's is shown; it costs several
    refits), so the values come without the budget's corrections (see :func:`refit_warnings`).
    """
    from ...method.reflectance import fit_reflectance

    return fit_reflectance(scan, mask, light, fit_settings_of(material), budget=False)


def inputs_from_session(session, scan_name: Optional[str] = None, *, calibration=None,
                        calibration_path: Optional[PathLike] = None, invocation: str = "GUI session", render_samples: int = 16,
                        region_ids: Optional[Sequence[int]] = None) -> ReportInputs:
    """The report inputs of a :class:`~reflectlab.core.model.session.Session`: the fitted regions of one scan.

    Parameters
    ----------
    session : Session
    scan_name : the scan to report; default the one with the most fitted material regions.
    calibration : Calibration the session's light came from (the GUI's loaded calibration), optional.
    calibration_path : its file, optional (hashed into the provenance).
    invocation : "GUI session", or the command line.
    render_samples : samples per pixel of a render made when the session has no preview of the scan.
    region_ids : only these regions (default every fitted material region of the scan).

    Raises
    ------
    ReflectLabError
        No fitted region (fit one first), or an unknown scan name.
    """
    fitted = {name: session.fitted_regions(name) for name in session.scans}
    if scan_name is None:
        ranked = sorted(fitted, key=lambda n: -len(fitted[n]))
        if not ranked or not fitted[ranked[0]]:
            raise ReflectLabError("the session has no fitted region: fit a region (Fit ▸ Fit region) before "
                                  "writing a report")
        scan_name = ranked[0]
    if scan_name not in session.scans:
        raise ReflectLabError(f"the session has no scan {scan_name!r}; it holds {', '.join(session.scans) or 'none'}")
    chosen = [r for r in fitted[scan_name] if region_ids is None or r.id in set(region_ids)]
    if not chosen:
        raise ReflectLabError(f"scan {scan_name} has no fitted region to report: fit one first")
    regions = []
    for r in chosen:
        mat = r.fit.material(r.name)
        regions.append(ReportRegion(r.name, mat, r.mask, r.fit.class_map, r.fit.pixels,
                                    f"regions/{r.id}.material.json" if session.path else None,
                                    session.compensation_of(r.id)))
    scan = session.scans[scan_name].scan
    preview = session.previews.get(scan_name)
    saved = session.path is not None and Path(session.path).exists()
    memory = {}
    if not saved or session.dirty:
        memory[f"scan {scan_name} (points + image, in memory)"] = array_digest(scan.points_mm, scan.image)
    inputs = [("session" + (" (as last saved; the report shows unsaved changes)" if session.dirty else ""),
               session.path)] if saved else []
    if calibration is not None and calibration_path:
        inputs.append(("calibration", calibration_path))
    origin = "" if preview is None else (f"session preview, {preview.metrics.get('bounces', '?')} bounce(s) x "
                                         f"{preview.metrics.get('samples', '?')} samples")
    return ReportInputs(regions, scan=scan, scan_name=scan_name, light=session.light, calibration=calibration,
                        calibration_path=calibration_path,
                        light_source="calibration file" if calibration is not None else "session",
                        render_linear=None if preview is None else np.asarray(preview.total, float),
                        render_origin=origin, render_samples=render_samples, inputs=inputs,
                        memory_digests=memory, invocation=invocation)


def inputs_from_files(regions: Sequence[Tuple[str, PathLike, Optional[PathLike]]], *, scan: Optional[PathLike] = None,
                      light: Optional[PathLike] = None, render: Optional[PathLike] = None,
                      render_samples: int = PREVIEW_SAMPLES, render_bounces: int = PREVIEW_BOUNCES,
                      invocation: str = "",
                      title: str = "") -> ReportInputs:
    """The report inputs of files on disk (the CLI).

    Parameters
    ----------
    regions : (name, MATERIAL.json, MASK.png or None) per region; name "" takes the material's name.
        With the scan, a mask and the light, the fit is re-run with the material's recorded settings
        for the plots (:func:`refit_pixels`); without them the material's own class map (if its
        ``*.classes.png`` lies beside it) is shown and the fit plots are left out.
    scan : scan folder, optional.
    light : light file or calibration file (its age, digitizer and L(r) samples are then shown).
    render : ``.npy`` H x W x 3 linear render (``reflectlab render --linear-out``), optional.

    Raises
    ------
    FormatError
        A file that cannot be read (named), or a mask of another size than the scan.
    """
    from ...model.calibration import CALIBRATION_FORMAT, load_calibration
    from ..imageio import read_mask
    from ...model.fit_result import read_class_map
    from ..jsonio import read_json
    from ...model.light_file import load_light
    from ..scan_io import load_npy, load_scan

    if not regions:
        raise FormatError("a report needs at least one material: give --material MATERIAL.json[:MASK.png]")
    scan_obj = load_scan(scan) if scan else None
    light_obj = cal = None
    source = ""
    if light:
        doc = read_json(light, "light file")
        if isinstance(doc, dict) and doc.get("format") == CALIBRATION_FORMAT:
            cal = load_calibration(light)
            light_obj, source = cal.light, "calibration file"
        else:
            light_obj, source = load_light(light), "light file"
    files: list = [("scan", scan)] if scan else []
    files += [("light" if source == "light file" else "calibration", light)] if light else []
    out = []
    warnings: List[str] = []
    for entry in material_entries(regions):
        name, material, mat_path, mask_path = entry["name"], entry["material"], entry["path"], entry["mask"]
        fitted_on = material.document.get("scan_id") or entry.get("scan_id")
        if scan_obj is not None and fitted_on and fitted_on != scan_obj.meta.scan_id:
            warnings.append(f"{name} was fitted on scan {fitted_on}, the report's scan is {scan_obj.meta.scan_id}: "
                            "its plots, class map and render show the report's scan")
        if all(str(p) != str(mat_path) for _, p in files):
            files.append((f"materials {Path(mat_path).name}" if entry["several"] else f"material {name}", mat_path))
        mask = class_map = pixels = None
        note = ""
        cm_name = material.document.get("class_map")
        cm_path = Path(mat_path).with_name(str(cm_name)) if isinstance(cm_name, str) and cm_name else None
        if cm_path is not None and cm_path.is_file():
            # checked against the SHA-256 the material file records for it
            class_map = read_class_map(mat_path, material.document)
            files.append((f"class map {name}", cm_path))
        if mask_path:
            if scan_obj is None:
                raise FormatError(f"the mask {mask_path} of {name} needs the scan it belongs to: add --scan SCAN")
            mask = read_mask(mask_path, scan_obj.shape, "region mask")
            files.append((f"region mask {name}", mask_path))
        elif class_map is not None:
            mask = class_map != OUTSIDE
        if entry["compensation"] is not None:
            note = ("a compensated fit: its per-pixel table is not in materials.json (a plain re-run would not "
                    "reproduce it); report the session it was made in for the fit plots")
        elif mask is not None and scan_obj is not None and light_obj is not None:
            light_obj.require_attenuation(str(light))
            fit = refit_pixels(scan_obj, mask, light_obj, material)
            pixels, class_map = fit.pixels, fit.class_map
            warnings += refit_warnings(name, material, fit)
        if class_map is not None and scan_obj is not None and class_map.shape != scan_obj.shape:
            raise FormatError(f"the class map of {name} is {class_map.shape[1]}x{class_map.shape[0]} but the scan is "
                              f"{scan_obj.shape[1]}x{scan_obj.shape[0]}: give the scan the material was fitted on")
        out.append(ReportRegion(name, material, mask, class_map, pixels, str(mat_path), entry["compensation"], note))
    render_linear = None
    if render:
        render_linear = load_npy(render, "render")
        if scan_obj is None or render_linear.shape != scan_obj.shape + (3,):
            raise FormatError(f"the render {render} has shape {render_linear.shape}; it must be the scan's "
                              f"H x W x 3 (reflectlab render SCAN ... --linear-out {Path(render).name})")
        files.append(("render", render))
    return ReportInputs(out, scan=scan_obj, scan_name=Path(scan).name if scan else "", light=light_obj,
                        calibration=cal, calibration_path=light if cal is not None else None, light_source=source,
                        render_linear=render_linear, render_origin=f"given ({Path(render).name})" if render else "",
                        render_bounces=render_bounces, render_samples=render_samples, inputs=files,
                        invocation=invocation, title=title, warnings=warnings)


def material_entries(regions: Sequence[Tuple[str, PathLike, Optional[PathLike]]]) -> List[dict]:
    """``{"name", "material", "path", "mask", "several", "compensation", "scan_id"}`` per material.

    A ``reflectlab.materials`` file (``reflectlab fit`` with several regions or ``--compensate``)
    gives one entry per region; its class maps beside it mark each region's pixels.
    """
    from ...method.compensation import MATERIALS_FORMAT
    from ..jsonio import read_json
    from ...model.material import load_material

    out = []
    for name, path, mask in regions:
        doc = read_json(path, "material file")
        if isinstance(doc, dict) and doc.get("format") == MATERIALS_FORMAT:
            if mask:
                raise FormatError(f"{path} holds several regions: give it without a mask (its class maps beside "
                                  "it mark each region's pixels)")
            from ...method.compensation import load_materials

            mats = load_materials(path)
            history = ((doc.get("compensation") or {}).get("history") or [{}])[0].get("regions") or []
            for i, (m, md) in enumerate(zip(mats, doc["materials"])):
                comp = None
                if doc.get("compensation"):
                    comp = dict(md.get("interreflection") or {})
                    if i < len(history):
                        comp["initial"] = {"Rd": history[i].get("Rd")}
                out.append({"name": m.name or f"region {i + 1}", "material": m, "path": path, "mask": None,
                            "several": True, "compensation": comp, "scan_id": doc.get("scan_id")})
            continue
        material = load_material(path)
        out.append({"name": name or material.name or Path(path).stem.replace(".material", ""),
                    "material": material, "path": path, "mask": mask, "several": False, "compensation": None})
    return out


def refit_warnings(name: str, material: Material, fit, k_sigma: float = 3.0) -> List[str]:
    """A warning when the fit re-run for the plots does not give the material file's Rd, Rs and n.

    The file's numbers are what the report states; the plots come from the re-run.  They
    agree unless the scan, mask, light or ReflectLab differ from the fit's own (more
    than ``k_sigma`` of the file's uncertainty, or 1e-6 relative where it has none).
    """
    doc = material.document or {}
    unc = doc.get("uncertainty") or {}
    corrections = (doc.get("uncertainty_budget") or {}).get("corrections") or {}
    out = []
    for key, file_v, new_v in (("Rd", material.Rd, fit.Rd), ("Rs", material.Rs, fit.Rs),
                               ("n", np.array([material.n]), np.array([fit.n]))):
        # the file's values carry the budget's corrections (added to the fit's); the re-run has none
        for amount in (corrections.get(key) or {}).values():
            file_v = file_v - np.asarray(amount, float)
        sigma = np.atleast_1d(np.asarray(unc.get(key) if unc.get(key) is not None else np.nan, float))
        tol = np.where(np.isfinite(sigma) & (sigma > 0), k_sigma * sigma, 1e-6 * np.abs(file_v))
        if np.any(np.abs(np.asarray(new_v, float) - file_v) > tol):
            out.append(f"{name}: the fit re-run for the plots gives {key} = "
                       f"{np.array2string(np.asarray(new_v, float), precision=4)} where the material file has "
                       f"{np.array2string(file_v, precision=4)}: the scan, mask or light is not the one it was "
                       "fitted with; the numbers shown are the file's, the plots the re-run's")
    return out


# ------------------------------------------------------------------------------------- computations
def comparison_images(scan, render_linear: np.ndarray, union: np.ndarray) -> dict:
    """Photo and render for display, and the per-pixel relative difference (render - photo) / photo in %.

    Both images go through one mapping (linear x exposure = fraction of full scale, sRGB
    curve), so equal intensities look equal.  The difference uses luminance
    (Rec. 709 weights) on the region pixels whose photo luminance is at least
    ``DARK_SHARE`` of the regions' median.
    """
    photo = scan.intensity()
    exp = float(scan.meta.exposure)
    rend = np.asarray(render_linear, float)
    lum_w = np.array([0.2126, 0.7152, 0.0722])
    p_l, r_l = photo @ lum_w, np.nan_to_num(rend) @ lum_w
    use = union & scan.valid() & np.isfinite(rend).all(axis=2)
    floor = DARK_SHARE * float(np.median(p_l[use])) if use.any() else 0.0
    use &= p_l > floor
    diff = np.full(scan.shape, np.nan)
    diff[use] = 100.0 * (r_l[use] - p_l[use]) / p_l[use]
    ch = np.full(3, np.nan)
    if use.any():
        ch = 100.0 * (np.nan_to_num(rend)[use].sum(axis=0) / photo[use].sum(axis=0) - 1.0)
    rms = float(np.sqrt(np.mean(diff[use] ** 2))) if use.any() else float("nan")
    limit = float(np.percentile(np.abs(diff[use]), 98)) if use.any() else 1.0
    shown = np.where(union[..., None], np.nan_to_num(rend), photo)
    return {"photo": rf.display_rgb(photo * exp), "render": rf.display_rgb(shown * exp), "difference": diff,
            "rms_pct": rms, "limit_pct": max(limit, 1.0), "pixels": int(use.sum()), "mean_relative_pct": ch}


def _region_summary(r: ReportRegion) -> Optional[dict]:
    if r.mask is None:
        return None
    v, u = np.nonzero(np.asarray(r.mask, bool))
    return {"pixels": int(v.size), "bbox_px": [int(u.min()), int(v.min()), int(u.max()), int(v.max())]
            if v.size else None}


def calibration_summary(inputs: ReportInputs) -> Optional[dict]:
    """What the page says about the calibration (see the module docstring); None without a light."""
    from ...model.calibration import calibration_warnings

    light, cal = inputs.light, inputs.calibration
    if light is None:
        return None
    doc = dict(getattr(light, "document", {}) or {})
    lp = (cal.light_position if cal is not None else doc.get("light_position")) or {}
    att_doc = (cal.attenuation if cal is not None else doc.get("attenuation")) or {}
    att = light.attenuation
    out = {"source": inputs.light_source or "light file",
           "position_mm": np.asarray(light.position_mm, float).tolist(),
           "position_uncertainty_mm": None if light.position_covariance_mm2 is None
           else light.position_uncertainty_mm.tolist(),
           "position_method": lp.get("method"), "position_residual_rms": lp.get("residual_rms"),
           "position_residual_unit": lp.get("residual_unit"),
           "attenuation": None if att is None else {
               **att.to_dict(), "uncertainty": att_doc.get("uncertainty"), "range_mm": att_doc.get("range_mm"),
               "residual_rms_relative": att_doc.get("residual_rms_relative")},
           "uncertainty_budget": doc.get("uncertainty_budget") or (
               (getattr(cal, "extra", None) or {}).get("uncertainty_budget") if cal is not None else None),
           "working_range_mm": None, "created_utc": None, "age_days_at_scan": None, "digitizer": None,
           "lamp": None, "warnings": []}
    if cal is not None:
        scan = inputs.scan
        at = scan.meta.acquired_utc if scan is not None else None
        try:
            age = cal.age_days(at) if at else cal.age_days()
        except (ValueError, FormatError):
            at, age = None, cal.age_days()
        device = None if scan is None else {"model": scan.meta.device, "serial_number": scan.meta.serial_number}
        out.update(working_range_mm=list(cal.working_range_mm), created_utc=cal.created_utc, age_days_at_scan=age,
                   digitizer=dict(cal.digitizer), lamp=cal.lamp, age_reference="scan" if at else "report",
                   warnings=calibration_warnings(cal, digitizer=device, now=at))
    return out


def report_document(inputs: ReportInputs, comparison: Optional[dict], comparison_note: dict, files: dict,
                    prov: dict) -> dict:
    """The ``report.json`` document (see the module docstring)."""
    scan = inputs.scan
    mats = []
    for r in inputs.regions:
        d = r.material.document or {}
        mats.append({"name": r.name, "Rd": r.material.Rd.tolist(), "Rs": r.material.Rs.tolist(),
                     "n": float(r.material.n), "uncertainty": d.get("uncertainty"),
                     "uncertainty_budget": d.get("uncertainty_budget"),
                     "estimator": (d.get("settings") or {}).get("estimator"), "settings": d.get("settings"),
                     "counts": d.get("counts"), "residuals": d.get("residuals"), "r_range_mm": d.get("r_range_mm"),
                     "scan_id": d.get("scan_id"), "material_file": r.material_file, "region": _region_summary(r),
                     "compensation": r.compensation, "plots": r.pixels is not None,
                     "plots_note": r.plots_note or None,
                     "reference": REFERENCE_NOTE, "plausibility": d.get("plausibility"),
                     "undetermined": d.get("undetermined")})
    comp = dict(comparison_note)
    if comparison is not None:
        comp.update(pixels=comparison["pixels"], rms_relative_pct=comparison["rms_pct"],
                    mean_relative_pct=comparison["mean_relative_pct"].tolist())
    return to_jsonable({
        "format": REPORT_FORMAT, "version": REPORT_VERSION, "created_utc": prov["created_utc"],
        "title": report_title(inputs),
        "scan": None if scan is None else {
            "name": inputs.scan_name, "scan_id": scan.meta.scan_id, "device": scan.meta.device,
            "serial_number": scan.meta.serial_number, "acquired_utc": scan.meta.acquired_utc,
            "shape_px": list(scan.shape), "encoding": scan.meta.encoding, "exposure": scan.meta.exposure},
        "warnings": list(inputs.warnings),
        "materials": mats, "calibration": calibration_summary(inputs), "comparison": comp,
        "provenance": prov, "files": files})


def report_title(inputs: ReportInputs) -> str:
    if inputs.title:
        return inputs.title
    names = ", ".join(r.name for r in inputs.regions)
    return f"Reflectance of {names}" + (f" (scan {inputs.scan_name})" if inputs.scan_name else "")


def classes_csv(regions: Sequence[ReportRegion]) -> str:
    """``u,v,region,class_code,class_name`` for every pixel of every region's class map, row-major per region."""
    lines = ["u,v,region,class_code,class_name"]
    for r in regions:
        if r.class_map is None:
            continue
        cm = np.asarray(r.class_map)
        if cm.ndim != 2:
            raise FormatError(f"a class map is one code per pixel (H x W), found shape {cm.shape}")
        v, u = np.nonzero(cm)
        name = r.name.replace('"', "'")
        quoted = f'"{name}"' if any(c in name for c in ',"\n') else name
        lines += [f"{a},{b},{quoted},{c},{CLASS_NAMES.get(int(c), 'unknown')}" for a, b, c in zip(u, v, cm[v, u])]
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------------------------------ figures
@dataclass
class _Figures:
    """Drawing functions for the report's figures, each ``(name, caption, draw(fig), width_in, height_in)``."""

    items: list = field(default_factory=list)

    def add(self, name: str, caption: str, draw: Callable, size: Tuple[float, float]) -> None:
        self.items.append((name, caption, draw, size))


def _figures(inputs: ReportInputs, cal: Optional[dict], comparison: Optional[dict]) -> _Figures:
    figs = _Figures()
    scan = inputs.scan
    if cal is not None and inputs.light.attenuation is not None:
        att_doc = (inputs.calibration.attenuation if inputs.calibration is not None
                   else (inputs.light.document or {}).get("attenuation")) or {}
        ranges = [(r.material.document or {}).get("r_range_mm") for r in inputs.regions]
        figs.add("attenuation", "L(r) of the calibration: the fitted curve per channel, the binned white-plate "
                 "samples it rests on (when the calibration file keeps them), the working range and the distances "
                 "of the measured regions' pixels from the lamp.",
                 lambda f: rf.draw_attenuation(f, inputs.light.attenuation, r_bins_mm=att_doc.get("r_bins_mm"),
                                               L_bins=att_doc.get("L_bins"), working_range_mm=cal["working_range_mm"]
                                               or att_doc.get("range_mm"), region_ranges_mm=ranges), (6.2, 3.0))
    maps = [r.class_map for r in inputs.regions if r.class_map is not None]
    if maps:
        shape = maps[0].shape
        box = rf.crop_box([m != OUTSIDE for m in maps], shape)
        photo = None
        if scan is not None and scan.shape == shape:
            photo = rf.display_rgb(scan.intensity() * float(scan.meta.exposure))
        names = [r.name for r in inputs.regions if r.class_map is not None]
        figs.add("classes", "Every region pixel's class (docs/formats.md, class map): the diffuse-only pixels "
                 "used for Rd, the highlight pixels used for n and Rs, and those left out.",
                 lambda f, below=False: rf.draw_class_map(f, maps, photo, names, box, legend_below=below),
                 (6.2, 2.9))
    for i, r in enumerate(inputs.regions):
        if r.pixels is None:
            continue
        bt = fit_settings_of(r.material).beta_threshold_deg
        figs.add(f"cosine_{i + 1}", f"{r.name}: I/L(r) against cos α on the diffuse-only pixels, per channel, "
                 "with the fitted line Rd cos α; pixels flagged as interreflection are not used.",
                 lambda f, r=r: rf.draw_cosine_fit(f, r.pixels, r.material, name=r.name), (6.8, 2.7))
        figs.add(f"highlight_{i + 1}", f"{r.name}: the highlight Is/L(r) = I/L(r) − Rd cos α against β on the "
                 "highlight pixels (β ≤ βt), with the fitted lobe Rs cosⁿ β.",
                 lambda f, r=r, bt=bt: rf.draw_highlight_fit(f, r.pixels, r.material, name=r.name, beta_t_deg=bt),
                 (6.8, 2.7))
    if comparison is not None:
        masks = [r.mask for r in inputs.regions if r.mask is not None]
        box = rf.crop_box(masks, scan.shape)
        figs.add("comparison", "The scan's photo, a render of the regions with the fitted materials (the rest of "
                 "the photo around them), and their relative difference in luminance on the region pixels.",
                 lambda f: rf.draw_comparison(f, comparison["photo"], comparison["render"], comparison["difference"],
                                              box, comparison["limit_pct"], comparison["rms_pct"]), (6.8, 2.5))
    return figs


def _figure_svgs(figs: _Figures, cancel) -> List[Tuple[str, str, bytes]]:
    out = []
    for name, caption, draw, (w, h) in figs.items:
        check(cancel)
        out.append((name, caption, rf.drawn_figure(draw, w, h, "svg")))
    return out


# --------------------------------------------------------------------------------------------- write
def write_report(folder: PathLike, inputs: ReportInputs, *, formats: Sequence[str] = FORMATS,
                 renderer: Optional[Callable] = None, progress: Optional[ProgressFn] = None,
                 cancel: Optional[CancelToken] = None) -> ReportResult:
    """Write the measurement report (HTML page, PDF, JSON, class CSV, figures) into ``folder``.

    This is the one function behind ``reflectlab report``, ``reflectlab export
    --format report`` and the workstation's File ▸ Export report.  Build ``inputs``
    with :func:`inputs_from_session` (a GUI session: pass ``invocation="GUI
    session"`` and the loaded calibration) or :func:`inputs_from_files`.  Run it
    off the GUI thread: it may render (region pixels x ``render_samples``) and
    draws several figures (about a second each on a small scan).

    Parameters
    ----------
    folder : the output folder (created; files in it of the same names are replaced).
    inputs : ReportInputs.
    formats : which of "html", "pdf" to write (JSON, CSV and figures are always written).
    renderer : ``renderer(scan, [(mask, Material)], light, bounces=, samples=, progress=, cancel=)``
        -> (H, W, 3) linear render, for the photo-vs-render figure when ``inputs`` has no render;
        :func:`reflectlab.core.pipelines.report.write_report` passes the preview procedure's
        (a format writer does not run procedures).  None: without a given render the figure is
        left out, and the report says so.
    progress, cancel : see :mod:`reflectlab.core.progress`.

    Returns
    -------
    ReportResult
        The folder, the files written (relative names) and the ``report.json`` document.

    Raises
    ------
    FormatError
        ``folder`` is a file, or an unknown format.
    ReflectLabError
        No region to report.
    """
    folder = Path(folder)
    unknown = [f for f in formats if f not in FORMATS]
    if unknown:
        raise FormatError(f"unknown report format {unknown[0]!r}: use {' and/or '.join(FORMATS)}")
    if folder.exists() and not folder.is_dir():
        raise FormatError(f"report output {folder} is a file; give a folder for the report")
    if not inputs.regions:
        raise ReflectLabError("nothing to report: give at least one fitted material")
    folder.mkdir(parents=True, exist_ok=True)
    report(progress, 0.0, "provenance: hashing the inputs")
    prov = provenance(inputs.inputs, invocation=inputs.invocation or "(not recorded)",
                      memory_digests=inputs.memory_digests, created_utc=utc_now())
    check(cancel)
    comparison, note = _comparison(inputs, renderer, sub_progress(progress, 0.05, 0.5), cancel)
    cal = calibration_summary(inputs)
    report(progress, 0.5, "figures")
    svgs = _figure_svgs(_figures(inputs, cal, comparison), cancel)
    files = {"json": "report.json", "classes_csv": None, "figures": [], "html": None, "pdf": None}
    for name, _, data in svgs:
        atomic_write_bytes(folder / "figures" / f"{name}.svg", data)
        files["figures"].append(f"figures/{name}.svg")
    if any(r.class_map is not None for r in inputs.regions):
        atomic_write_bytes(folder / "classes.csv", classes_csv(inputs.regions).encode("utf-8"))
        files["classes_csv"] = "classes.csv"
    if "html" in formats:
        files["html"] = "report.html"
    if "pdf" in formats:
        files["pdf"] = "report.pdf"
    doc = report_document(inputs, comparison, note, files, prov)
    if "html" in formats:
        from .report_html import report_html

        atomic_write_bytes(folder / "report.html", report_html(doc, svgs).encode("utf-8"))
    if "pdf" in formats:
        from .report_pdf import report_pdf

        report(progress, 0.75, "PDF")
        check(cancel)
        atomic_write_bytes(folder / "report.pdf", report_pdf(doc, _figures(inputs, cal, comparison)))
    atomic_write_json(folder / "report.json", doc)
    report(progress, 1.0, "report written")
    return ReportResult(folder, files, doc)


def _comparison(inputs: ReportInputs, renderer, progress, cancel):
    """(comparison images or None, the JSON note saying what was compared or why nothing was)."""
    scan = inputs.scan
    masks = [r.mask for r in inputs.regions if r.mask is not None]
    if scan is None or not masks:
        return None, {"omitted": "no scan and region masks: give the scan and the regions' masks for photo vs render"}
    union = np.zeros(scan.shape, bool)
    for m in masks:
        union |= np.asarray(m, bool)
    render_linear = inputs.render_linear
    note = {"render": inputs.render_origin or "given"}
    if render_linear is None:
        if inputs.light is None or inputs.light.attenuation is None or inputs.render_samples <= 0 or renderer is None:
            why = ("rendering was turned off (render samples 0)" if inputs.render_samples <= 0
                   else "no light with attenuation to render with" if renderer is not None
                   else "no render given and no renderer to make one")
            return None, {"omitted": why}
        report(progress, 0.0, f"rendering the regions ({inputs.render_bounces} bounce(s) x "
                              f"{inputs.render_samples} samples)")
        render_linear = renderer(scan, [(r.mask, r.material) for r in inputs.regions if r.mask is not None],
                                 inputs.light, bounces=inputs.render_bounces, samples=inputs.render_samples,
                                 progress=progress, cancel=cancel)
        inputs.render_origin = (f"rendered for this report (the preview's renderer): {inputs.render_bounces} "
                                f"bounce(s) x {inputs.render_samples} samples")
        note = {"render": "rendered for this report", "bounces": inputs.render_bounces,
                "samples": inputs.render_samples}
    return comparison_images(scan, render_linear, union), note


