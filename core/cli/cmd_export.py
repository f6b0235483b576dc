"""``reflectlab export``: a fitted material (and the light, the mesh, a report) in other tools' formats."""
from __future__ import annotations

import argparse
import importlib
from pathlib import Path

from ..errors import FormatError, ReflectLabError
from ..material import load_material

FORMATS = ("mtl", "gltf", "mtlx", "usda", "vtk", "light", "report")
SUFFIXES = {"mtl": (".mtl", ".obj"), "gltf": (".glb",), "mtlx": (".mtlx",), "usda": (".usda",), "vtk": (".vtp",),
            "light": (".json",)}


def register(sub) -> None:
    p = sub.add_parser(
        "export",
        help="write a material (and light, mesh, report) as OBJ/MTL, glTF, MaterialX, USD or a VTK scene",
        description="Export a fitted material.json. mtl: FILE.mtl (Kd, Ks, Ns, illum 2) or FILE.obj (+ FILE.mtl, "
        "needs --scan and --region); gltf: FILE.glb (KHR_materials_specular + KHR_materials_ior); mtlx: MaterialX "
        "standard_surface; usda: USD Preview Surface; vtk: FILE.vtp scene with the light as three RGB point lights "
        "(needs --light and pyvista); light: FILE.json with position and per-channel attenuation (needs --light); "
        "report: a folder with the measurement report (report.html, report.pdf, report.json; the fit plots and "
        "the render need --scan, --region and --light), as 'reflectlab report'. "
        "How Rd, Rs and n map into each format: docs/formats.md, 'Export and import'.",
    )
    p.add_argument("material", metavar="MATERIAL.json", help="material file written by 'reflectlab fit'")
    p.add_argument("--format", required=True, choices=FORMATS, help="what to write")
    p.add_argument("-o", "--output", required=True, metavar="FILE", help="file (or folder for report) to write")
    p.add_argument("--scan", metavar="SCAN", help="scan folder whose region becomes the exported mesh")
    p.add_argument("--region", metavar="MASK.png", help="region mask of the scan (with --scan)")
    p.add_argument("--light", metavar="LIGHT.json", help="light file (vtk, light, report)")
    p.add_argument("--vertex-colors", action="store_true",
                   help="OBJ only: write the scan's linear intensity as vertex colours")
    p.set_defaults(func=run)


def _mesh(args):
    if bool(args.scan) != bool(args.region):
        raise FormatError("--scan and --region go together: the mesh is the region of the scan")
    if not args.scan:
        return None, None, None
    from ..export.mesh import mesh_from_scan_region
    from ..imageio import read_mask
    from ..scan_io import load_scan

    scan = load_scan(args.scan)
    region = read_mask(args.region, scan.shape, "region mask")
    return mesh_from_scan_region(scan, region), scan, region


def _need_light(args, what: str):
    from ..light_model import load_light

    if not args.light:
        raise FormatError(f"--format {what} needs the light: add --light LIGHT.json")
    light = load_light(args.light)
    light.require_attenuation(args.light)
    return light


def run(args: argparse.Namespace) -> int:
    material = load_material(args.material)
    out = Path(args.output)
    fmt = args.format
    if fmt in SUFFIXES and out.suffix.lower() not in SUFFIXES[fmt]:
        raise FormatError(f"--format {fmt} writes {' or '.join(SUFFIXES[fmt])} files, not {out.name}: "
                          f"name the output accordingly")
    notes = []
    if fmt in ("gltf", "mtlx", "usda"):
        from ..export.pbr import pbr_from_material

        notes = pbr_from_material(material).approximations
    if fmt == "mtl":
        from ..export.obj_mtl import write_mtl, write_obj

        if out.suffix.lower() == ".mtl":
            write_mtl(out, [material])
            written = [out]
        else:
            mesh, _, _ = _mesh(args)
            if mesh is None:
                raise FormatError("an OBJ needs a mesh: add --scan SCAN --region MASK.png (or write FILE.mtl alone)")
            written = list(write_obj(out, mesh, material, with_colors=args.vertex_colors))
    elif fmt == "gltf":
        from ..export.gltf import write_glb

        written = [write_glb(out, material, _mesh(args)[0])]
    elif fmt == "mtlx":
        from ..export.materialx import write_mtlx

        written = [write_mtlx(out, material)]
    elif fmt == "usda":
        from ..export.usd import write_usda

        written = [write_usda(out, material, _mesh(args)[0])]
    elif fmt == "light":
        from ..export.light import write_light_export

        written = [write_light_export(out, _need_light(args, fmt), args.light)]
    elif fmt == "vtk":
        light = _need_light(args, fmt)
        mesh = _mesh(args)[0]
        if mesh is None:
            from ..export.mesh import preview_sphere

            mesh = preview_sphere()
            notes.append("no --scan: the scene shows the material on a 50 mm preview sphere at [0, 0, -600] mm")
        try:
            vtk_scene = importlib.import_module("reflectlab.widgets.vtk_scene")
        except ImportError as exc:
            raise ReflectLabError(f"--format vtk needs VTK and pyvista: pip install 'reflectlab[gui]' ({exc})") from None
        written = [vtk_scene.write_scene(out, light, material, mesh)]
    else:
        written = [_report(args, material, out)]
    for note in notes:
        print(f"approximation: {note}")
    print("wrote " + ", ".join(str(w) for w in written))
    return 0


def _report(args, material, out: Path) -> Path:
    """The measurement report of one material: the same code as ``reflectlab report``."""
    from ..export.provenance import command_line
    from ..export.report import inputs_from_files, write_report
    from .cmd_report import print_summary

    if bool(args.scan) != bool(args.region):
        raise FormatError("--scan and --region go together: the report's plots need the region of the scan")
    inputs = inputs_from_files([(material.name, args.material, args.region)], scan=args.scan, light=args.light,
                               invocation=command_line(getattr(args, "command_line", None)))
    result = write_report(out, inputs)
    print_summary(result)
    return result.html_path
