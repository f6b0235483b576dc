"""Export: fitted materials (with their surfaces, the light) in other tools' formats.

One procedure for ``reflectlab export`` and the workstation's *File ▸ Export
material(s)*: a list of :class:`ExportPart` (a region's name, its material and,
optionally, its measured surface) goes out either as one file holding them all
(:func:`write_export`: a glTF/USD/MaterialX/OBJ of a whole scan with its
materials, a VTK scene of all surfaces under the light) or as one file per part,
named after the part (:func:`export_parts`).  What each format means and where
it is approximate is in :data:`FORMATS` (shown by the workstation's export
dialog; the long form is ``docs/formats.md``, "Export and import").
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, List, Optional, Sequence, Tuple

import numpy as np

from ..errors import FormatError
from ..model.material import Material
from ..progress import check as check_cancel


@dataclass(frozen=True)
class ExportFormat:
    """One export format: what it writes, what it means for Rd, Rs, n, and its limits."""

    name: str
    title: str
    suffixes: Tuple[str, ...]
    meaning: str
    limits: str
    #: several materials go into one file
    combines: bool = True
    #: the file holds surfaces (a region without one is refused / written without)
    mesh: str = "optional"   # "no", "optional" or "required"
    needs_light: bool = False
    #: the output is a folder, not a file
    folder: bool = False
    #: the optional dependency group whose package supplies the writer through
    #: :mod:`reflectlab.core.io.export.registry` (core cannot write the format itself); "" for core's own
    extra: str = ""


FORMATS = {f.name: f for f in (
    ExportFormat(
        "mtl", "Wavefront OBJ + MTL", (".obj", ".mtl"),
        "Kd = Rd, Ks = Rs, Ns = n with illum 2, whose MTL definition Kd (N·L) + Ks (N·H)^Ns is eq. (1): exact, "
        "full precision. FILE.obj holds the measured surface(s) (mm, digitizer frame) and FILE.mtl beside it; "
        "FILE.mtl alone holds only the materials.",
        "Programs read Ns their own way: Blender turns it into an empirical roughness (n = 100 gives 0.68 where "
        "the Beckmann equivalence gives 0.375) and drops the colour of Ks; three.js normalises the lobe, so the "
        "highlight comes out (n+2)/8 times too bright. For those prefer glTF.", mesh="optional"),
    ExportFormat(
        "gltf", "glTF 2.0", (".glb", ".gltf"),
        "baseColor = Rd; F0 = 8 Rs/(n+2) as KHR_materials_ior + KHR_materials_specular (the colour of Rs); "
        "roughness = (2/(n+2))^(1/4), the Blinn-Phong/Beckmann equivalence. .glb is binary, .gltf text with the "
        "buffer embedded; the surfaces in metres. The measured values are kept verbatim in extras.reflectlab.",
        "Exact only near the highlight's peak at normal viewing: GGX has a narrower core and longer tails than "
        "cos^n (n = 100: 0.16 against 0.22 of the peak at 10°), a PBR highlight grows towards grazing views and "
        "its Fresnel rises to white; Rd above 1 is capped."),
    ExportFormat(
        "mtlx", "MaterialX standard_surface", (".mtlx",),
        "base_color = Rd (base 1, metalness 0); specular_color × f0(specular_IOR) = F0 = 8 Rs/(n+2); "
        "specular_roughness = (2/(n+2))^(1/4). One document, one surfacematerial per region; materials only.",
        "As glTF, and Standard Surface darkens the base by the specular layer's albedo (a few percent) where "
        "eq. (1) adds the two terms. No geometry: bind the materials in your scene.", mesh="no"),
    ExportFormat(
        "usda", "USD Preview Surface", (".usda", ".usd"),
        "diffuseColor = Rd; specularColor = F0 = 8 Rs/(n+2) (useSpecularWorkflow 1); roughness = (2/(n+2))^(1/4); "
        "a text layer (mm, +y up) with each region's surface bound to its material; the measured values in "
        "customData.",
        "As glTF; shader inputs are 32-bit floats. Large scans make large text files (about 100 bytes per "
        "vertex)."),
    ExportFormat(
        "vtk", "VTK scene", (".vtp", ".vtk"),
        "The surfaces with DiffuseColor = Rd, SpecularColor = Rs, SpecularPower = n/4 under the calibrated light "
        "as three red, green and blue point lights with each channel's kc, kl, kq: VTK's own shading then shows "
        "L(r) exactly. Material and light documents in the field data (the writer's load_scene_parts reads them).",
        "Diffuse exact; VTK's Phong lobe (R·V)^(n/4) matches cos^n(β) only near the peak and elongates the "
        "highlight differently off the light-normal-view plane. Needs the calibrated light and pyvista.",
        mesh="required", needs_light=True, extra="gui"),
    ExportFormat(
        "light", "Light (JSON)", (".json",),
        "The light position P ± 1σ (mm) and L(r) = 1/(kq r² + kl r + kc) per RGB channel, with the VTK light "
        "parameters that reproduce it (reflectlab.light_export).",
        "Only the light, no material; a point light: the lamp's size and its angular emission are not in it.",
        combines=True, mesh="no", needs_light=True),
    ExportFormat(
        "report", "Measurement report (folder)", ("",),
        "Per region a folder with the measurement report: report.html (one page), report.pdf, report.json "
        "(material, 1σ uncertainties and budget, counts, residuals, the light, provenance), classes.csv and "
        "the figures (class map, fit plots, L(r)).",
        "One folder per region, without the photo and render (File ▸ Export report writes one report of the "
        "shown scan with them); the plots need the fit's per-pixel table (a fit made in this session).",
        combines=False, mesh="no", folder=True),
)}


@dataclass
class ExportPart:
    """One region to export.

    Attributes
    ----------
    name : the region's name (files are named after it).
    material : its fitted material.
    mesh : ExportMesh of its measured surface, optional.
    class_map, pixels, scan_ids : the fit's class map (H, W), per-pixel table and scan ids (reports).
    """

    name: str
    material: Material
    mesh: Optional[object] = None
    class_map: Optional[np.ndarray] = None
    pixels: Optional[object] = None
    scan_ids: Sequence[str] = ()


@dataclass
class ExportResult:
    """What an export wrote, and the approximations its conversion made."""

    written: List[Path] = field(default_factory=list)
    notes: List[str] = field(default_factory=list)


def export_format(name: str) -> ExportFormat:
    """The :class:`ExportFormat` called ``name`` (FormatError naming the choices)."""
    try:
        return FORMATS[name]
    except KeyError:
        raise FormatError(f"unknown export format {name!r}: choose one of {', '.join(FORMATS)}") from None


def check_output(fmt: str, path) -> Path:
    """``path`` if it names a file ``fmt`` writes; else a FormatError saying exactly what to name it."""
    f = export_format(fmt)
    path = Path(path)
    if f.folder:
        if path.exists() and not path.is_dir():
            raise FormatError(f"--format {fmt} writes a folder, and {path} is a file: give a folder name")
        return path
    if path.suffix.lower() not in f.suffixes:
        choices = " or ".join(f"FILE{s}" for s in f.suffixes)
        raise FormatError(f"--format {fmt} ({f.title}) writes {choices}, not {path.name}: name the output "
                          f"{path.stem}{f.suffixes[0]}" + (f" (or {path.stem}{f.suffixes[1]})" if len(f.suffixes) > 1
                                                             else ""))
    return path


def safe_file_stem(name: str, fallback: str = "material") -> str:
    """A file name stem from a region's name (letters, digits, ``-_.``; others become ``_``)."""
    keep = "".join(c if c.isalnum() or c in "-_." else "_" for c in name.strip())
    return keep.strip("._") or fallback


