"""Measure: fit the reflectance of one or many regions of a scan, optionally compensated.

One procedure for ``reflectlab fit``, the workstation's *Fit region* / *Fit all* (with or
without *compensate interreflection*) and ``reflectlab batch``:

* without compensation every region is fitted on its own by
  :func:`~reflectlab.core.method.reflectance.fit_reflectance`, with its uncertainty budget
  (METHOD §5; the budget's sources in ``docs/uncertainty.md``);
* with compensation all regions are fitted together by
  :func:`~reflectlab.core.method.compensation.fit_regions` (METHOD §8), which returns each
  region's compensated fit, its budget and the loop's record.

:func:`measure` returns a :class:`Measurement`: the fits with their budgets, in the
order given, and -- compensated -- the record the session keeps beside the
compensated fits (:class:`~reflectlab.core.model.session.CompensationRecord`, built here and
nowhere else).  :meth:`Measurement.save` writes it as ``material.json`` (one region,
not compensated) or ``materials.json`` (see :mod:`reflectlab.core.method.compensation`).

Everything is deterministic for the same scan, regions, light and settings (the
budget's bootstrap and the compensation's Monte Carlo use fixed seeds): the GUI, the
CLI and a batch run on any worker give the same numbers bit for bit.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable, List, Optional, Sequence, Union

import numpy as np

from ..method.compensation import (TIMING_KEYS, CompensationResult, CompensationSettings, RegionResult, fit_regions,
                                   region_labels, save_materials)
from ..errors import FitError
from ..model.light_model import Light
from ..progress import check, report, sub_progress
from ..method.reflectance import fit_reflectance
from ..model.fit_result import FitSettings, ReflectanceFit, save_fit
from ..model.scan import Scan
from ..method.separation import prepare_region
from ..model.session import CompensationRecord

PathLike = Union[str, os.PathLike]


@dataclass
class RegionInput:
    """One region to measure.

    Attributes
    ----------
    name : the material's name (unique within a measurement).
    mask : (H, W) bool, the region's pixels.
    settings : its FitSettings (``highlight=False`` for a matte region); None: the defaults.
    mask_file : the mask's file name, recorded in ``materials.json`` (optional).
    """

    name: str
    mask: np.ndarray
    settings: Optional[FitSettings] = None
    mask_file: Optional[str] = None


@dataclass
class MeasuredRegion:
    """One measured region: its final fit (with budget) and, compensated, what the loop did to it."""

    name: str
    fit: ReflectanceFit
    #: the fit before compensation (the same object as ``fit`` without compensation)
    initial: ReflectanceFit
    #: the compensation's RegionResult (None without compensation)
    compensation: Optional[RegionResult] = field(default=None, repr=False)

    @property
    def budget(self):
        """The uncertainty budget of the final fit (compensated: the loop's, else the fit's own)."""
        if self.compensation is not None and self.compensation.budget is not None:
            return self.compensation.budget
        return self.fit.budget

    def sigma(self, parameter: str) -> np.ndarray:
        """Combined 1-sigma of ``parameter`` ("Rd", "Rs" or "n")."""
        if self.compensation is not None:
            return self.compensation.sigma(parameter)
        return np.asarray(getattr(self.fit, f"{parameter}_sigma"), float)

    def material(self):
        """The region's :class:`~reflectlab.core.model.material.Material` (its document holds the fit)."""
        return self.compensation.material() if self.compensation is not None else self.fit.material(self.name)


