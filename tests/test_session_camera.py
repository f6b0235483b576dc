"""The session's camera calibration: the one writer of it, and the object scans it linearises (issue 16)."""
from __future__ import annotations

import numpy as np

from reflectlab.core.model.session import Session

def _gamma_camera():
    """A camera calibration of a plain 2.2 gamma with a 10 % red gain, 8-bit."""
    from reflectlab.core.model.camera import CameraCalibration

    codes = np.linspace(0.0, 255.0, 33)
    return CameraCalibration(max_code=255, inverse_code=codes, inverse_signal=(codes / 255.0) ** 2.2,
                             dark_signal=np.zeros(3), color_matrix=np.diag([1.1, 1.0, 1.0]),
                             white_balance=np.array([1 / 1.1, 1.0, 1.0]), crosstalk=np.eye(3),
                             valid_code_range=(0.0, 255.0))


def test_a_loaded_camera_calibration_linearises_the_object_scans(small_scan, tmp_path):
    # issue 16: every later scan is linearised through the calibration's camera -- object scans
    # only (cylinders, plates and charts are the calibration's own inputs), a scan's own kept
    from dataclasses import replace

    camera = _gamma_camera()
    s = Session()
    before = s.add_scan(replace(small_scan, meta=replace(small_scan.meta)), "object", "obj")
    plate = s.add_scan(replace(small_scan, meta=replace(small_scan.meta)), "plate", "plate_at_500mm")
    raw = s.scans[before].scan.intensity()
    events = []
    s.scans_changed.connect(lambda: events.append(1))
    notes = s.set_camera(camera)
    assert len(notes) == 1 and "linearised through the camera calibration" in notes[0] and events
    got = s.scans[before].scan
    assert got.meta.camera_calibration == camera.to_dict()
    assert np.allclose(got.intensity(), camera.linear_intensity(small_scan.image, 255) / small_scan.meta.exposure)
    assert not np.allclose(got.intensity(), raw)
    assert s.scans[plate].scan.meta.camera_calibration is None          # the calibration's input, as taken
    later = s.add_scan(replace(small_scan, meta=replace(small_scan.meta)), "object", "obj")
    assert s.scans[later].scan.meta.camera_calibration == camera.to_dict()
    # a saved session keeps what its numbers rest on
    back = Session.load(s.save(tmp_path / "s.rlsession"))
    assert back.scans[before].scan.meta.camera_calibration == camera.to_dict()
    assert np.allclose(back.scans[before].scan.intensity(), got.intensity())
    s.set_camera(None)
    assert s.scans[before].scan.meta.camera_calibration == camera.to_dict()   # kept: the scan was measured so
    assert s.scans[s.add_scan(small_scan, "object", "obj")].scan.meta.camera_calibration is None
