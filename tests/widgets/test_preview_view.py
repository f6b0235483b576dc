"""PreviewView: difference map, error figures, synchronised zoom and pan (real window)."""
from __future__ import annotations

import numpy as np
import pytest
from PySide6.QtCore import QPoint, QPointF, Qt
from PySide6.QtGui import QWheelEvent
from PySide6.QtWidgets import QApplication

from reflectlab.widgets.preview_view import PreviewView, format_metrics
from widgets_testutil import save_png


@pytest.fixture
def preview(qtbot, scan_data):
    p = PreviewView()
    p.resize(900, 360)
    qtbot.addWidget(p)
    p.show()
    qtbot.waitExposed(p)
    return p


def _render_of(photo):
    r = photo.astype(np.int16).copy()
    r[30:60, 40:80] += 40          # render brighter here
    r[80:100, 90:110] -= 30        # darker here (on the red cylinder, so nothing clips at 0)
    return np.clip(r, 0, 255).astype(np.uint8)


def test_difference_and_error_figures(preview, scan_data, screenshot_dir):
    photo = scan_data["scan"].image
    render = _render_of(photo)
    preview.set_photo(photo)
    preview.set_render(render)
    d = preview.difference()
    diff = render.astype(float) - photo.astype(float)
    assert d == pytest.approx(diff.mean(axis=2))
    f = preview.error_figures()
    assert f["pixels"] == 160 * 120
    assert f["rmse_codes"] == pytest.approx(np.sqrt(np.mean(diff ** 2)))
    assert f["max_codes"] == pytest.approx(np.abs(diff).max())
    preview.set_metrics({"rmse_linear": 0.0123, "max_linear": 0.25})
    text = preview.metrics_text()
    assert "RMSE 0.0123 linear intensity" in text and "max 0.25 linear intensity" in text
    assert f"RMSE {f['rmse_codes']:.2f} codes" in text
    # the difference pane shows red where the render is brighter, blue where darker, black where equal
    img = preview.diff_view.grab_image()
    p = preview.diff_view.image_to_widget(60, 45)
    q = preview.diff_view.image_to_widget(100, 90)
    e = preview.diff_view.image_to_widget(20, 110)
    assert img[p.y(), p.x(), 0] > 200 and img[p.y(), p.x(), 2] < 100
    assert img[q.y(), q.x(), 2] > 150 and img[q.y(), q.x(), 0] < 100   # -30 codes at a +-40 scale
    assert img[e.y(), e.x()].max() < 10
    save_png(screenshot_dir / "preview_view.png", _grab(preview))


def _grab(widget):
    from PySide6.QtGui import QImage
    im = widget.grab().toImage().convertToFormat(QImage.Format.Format_RGB888)
    h, w, bpl = im.height(), im.width(), im.bytesPerLine()
    return np.frombuffer(im.constBits(), np.uint8, count=bpl * h).reshape(h, bpl)[:, :3 * w].reshape(h, w, 3).copy()


def test_progressive_render_and_mask(preview, scan_data):
    photo = scan_data["scan"].image
    render = _render_of(photo)
    preview.set_photo(photo)
    rendered = np.zeros((120, 160), bool)
    rendered[:40] = True
    preview.set_render(render, rendered=rendered, fraction=0.33)
    assert preview.error_figures()["pixels"] == 40 * 160
    assert preview._titles[1].text() == "render (33 %)"
    preview.set_render(render)
    assert preview._titles[1].text() == "render"
    mask = np.zeros((120, 160), bool)
    mask[0:20, 0:20] = True                      # no difference there
    preview.set_mask(mask)
    assert preview.error_figures() == {"rmse_codes": 0.0, "max_codes": 0.0, "pixels": 400}
    preview.set_mask(np.zeros((120, 160), bool))
    assert "no pixels to compare" in preview.metrics_text()


def test_zoom_and_pan_are_synchronised(qtbot, preview, scan_data):
    photo = scan_data["scan"].image
    preview.set_photo(photo)
    preview.set_render(_render_of(photo))
    src = preview.render_view
    pos = src.image_to_widget(50, 40)
    ev = QWheelEvent(QPointF(pos), QPointF(src.canvas.mapToGlobal(pos)), QPoint(0, 0), QPoint(0, 240),
                     Qt.MouseButton.NoButton, Qt.KeyboardModifier.NoModifier, Qt.ScrollPhase.NoScrollPhase, False)
    QApplication.sendEvent(src.canvas, ev)
    qtbot.mousePress(src.canvas, Qt.MouseButton.MiddleButton, pos=QPoint(100, 100))
    qtbot.mouseMove(src.canvas, QPoint(130, 110))
    qtbot.mouseRelease(src.canvas, Qt.MouseButton.MiddleButton, pos=QPoint(130, 110))
    z = src.zoom()
    for view in preview.views():
        assert view.zoom() == pytest.approx(z)
        assert view.image_to_widget(70, 70) == src.image_to_widget(70, 70)


def test_format_metrics_units():
    assert format_metrics({"rmse": 2.5, "max": 9.0, "units": "codes"}) == "RMSE 2.5 codes, max 9 codes"
    assert format_metrics({"rmse_codes": 1.25, "pixels": 12}) == "RMSE 1.25 codes, pixels: 12"