@dataclass
class Measurement:
    """What :func:`measure` returns.

    Attributes
    ----------
    regions : list of MeasuredRegion, in the order given.
    compensated : bool
    result : CompensationResult, the ``materials.json`` view of the measurement (with or
        without compensation).
    record : CompensationRecord or None, the session's record of the compensation (None
        without compensation).
    """

    regions: List[MeasuredRegion]
    compensated: bool
    result: CompensationResult = field(repr=False)
    record: Optional[CompensationRecord] = field(default=None, repr=False)

    @property
    def fits(self) -> List[ReflectanceFit]:
        return [r.fit for r in self.regions]

    def status(self) -> str:
        """The compensation loop's state in words ("not compensated" without it)."""
        return self.result.status()

    def to_dict(self, timings: bool = True) -> dict:
        """The ``materials.json`` document (without the side files' names)."""
        doc = self.result.to_dict()
        if not timings:
            _drop_timings(doc)
        return doc

    def save(self, path: PathLike, *, single: Optional[bool] = None, name: Optional[str] = None,
             timings: bool = True) -> List[Path]:
        """Write the measurement; returns the files written (the document last).

        Parameters
        ----------
        path : ``material.json`` or ``materials.json``.
        single : write one region uncompensated as a ``material.json`` (and its class map);
            default: when there is one region, not compensated, fitted with its highlight.
        name : the material's name in a single ``material.json`` (None: the region's).
        timings : record the loop's wall-clock times (False: files identical between runs).
        """
        path = Path(path)
        if single is None:
            single = (len(self.regions) == 1 and not self.compensated
                      and bool(getattr(self.regions[0].fit.settings, "highlight", True)))
        if single:
            if len(self.regions) != 1 or self.compensated:
                raise FitError("a material.json holds one uncompensated region: write a materials.json")
            from ..model.fit_result import class_map_path

            save_fit(self.regions[0].fit, path, name=self.regions[0].name if name is None else name)
            return [class_map_path(path), path]
        from ..method.compensation import side_file

        save_materials(self.result, path, timings=timings)
        files = [side_file(path, f"{r.name}.classes.png") for r in self.regions]
        if self.compensated and self.result.interreflection_map is not None:
            files.append(side_file(path, "interreflection.npy"))
        return files + [path]


def _drop_timings(doc: dict) -> None:
    comp = doc.get("compensation")
    if isinstance(comp, dict):
        for k in TIMING_KEYS:
            comp.pop(k, None)


def measure(scan: Scan, regions: Sequence[RegionInput], light: Light, *, compensate: bool = False,
            compensation: Optional[CompensationSettings] = None, budget: bool = True,
            disjoint: bool = True, scan_name: str = "", region_ids: Optional[Sequence[int]] = None,
            progress: Optional[Callable] = None, cancel=None) -> Measurement:
    """Fit ``regions`` of ``scan`` under ``light``, optionally compensating interreflection.

    Parameters
    ----------
    scan : Scan
    regions : RegionInput per region (at least one; names unique).
    light : Light with attenuation (a light or calibration file's).
    compensate : fit all regions together with interreflection compensation (METHOD §8).
    compensation : CompensationSettings of the loop (default: the defaults).
    budget : measure each uncompensated fit's uncertainty budget (about 20 refits a region).
    disjoint : refuse regions that share pixels (always so with compensation: a pixel has one
        material).
    scan_name, region_ids : the session's names of the scan and regions, for the compensation
        record (default the scan id and 1, 2, ...).
    progress, cancel : see :mod:`reflectlab.core.progress`.

    Raises
    ------
    FitError
        No region, a region of another size, overlapping regions, names repeated, an empty region,
        a fit that fails (the region named, with what to do).
    """
    light.require_attenuation()
    regions = list(regions)
    if not regions:
        raise FitError("no region given: mark at least one region of uniform reflectance (--region MASK.png)")
    names = [r.name for r in regions]
    if len(set(names)) != len(names):
        raise FitError(f"region names must be unique, got {', '.join(names)}: give each region its own name")
    masks = [_checked_mask(r, scan.shape) for r in regions]
    if disjoint or compensate:
        region_labels(masks, names, scan.shape)    # refuses overlapping regions, both named
    settings = [replace(r.settings) if r.settings is not None else FitSettings() for r in regions]
    ids = [int(i) for i in region_ids] if region_ids is not None else list(range(1, len(regions) + 1))
    if len(ids) != len(regions):
        raise FitError(f"{len(ids)} region ids for {len(regions)} regions")
    if compensate:
        res = fit_regions(scan, masks, light, settings, compensate=True,
                          compensation=compensation or CompensationSettings(), names=names,
                          region_masks=[r.mask_file for r in regions], progress=progress, cancel=cancel)
        out = [MeasuredRegion(r.name, r.fit, r.initial, r) for r in res.regions]
        return Measurement(out, True, res, compensation_record(scan_name or scan.meta.scan_id, ids, res))
    fits, preps = [], []
    n = len(regions)
    for i, (r, m, st) in enumerate(zip(regions, masks, settings)):
        check(cancel)
        part = sub_progress(progress, i / n, (i + 1) / n)
        try:
            prep = prepare_region(scan, m, light.position_mm, light.require_attenuation(),
                                  progress=sub_progress(part, 0.0, 0.8), cancel=cancel)
            fit = fit_reflectance(scan, m, light, st, prepared=prep, budget=budget,
                                  progress=sub_progress(part, 0.8, 1.0), cancel=cancel)
        except FitError as exc:
            raise FitError(f"region {r.name!r}: {exc}" if n > 1 else str(exc)) from None
        fits.append(fit)
        preps.append(prep)
    report(progress, 1.0, f"fitted {n} region{'s' if n != 1 else ''}")
    regs = [RegionResult(r.name, f, f, np.zeros((p.size, 3)), None, None, p, r.mask_file)
            for r, f, p in zip(regions, fits, preps)]
    res = CompensationResult(regs, False, None, 0, True, [], [], None, None, 0.0, 0.0, 0.0, 0,
                             scan.meta.scan_id, np.asarray(light.position_mm, float))
    return Measurement([MeasuredRegion(r.name, f, f) for r, f in zip(regions, fits)], False, res)


