"""``reflectlab export``: fitted materials (and the light, the meshes, a report) in other tools' formats.

Several materials go into one file where the format holds several (OBJ/MTL, glTF, MaterialX, USD,
VTK): give them in order, each with its ``--region`` when a scan supplies the surfaces; a report
writes one folder per material under the output folder.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from ..errors import FormatError
from ..model.material import load_material

FORMATS = ("mtl", "gltf", "mtlx", "usda", "vtk", "light", "report")


def register(sub) -> None:
    p = sub.add_parser(
        "export",
        help="write a material (and light, mesh, report) as OBJ/MTL, glTF, MaterialX, USD or a VTK scene",
        description="Export a fitted material.json. mtl: FILE.mtl (Kd, Ks, Ns, illum 2) or FILE.obj (+ FILE.mtl, "
        "needs --scan and --region); gltf: FILE.glb or FILE.gltf (text, buffer embedded; KHR_materials_specular + "
        "KHR_materials_ior); mtlx: FILE.mtlx, MaterialX standard_surface; usda: FILE.usda or FILE.usd, USD Preview "
        "Surface (text); vtk: FILE.vtp or FILE.vtk scene with the light as three RGB point lights "
        "(needs --light and pyvista); light: FILE.json with position and per-channel attenuation (needs --light); "
        "report: a folder with the measurement report (report.html, report.pdf, report.json; the fit plots and "
        "the render need --scan, --region and --light), as 'reflectlab report'. "
        "How Rd, Rs and n map into each format: docs/formats.md, 'Export and import'.",
    )
    p.add_argument("material", metavar="MATERIAL.json", nargs="+",
                   help="material file(s) written by 'reflectlab fit'; several go into one file (one region each)")
    p.add_argument("--format", required=True, choices=FORMATS, help="what to write")
    p.add_argument("-o", "--output", required=True, metavar="FILE", help="file (or folder for report) to write")
    p.add_argument("--scan", metavar="SCAN", help="scan folder whose region becomes the exported mesh")
    p.add_argument("--region", metavar="MASK.png", action="append", default=[],
                   help="region mask of the scan (with --scan); once per material, in the same order")
    p.add_argument("--light", metavar="LIGHT.json", help="light file (vtk, light, report)")
    p.add_argument("--vertex-colors", action="store_true",
                   help="OBJ only: write the scan's linear intensity as vertex colours")
    p.set_defaults(func=run)


def _meshes(args, count: int):
    """The surface of each material's region (``None`` each without ``--scan``), and the scan."""
    regions = list(args.region or [])
    if bool(args.scan) != bool(regions):
        raise FormatError("--scan and --region go together: the mesh is the region of the scan")
    if not args.scan:
        return [None] * count, None
    if len(regions) != count:
        raise FormatError(f"{count} material(s) but {len(regions)} --region mask(s): give one --region per "
                          "material, in the same order")
    from ..io.export.mesh import mesh_from_scan_region
    from ..io.imageio import read_mask
    from ..io.scan_io import load_scan

    scan = load_scan(args.scan)
    meshes = [mesh_from_scan_region(scan, read_mask(r, scan.shape, f"region mask {r}")) for r in regions]
    return meshes, scan


def _need_light(args, what: str):
    from ..model.light_file import load_light

    if not args.light:
        raise FormatError(f"--format {what} needs the light: add --light LIGHT.json")
    light = load_light(args.light)
    light.require_attenuation(args.light)
    return light


def run(args: argparse.Namespace) -> int:
    from ..pipelines.export import ExportPart, check_output, write_export

    materials = [load_material(m) for m in args.material]
    fmt = args.format
    out = check_output(fmt, args.output)
    if fmt == "report":
        written = [_report(args, materials, out)]
        notes: list = []
    else:
        light = _need_light(args, fmt) if fmt in ("vtk", "light") else None
        meshes = [None] * len(materials)
        if fmt == "mtl" and out.suffix.lower() == ".obj":
            meshes = _meshes(args, len(materials))[0]
            if meshes[0] is None:
                raise FormatError("an OBJ needs a mesh: add --scan SCAN --region MASK.png (or write FILE.mtl alone)")
        elif fmt in ("gltf", "usda", "vtk"):
            meshes = _meshes(args, len(materials))[0]
        parts = [ExportPart(m.name or Path(f).stem, m, mesh) for m, f, mesh in zip(materials, args.material, meshes)]
        result = write_export(fmt, out, parts, light=light, light_source=str(args.light or ""),
                              vertex_colors=args.vertex_colors)
        written, notes = result.written, result.notes
    for note in notes:
        print(note if "preview sphere" in note else f"approximation: {note}")
    print("wrote " + ", ".join(str(w) for w in written))
    return 0


def _report(args, materials, out: Path) -> Path:
    """The measurement report of the materials: the same code as ``reflectlab report``."""
    from ..io.export.provenance import command_line
    from ..io.export.report import inputs_from_files
    from ..pipelines.report import write_report
    from .cmd_report import print_summary

    regions = list(args.region or [])
    if bool(args.scan) != bool(regions):
        raise FormatError("--scan and --region go together: the report's plots need the region of the scan")
    if regions and len(regions) != len(materials):
        raise FormatError(f"{len(materials)} material(s) but {len(regions)} --region mask(s): give one --region "
                          "per material, in the same order")
    masks = regions or [None] * len(materials)
    inputs = inputs_from_files([(m.name, f, r) for m, f, r in zip(materials, args.material, masks)],
                               scan=args.scan, light=args.light,
                               invocation=command_line(getattr(args, "command_line", None)))
    result = write_report(out, inputs)
    print_summary(result)
    return result.html_path
