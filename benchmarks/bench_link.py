"""Digitizer link benchmark: throughput, faulty transfers, unplug detection and resume.

Runs the virtual digitizer on a real pseudo-terminal, paced to the baud rate,
and the driver against it (same process, separate threads)::

    python benchmarks/bench_link.py                 # the acceptance figures (~10 min)
    python benchmarks/bench_link.py --quick         # small scans, 3 faulty runs (~1 min)
    python benchmarks/bench_link.py --compressed    # only 4., the compressed transfer (~4 min)

Figures printed:

1. a full 640x480 scan at 921600 baud: payload bytes / (baud / 10) / transfer
   time (the fraction of the line rate), and whether it arrived bit-identical
   (SHA-256 of points and image);
2. 20 seeded transfers with 1e-4 per-byte corruption plus 0.1 % dropped bytes
   (both directions): each bit-identical?, time / clean time;
3. unplugged at 50 %: time until the driver reports "disconnected", and the
   chunks fetched after reconnecting against the chunks that were missing;
   the same for a device that goes silent (no port error) at 50 %;
4. the compressed transfer (transfer encoding 1): 640x480 virtual-lab scans
   (cylinders, white plate, paper pair) against their raw line time
   (payload bytes / (baud / 10)), goal <= 1/2.5; random points and colours
   compressed against a raw transfer of the same scan in the same run (goal:
   no slower); decoding speed on one core against the line rate (goal >= 10x).

The scans are random (worst case for COBS: few zero bytes) with 20 % NaN
points; the link does not care what the bytes mean.
"""
from __future__ import annotations

import argparse
import hashlib
import statistics
import sys
import time

import numpy as np

from reflectlab.core.digitizer import DigitizerDriver, LinkState
from reflectlab.core.digitizer.sim import DigitizerSimulator, PtyTransport, VirtualLab
from reflectlab.core.model.scan import Scan, ScanMeta

FAULT = "corrupt=1e-4,drop=1e-3"


def make_scan(w: int, h: int, seed: int = 0) -> Scan:
    rng = np.random.default_rng(seed)
    pts = (rng.normal(0, 100, (h, w, 3)) + [0, 0, -600]).astype(np.float32)
    pts[rng.random((h, w)) < 0.2] = np.nan
    img = rng.integers(0, 256, (h, w, 3)).astype(np.uint8)
    return Scan(pts, img, [0, 0, 20.0], ScanMeta(device="virtual", scan_id=f"bench{seed}",
                                                 acquired_utc="2024-01-01T00:00:00+00:00"))


def digest(scan: Scan) -> tuple:
    return (hashlib.sha256(scan.points_mm.tobytes()).hexdigest(), hashlib.sha256(scan.image.tobytes()).hexdigest())


def transfer(scan: Scan, baud: int, fault=None, chunk=None, on_progress=None, link=None, compress=True):
    """One scan + fetch over a fresh pty; returns (scan, stats, driver events, simulator)."""
    events = []
    sim = DigitizerSimulator(PtyTransport(link=link), VirtualLab(lambda n: scan, scene="bench"), baud=baud,
                             fault=fault, fine_scan_s=0.05)
    sim.start()
    try:
        dz = DigitizerDriver(link or sim.address, baudrate=baud, chunk=chunk, reconnect_timeout_s=10,
                             listener=lambda s, d: events.append((time.monotonic(), s)), compress=compress)
        dz.connect()
        dz.start_scan()
        dz.wait_for_scan()
        progress = (lambda f, m: on_progress(f, sim, dz)) if on_progress else None
        got = dz.fetch_scan(progress=progress)
        dz.close()
        return got, dz.last_stats, events, sim
    finally:
        sim.stop()