def _checked_mask(region: RegionInput, shape) -> np.ndarray:
    m = np.asarray(region.mask)
    if m.shape != tuple(shape):
        raise FitError(f"region {region.name!r} is {m.shape[1] if m.ndim > 1 else '?'}x{m.shape[0]} pixels but the "
                       f"scan is {shape[1]}x{shape[0]}: masks must match the scan pixel for pixel")
    return m.astype(bool)      # an empty one is refused by the fit, in its words


def compensation_record(scan_name: str, region_ids: Sequence[int], result: CompensationResult) -> CompensationRecord:
    """The session's :class:`~reflectlab.core.model.session.CompensationRecord` of a compensated ``result``.

    Its summary (see core/model/session.py) keeps per region the fit before compensation, the
    modelled interreflection, the flags and the combined uncertainty with its budget, and the
    loop's "compensation" and "surroundings" blocks of ``materials.json``.
    """
    from ..io.jsonio import to_jsonable

    doc = result.to_dict()
    regions = {}
    for rid, r in zip(region_ids, result.regions):
        f = r.initial
        regions[str(rid)] = {"name": r.name,
                             "initial": {"Rd": np.asarray(f.Rd).tolist(), "Rs": np.asarray(f.Rs).tolist(),
                                         "n": float(f.n), "Rd_sigma": np.asarray(f.Rd_sigma).tolist(),
                                         "counts": dict(f.counts),
                                         "detection": bool(f.settings.interreflection_detection)},
                             "mean_relative": np.asarray(r.mean_relative).tolist(),
                             "remaining_excess_relative": np.asarray(r.remaining_excess_relative).tolist(),
                             "flags": list(r.flags),
                             "uncertainty": {k: np.asarray(r.sigma(k)).tolist() for k in ("Rd", "Rs", "n")},
                             "uncertainty_budget": (r.budget.to_dict({"Rd": r.fit.Rd, "Rs": r.fit.Rs, "n": r.fit.n})
                                                    if r.budget is not None else None)}
    summary = to_jsonable({"region_ids": [int(i) for i in region_ids], "compensation": doc["compensation"],
                           "surroundings": doc["surroundings"], "regions": regions})
    imap = None if result.interreflection_map is None else np.asarray(result.interreflection_map, np.float32)
    return CompensationRecord(scan_name, summary, imap)
