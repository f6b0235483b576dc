"""Benchmark: coverage of the uncertainty budget over seeds of sensor and range noise (issue 12).

For every parameter (light position P per axis, L(r) per channel at the target's
distance, Rd and Rs per channel, n) and every seed, the whole detection-only
method runs (light position from three cylinders, L(r) from five white plates,
the reflectance fit with its budget) and z = (estimate - truth) / combined 1-sigma
is recorded.  Printed per parameter: the cases, the coverage at 2 sigma (target:
>= 90 %), median |z| (about 0.67 for an honest normal sigma), the median 1-sigma
(P in mm, the others relative to the truth) and the largest |z|; then the same
coverage with the fit's statistical term alone (about what was stated before the
budget: the issue measured 0 % for n).

Labs: ``analytic`` (tests/analytic_lab.py, independent of the core's renderer,
direct light only) and ``virtual`` (the shipped scenes of core/lab/synth.py, rendered
once with their interreflection, digitized with each seed; targets paper_pair's
two cylinders and paper_pair_alone's white one).

Measured (the tables with all figures are in docs/uncertainty.md), with the lobe's baseline term and
the normals' bootstrap seeded from the data (core/method/fit_budget.py): coverage at 2 sigma of P, L,
Rd, Rs, n: analytic, seeds 0-99: 99/99/99/99/100 %; virtual paper_pair_alone (320x240), seeds 0-99:
98/98/99/97/97 % (Rs z mean +0.03, sd 0.93-1.04; it was +0.20 and 1.12 with the constant seed);
paper_pair (320x240), seeds 0-19: 98/97/100/100/100 %.  The statistical term alone covered n in 41 %
(analytic) and 0 % (paper_pair).  Seeds 0-19 are a weak judge: the analytic lab's n covered 90 % there
and 96 % over seeds 0-99 with the same code.

``--source-check intensities|light FITS`` (virtual lab) does the same for the statistical and
lobe-baseline terms (the sensor's codes drawn again, points and true light kept) or the light's
(the light calibrated again from other seeds' scans).

``--normals-check FITS`` (virtual lab) measures the normals' term itself: the first seed's
intensities kept, its points digitized again FITS times and the whole fit redone; the spread of
Rs and n over those fits against the bootstrap on the first seed's scan with 200 replicates.

Run: ``python benchmarks/bench_coverage.py [--seeds 20] [--lab analytic|virtual|both]
[--target paper_pair|paper_pair_alone|both] [--first-seed S] [--normals-check FITS]
[--source-check intensities|light FITS]``
(measured on a loaded 2-core machine: analytic about 3 s a seed; virtual: renders the scenes once,
35-180 s, then 4-5 s a seed at ``--width 320`` and about 35 s at the scenes' 640x480).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from coverage_lab import SOURCE_TERMS, VirtualLab, analytic_trial, normals_spread, source_spread, summary  # noqa: E402


def print_summary(title: str, trials, seconds: float) -> None:
    print(f"\n{title}: {len(trials)} seeds, {seconds:.0f} s")
    print(f"  {'parameter':<10} {'cases':>5} {'cover 2s':>9} {'med |z|':>8} {'max |z|':>8} {'median sigma':>14}")
    for p, s in summary(trials).items():
        unit = " mm" if p == "P" else " (rel.)"
        print(f"  {p:<10} {s['cases']:>5} {100 * s['coverage_2sigma']:>8.0f}% {s['median_abs_z']:>8.2f} "
              f"{s['max_abs_z']:>8.2f} {s['median_sigma']:>11.3g}{unit}")
    st = summary(trials, statistical_only=True)
    if st:
        print("  statistical term alone (no budget, no correction):")
        for p, s in st.items():
            print(f"  {p:<10} {s['cases']:>5} {100 * s['coverage_2sigma']:>8.0f}% {s['median_abs_z']:>8.2f} "
                  f"{s['max_abs_z']:>8.2f}")


def _dump(path, trials) -> None:
    import json

    doc = {t: [{"z": {k: [float(x) for x in v] for k, v in tr.z.items()},
                "sigma": {k: [float(x) for x in v] for k, v in tr.sigma.items()},
                "z_stat": {k: [float(x) for x in v] for k, v in tr.z_stat.items()}} for tr in trs]
           for t, trs in trials.items()}
    Path(path).write_text(json.dumps(doc))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--lab", choices=("analytic", "virtual", "both"), default="both")
    ap.add_argument("--width", type=int, default=None, help="virtual lab: digitizer width (default the scenes')")
    ap.add_argument("--first-seed", type=int, default=0, help="first seed (to split a long run over processes)")
    ap.add_argument("--target", choices=("paper_pair", "paper_pair_alone", "both"), default="both",
                    help="virtual lab: the target scene(s) (default both)")
    ap.add_argument("--normals-check", type=int, default=0, metavar="FITS",
                    help="virtual lab: instead of the coverage, the normals' bootstrap (200 replicates) on the "
                         "first seed's scan against the spread of FITS fits with the points digitized again")
    ap.add_argument("--source-check", nargs=2, default=None, metavar=("SOURCE", "FITS"),
                    help="virtual lab: instead of the coverage, the budget's terms of SOURCE (intensities or light) "
                         "on the first seed's scan against the spread of FITS refits with that source drawn again")
    ap.add_argument("--dump", default=None, metavar="FILE.json", help="write every trial's z and sigma")
    args = ap.parse_args(argv)
    if args.source_check and args.source_check[0] not in SOURCE_TERMS:
        ap.error(f"--source-check: SOURCE is one of {', '.join(SOURCE_TERMS)}, not {args.source_check[0]!r}")
    if args.lab in ("analytic", "both"):
        t0 = time.perf_counter()
        trials = []
        for s in range(args.first_seed, args.first_seed + args.seeds):
            trials.append(analytic_trial(s))
            if args.dump:
                _dump(args.dump, {"analytic": trials})
            print(f"  analytic seed {s}: n z {trials[-1].z['n'][0]:+.2f}", flush=True)
            if (s + 1 - args.first_seed) % 5 == 0 and s + 1 - args.first_seed < args.seeds:
                print_summary("analytic lab, so far", trials, time.perf_counter() - t0)
        print_summary("analytic lab (tests/analytic_lab.py)", trials, time.perf_counter() - t0)
    if args.lab in ("virtual", "both"):
        t0 = time.perf_counter()
        ov = None
        if args.width:
            ov = {"digitizer": {"width_px": args.width, "height_px": args.width * 3 // 4}}
        targets = ("paper_pair", "paper_pair_alone") if args.target == "both" else (args.target,)
        lab = VirtualLab(targets, overrides=ov)
        print(f"  rendered {', '.join(lab.renders)} in {time.perf_counter() - t0:.0f} s", flush=True)
        if args.source_check:
            source, fits = args.source_check[0], int(args.source_check[1])
            first = 2000 if source == "light" else 3000       # seeds no coverage run uses

            def fmt(v):
                return (f"Rd {', '.join(f'{100 * x:.4f}' for x in v[:3])} %; "
                        f"Rs {', '.join(f'{100 * x:.3f}' for x in v[3:6])} %; n {v[6]:.4f}")
            for t in targets:
                r = source_spread(lab, t, 100 + args.first_seed, source, range(first, first + fits))
                print(f"\n{t}, white cylinder, scan of seed {args.first_seed}, {source} drawn again:\n"
                      f"  real ({r['fits']} refits): {fmt(r['real'])}\n"
                      f"  stated ({' + '.join(SOURCE_TERMS[source])}): {fmt(r['stated'])}", flush=True)
                if "stated_rms" in r:
                    print(f"  stated by each drawn calibration, RMS: {fmt(r['stated_rms'])}\n"
                          f"  ({r['lobe_calibrations']} of the {r['fits']} calibrations detected a lobe on a plate)\n"
                          f"  the budget's refits (classes frozen) under the same lights: {fmt(r['frozen'])}\n"
                          f"  their paired difference from the real refits: {fmt(r['frozen_minus_real'])}",
                          flush=True)
            return 0
        if args.normals_check:
            for t in targets:
                s0 = 100 + args.first_seed
                r = normals_spread(lab, t, s0, range(1000, 1000 + args.normals_check))
                print(f"\n{t}, white cylinder, intensities of seed {args.first_seed}, true light: 1-sigma of Rs "
                      f"(% per channel) and n from the normals' noise:\n"
                      f"  real ({r['fits']} fits, points digitized again): Rs "
                      f"{', '.join(f'{100 * x:.3f}' for x in r['Rs_real'])}; n {r['n_real']:.3f}\n"
                      f"  bootstrap (200 replicates on seed {args.first_seed}):  Rs "
                      f"{', '.join(f'{100 * x:.3f}' for x in r['Rs_bootstrap'])}; n {r['n_bootstrap']:.3f}",
                      flush=True)
            return 0
        t1 = time.perf_counter()
        trials = {t: [] for t in targets}
        for s in range(args.first_seed, args.first_seed + args.seeds):
            cal = lab.calibrate(100 + s)
            for t in targets:
                trials[t].append(lab.trial(100 + s, t, cal))
            if args.dump:
                _dump(args.dump, trials)
            print(f"  seed {s}: n z " + "; ".join(f"{t} {', '.join(f'{z:+.2f}' for z in trials[t][-1].z['n'])}"
                                                 for t in targets), flush=True)
            if (s + 1 - args.first_seed) % 5 == 0 and s + 1 - args.first_seed < args.seeds:
                for t in targets:
                    print_summary(f"virtual lab ({t}), so far", trials[t], time.perf_counter() - t1)
        for t in targets:
            print_summary(f"virtual lab ({t}, detection only)", trials[t], time.perf_counter() - t1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
