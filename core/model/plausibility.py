"""Plausibility checks a lab scientist expects of a fitted material (issue 12, item 6).

Energy: with the BRDF of METHOD §6, f(wi, wo) = (1/pi) (Rd + Rs cos^n(beta) /
cos(theta_i)), which reproduces eq. (1) for the direct light, the fraction of
the light arriving at incidence theta_i that the surface reflects into the
hemisphere is

    A(theta_i) = Rd + A_s(theta_i),
    A_s(theta_i) = (Rs / (pi cos theta_i)) * integral over the hemisphere of cos^n(beta) cos(theta_o) dw_o,

per channel.  A real surface reflects at most what it receives: A <= 1.  A_s
grows toward grazing incidence (the 1/cos theta_i), so it is evaluated at the
angles of incidence the region was actually lit at (the used pixels' alpha)
and a warning names the angle where the sum first exceeds 1.  A_s is computed
by quadrature on the hemisphere (theta_o, phi_o), not by the sharp-lobe
approximation 8 Rs cos(theta_i) / (n + 1), which fails for broad lobes.

Reference: Rd is measured against the white plate of the light-colour
calibration (METHOD §4: the plate's Rd = (1, 1, 1) by definition), so every Rd
(and Rs) is *relative to that plate*; the absolute reflectance is Rd times the
plate's own diffuse reflectance (about 0.95-0.99 for white PTFE, less for
plastic), which the method does not measure.
"""
from __future__ import annotations

from typing import Optional

import numpy as np

#: What the results say about the reference of Rd and Rs.
REFERENCE_NOTE = ("Rd and Rs are relative to the white plate of the light-colour calibration (its Rd = 1 by "
                  "definition, METHOD section 4); multiply by the plate's own diffuse reflectance for absolute values")


def specular_albedo(Rs, n: float, incidence_deg, samples: int = 128) -> np.ndarray:
    """A_s(theta_i) of the module docstring for each incidence angle: (len(incidence_deg), 3).

    Parameters
    ----------
    Rs : (3,) specular reflectance.
    n : float, the lobe's exponent.
    incidence_deg : (K,) angles of incidence theta_i in degrees (0 <= theta_i < 90).
    """
    rs = np.asarray(Rs, float).reshape(3)
    th_i = np.radians(np.atleast_1d(np.asarray(incidence_deg, float)))
    # the hemisphere in (theta_o, phi_o) with midpoint quadrature; finer near the mirror direction is not
    # needed for n up to a few thousand at this resolution (the lobe spans > 2 cells for n < 2000)
    t = (np.arange(samples) + 0.5) * (0.5 * np.pi / samples)
    p = (np.arange(2 * samples) + 0.5) * (2 * np.pi / (2 * samples)) - np.pi
    T, Pp = np.meshgrid(t, p, indexing="ij")
    dw = np.sin(T) * (0.5 * np.pi / samples) * (2 * np.pi / (2 * samples))
    wo = np.stack([np.sin(T) * np.cos(Pp), np.sin(T) * np.sin(Pp), np.cos(T)], -1)
    out = np.zeros((th_i.size, 3))
    for k, a in enumerate(th_i):
        wi = np.array([np.sin(a), 0.0, np.cos(a)])
        h = wi + wo
        h /= np.linalg.norm(h, axis=-1, keepdims=True)
        cb = np.clip(h[..., 2], 0.0, 1.0)
        integral = float(np.sum(np.exp(n * np.log(np.maximum(cb, 1e-300))) * wo[..., 2] * dw))
        out[k] = rs * integral / (np.pi * max(np.cos(a), 1e-6))
    return out


def energy_check(Rd, Rs, n: float, incidence_deg: np.ndarray, determined: bool = True) -> dict:
    """Rd + A_s at the lit angles of incidence: the largest sum per channel, where, and a warning if > 1.

    Returns a dict ``{"max_total_albedo": [r, g, b], "at_incidence_deg": [r, g, b],
    "lit_incidence_deg": [min, max], "warnings": [...]}``.
    """
    inc = np.asarray(incidence_deg, float)
    inc = inc[np.isfinite(inc)]
    rd = np.asarray(Rd, float).reshape(3)
    if inc.size == 0:
        return {"max_total_albedo": rd.tolist(), "at_incidence_deg": [None] * 3, "lit_incidence_deg": None,
                "warnings": []}
    grid = np.linspace(float(inc.min()), float(min(inc.max(), 89.0)), 12)
    a_s = specular_albedo(Rs, n, grid) if determined else np.zeros((grid.size, 3))
    total = rd[None, :] + a_s
    j = np.argmax(total, axis=0)
    warnings = []
    for ch, name in enumerate(("red", "green", "blue")):
        over = np.nonzero(total[:, ch] > 1.0)[0]
        if over.size:
            k = int(over[0])
            warnings.append(
                f"{name}: Rd + specular albedo = {total[k, ch]:.3f} > 1 at incidence {grid[k]:.0f} deg (Rd "
                f"{rd[ch]:.3f}, specular {a_s[k, ch]:.3f}): the surface would reflect more light than it receives; "
                "check the light's attenuation and position, the plate reference and the region (an Rd above 1 "
                "means the target is brighter than the white plate, or the light calibration is off)")
    return {"max_total_albedo": total[j, np.arange(3)].tolist(), "at_incidence_deg": grid[j].tolist(),
            "lit_incidence_deg": [float(inc.min()), float(inc.max())], "warnings": warnings}


def plausibility(Rd, Rs, n: float, incidence_deg: Optional[np.ndarray], determined: bool = True) -> dict:
    """The ``"plausibility"`` object of a material document: energy check and the reference of Rd."""
    doc = energy_check(Rd, Rs, n, incidence_deg if incidence_deg is not None else np.zeros(0), determined)
    doc["reference"] = REFERENCE_NOTE
    return doc
