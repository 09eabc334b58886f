"""Processing algorithms: DSM and intensity rasters from LAS/LAZ strips (lidarcal.raster)."""
from qgis.core import (QgsProcessingParameterNumber, QgsProcessingParameterRasterDestination,
                       QgsProcessingParameterString, QgsProcessingOutputNumber)

from .. import compat
from .. import engine as bridge
from ..deps import LazyModule
from .base import LidarcalAlgorithm, tr

np = LazyModule("numpy")  # imported on first use, never at plugin load


def pick_intensity_dim(dims, wanted=""):
    """Name of the intensity dimension: ``wanted``, else a corrected one, else 'intensity'.

    Decision: a strip written by *Correct intensity* carries the corrected values in an extra
    dimension whose name contains 'intens' and 'corr' (or 'norm'); that one is preferred.
    """
    if wanted:
        if wanted not in dims:
            from lidarcal.errors import InputError
            raise InputError("the strips have no dimension %r (they have %s); choose another intensity "
                             "dimension" % (wanted, ", ".join(sorted(dims))))
        return wanted
    for name in dims:
        low = name.lower()
        if "intens" in low and ("corr" in low or "norm" in low):
            return name
    return "intensity"


class _RasterAlgorithm(LidarcalAlgorithm):
    GROUP = "Rasters and classification"
    GROUP_ID = "rasters"
    STYLE = ""
    DASK_OK = False     # the DSM only: counts and maxima combine exactly across files (docs/scale.md)

    def initAlgorithm(self, config=None):
        self.add_strips()
        self.addParameter(QgsProcessingParameterNumber("CELL", tr("Cell size (m)"),
                                                       compat.DOUBLE, 1.0, minValue=0.01))
        self.addParameter(QgsProcessingParameterNumber("WINDOW", tr("Gap-fill window (cells, 0 = none)"),
                                                       compat.INTEGER, 2, minValue=0))
        self.extra_parameters()
        self.addParameter(QgsProcessingParameterRasterDestination("OUTPUT", tr(self.DISPLAY)))
        self.addOutput(QgsProcessingOutputNumber("VALID_CELLS", tr("Cells with data")))

    def extra_parameters(self):
        pass

    def compute(self, parameters, context, feedback):
        las = bridge.engine("io.las")
        raster = bridge.engine("raster")
        paths = self.strips(parameters, context)
        cell = self.parameterAsDouble(parameters, "CELL", context)
        window = self.parameterAsInt(parameters, "WINDOW", context)
        out = self.parameterAsOutputLayer(parameters, "OUTPUT", context)
        if self.DASK_OK:
            with self.dask_client(parameters, context, feedback) as client:
                if client is not None:     # one Dask task per file (lidarcal.raster_stream.dsm_files)
                    got = {}
                    self.write_output(out, lambda p: got.update(bridge.engine("raster_stream").dsm_files(
                        paths, p, resolution=cell, window_size=window, dask=client)))
                    g, valid = got["grid"], got["valid_cells"]
                    feedback.pushInfo(tr("%s: %d x %d cells, %d with data") % (out, g.width, g.height, valid))
                    self.load_on_completion(context, out, self.LAYER, "OUTPUT", self.STYLE)
                    return {"OUTPUT": out, "VALID_CELLS": valid}
        feedback.pushInfo(tr("reading %d strips") % len(paths))
        strips = las.read_strips(paths, split_by_source=False)
        cancel = bridge.cancel_for(feedback)
        cancel.check()
        xyz = np.vstack([s.xyz for s in strips])
        crs = next((s.crs for s in strips if s.crs is not None), None)
        product = self.make(raster, strips, xyz, cell, window, crs, parameters, context,
                            bridge.progress_for(feedback, 0.1, 0.9))
        cancel.check()
        self.write_output(out, product.write)
        valid = int(np.isfinite(product.array).sum())
        feedback.pushInfo(tr("%s: %d x %d cells, %d with data") % (out, product.grid.width, product.grid.height, valid))
        self.load_on_completion(context, out, self.LAYER, "OUTPUT", self.STYLE)
        return {"OUTPUT": out, "VALID_CELLS": valid}


class MakeDsm(_RasterAlgorithm):
    NAME = "dsm"
    DISPLAY = "DSM raster"
    LAYER = "DSM"
    STYLE = "dsm"
    HELP = ("Digital surface model from LAS/LAZ strips: the highest return in each cell (PDAL "
            "writers.gdal 'max', binmode), small gaps filled by inverse-distance averaging within "
            "the gap-fill window. The grid starts at the minimum x, y of the points. Loaded with a "
            "terrain colour ramp.")

    DASK_OK = True

    def extra_parameters(self):
        self.add_dask()

    def make(self, raster, strips, xyz, cell, window, crs, parameters, context, progress):
        return raster.make_dsm(xyz, cell, crs=crs, window_size=window, progress=progress)


class MakeIntensity(_RasterAlgorithm):
    NAME = "intensity"
    DISPLAY = "Intensity raster"
    LAYER = "Intensity"
    STYLE = "intensity"
    HELP = ("Intensity image from LAS/LAZ strips: the mean intensity in each cell (PDAL writers.gdal "
            "'mean'). By default a corrected-intensity dimension written by 'Correct intensity' is used "
            "when present, else the LAS intensity. Made from the same strips and cell size as the DSM, "
            "it lies on the same grid, so both can be classified together. Loaded in greyscale.")

    def extra_parameters(self):
        self.addParameter(QgsProcessingParameterString("DIMENSION", tr("Intensity dimension (empty = auto)"),
                                                       optional=True, defaultValue=""))

    def make(self, raster, strips, xyz, cell, window, crs, parameters, context, progress):
        wanted = self.parameterAsString(parameters, "DIMENSION", context).strip()
        name = pick_intensity_dim(strips[0].dims, wanted)
        values = []
        cancel = bridge.cancel_for(getattr(progress, "feedback", None))
        for s in strips:
            cancel.check()
            if name not in s.dims:
                from lidarcal.errors import InputError
                raise InputError("strip %s has no %r dimension; correct all strips or choose the dimension" % (s.name, name))
            values.append(np.asarray(s.dims[name], float))
        return raster.make_intensity_raster(xyz, np.concatenate(values), cell, crs=crs, window_size=window,
                                            progress=progress)
