"""The virtual lab's plate placed in mm from the lamp (lab-control ``plate-at D``)."""
from __future__ import annotations

import numpy as np
import pytest

from reflectlab.core.digitizer.sim.placements import (load_placement, plate_centre_mm, plate_distance_of,
                                                      plate_distances_mm, plate_lamp_distance_mm, plate_placement)
from reflectlab.core.errors import FormatError

LAMP = np.array([-131.8, -41.4, -112.8])


def test_the_plate_centre_is_the_asked_distance_from_the_lamp_on_the_optical_axis():
    scene = load_placement(plate_placement(432.5), {"digitizer": {"width_px": 32, "height_px": 24}})
    plate = scene.document["objects"][0]
    c = np.asarray(plate["center_mm"])
    assert np.linalg.norm(c - LAMP) == pytest.approx(432.5, abs=1e-6)
    assert c[0] == pytest.approx(0.0) and c[1] == pytest.approx(0.0)   # on the axis E -> look-at
    assert scene.digitizer.width_px == 32 and plate["normal"] == load_placement("plate_3").document["objects"][0][
        "normal"]
    lamp, eye = plate_distances_mm("plate_at_432.5mm")
    assert lamp == pytest.approx(432.5) and eye == pytest.approx(np.linalg.norm(c - [0, 0, 20]))
    assert plate_lamp_distance_mm(eye) == pytest.approx(432.5)
    # the shipped plates, in the same units
    assert [round(plate_distances_mm(f"plate_{k}")[0]) for k in range(1, 6)] == [250, 410, 570, 730, 890]
    assert plate_distance_of("plate_3") is None and plate_distance_of("plate_at_510mm") == 510.0


def test_an_impossible_distance_says_why():
    with pytest.raises(FormatError, match="138 mm from the digitizer's optical axis"):
        plate_centre_mm(100.0)
    with pytest.raises(FormatError, match="positive"):
        plate_placement(-5)


def test_lab_control_places_the_plate_in_mm():
    from reflectlab.core.digitizer.sim import DigitizerSimulator, TcpTransport, VirtualLab

    seen = []
    lab = VirtualLab(scan_source=lambda scene: seen.append(scene) or None, background=False)
    sim = DigitizerSimulator(TcpTransport("127.0.0.1", 0), lab)
    reply = sim.control("plate-at 510")
    assert reply == "ok placed plate_at_510mm (510 mm from the lamp, 624 mm from the digitizer)"
    assert lab.scene == "plate_at_510mm"
    assert sim.control("plate-at far").startswith("error usage: plate-at D")
    assert "at least that far" in sim.control("plate-at 90")


def test_a_plate_at_placement_renders_through_the_scene_catalog():
    """The scan sources that read scene files resolve plate_at_<D>mm through the lab's catalog."""
    from reflectlab.core.digitizer.sim import VirtualLab, scan_source_for

    lab = VirtualLab(scan_source=scan_source_for(32, 24, bounces=1, samples=4), background=False)
    lab.place("plate_at_400mm")
    job = lab.job()
    assert job.error is None and job.result is not None
    assert job.result.scan.shape == (24, 32) and np.isfinite(job.result.scan.points_mm).any()
