"""The workflow dialog: data -> calibrate -> correct -> rasters -> classify -> assess.

Each step runs a lidarcal Processing algorithm as a ``QgsProcessingAlgRunnerTask`` on QGIS's
task manager, so the interface stays responsive; results (layers) are loaded into the project
with the algorithms' styles when the task ends. The calibration step shows the estimated
biases with their sigmas (angles in arc-seconds) and the quality plots.
"""
import os
import time

from qgis.PyQt.QtCore import Qt, pyqtSignal
from qgis.PyQt.QtGui import QIcon, QPixmap
from qgis.PyQt.QtWidgets import (QCheckBox, QComboBox, QDialog, QDoubleSpinBox, QFileDialog, QFormLayout,
                                 QHBoxLayout, QLabel, QLineEdit, QListWidget,
                                 QPlainTextEdit, QProgressBar, QPushButton, QSplitter, QSpinBox, QStackedWidget,
                                 QTableWidget, QTableWidgetItem, QTextBrowser, QVBoxLayout, QWidget)
from qgis.core import (QgsApplication, QgsProcessingAlgRunnerTask, QgsProcessingContext,
                       QgsProcessingFeedback, QgsProject)

from . import calibration_view
from .widgets import PathRow, legend_html, preview

HERE = os.path.dirname(os.path.abspath(__file__))
STEPS = ("1  Data", "2  Calibrate", "3  Correct", "4  Rasters", "5  Classify", "6  Assess")


