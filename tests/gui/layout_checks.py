"""Geometry checks for the GUI tests: text that does not fit its widget, legends over the data.

``clipped_texts(root)`` lists every visible label, button, check box, group-box title, tab, combo box,
tool bar, table or tree cell and plot text (title, axis labels, legend, colour bar) under ``root`` whose
text needs more room than the widget (the cell's column) has.  A widget that elides on purpose (its full text in the tooltip) carries the
dynamic property ``elides`` and is skipped.  ``overlapping_legends(root)`` lists plot legends drawn
over their plot's data area.  ``sideways_scrolled(root)`` lists panels whose content is wider than their
viewport (a tree's second column, a form, out of sight to the side).
"""
from __future__ import annotations

from typing import List

from PySide6.QtCore import Qt
from PySide6.QtWidgets import (QAbstractButton, QCheckBox, QComboBox, QGroupBox, QLabel, QPushButton, QRadioButton,
                               QStyle, QStyleOptionButton, QTableWidget, QTabBar, QToolBar, QTreeWidget, QWidget)

SLACK_PX = 2


def _visible(w: QWidget) -> bool:
    return w.isVisible() and w.width() > 0 and w.height() > 0


def _name(w: QWidget) -> str:
    return f"{type(w).__name__}({w.objectName() or '-'})"


def _label_problem(lab: QLabel):
    text = lab.text()
    if not text or lab.property("elides") or lab.pixmap() is not None and not lab.pixmap().isNull():
        return None
    rect = lab.contentsRect()
    if lab.wordWrap():
        need = lab.heightForWidth(rect.width())
        if need > rect.height() + SLACK_PX:
            return f"{_name(lab)} {text[:60]!r}: needs {need} px height, has {rect.height()}"
        return None
    if lab.textFormat() == 1 or ("<" in text and ">" in text):   # rich text: its laid-out width
        need = lab.sizeHint().width() - (lab.width() - rect.width())
    else:
        need = max(lab.fontMetrics().horizontalAdvance(line) for line in text.splitlines() or [""])
    need += 2 * lab.margin() + lab.indent() if lab.indent() > 0 else 2 * lab.margin()
    if need > rect.width() + SLACK_PX:
        return f"{_name(lab)} {text[:60]!r}: needs {need} px, has {rect.width()}"
    return None


def _button_problem(b: QAbstractButton):
    text = b.text()
    if not text or b.property("elides"):
        return None
    fm = b.fontMetrics()
    need = fm.horizontalAdvance(text.replace("&", ""))
    if isinstance(b, (QCheckBox, QRadioButton)):
        opt = QStyleOptionButton()
        b.initStyleOption(opt) if hasattr(b, "initStyleOption") else None
        metric = QStyle.PM_IndicatorWidth if isinstance(b, QCheckBox) else QStyle.PM_ExclusiveIndicatorWidth
        need += b.style().pixelMetric(metric) + b.style().pixelMetric(QStyle.PM_CheckBoxLabelSpacing)
    elif isinstance(b, QPushButton):
        need += 8
        if not b.icon().isNull():
            need += b.iconSize().width() + 4
    else:
        return None
    if need > b.width() + SLACK_PX:
        return f"{_name(b)} {text!r}: needs {need} px, has {b.width()}"
    return None


def _combo_problem(c: QComboBox):
    text = c.currentText()
    if not text or c.property("elides"):
        return None
    need = c.fontMetrics().horizontalAdvance(text) + 28   # frame and arrow
    if need > c.width() + SLACK_PX:
        return f"{_name(c)} {text!r}: needs {need} px, has {c.width()}"
    return None


def _tabs_problems(t: QTabBar):
    """A tab whose text (plus a minimal padding) is wider than the tab is shown elided; a tab outside the bar
    is behind its scroll arrows."""
    out = []
    for i in range(t.count()):
        need = t.fontMetrics().horizontalAdvance(t.tabText(i).replace("&", "")) + 4
        if t.isTabVisible(i) and need > t.tabRect(i).width() + SLACK_PX:
            out.append(f"tab {t.tabText(i)!r}: needs {need} px, has {t.tabRect(i).width()}")
        elif t.isTabVisible(i) and not t.rect().adjusted(-SLACK_PX, 0, SLACK_PX, 0).contains(t.tabRect(i)):
            out.append(f"tab {t.tabText(i)!r} is scrolled out of sight (the tab bar is narrower than its tabs)")
    return out