def approximations(parts: Sequence[ExportPart], fmt: str) -> List[str]:
    """The approximations the conversion to ``fmt`` makes, one line per region that has any."""
    if fmt not in ("gltf", "mtlx", "usda"):
        return []
    from ..io.export.pbr import pbr_from_material

    notes = []
    for p in parts:
        for note in pbr_from_material(p.material).approximations:
            notes.append(f"{p.name}: {note}" if len(parts) > 1 else note)
    return notes


def format_writer(fmt: str) -> Callable:
    """The writer of a format core cannot write itself (``extra`` set), from the exporter registry."""
    from ..io.export.registry import exporter

    f = export_format(fmt)
    return exporter(fmt, f"pip install 'reflectlab[{f.extra}]'")


def write_export(fmt: str, path, parts: Sequence[ExportPart], light=None, light_source: str = "",
                 vertex_colors: bool = False) -> ExportResult:
    """Write every part into one file (or, for ``report``, one folder per part under ``path``).

    Parameters
    ----------
    fmt : a key of :data:`FORMATS`.
    path : the file to write; its suffix chooses the variant (.glb/.gltf, .usda/.usd, .obj/.mtl, .vtp/.vtk).
    parts : the regions; at least one.
    light : Light with attenuation (``vtk``, ``light``; recorded by ``report``).
    light_source : where the light came from (a file name, "session"), for the light export and reports.
    vertex_colors : OBJ only: write the scan's linear intensity as vertex colours.
    """
    f = export_format(fmt)
    path = check_output(fmt, path)
    if not parts and fmt != "light":
        raise FormatError("nothing to export: choose at least one fitted region")
    if f.needs_light:
        if light is None:
            raise FormatError(f"{f.title} needs the calibrated light: calibrate it (or load a light or calibration "
                              "file) first; from the CLI add --light LIGHT.json")
        light.require_attenuation(light_source or "the light")
    result = ExportResult(notes=approximations(parts, fmt))
    if fmt == "mtl":
        from ..io.export.obj_mtl import write_mtl, write_obj_parts

        if path.suffix.lower() == ".mtl":
            result.written = [write_mtl(path, [p.material for p in parts])]
        else:
            missing = [p.name for p in parts if p.mesh is None]
            if missing:
                raise FormatError(f"an OBJ needs each region's surface; {', '.join(missing)} has none: add --scan "
                                  "SCAN --region MASK.png (or write FILE.mtl alone)")
            result.written = list(write_obj_parts(path, [(p.material, p.mesh) for p in parts], vertex_colors))
    elif fmt == "gltf":
        from ..io.export.gltf import write_gltf_parts

        result.written = [write_gltf_parts(path, [(p.material, p.mesh) for p in parts])]
    elif fmt == "mtlx":
        from ..io.export.materialx import write_mtlx_parts

        result.written = [write_mtlx_parts(path, [p.material for p in parts])]
    elif fmt == "usda":
        from ..io.export.usd import write_usda_parts

        result.written = [write_usda_parts(path, [(p.material, p.mesh) for p in parts])]
    elif fmt == "light":
        from ..io.export.light import write_light_export

        result.written = [write_light_export(path, light, light_source or "the light")]
    elif fmt == "vtk":
        writer = format_writer(fmt)  # first: without VTK, say what to install before any work
        pairs = []
        for p in parts:
            mesh = p.mesh
            if mesh is None:
                from ..io.export.mesh import preview_sphere

                mesh = preview_sphere()
                result.notes.append(f"{p.name}: no surface, so the scene shows the material on a 50 mm preview "
                                    "sphere at [0, 0, -600] mm")
            pairs.append((p.material, mesh))
        result.written = [writer(path, light, pairs)]
    else:
        result.written = _write_reports(path, parts, light, light_source)
    return result


