"""``reflectlab import-scan``: make a scan folder from plain arrays."""
from __future__ import annotations

import argparse

from ..model.camera import load_camera_calibration
from ..io.scan_io import import_scan, save_scan
from .terminal import parse_vector3


def register(sub) -> None:
    p = sub.add_parser(
        "import-scan",
        help="make a scan folder from an .npy point grid and an RGB image",
        description="Make a scan folder from plain arrays: the way data from any digitizer comes in. "
        "XYZ is H x W x 3 float32 in mm (NaN = not measured) in the same frame as the viewpoint; "
        "IMAGE is an RGB PNG (8 or 16 bit) registered pixel for pixel with it.",
    )
    p.add_argument("--xyz", required=True, help="H x W x 3 float32 .npy point grid, mm")
    p.add_argument("--image", required=True, help="RGB PNG, 8 or 16 bit")
    p.add_argument("--viewpoint", required=True, metavar="X,Y,Z", help="viewpoint E in mm")
    p.add_argument("--mask", help="optional valid-measurement mask PNG (non-zero = valid)")
    p.add_argument("--saturation", type=int, metavar="LEVEL",
                   help="code at or above which a channel is saturated (default: the largest code)")
    p.add_argument("--encoding", default="linear", metavar="linear|srgb|gamma:G",
                   help="how image codes map to linear intensity (default: linear)")
    p.add_argument("--exposure", type=float, default=1.0,
                   help="relative exposure of the image; intensities are divided by it (default 1)")
    p.add_argument("--device", default="imported", help="digitizer model to record")
    p.add_argument("--camera", metavar="camera.json",
                   help="camera calibration (reflectlab calibrate-camera, or a calibration file with one): the "
                   "codes stay raw in the scan, the calibration is recorded in its manifest and linearises them")
    p.add_argument("-o", "--output", required=True, metavar="SCAN_DIR", help="scan folder to write")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    viewpoint = parse_vector3(args.viewpoint, "--viewpoint")
    camera = load_camera_calibration(args.camera).to_dict() if args.camera else None
    scan = import_scan(args.xyz, args.image, viewpoint, mask_path=args.mask, saturation_level=args.saturation,
                       encoding=args.encoding, exposure=args.exposure, device=args.device, camera_calibration=camera)
    save_scan(scan, args.output)
    h, w = scan.shape
    print(f"wrote scan {args.output}: {w}x{h} px, {int(scan.valid().sum())} measured points, "
          f"{int(scan.saturated().sum())} saturated pixels"
          + (f", linearised through {args.camera} (sha256 {scan.meta.camera().sha256()[:12]})" if camera else ""))
    return 0
