"""File ▸ Export material(s): which regions, which format, one file or one per region, where.

The dialog only collects the choice (:class:`ExportChoice`); the main window runs
:func:`reflectlab.core.pipelines.export.export_parts` in a worker, the same
procedure as ``reflectlab export``.  Each format's meaning for Rd, Rs and n and
its limits (``FORMATS``) are shown under the format list.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import List, Optional, Sequence

from PySide6.QtCore import Qt
from PySide6.QtWidgets import (QButtonGroup, QComboBox, QDialog, QDialogButtonBox, QFileDialog, QFormLayout,
                               QHBoxLayout, QLabel, QLineEdit, QListWidget, QListWidgetItem, QPushButton,
                               QRadioButton, QVBoxLayout, QWidget)

from ..core.errors import ReflectLabError
from ..core.pipelines.export import FORMATS, ExportPart, planned_outputs


@dataclass
class ExportChoice:
    """What the user asked for."""

    region_ids: List[int]
    fmt: str
    suffix: str
    combine: bool
    folder: Path
    scene_name: str


class ExportDialog(QDialog):
    """Choose regions, format, variant, one file or one per region, and the folder.

    Parameters
    ----------
    regions : sequence of (region id, label, scan name, fitted) for every material region.
    preselect : region ids ticked at start.
    folder : the folder proposed.
    have_light : whether the session has a calibrated light (VTK scene and light export need it).
    """

    def __init__(self, regions: Sequence[tuple], preselect: Sequence[int], folder, have_light: bool,
                 parent: Optional[QWidget] = None) -> None:
        super().__init__(parent)
        self.setWindowTitle("Export material(s)")
        self.setObjectName("exportDialog")
        self.have_light = have_light
        self._scans = {rid: scan for rid, _label, scan, _fitted in regions}
        lay = QVBoxLayout(self)
        lay.addWidget(QLabel("Regions (fitted material regions; several go into one file or one file each):"))
        self.region_list = QListWidget()
        self.region_list.setObjectName("exportRegions")
        for rid, label, scan, fitted in regions:
            it = QListWidgetItem(f"{label}   ({scan})" + ("" if fitted else "   — not fitted"))
            it.setData(Qt.UserRole, rid)
            it.setData(Qt.UserRole + 1, label)
            flags = Qt.ItemIsUserCheckable | (Qt.ItemIsEnabled if fitted else Qt.NoItemFlags)
            it.setFlags(flags)
            it.setCheckState(Qt.Checked if (rid in preselect and fitted) else Qt.Unchecked)
            self.region_list.addItem(it)
        self.region_list.setMaximumHeight(150)
        lay.addWidget(self.region_list)

        form = QFormLayout()
        self.format_combo = QComboBox()
        self.format_combo.setObjectName("exportFormat")
        for f in FORMATS.values():
            self.format_combo.addItem(f.title, f.name)
        self.suffix_combo = QComboBox()
        self.suffix_combo.setObjectName("exportSuffix")
        row = QHBoxLayout()
        row.addWidget(self.format_combo, 1)
        row.addWidget(self.suffix_combo)
        form.addRow("Format", row)
        self.combine_radio = QRadioButton("one file for all (named after the scan)")
        self.separate_radio = QRadioButton("one file per region (named after the region)")
        self.combine_radio.setChecked(True)
        group = QButtonGroup(self)
        group.addButton(self.combine_radio)
        group.addButton(self.separate_radio)
        crow = QVBoxLayout()
        crow.addWidget(self.combine_radio)
        crow.addWidget(self.separate_radio)
        form.addRow("Files", crow)
        self.folder_edit = QLineEdit(str(folder))
        self.folder_edit.setObjectName("exportFolder")
        browse = QPushButton("Browse…")
        browse.clicked.connect(self._browse)
        frow = QHBoxLayout()
        frow.addWidget(self.folder_edit, 1)
        frow.addWidget(browse)
        form.addRow("Folder", frow)
        lay.addLayout(form)

        self.info_label = QLabel("")
        self.info_label.setObjectName("exportFormatInfo")
        self.info_label.setWordWrap(True)
        self.info_label.setTextFormat(Qt.RichText)
        self.info_label.setMinimumWidth(520)
        lay.addWidget(self.info_label)
        self.files_label = QLabel("")
        self.files_label.setObjectName("exportFiles")
        self.files_label.setWordWrap(True)
        lay.addWidget(self.files_label)
        self.buttons = QDialogButtonBox(QDialogButtonBox.Ok | QDialogButtonBox.Cancel)
        self.buttons.button(QDialogButtonBox.Ok).setText("Export")
        self.buttons.accepted.connect(self.accept)
        self.buttons.rejected.connect(self.reject)
        lay.addWidget(self.buttons)

        self.format_combo.currentIndexChanged.connect(self._on_format)
        self.suffix_combo.currentIndexChanged.connect(self._update)
        self.combine_radio.toggled.connect(self._update)
        self.folder_edit.textChanged.connect(self._update)
        self.region_list.itemChanged.connect(self._update)
        self._on_format()

    # -- state ----------------------------------------------------------------
    def fmt(self) -> str:
        return str(self.format_combo.currentData())

    def set_format(self, name: str, suffix: Optional[str] = None) -> None:
        self.format_combo.setCurrentIndex(self.format_combo.findData(name))
        if suffix is not None:
            self.suffix_combo.setCurrentIndex(max(0, self.suffix_combo.findText(suffix)))

    def checked_ids(self) -> List[int]:
        return [self.region_list.item(i).data(Qt.UserRole) for i in range(self.region_list.count())
                if self.region_list.item(i).checkState() == Qt.Checked]

    def scene_name(self) -> str:
        scans = sorted({self._scans[rid] for rid in self.checked_ids()})
        return scans[0] if len(scans) == 1 else "session"

    def choice(self) -> ExportChoice:
        f = FORMATS[self.fmt()]
        return ExportChoice(self.checked_ids(), f.name, self.suffix_combo.currentText() if not f.folder else "",
                            self.combine_radio.isChecked() and f.combines, Path(self.folder_edit.text().strip()),
                            self.scene_name())

    # -- view -----------------------------------------------------------------
    def _browse(self) -> None:
        folder = QFileDialog.getExistingDirectory(self, "Export into folder", self.folder_edit.text())
        if folder:
            self.folder_edit.setText(folder)

    def _on_format(self) -> None:
        f = FORMATS[self.fmt()]
        self.suffix_combo.blockSignals(True)
        self.suffix_combo.clear()
        if not f.folder:
            self.suffix_combo.addItems(list(f.suffixes))
        self.suffix_combo.setVisible(not f.folder)
        self.suffix_combo.blockSignals(False)
        self.combine_radio.setEnabled(f.combines and f.name != "light")
        self.separate_radio.setEnabled(f.combines and f.name != "light")
        mesh = {"no": "materials only (no geometry)", "optional": "materials and each region's measured surface",
                "required": "each region's measured surface in its material"}[f.mesh]
        need = "" if not f.needs_light else (
            "<br><b>Needs the calibrated light</b>" + ("" if self.have_light else
                                                       " — <span style='color:#b00020'>not calibrated yet</span>"))
        self.info_label.setText(f"<b>{f.title}</b>: {mesh}.<br>{f.meaning}<br><i>Limits:</i> {f.limits}{need}")
        # the dialog grows with the text (a longer description must not be cut)
        self.info_label.setMinimumHeight(self.info_label.heightForWidth(max(self.info_label.width(), 520)))
        self.layout().activate()
        if self.height() < self.sizeHint().height():
            self.resize(self.width(), self.sizeHint().height())
        self._update()

    def _update(self) -> None:
        c = self.choice()
        ok = bool(c.region_ids) or c.fmt == "light"
        text = ""
        try:
            parts = [ExportPart(self._label(rid), None) for rid in c.region_ids]  # names only
            paths = planned_outputs(c.fmt, c.folder, parts, c.combine, c.scene_name, c.suffix or None)
            text = "writes: " + ", ".join(p.name for p in paths) if ok else "tick at least one fitted region"
        except ReflectLabError as exc:
            text, ok = str(exc), False
        if FORMATS[c.fmt].needs_light and not self.have_light:
            ok = False
        if not str(c.folder):
            ok, text = False, "choose a folder"
        self.files_label.setText(text)
        self.buttons.button(QDialogButtonBox.Ok).setEnabled(ok)

    def _label(self, rid: int) -> str:
        for i in range(self.region_list.count()):
            it = self.region_list.item(i)
            if it.data(Qt.UserRole) == rid:
                return str(it.data(Qt.UserRole + 1))
        return str(rid)
