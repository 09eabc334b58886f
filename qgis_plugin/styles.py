"""Layer styles for the outputs: DSM colour ramp, intensity greyscale, classification palette.

:class:`StylePostProcessor` applies one of them when Processing loads the output into the
project (``QgsProcessingLayerPostProcessorInterface``). Decision: ramps stretch between the
2nd and 98th percentiles of the band (cumulative cut), as QGIS does by default, so a few
outliers (birds, multipath) do not flatten the picture.
"""
from qgis.PyQt.QtGui import QColor
from qgis.core import (QgsColorRampShader, QgsContrastEnhancement, QgsGradientColorRamp,
                       QgsGradientStop, QgsPalettedRasterRenderer, QgsProcessingLayerPostProcessorInterface,
                       QgsRasterLayer, QgsRasterShader, QgsSingleBandGrayRenderer,
                       QgsSingleBandPseudoColorRenderer)

from . import compat

#: class code -> (name, colour): ASPRS-like codes, as the simulator's land cover and the LAS
#: classification use them (2 soil/ground, 3 grass/low vegetation, 5 tree/high vegetation,
#: 6 built-up/building). Any other code found in a raster gets a generated colour.
CLASS_PALETTE = {
    1: ("unclassified", "#bdbdbd"),
    2: ("soil", "#bf812d"),
    3: ("grass", "#a6d96a"),
    4: ("medium vegetation", "#66bd63"),
    5: ("tree", "#1b7837"),
    6: ("built-up", "#d73027"),
    7: ("noise", "#000000"),
    9: ("water", "#4575b4"),
}


def class_palette(names=None):
    """Class palette, with names from the engine when it offers them (``{code: name}``)."""
    pal = dict(CLASS_PALETTE)
    for code, name in (names or {}).items():
        colour = pal.get(int(code), (None, None))[1] or QColor.fromHsv((int(code) * 47) % 360, 200, 200).name()
        pal[int(code)] = (str(name), colour)
    return pal


def _min_max(layer, band=1, cut=(0.02, 0.98)):
    lo, hi = layer.dataProvider().cumulativeCut(band, cut[0], cut[1])
    if not hi > lo:
        stats = layer.dataProvider().bandStatistics(band, compat.STAT_MIN | compat.STAT_MAX)
        lo, hi = stats.minimumValue, stats.maximumValue
        if not hi > lo:
            hi = lo + 1.0
    return lo, hi


def style_dsm(layer, band=1):
    """Terrain colour ramp (green - yellow - brown - white) over the band's 2-98 % range."""
    lo, hi = _min_max(layer, band)
    ramp = QgsGradientColorRamp(QColor("#1a9641"), QColor("#ffffff"),
                                False, [QgsGradientStop(0.33, QColor("#ffffbf")),
                                        QgsGradientStop(0.66, QColor("#a6611a"))])
    fcn = QgsColorRampShader(lo, hi)
    fcn.setSourceColorRamp(ramp)
    fcn.setColorRampType(compat.RAMP_LINEAR)
    fcn.classifyColorRamp(5, band)
    shader = QgsRasterShader()
    shader.setRasterShaderFunction(fcn)
    renderer = QgsSingleBandPseudoColorRenderer(layer.dataProvider(), band, shader)
    renderer.setClassificationMin(lo)
    renderer.setClassificationMax(hi)
    layer.setRenderer(renderer)
    layer.triggerRepaint()
    return renderer


def style_intensity(layer, band=1):
    """Greyscale, stretched between the 2nd and 98th percentile of the band."""
    lo, hi = _min_max(layer, band)
    renderer = QgsSingleBandGrayRenderer(layer.dataProvider(), band)
    ce = QgsContrastEnhancement(layer.dataProvider().dataType(band))
    ce.setContrastEnhancementAlgorithm(QgsContrastEnhancement.StretchToMinimumMaximum)
    ce.setMinimumValue(lo)
    ce.setMaximumValue(hi)
    renderer.setContrastEnhancement(ce)
    layer.setRenderer(renderer)
    layer.triggerRepaint()
    return renderer


def style_classes(layer, band=1, names=None):
    """Paletted renderer with one entry per class code present in the raster (0 = nodata)."""
    pal = class_palette(names)
    present = [int(c.value) for c in QgsPalettedRasterRenderer.classDataFromRaster(layer.dataProvider(), band)]
    classes = []
    for code in sorted(set(present) - {0}):
        name, colour = pal.get(code, ("class %d" % code, QColor.fromHsv((code * 47) % 360, 200, 200).name()))
        classes.append(QgsPalettedRasterRenderer.Class(code, QColor(colour), "%d %s" % (code, name)))
    renderer = QgsPalettedRasterRenderer(layer.dataProvider(), band, classes)
    layer.setRenderer(renderer)
    layer.triggerRepaint()
    return renderer


STYLES = {"dsm": style_dsm, "intensity": style_intensity, "classes": style_classes}


class StylePostProcessor(QgsProcessingLayerPostProcessorInterface):
    """Applies ``STYLES[kind]`` to a raster output once Processing has loaded it."""

    _keep = []  # Processing holds only a raw pointer: keep the Python objects alive

    def __init__(self, kind):
        super().__init__()
        self.kind = kind

    def postProcessLayer(self, layer, context, feedback):
        if isinstance(layer, QgsRasterLayer) and layer.isValid():
            STYLES[self.kind](layer)

    @classmethod
    def create(cls, kind):
        obj = cls(kind)
        cls._keep.append(obj)
        del cls._keep[:-64]
        return obj