def _write_reports(folder: Path, parts: Sequence[ExportPart], light, light_source: str) -> List[Path]:
    """A measurement report (core.pipelines.report.write_report) per part, in ``folder`` or ``<stem>_report``."""
    from ..io.export.report import ReportInputs, ReportRegion
    from .report import write_report

    written = []
    stems = unique_stems([p.name for p in parts])
    for p, stem in zip(parts, stems):
        target = folder if len(parts) == 1 else folder / f"{stem}_report"
        mask = None if p.class_map is None else np.asarray(p.class_map) != 0
        region = ReportRegion(p.name, p.material, mask, p.class_map, p.pixels)
        inputs = ReportInputs([region], light=light, light_source=light_source or "session",
                              invocation="GUI session" if light_source in ("", "session") else "export pipeline",
                              memory_digests={})
        written.append(write_report(target, inputs).html_path)
    return written


def unique_stems(names: Sequence[str]) -> List[str]:
    """File stems for ``names``, distinct (a repeated name gets ``_2``, ``_3``, ...)."""
    stems: List[str] = []
    for i, n in enumerate(names):
        base = safe_file_stem(n, f"material_{i + 1}")
        stem, k = base, 2
        while stem.lower() in (s.lower() for s in stems):
            stem, k = f"{base}_{k}", k + 1
        stems.append(stem)
    return stems