def size_arg(text: str) -> tuple:
    w, h = text.lower().split("x")
    return int(w), int(h)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--baud", type=int, default=921600)
    ap.add_argument("--full", type=size_arg, default=(640, 480), metavar="WxH", help="full-scan size (640x480)")
    ap.add_argument("--faulty-scan", type=size_arg, default=(320, 240), metavar="WxH",
                    help="scan size of the faulty runs (320x240, 1.15 MB)")
    ap.add_argument("--faulty-runs", type=int, default=20)
    ap.add_argument("--quick", action="store_true", help="small scans and 3 faulty runs")
    ap.add_argument("--compressed", action="store_true", help="only section 4, the compressed transfer")
    ap.add_argument("--scans", nargs="*", metavar="SCAN_DIR",
                    help="section 4 on these scan folders instead of rendering the three scenes at 640x480")
    args = ap.parse_args(argv)
    if args.quick:
        args.full, args.faulty_scan, args.faulty_runs = (160, 120), (160, 120), 3
    baud = args.baud
    line = baud / 10.0
    print(f"digitizer link benchmark: pty, {baud} baud (line rate {line:.0f} B/s)")
    if args.compressed:
        return compressed_section(baud, args.scans, (320, 240) if args.quick else (640, 480))

    # 1. full scan, clean
    scan = make_scan(*args.full)
    t0 = time.monotonic()
    got, stats, _, _ = transfer(scan, baud)
    ok = digest(got) == digest(scan)
    frac = stats.size_bytes / line / stats.elapsed_s
    print(f"\n1. full scan {args.full[0]}x{args.full[1]}: {stats.size_bytes} bytes ({stats.encoding}; payload "
          f"{stats.payload_bytes}) in {stats.elapsed_s:.2f} s "
          f"= {100 * frac:.1f}% of line rate; bit-identical: {ok}; chunk {stats.chunk_size} B, "
          f"{stats.requests_sent} READs ({time.monotonic() - t0:.1f} s with handshake and scan)")

    # 2. faulty transfers against the clean time of the same scan
    scan = make_scan(*args.faulty_scan, seed=1)
    _, clean, _, _ = transfer(scan, baud)
    print(f"\n2. {args.faulty_runs} seeded transfers of {args.faulty_scan[0]}x{args.faulty_scan[1]} "
          f"({clean.size_bytes} B) with {FAULT} both ways; clean: {clean.elapsed_s:.2f} s "
          f"({100 * clean.size_bytes / line / clean.elapsed_s:.1f}% of line rate)")
    ratios, all_ok = [], True
    for seed in range(args.faulty_runs):
        got, st, _, sim = transfer(scan, baud, fault=f"{FAULT},seed={seed}")
        ok = digest(got) == digest(scan)
        all_ok &= ok
        ratio = st.elapsed_s / clean.elapsed_s
        ratios.append(ratio)
        f = sim._faults
        print(f"   seed {seed:2d}: {st.elapsed_s:6.2f} s  ratio {ratio:.3f}  identical {ok}  "
              f"faults tx {f.tx.corrupted}c/{f.tx.dropped}d rx {f.rx.corrupted}c/{f.rx.dropped}d  "
              f"gaps {st.gaps_detected}  tail re-asks {st.timeouts}  chunk {st.chunk_size}  "
              f"checksum failures {st.checksum_failures}", flush=True)
    print(f"   all bit-identical: {all_ok}; ratio faulty/clean: max {max(ratios):.3f}, median "
          f"{statistics.median(ratios):.3f}, min {min(ratios):.3f} (acceptance: <= 1.5)")

    # 3. unplug at 50 %, then the cable comes back after 1 s
    scan = make_scan(*args.faulty_scan, seed=2)
    for kind in ("unplug", "silent"):
        cut = {}

        def on_progress(fraction, sim, dz, kind=kind):
            if fraction >= 0.5 and not cut:
                cut["t"] = time.monotonic()
                if kind == "unplug":
                    sim.unplug(seconds=1.0)
                else:
                    sim.set_fault("dead=1:1.5")  # silent from the next frame on

        chunk = 1024
        got, st, events, _ = transfer(scan, baud, chunk=chunk, on_progress=on_progress,
                                      link=f"/tmp/reflectlab-bench-link-{kind}")
        t_disc = next(t for t, s in events if s is LinkState.DISCONNECTED and t >= cut["t"])
        total = -(-st.size_bytes // chunk)
        before = st.chunks_received_per_link[0]
        after = sum(st.chunks_received_per_link[1:])
        what = "cable pulled (port error)" if kind == "unplug" else "device silent (no port error)"
        print(f"\n3. {what} at 50%: 'disconnected' after {t_disc - cut['t']:.3f} s; {st.reconnects} reconnect(s); "
              f"chunks before {before}, fetched after reconnect {after}, missing were {total - before} "
              f"(of {total}); duplicates {st.duplicate_chunks}; bit-identical {digest(got) == digest(scan)}")
    return compressed_section(baud, args.scans, (320, 240) if args.quick else (640, 480))


def compressed_section(baud: int, scan_dirs, size) -> int:
    """Section 4: the compressed transfer against the raw line time and a raw transfer."""
    from timing import best_of

    from reflectlab.core.digitizer.payload import scan_to_payload
    from reflectlab.core.digitizer.zstream import decode_stream, encode_stream

    line = baud / 10.0
    if scan_dirs:
        from reflectlab.core.io.scan_io import load_scan

        scans = [(d.rstrip("/").rsplit("/", 1)[-1], load_scan(d)) for d in scan_dirs]
    else:
        from reflectlab.core.digitizer.sim import scan_source_for

        render = scan_source_for(*size)
        from reflectlab.core.lab.resources import scene_path

        scans = []
        for name in ("calib_cylinders", "plate_3", "paper_pair"):
            t = time.monotonic()
            # the scan source gives a capture (re-digitizable at other exposures): its scan at the defaults
            scans.append((name, render(str(scene_path(name))).scan))
            print(f"   (rendered {name} {size[0]}x{size[1]} in {time.monotonic() - t:.0f} s)", flush=True)
    print(f"\n4. compressed transfer at {baud} baud:")
    goal_ok = True
    for name, scan in scans:
        got, st, _, _ = transfer(scan, baud)
        raw_line_s = st.payload_bytes / line
        ratio = st.elapsed_s / raw_line_s
        payload = scan_to_payload(scan)
        stream = encode_stream(payload)
        dec_s, _ = best_of(lambda: decode_stream(stream, len(payload)))
        goal_ok &= ratio <= 1 / 2.5 and digest(got) == digest(scan)
        print(f"   {name:16s} {scan.shape[1]}x{scan.shape[0]}: {st.payload_bytes} B payload -> {st.size_bytes} B "
              f"({st.payload_bytes / st.size_bytes:.2f}x, {st.encoding}) in {st.elapsed_s:.2f} s = {ratio:.3f} of "
              f"the raw line time {raw_line_s:.1f} s (goal <= 0.400); identical {digest(got) == digest(scan)}; "
              f"decode {dec_s * 1e3:.0f} ms = {len(payload) / dec_s / 1e6:.0f} MB/s = "
              f"{len(payload) / dec_s / line:.0f}x line rate (goal >= 10)", flush=True)
    rnd = make_scan(320, 240, seed=9)
    got_z, st_z, _, _ = transfer(rnd, baud)
    got_r, st_r, _, _ = transfer(rnd, baud, compress=False)
    print(f"   random 320x240: compressed {st_z.size_bytes} B ({st_z.encoding}) in {st_z.elapsed_s:.2f} s, raw "
          f"{st_r.size_bytes} B in {st_r.elapsed_s:.2f} s: ratio {st_z.elapsed_s / st_r.elapsed_s:.3f} "
          f"(goal <= 1.0); identical {digest(got_z) == digest(rnd) == digest(got_r)}")
    print(f"   all virtual-lab scans within 1/2.5 of the raw line time and identical: {goal_ok}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