def _plot_problems(plot) -> List[str]:
    """pyqtgraph PlotWidget: title, axis labels and legend entries inside the plot's rectangle."""
    out = []
    item = plot.getPlotItem()
    scene_rect = plot.sceneRect() if plot.sceneRect().width() else plot.scene().sceneRect()
    full = plot.mapToScene(plot.viewport().rect()).boundingRect()
    del scene_rect
    title = item.titleLabel
    if title.isVisible() and title.text:
        r = title.item.sceneBoundingRect()
        if r.width() > full.width() + SLACK_PX or r.left() < full.left() - SLACK_PX or r.right() > full.right() + SLACK_PX:
            out.append(f"plot {plot.objectName() or type(plot).__name__} title {title.text[:50]!r} is cut "
                       f"({r.width():.0f} px of text in {full.width():.0f})")
    for side in ("left", "bottom"):
        axis = item.getAxis(side)
        if not axis.isVisible() or not axis.label.isVisible():
            continue
        text = axis.label.toPlainText()
        r = axis.label.sceneBoundingRect()
        length = axis.sceneBoundingRect().height() if side == "left" else axis.sceneBoundingRect().width()
        extent = r.height() if side == "left" else r.width()
        if text and extent > length + SLACK_PX:
            out.append(f"plot {type(plot).__name__} {side} axis label {text!r} is longer than the axis "
                       f"({extent:.0f} > {length:.0f} px)")
    legend = item.legend
    if legend is not None and legend.isVisible() and legend.items:
        r = legend.sceneBoundingRect()
        if not full.adjusted(-SLACK_PX, -SLACK_PX, SLACK_PX, SLACK_PX).contains(r):
            out.append(f"plot {type(plot).__name__} legend is cut by the plot's edge")
    return out


def _view_problems(t) -> List[str]:
    """Columns of a table or tree narrower than the widest cell Qt's delegate would draw (indentation included)."""
    out = []
    model = t.model()
    for c in range(model.columnCount()):
        if t.isColumnHidden(c):
            continue
        need = t.sizeHintForColumn(c)
        if need > t.columnWidth(c) + SLACK_PX:
            out.append(f"{_name(t)} column {c} ({model.headerData(c, Qt.Horizontal)!r}): its widest cell needs "
                       f"{need} px, has {t.columnWidth(c)}")
    return out


def clipped_texts(root: QWidget) -> List[str]:
    """Every piece of text under ``root`` that does not fit (see the module docstring)."""
    import pyqtgraph as pg

    problems: List[str] = []
    for w in [root] + root.findChildren(QWidget):
        if not _visible(w):
            continue
        p = None
        if isinstance(w, QLabel):
            p = _label_problem(w)
        elif isinstance(w, QAbstractButton):
            p = _button_problem(w)
        elif isinstance(w, QComboBox):
            p = _combo_problem(w)
        elif isinstance(w, QGroupBox) and w.title():
            need = w.fontMetrics().horizontalAdvance(w.title()) + 16
            if need > w.width() + SLACK_PX:
                p = f"{_name(w)} title {w.title()!r}: needs {need} px, has {w.width()}"
        elif isinstance(w, QTabBar):
            problems += _tabs_problems(w)
        elif isinstance(w, QToolBar):
            ext = [c for c in w.findChildren(QAbstractButton) if c.objectName() == "qt_toolbar_ext_button"]
            if any(c.isVisible() for c in ext):
                p = f"{_name(w)} overflows: some of its actions are hidden behind the extension button"
        elif isinstance(w, pg.PlotWidget):
            problems += _plot_problems(w)
        elif isinstance(w, (QTableWidget, QTreeWidget)):
            problems += _view_problems(w)
        if hasattr(w, "layout_problems") and callable(w.layout_problems):
            problems += list(w.layout_problems())
        if p:
            problems.append(p)
    return problems


def overlapping_legends(root: QWidget) -> List[str]:
    """Plot legends that sit over their plot's data area (they belong beside it)."""
    import pyqtgraph as pg

    out = []
    for plot in root.findChildren(pg.PlotWidget):
        if not _visible(plot):
            continue
        item = plot.getPlotItem()
        legend = item.legend
        if legend is None or not legend.isVisible() or not legend.items:
            continue
        if legend.sceneBoundingRect().intersects(item.getViewBox().sceneBoundingRect()):
            out.append(f"{type(plot).__name__} {item.titleLabel.text[:40]!r}")
    return out


def sideways_scrolled(root: QWidget) -> List[str]:
    """Visible panels under ``root`` (scroll areas, trees, tables, lists, text views) whose content is wider than
    their viewport, so that part of it is off to the side: their horizontal scroll bar has a range.  Views that
    pan on purpose (an image zoomed in) carry the dynamic property ``pans`` and are skipped."""
    from PySide6.QtWidgets import QAbstractScrollArea

    out = []
    for w in [root] + root.findChildren(QAbstractScrollArea):
        if not isinstance(w, QAbstractScrollArea) or not _visible(w) or w.property("pans"):
            continue
        bar = w.horizontalScrollBar()
        if bar is not None and bar.maximum() > bar.minimum() + SLACK_PX:
            out.append(f"{_name(w)} scrolls sideways: {bar.maximum() - bar.minimum()} px of its content are off "
                       f"to the side of its {w.viewport().width()} px")
    return out