def planned_outputs(fmt: str, folder, parts: Sequence[ExportPart], combine: bool, scene_name: str = "scene",
                    suffix: Optional[str] = None) -> List[Path]:
    """The files :func:`export_parts` would write into ``folder`` (to warn before overwriting)."""
    f = export_format(fmt)
    folder = Path(folder)
    suffix = f.suffixes[0] if suffix is None else suffix
    if suffix not in f.suffixes:
        raise FormatError(f"{f.title} writes {' or '.join(f.suffixes)}, not {suffix}")
    if fmt == "light":
        return [folder / f"{safe_file_stem(scene_name, 'scene')}_light{suffix}"]
    if f.folder:
        return [folder / f"{s}_report" for s in unique_stems([p.name for p in parts])]
    if combine and f.combines:
        return [folder / f"{safe_file_stem(scene_name, 'scene')}{suffix}"]
    return [folder / f"{s}{suffix}" for s in unique_stems([p.name for p in parts])]


def export_parts(fmt: str, folder, parts: Sequence[ExportPart], *, combine: bool = True, scene_name: str = "scene",
                 suffix: Optional[str] = None, light=None, light_source: str = "", vertex_colors: bool = False,
                 progress: Optional[Callable] = None, cancel=None) -> ExportResult:
    """Export ``parts`` into ``folder``: one file named after the scene, or one per part named after it.

    Parameters
    ----------
    fmt : a key of :data:`FORMATS`.
    combine : all parts in one file ``<scene_name><suffix>`` (formats that hold several materials);
        otherwise one file ``<part name><suffix>`` each.  Reports are always one folder per part,
        the light one file ``<scene_name>_light.json``.
    suffix : the file variant (default the format's first suffix).
    progress, cancel : the usual ``progress(fraction, message)`` and cancel token.
    """
    f = export_format(fmt)
    folder = Path(folder)
    targets = planned_outputs(fmt, folder, parts, combine, scene_name, suffix)
    folder.mkdir(parents=True, exist_ok=True)
    if fmt == "light" or f.folder or (combine and f.combines):
        groups = [(targets[0], list(parts))] if not f.folder else list(zip(targets, [[p] for p in parts]))
    else:
        groups = list(zip(targets, [[p] for p in parts]))
    result = ExportResult()
    for k, (target, group) in enumerate(groups):
        check_cancel(cancel)
        if progress is not None:
            progress(k / len(groups), f"writing {target.name}")
        r = write_export(fmt, target, group, light, light_source, vertex_colors)
        result.written += r.written
        result.notes += [n for n in r.notes if n not in result.notes]
    if progress is not None:
        progress(1.0, f"wrote {len(result.written)} file(s)")
    return result


def region_part(name: str, fit, scan, mask, with_mesh: bool = True) -> ExportPart:
    """The export part of one fitted region: its material, measured surface and the fit's tables."""
    from ..io.export.mesh import mesh_from_scan_region

    mesh = mesh_from_scan_region(scan, mask) if with_mesh else None
    return ExportPart(name, fit.material(name), mesh, fit.class_map, fit.pixels, [scan.meta.scan_id])


def session_parts(session, region_ids: Sequence[int], with_mesh: bool = True, progress: Optional[Callable] = None,
                  cancel=None) -> List[ExportPart]:
    """The export parts of fitted regions of a :class:`~reflectlab.core.model.session.Session`.

    Parameters
    ----------
    region_ids : material regions with a fit (a region without one is refused, naming it).
    with_mesh : build each region's measured surface (:func:`~reflectlab.core.io.export.mesh.mesh_from_scan_region`).
    """
    parts = []
    for k, (name, fit, scan, mask) in enumerate(session_region_inputs(session, region_ids)):
        check_cancel(cancel)
        if progress is not None:
            progress(k / max(1, len(region_ids)), f"surface of {name}")
        parts.append(region_part(name, fit, scan, mask, with_mesh))
    if progress is not None:
        progress(1.0, "surfaces built")
    return parts


def session_region_inputs(session, region_ids: Sequence[int]) -> list:
    """``(name, fit, scan, mask copy)`` of each region, checked: it exists, is a material region and is fitted.

    Taken apart from :func:`region_part` so that a GUI can take this snapshot on its own thread
    and build the surfaces in a worker.
    """
    out = []
    for rid in region_ids:
        region = session.regions.get(rid)
        if region is None:
            raise FormatError(f"region {rid} is not in the session")
        if region.purpose != "material":
            raise FormatError(f"{region.name} is a {region.purpose} region: only material regions are exported")
        if region.fit is None:
            raise FormatError(f"{region.name} is not fitted: fit it first (Fit ▸ Fit region), then export")
        out.append((region.name, region.fit, session.scans[region.scan_name].scan, region.mask.copy()))
    return out
