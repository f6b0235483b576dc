"""Benchmark: the reflectance fit of a 1e5-pixel region of a 640x480 scan.

Target (issue 15): under 0.1 s of CPU for the fit (normals, shadow test,
separation, detection, Rd, n, Rs), timed twice: cold (the shadow test's
scene built, as for the first fit of a region) and warm (a refit of the same
region on the same scan, which keeps the scene); the uncertainty budget that
``fit_reflectance`` measures by default (about 20 refits, ``core/method/fit_budget.py``)
is timed beside it.  CPU time of this process (``time.process_time``), best of
three, printed beside a baseline measured in the same run on the same pixels
(one plain numpy pass: I / (L cos alpha) from precomputed arrays, repeated 10
times), so that a loaded machine shows up as a larger baseline rather than as a
false regression.

Run: ``python benchmarks/bench_fit.py``
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from analytic_lab import Cyl, Lab, render  # noqa: E402
from timing import best_cpu_of, load_average  # noqa: E402

from reflectlab.core.model.light_model import Attenuation, Light  # noqa: E402
from reflectlab.core.method.reflectance import fit_prepared, fit_reflectance  # noqa: E402
from reflectlab.core.model.fit_result import FitSettings  # noqa: E402
from reflectlab.core.method.separation import forget_shadow_scenes, prepare_region  # noqa: E402

TARGET_S = 0.1


def scene():
    lab = Lab(width=640, height=480, fov_y_deg=20.0,
              objects=[Cyl((0, -110, -600), (0, 1, 0), 80, 220, Rd=(0.81, 0.84, 0.88),
                           Rs=(0.084, 0.192, 0.112), n=103)],
              exposure=2.5, range_noise_mm=0.05, intensity_noise=0.002, seed=1)
    scan, labels, _, _ = render(lab)
    v, u = np.nonzero(labels == 1)
    region = np.zeros(labels.shape, bool)
    region[v[:100_000], u[:100_000]] = True
    light = Light(np.array(lab.light), None, Attenuation(lab.kq, lab.kl, lab.kc))
    return scan, region, light


def main() -> int:
    scan, region, light = scene()
    n_pix = int(region.sum())
    fit_reflectance(scan, region, light, FitSettings(), budget=False)       # imports, caches of the process
    t_fit, fit = best_cpu_of(lambda: fit_reflectance(scan, region, light, FitSettings(), budget=False))

    def cold_fit():
        forget_shadow_scenes()
        return fit_reflectance(scan, region, light, FitSettings(), budget=False)

    t_cold, _ = best_cpu_of(cold_fit)

    def cold_prep():
        forget_shadow_scenes()
        return prepare_region(scan, region, light.position_mm, light.attenuation)

    t_prep_cold, _ = best_cpu_of(cold_prep)
    t_full, full = best_cpu_of(lambda: fit_reflectance(scan, region, light, FitSettings()))
    prep = prepare_region(scan, region, light.position_mm, light.attenuation)
    t_prep, _ = best_cpu_of(lambda: prepare_region(scan, region, light.position_mm, light.attenuation))
    t_refit, _ = best_cpu_of(lambda: fit_prepared(prep, FitSettings(beta_threshold_deg=15.0)))
    I, L, c = prep.intensity, prep.L, prep.cos_alpha

    def baseline():
        for _ in range(10):
            (I / (L * c[:, None])).mean(axis=0)

    t_base, _ = best_cpu_of(baseline)
    print(f"load average {load_average()}; CPU times of this process, best of 3")
    print(f"region: {n_pix} pixels of a {scan.shape[1]}x{scan.shape[0]} scan; counts {fit.counts}")
    print(f"fit (normals, shadows, separation, detection, Rd, n, Rs), cold: {t_cold:.3f} s "
          f"(target < {TARGET_S} s: {'PASS' if t_cold < TARGET_S else 'FAIL'}); of it the region's geometry "
          f"(prepare_region) {t_prep_cold:.3f} s")
    print(f"fit, warm (the same region again: the shadow scene kept): {t_fit:.3f} s; of it prepare_region "
          f"{t_prep:.3f} s")
    print(f"fit with its uncertainty budget (fit_reflectance's default): {t_full:.3f} s "
          f"(the budget {t_full - t_fit:.3f} s)")
    print(f"refit on a prepared region (new beta_t): {t_refit:.3f} s")
    print(f"baseline (10 numpy passes of I/(L cos a) over the same pixels): {t_base:.4f} s; "
          f"fit = {t_cold / t_base:.1f} x baseline cold, {t_fit / t_base:.1f} x warm, with budget "
          f"{t_full / t_base:.1f} x")
    print(f"Rd {np.round(full.Rd, 4)} +- {np.round(full.Rd_sigma, 4)}  Rs {np.round(full.Rs, 4)} "
          f"+- {np.round(full.Rs_sigma, 4)}  n {full.n:.2f} +- {full.n_sigma:.2f}")
    return 0 if t_cold < TARGET_S else 1


if __name__ == "__main__":
    sys.exit(main())
