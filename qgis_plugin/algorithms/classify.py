"""Processing algorithms: maximum-likelihood classification and accuracy assessment."""
import os

from qgis.core import (QgsProcessingException, QgsProcessingOutputNumber,
                       QgsProcessingParameterFeatureSource, QgsProcessingParameterField,
                       QgsProcessingParameterFileDestination, QgsProcessingParameterMultipleLayers,
                       QgsProcessingParameterNumber, QgsProcessingParameterRasterDestination,
                       QgsProcessingParameterRasterLayer)

from .. import compat
from .. import engine as bridge
from ..deps import LazyModule
from .base import LidarcalAlgorithm, tr

np = LazyModule("numpy")  # imported on first use, never at plugin load


HTML_FILTER = "HTML files (*.html)"


def _labels(alg, parameters, context, feedback, grid, raster_name, vector_name, field_name, what):
    """(H, W) class labels on ``grid`` from a class raster or polygons/points with a class field."""
    classify = bridge.engine("classify", "raster")
    layer = alg.parameterAsRasterLayer(parameters, raster_name, context)
    if layer is not None:
        arr, g = bridge.engine("raster", "raster").read_geotiff(layer.source(), band=1)
        if not grid.same_grid(g):
            raise QgsProcessingException(tr("the %s raster is not on the grid of the classified rasters "
                                            "(%dx%d vs %dx%d cells); resample it or use a vector") %
                                         (what, g.width, g.height, grid.width, grid.height))
        return np.where(np.isfinite(arr), arr, 0).astype(np.int64), None
    if parameters.get(vector_name):
        path = alg.parameterAsCompatibleSourceLayerPath(parameters, vector_name, context, ["gpkg", "shp", "geojson"],
                                                        "gpkg", feedback)
        field = alg.parameterAsString(parameters, field_name, context) or "class"
        return classify.labels_from_vector(path, field, grid), path
    raise QgsProcessingException(tr("no %s data: give a class raster or a vector layer with a class field") % what)


class MaximumLikelihood(LidarcalAlgorithm):
    NAME = "classify"
    DISPLAY = "Maximum-likelihood classification"
    GROUP = "Rasters and classification"
    GROUP_ID = "rasters"
    HELP = ("Gaussian maximum-likelihood classification of a raster stack (e.g. DSM + intensity, as in "
            "Habib et al. 2011 Section 5.4). Each class's mean and covariance come from the training "
            "pixels (a class raster on the same grid, or polygons/points with an integer class field); "
            "every cell goes to the class with the largest discriminant. Optional rejection leaves "
            "cells beyond the chi-square contour unclassified (0). The class signatures go to the HTML "
            "report. Loaded with a classification palette.")

    def initAlgorithm(self, config=None):
        self.addParameter(QgsProcessingParameterMultipleLayers("RASTERS", tr("Rasters to classify (same grid)"),
                                                               compat.SOURCE_RASTER))
        self.addParameter(QgsProcessingParameterRasterLayer("TRAINING_RASTER", tr("Training class raster"),
                                                            optional=True))
        self.addParameter(QgsProcessingParameterFeatureSource("TRAINING", tr("Training polygons/points"),
                                                              [compat.SOURCE_VECTOR_ANY], optional=True))
        self.addParameter(QgsProcessingParameterField("CLASS_FIELD", tr("Class field"), "class", "TRAINING",
                                                      compat.FIELD_NUMERIC, optional=True))
        self.addParameter(QgsProcessingParameterNumber("REJECT", tr("Rejection probability (0 = classify all)"),
                                                       compat.DOUBLE, 0.0, minValue=0.0,
                                                       maxValue=0.999999))
        self.addParameter(QgsProcessingParameterRasterDestination("OUTPUT", tr("Classification")))
        self.addParameter(QgsProcessingParameterFileDestination("REPORT", tr("Signatures report"), HTML_FILTER,
                                                                optional=True, createByDefault=False))
        self.addOutput(QgsProcessingOutputNumber("N_CLASSES", tr("Number of classes")))

    def compute(self, parameters, context, feedback):
        classify = bridge.engine("classify", "raster")
        layers = self.parameterAsLayerList(parameters, "RASTERS", context)
        if not layers:
            raise QgsProcessingException(tr("no rasters to classify; give the DSM and intensity rasters"))
        paths = [lyr.source() for lyr in layers]
        stack, grid = classify.read_stack(paths)
        feedback.setProgress(20)
        labels, _ = _labels(self, parameters, context, feedback, grid, "TRAINING_RASTER", "TRAINING",
                            "CLASS_FIELD", "training")
        X, y = classify.training_samples(stack, labels)
        reject = self.parameterAsDouble(parameters, "REJECT", context)
        clf = classify.MaximumLikelihoodClassifier(reject_probability=reject if reject > 0 else None).fit(X, y)
        bridge.cancel_for(feedback).check()
        feedback.setProgress(50)
        classes = classify.classify_stack(clf, stack)
        out = self.parameterAsOutputLayer(parameters, "OUTPUT", context)
        self.write_output(out, classify.write_class_raster, classes, grid)
        feedback.setProgress(90)
        result = {"OUTPUT": out, "N_CLASSES": int(len(clf.classes_))}
        report_path = self.parameterAsFileOutput(parameters, "REPORT", context)
        if report_path:
            Report = bridge.engine("report", "raster").Report
            rep = Report("Maximum-likelihood signatures")
            names = [os.path.basename(p) for p in paths]
            rows = []
            for sig in clf.signatures(band_names=names):
                rows.append([sig["class"], sig["n"]] + ["%.3f ± %.3f" % (m, s) for m, s in zip(sig["mean"], sig["std"])])
            rep.table(rows, ["class", "training pixels"] + names, caption="mean ± std per band")
            self.write_output(report_path, rep.save)
            result["REPORT"] = report_path
        self.load_on_completion(context, out, "Classification", "OUTPUT", "classes")
        return result