class WorkflowDialog(QDialog):
    """Guided calibration workflow. ``state`` holds the paths produced so far."""

    step_finished = pyqtSignal(str, bool)  # algorithm id, success

    def __init__(self, iface=None, parent=None):
        super().__init__(parent)
        self.iface = iface
        self.setWindowTitle("LiDAR calibration workflow (lidarcal)")
        self.setWindowIcon(QIcon(os.path.join(HERE, "icons", "lidarcal.svg")))
        self.resize(980, 640)
        self.state = {}
        self.results = {}
        self._running = {}  # alg id -> (task, context, feedback)
        self.steps = QListWidget(self)
        self.steps.addItems(STEPS)
        self.steps.setMaximumWidth(150)
        self.pages = QStackedWidget(self)
        for build in (self._page_data, self._page_calibrate, self._page_correct, self._page_rasters,
                      self._page_classify, self._page_assess):
            self.pages.addWidget(build())
        self.steps.currentRowChanged.connect(self.pages.setCurrentIndex)
        self.progress = QProgressBar(self)
        self.log = QPlainTextEdit(self)
        self.log.setReadOnly(True)
        self.log.setMaximumHeight(110)
        self.cancel_btn = QPushButton("Cancel", self)
        self.cancel_btn.setEnabled(False)
        self.cancel_btn.clicked.connect(self.cancel_running)
        self.back = QPushButton("◀ Back", self)
        self.next = QPushButton("Next ▶", self)
        self.back.clicked.connect(lambda: self.go(self.steps.currentRow() - 1))
        self.next.clicked.connect(lambda: self.go(self.steps.currentRow() + 1))
        top = QHBoxLayout()
        top.addWidget(self.steps)
        top.addWidget(self.pages, 1)
        nav = QHBoxLayout()
        nav.addWidget(self.progress, 1)
        nav.addWidget(self.cancel_btn)
        nav.addWidget(self.back)
        nav.addWidget(self.next)
        lay = QVBoxLayout(self)
        lay.addLayout(top, 1)
        lay.addWidget(self.log)
        lay.addLayout(nav)
        self.go(0)

    # -- navigation ----------------------------------------------------------------------------
    def go(self, index):
        index = max(0, min(index, len(STEPS) - 1))
        self.steps.setCurrentRow(index)
        self.back.setEnabled(index > 0)
        self.next.setEnabled(index < len(STEPS) - 1)

    def say(self, text):
        self.log.appendPlainText(text)

    @staticmethod
    def _page(title, intro):
        page = QWidget()
        lay = QVBoxLayout(page)
        head = QLabel("<h2>%s</h2><p>%s</p>" % (title, intro))
        head.setWordWrap(True)
        lay.addWidget(head)
        return page, lay

    # -- pages ---------------------------------------------------------------------------------
    def _page_data(self):
        page, lay = self._page("Data", "Choose the overlapping strips, the trajectory (SBET or text) and, "
                                       "optionally, ground control. No data at hand? Simulate a demo mission.")
        self.strip_list = QListWidget()
        add = QPushButton("Add LAS/LAZ strips…")
        add.clicked.connect(self._add_strips)
        clear = QPushButton("Clear")
        clear.clicked.connect(self.strip_list.clear)
        self.traj = PathRow("Trajectory", "Trajectories (*.out *.sbet *.txt *.csv *.pos)")
        self.control = PathRow("Control points", "Control (*.csv *.txt)")
        self.out_dir = PathRow("Output folder", mode="folder")
        self.sim_preset = QComboBox()
        self.sim_preset.addItems(["small", "bcit"])
        sim = QPushButton("Simulate demo mission")
        sim.clicked.connect(self.run_simulate)
        form = QFormLayout()
        row = QHBoxLayout()
        row.addWidget(add)
        row.addWidget(clear)
        form.addRow("Strips", self.strip_list)
        form.addRow("", row)
        form.addRow("Trajectory", self.traj)
        form.addRow("Control (optional)", self.control)
        form.addRow("Output folder", self.out_dir)
        srow = QHBoxLayout()
        srow.addWidget(self.sim_preset)
        srow.addWidget(sim)
        form.addRow("Demo data", srow)
        # the packages QGIS does not ship (laspy, lazrs): status and the one-click installer
        self.deps_status = QLabel()
        self.install_btn = QPushButton("Install missing packages")
        self.install_btn.setToolTip("Installs the pinned laspy and lazrs (and, where it has wheels, the "
                                    "optional pythoncdt) with the Python that QGIS runs into this QGIS profile "
                                    "(pip --no-deps --target); numpy, scipy, GDAL and pyproj are never touched")
        self.install_btn.clicked.connect(self.run_install)
        drow = QHBoxLayout()
        drow.addWidget(self.deps_status, 1)
        drow.addWidget(self.install_btn)
        form.addRow("Packages", drow)
        self.refresh_deps()
        lay.addLayout(form)
        lay.addStretch(1)
        return page

    def _page_calibrate(self):
        page, lay = self._page("Calibrate", "Estimate the lever-arm, boresight, range and mirror-angle biases "
                                            "from the strip overlaps (Habib et al. 2011, point-to-patch). "
                                            "Unknowns the flight configuration cannot determine are held fixed.")
        self.use_control = QCheckBox("Use control points")
        self.use_control.setChecked(True)
        self.iterations = QSpinBox()
        self.iterations.setRange(1, 50)
        self.iterations.setValue(8)
        self.max_points = QSpinBox()
        self.max_points.setRange(0, 10_000_000)
        self.max_points.setSingleStep(10000)
        self.max_points.setSpecialValueText("default")
        run = QPushButton("Run calibration")
        run.clicked.connect(self.run_calibrate)
        self.pairs = QLineEdit("auto")
        self.pairs.setToolTip("strip pairs: 'auto' or e.g. 1-2,3-4 (also used by the quality report)")
        row = QHBoxLayout()
        row.addWidget(self.use_control)
        row.addSpacing(12)
        row.addWidget(QLabel("strip pairs"))
        row.addWidget(self.pairs, 1)
        lay.addLayout(row)
        row = QHBoxLayout()
        row.addWidget(QLabel("iterations"))
        row.addWidget(self.iterations)
        row.addSpacing(12)
        row.addWidget(QLabel("points per pair"))
        row.addWidget(self.max_points)
        row.addStretch(1)
        row.addWidget(run)
        lay.addLayout(row)
        split = QSplitter(Qt.Horizontal)
        self.calib_table = QTableWidget(0, 5)
        self.calib_table.setHorizontalHeaderLabels(["Parameter", "Value", "σ", "Unit", "Status"])
        self.calib_table.verticalHeader().setVisible(False)
        self.calib_table.setMinimumWidth(470)
        self.calib_plot = QLabel("quality plots appear here after the run")
        self.calib_plot.setAlignment(Qt.AlignCenter)
        self.calib_plot.setMinimumWidth(300)
        split.addWidget(self.calib_table)
        split.addWidget(self.calib_plot)
        split.setStretchFactor(0, 3)
        split.setStretchFactor(1, 2)
        lay.addWidget(split, 1)
        self.calib_summary = QLabel("")
        self.calib_summary.setWordWrap(True)
        lay.addWidget(self.calib_summary)
        return page

    def _page_correct(self):
        page, lay = self._page("Correct", "Apply the calibration to every strip (Habib Eq. 13) and normalise the "
                                          "intensity for range and incidence angle (Habib Eq. 35-36).")
        self.range_exp = QDoubleSpinBox()
        self.range_exp.setRange(0.0, 4.0)
        self.range_exp.setValue(2.0)
        apply_btn = QPushButton("Apply calibration")
        apply_btn.clicked.connect(self.run_apply)
        inten_btn = QPushButton("Correct intensity")
        inten_btn.clicked.connect(self.run_intensity)
        qual_btn = QPushButton("Strip quality: raw vs calibrated")
        qual_btn.clicked.connect(self.run_quality)
        form = QFormLayout()
        form.addRow("Range exponent", self.range_exp)
        lay.addLayout(form)
        row = QHBoxLayout()
        row.addWidget(apply_btn)
        row.addWidget(inten_btn)
        row.addWidget(qual_btn)
        row.addStretch(1)
        lay.addLayout(row)
        self.correct_list = QListWidget()
        lay.addWidget(self.correct_list, 1)
        self.quality_table = QTableWidget(0, 3)
        self.quality_table.setHorizontalHeaderLabels(["Strips", "pair RMS (m)", "check-point RMSE Z (m)"])
        self.quality_table.setMaximumHeight(110)
        lay.addWidget(self.quality_table)
        return page

    def _page_rasters(self):
        page, lay = self._page("Rasters", "Grid the corrected strips into a DSM (colour ramp) and an intensity "
                                          "image (greyscale); both are added to the project.")
        self.cell = QDoubleSpinBox()
        self.cell.setRange(0.05, 100.0)
        self.cell.setValue(1.0)
        self.cell.setSuffix(" m")
        form = QFormLayout()
        form.addRow("Cell size", self.cell)
        lay.addLayout(form)
        row = QHBoxLayout()
        for text, kind in (("Make DSM", "dsm"), ("Make intensity raster", "intensity")):
            b = QPushButton(text)
            b.clicked.connect(lambda _=False, k=kind: self.run_raster(k))
            row.addWidget(b)
        row.addStretch(1)
        lay.addLayout(row)
        self.raster_previews = QHBoxLayout()
        self.raster_labels = {}
        for kind in ("dsm", "intensity"):
            lab = QLabel("%s preview" % kind.upper())
            lab.setAlignment(Qt.AlignCenter)
            lab.setMinimumSize(300, 240)
            self.raster_labels[kind] = lab
            self.raster_previews.addWidget(lab)
        lay.addLayout(self.raster_previews, 1)
        self.raster_info = QLabel("")
        self.raster_info.setWordWrap(True)
        lay.addWidget(self.raster_info)
        return page

    def _page_classify(self):
        page, lay = self._page("Classify", "Maximum-likelihood land-cover classification of the rasters, "
                                           "trained on labelled samples (a class raster or polygons with a "
                                           "class field).")
        self.training = PathRow("Training samples", "Rasters or vectors (*.tif *.gpkg *.shp *.geojson)")
        self.class_field = QLineEdit("class")
        form = QFormLayout()
        form.addRow("Training samples", self.training)
        form.addRow("Class field (vector)", self.class_field)
        lay.addLayout(form)
        run = QPushButton("Classify")
        run.clicked.connect(self.run_classify)
        lay.addWidget(run, 0, Qt.AlignLeft)
        row = QHBoxLayout()
        self.classify_preview = QLabel("classification preview")
        self.classify_preview.setAlignment(Qt.AlignCenter)
        self.classify_preview.setMinimumSize(320, 260)
        self.classify_info = QTextBrowser()
        row.addWidget(self.classify_preview, 1)
        row.addWidget(self.classify_info, 1)
        lay.addLayout(row, 1)
        return page

    def _page_assess(self):
        page, lay = self._page("Assess", "Confusion matrix, overall accuracy and kappa of the classification "
                                         "against reference data (Habib Tables 6-7).")
        self.reference = PathRow("Reference", "Rasters or vectors (*.tif *.gpkg *.shp *.geojson)")
        form = QFormLayout()
        form.addRow("Reference", self.reference)
        lay.addLayout(form)
        run = QPushButton("Assess accuracy")
        run.clicked.connect(self.run_assess)
        lay.addWidget(run, 0, Qt.AlignLeft)
        self.assess_view = QTextBrowser()
        lay.addWidget(self.assess_view, 1)
        return page

    # -- data helpers --------------------------------------------------------------------------
    def _add_strips(self):
        paths = QFileDialog.getOpenFileNames(self, "LAS/LAZ strips", "", "LAS/LAZ (*.las *.laz)")[0]
        self.set_strips(list(self.strips()) + list(paths))

    def set_strips(self, paths):
        self.strip_list.clear()
        self.strip_list.addItems([str(p) for p in paths])

    def strips(self):
        return [self.strip_list.item(i).text() for i in range(self.strip_list.count())]

    def folder(self, sub=""):
        base = self.out_dir.text() or os.path.join(os.path.expanduser("~"), "lidarcal")
        path = os.path.join(base, sub) if sub else base
        os.makedirs(path, exist_ok=True)
        return path

    # -- running -------------------------------------------------------------------------------
    def run_alg(self, alg_id, params, on_done=None):
        """Run ``alg_id`` as a background Processing task; ``on_done(results)`` on success."""
        if alg_id in self._running:
            self.say("%s is already running" % alg_id)
            return None
        alg = QgsApplication.processingRegistry().createAlgorithmById(alg_id)
        if alg is None:
            self.say("algorithm %s is not registered; is the lidarcal provider enabled?" % alg_id)
            return None
        context = QgsProcessingContext()
        context.setProject(QgsProject.instance())
        feedback = QgsProcessingFeedback()
        feedback.progressChanged.connect(lambda v: self.progress.setValue(int(v)))
        task = QgsProcessingAlgRunnerTask(alg, params, context, feedback)

        started = time.time()

        def _executed(ok, results):
            self._running.pop(alg_id, None)
            self.progress.setValue(100 if ok else 0)
            if ok:
                self.results[alg_id] = results
                self._load_outputs(alg, context, feedback, params)
                self.say("%s finished in %.1f s" % (alg.displayName(), time.time() - started))
                if on_done is not None:
                    try:
                        on_done(results)
                    except Exception as exc:  # show, never crash the dialog
                        self.say("could not show the results of %s: %s" % (alg.displayName(), exc))
            else:
                lines = [ln for ln in feedback.textLog().strip().splitlines() if ln.strip()]
                why = "cancelled" if feedback.isCanceled() else (lines[-1] if lines else "see the Processing log")
                self.say("%s failed: %s" % (alg.displayName(), why))
            self.cancel_btn.setEnabled(bool(self._running))
            self.step_finished.emit(alg_id, bool(ok))

        task.executed.connect(_executed)
        self._running[alg_id] = (task, context, feedback, alg)
        self.cancel_btn.setEnabled(True)
        self.progress.setValue(0)
        self.say("running %s…" % alg.displayName())
        QgsApplication.taskManager().addTask(task)
        return task

    def _load_outputs(self, alg, context, feedback, params):
        if not context.layersToLoadOnCompletion():
            return
        try:
            from processing.gui.Postprocessing import handleAlgorithmResults
            handleAlgorithmResults(alg, context, feedback, False, params)
        except Exception as exc:  # pragma: no cover - GUI post-processing unavailable
            self.say("outputs written but not loaded: %s" % exc)

    def busy(self):
        return bool(self._running)

    def cancel_running(self):
        """Cancel every running step (the algorithms stop at their next cancel check)."""
        for task, _context, feedback, _alg in list(self._running.values()):
            feedback.cancel()
            task.cancel()
        self.say("cancelling…")

    # -- steps ---------------------------------------------------------------------------------
    def refresh_deps(self):
        """Show which engine packages are missing; the install button is enabled when laspy/lazrs are."""
        from . import deps
        deps.add_packages_dir()
        names = deps.missing(deps.NEEDS["core"])
        ours = [n for n in names if n in deps.INSTALLABLE]
        optional = deps.optional_missing()
        if not names:
            self.deps_status.setText("all found" + ("; optional %s missing (the calibration's faster "
                                                    "triangulation)" % ", ".join(optional) if optional else ""))
        else:
            self.deps_status.setText("missing: %s" % ", ".join(names))
        self.deps_status.setToolTip("the engine needs laspy, lazrs, numpy, scipy and pyproj, and uses pythoncdt "
                                    "when it is installed%s" % ("" if not names else "; missing: %s" % ", ".join(names)))
        self.install_btn.setEnabled(bool(ours or optional))
        return names

    def run_install(self):
        """Run the installer algorithm (background task: progress bar, Cancel, messages in the log)."""
        def done(res):
            self.say("installed %s into %s" % (res.get("INSTALLED", ""), res.get("TARGET", "")))
            self.refresh_deps()
        return self.run_alg("lidarcal:install_dependencies", {}, done)

    def run_simulate(self):
        def done(res):
            self.set_strips(res["STRIPS"])
            self.traj.setText(res["TRAJECTORY"])
            self.control.setText(res.get("CONTROL", ""))
            self.state["truth"] = res.get("TRUTH")
            self.training.setText(res.get("TRAINING", ""))
            self.reference.setText(res.get("CHECK", ""))
            self.say("demo mission: %d strips in %s" % (len(res["STRIPS"]), res["OUTPUT"]))
        return self.run_alg("lidarcal:simulate", {"PRESET": self.sim_preset.currentIndex(), "SEED": 1,
                                                  "OUTPUT": self.folder("mission")}, done)

    def run_calibrate(self):
        params = {"STRIPS": self.strips(), "TRAJECTORY": self.traj.text(),
                  "CONTROL": self.control.text() if self.use_control.isChecked() else "",
                  "ITERATIONS": self.iterations.value(), "MAX_POINTS": self.max_points.value(),
                  "PAIRS": self.pairs.text().strip() or "auto",
                  "OUTPUT": os.path.join(self.folder(), "calibration.json"),
                  "PLOT": os.path.join(self.folder(), "calibration.png"),
                  "REPORT": os.path.join(self.folder(), "calibration.html")}

        def done(res):
            self.state["calibration"] = res["OUTPUT"]
            self.show_calibration(res["OUTPUT"], res.get("PLOT"))
        return self.run_alg("lidarcal:calibrate", params, done)

    def show_calibration(self, json_path, plot_path=None):
        data = calibration_view.load(json_path)
        rows = calibration_view.rows(data)
        self.state["calibration"] = json_path
        self.calib_table.setRowCount(len(rows))
        for i, (name, label, value, sigma, unit, status) in enumerate(rows):
            for j, text in enumerate((name, calibration_view.fmt(value, unit),
                                      calibration_view.fmt(sigma, unit), unit or "–", status)):
                item = QTableWidgetItem(text)
                if j in (1, 2):
                    item.setTextAlignment(int(Qt.AlignRight | Qt.AlignVCenter))
                if j == 0:
                    item.setToolTip(label)
                if j == 4 and status != "estimated":
                    item.setToolTip(((data.get("parameters") or {}).get(name) or {}).get("reason", "held fixed"))
                self.calib_table.setItem(i, j, item)
        self.calib_table.resizeColumnsToContents()
        s0 = data.get("sigma0") if isinstance(data, dict) else None
        self.calib_summary.setText("σ0 = %s m; %s" % ("%.4f" % s0 if s0 is not None else "—",
                                                      "result: " + json_path))
        if plot_path and os.path.isfile(plot_path):
            pix = QPixmap(plot_path)
            self.calib_plot.setPixmap(pix.scaledToHeight(min(pix.height(), 290), Qt.SmoothTransformation))
        return rows

    def run_apply(self):
        def done(res):
            self.state["corrected"] = res["STRIPS_OUT"]
            self.correct_list.addItems(["calibrated: " + p for p in res["STRIPS_OUT"]])
        return self.run_alg("lidarcal:apply", {"STRIPS": self.strips(), "TRAJECTORY": self.traj.text(),
                                               "CALIBRATION": self.state.get("calibration", ""),
                                               "OUTPUT": self.folder("calibrated")}, done)

    def run_quality(self, max_points=20000):
        """Strip quality of the raw strips, and after the calibration when there is one."""
        params = {"STRIPS": self.strips(), "TRAJECTORY": self.traj.text(), "CONTROL": self.control.text(),
                  "CALIBRATION": self.state.get("calibration", ""), "MAX_POINTS": max_points,
                  "PAIRS": self.pairs.text().strip() or "auto",
                  "OUTPUT": os.path.join(self.folder(), "quality.html")}

        def done(res):
            self.state["quality"] = res
            rows = [("raw", res["RMS_BEFORE"], res["CONTROL_RMSE_BEFORE"])]
            if params["CALIBRATION"]:
                rows.append(("calibrated", res["RMS_AFTER"], res["CONTROL_RMSE_AFTER"]))
            self.quality_table.setRowCount(len(rows))
            for r, row in enumerate(rows):
                for j, v in enumerate(row):
                    self.quality_table.setItem(r, j, QTableWidgetItem(v if j == 0 else "%.4f" % v))
            self.quality_table.resizeColumnsToContents()
        return self.run_alg("lidarcal:quality", params, done)

    def run_intensity(self):
        def done(res):
            self.state["intensity"] = res["STRIPS_OUT"]
            self.correct_list.addItems(["intensity: " + p for p in res["STRIPS_OUT"]])
        return self.run_alg("lidarcal:correct_intensity",
                            {"STRIPS": self.state.get("corrected") or self.strips(), "TRAJECTORY": self.traj.text(),
                             "RANGE_EXPONENT": self.range_exp.value(), "OUTPUT": self.folder("intensity")}, done)

    def run_raster(self, kind):
        src = self.state.get("intensity") or self.state.get("corrected") or self.strips()
        out = os.path.join(self.folder("rasters"), "%s.tif" % kind)

        def done(res):
            self.state[kind + "_raster"] = res["OUTPUT"]
            self.raster_labels[kind].setPixmap(preview(res["OUTPUT"], kind))
            self.raster_info.setText("<br>".join("<b>%s</b>: %s" % (k, self.state[k + "_raster"])
                                                for k in ("dsm", "intensity") if self.state.get(k + "_raster")))
        return self.run_alg("lidarcal:" + kind, {"STRIPS": src, "CELL": self.cell.value(), "OUTPUT": out}, done)

    def run_classify(self):
        bands = [p for p in (self.state.get("dsm_raster"), self.state.get("intensity_raster"))
                 if p]
        out = os.path.join(self.folder("rasters"), "classes.tif")

        training = self.training.text()
        params = {"RASTERS": bands, "OUTPUT": out, "CLASS_FIELD": self.class_field.text(),
                  "REPORT": os.path.join(self.folder(), "signatures.html")}
        params["TRAINING_RASTER" if training.lower().endswith((".tif", ".tiff")) else "TRAINING"] = training

        def done(res):
            self.state["classes"] = res["OUTPUT"]
            self.classify_preview.setPixmap(preview(res["OUTPUT"], "classes"))
            self.classify_info.setHtml(legend_html(res["OUTPUT"], res.get("REPORT")))
        return self.run_alg("lidarcal:classify", params, done)

    def run_assess(self):
        out = os.path.join(self.folder(), "accuracy.html")

        def done(res):
            with open(res["OUTPUT"], encoding="utf-8") as fh:
                self.assess_view.setHtml(fh.read())
        ref = self.reference.text()
        params = {"CLASSIFICATION": self.state.get("classes", ""), "OUTPUT": out, "CLASS_FIELD": self.class_field.text()}
        params["REFERENCE_RASTER" if ref.lower().endswith((".tif", ".tiff")) else "REFERENCE"] = ref
        return self.run_alg("lidarcal:accuracy", params, done)

    def closeEvent(self, event):  # noqa: N802
        if self._running:
            self.cancel_running()
        super().closeEvent(event)