class AccuracyAssessment(LidarcalAlgorithm):
    NAME = "accuracy"
    DISPLAY = "Accuracy assessment"
    GROUP = "Rasters and classification"
    GROUP_ID = "rasters"
    HELP = ("Confusion matrix (rows = classification, columns = reference), overall accuracy, overall "
            "kappa and per-class conditional kappa, producer's and user's accuracy (Habib et al. 2011 "
            "Tables 6-7). Reference: check points with a class field (each point samples the cell it "
            "falls in; a polygon counts once, at its centroid) or a class raster on the same grid "
            "(every labelled cell counts). The "
            "result is an HTML report.")

    def initAlgorithm(self, config=None):
        self.addParameter(QgsProcessingParameterRasterLayer("CLASSIFICATION", tr("Classification raster")))
        self.addParameter(QgsProcessingParameterRasterLayer("REFERENCE_RASTER", tr("Reference class raster"),
                                                            optional=True))
        self.addParameter(QgsProcessingParameterFeatureSource("REFERENCE", tr("Reference points/polygons"),
                                                              [compat.SOURCE_VECTOR_ANY], optional=True))
        self.addParameter(QgsProcessingParameterField("CLASS_FIELD", tr("Reference class field"), "class",
                                                      "REFERENCE", compat.FIELD_NUMERIC, optional=True))
        self.addParameter(QgsProcessingParameterFileDestination("OUTPUT", tr("Accuracy report"), HTML_FILTER))
        self.addOutput(QgsProcessingOutputNumber("OVERALL_ACCURACY", tr("Overall accuracy")))
        self.addOutput(QgsProcessingOutputNumber("KAPPA", tr("Kappa")))

    def compute(self, parameters, context, feedback):
        classify = bridge.engine("classify", "raster")
        raster = bridge.engine("raster", "raster")
        layer = self.parameterAsRasterLayer(parameters, "CLASSIFICATION", context)
        if layer is None:
            raise QgsProcessingException(tr("no classification raster was given"))
        classes, grid = raster.read_geotiff(layer.source(), band=1)
        classes = np.where(np.isfinite(classes), classes, 0).astype(np.int64)
        if self.parameterAsRasterLayer(parameters, "REFERENCE_RASTER", context) is None and parameters.get("REFERENCE"):
            path = self.parameterAsCompatibleSourceLayerPath(parameters, "REFERENCE", context,
                                                             ["gpkg", "shp", "geojson"], "gpkg", feedback)
            field = self.parameterAsString(parameters, "CLASS_FIELD", context) or "class"
            xy, ref, _ = classify.points_from_vector(path, field)
            got = classify.sample_raster(classes.astype(float), grid, xy)
            ok = np.isfinite(got)
            classified, reference = got[ok].astype(np.int64), ref[ok]
            source = "%d check points of %s" % (len(ref), os.path.basename(path))
        else:
            labels, _ = _labels(self, parameters, context, feedback, grid, "REFERENCE_RASTER", "REFERENCE",
                                "CLASS_FIELD", "reference")
            classified, reference = classes.ravel(), labels.ravel()
            source = "%d labelled reference cells" % int((reference > 0).sum())
        labels_used = sorted(set(np.unique(reference).tolist()) - {0})
        cm = classify.confusion_matrix(classified, reference, labels=labels_used)
        rep = classify.accuracy_report(cm, labels=labels_used)
        out = self.parameterAsFileOutput(parameters, "OUTPUT", context)
        Report = bridge.engine("report", "raster").Report
        page = Report("Classification accuracy")
        page.paragraph("Classification %s against %s." % (os.path.basename(layer.source()), source))
        header, rows = rep.table()
        page.table(rows, header, caption="Confusion matrix (rows: classification, columns: reference)")
        page.table([["Overall accuracy", "%.1f %%" % (100 * rep.overall_accuracy)], ["Kappa", "%.3f" % rep.kappa],
                    ["Samples", rep.n]], ["figure", "value"], caption="Summary")
        self.write_output(out, page.save)
        feedback.pushInfo(rep.text())
        return {"OUTPUT": out, "OVERALL_ACCURACY": float(rep.overall_accuracy), "KAPPA": float(rep.kappa)}
