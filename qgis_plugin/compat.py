"""The few QGIS enum values whose home moved between the supported versions (3.22 - 3.40 LTR).

QGIS 3.36 moved the Processing enums into the ``Qgis`` class (``Qgis.ProcessingNumberParameterType``,
``Qgis.ProcessingParameterFlag``, ...); the old class attributes (``QgsProcessingParameterNumber.Double``,
``QgsProcessingParameterDefinition.FlagAdvanced``, ...) stay as deprecated aliases in the PyQt5
builds of 3.36 - 3.40. The plugin takes the new value where it exists and the old one before:
one name per value, no deprecation warnings on 3.36+. What was checked: docs/qgis.md, "Compatibility".
"""
from qgis.core import (Qgis, QgsProcessing, QgsProcessingAlgorithm, QgsProcessingParameterDefinition,
                       QgsProcessingParameterField, QgsProcessingParameterFile, QgsProcessingParameterNumber)


def _pick(new, old_owner, old_name):
    """``Qgis.<new>`` (QGIS >= 3.36) if present, else ``old_owner.<old_name>`` (QGIS 3.22 - 3.34)."""
    obj = Qgis
    try:
        for part in new.split("."):
            obj = getattr(obj, part)
        return obj
    except AttributeError:
        return getattr(old_owner, old_name)


DOUBLE = _pick("ProcessingNumberParameterType.Double", QgsProcessingParameterNumber, "Double")
INTEGER = _pick("ProcessingNumberParameterType.Integer", QgsProcessingParameterNumber, "Integer")
FILE = _pick("ProcessingFileParameterBehavior.File", QgsProcessingParameterFile, "File")
FOLDER = _pick("ProcessingFileParameterBehavior.Folder", QgsProcessingParameterFile, "Folder")
ADVANCED = _pick("ProcessingParameterFlag.Advanced", QgsProcessingParameterDefinition, "FlagAdvanced")
NO_THREADING = _pick("ProcessingAlgorithmFlag.NoThreading", QgsProcessingAlgorithm, "FlagNoThreading")
SOURCE_FILE = _pick("ProcessingSourceType.File", QgsProcessing, "TypeFile")
SOURCE_RASTER = _pick("ProcessingSourceType.Raster", QgsProcessing, "TypeRaster")
SOURCE_VECTOR_ANY = _pick("ProcessingSourceType.VectorAnyGeometry", QgsProcessing, "TypeVectorAnyGeometry")
FIELD_NUMERIC = _pick("ProcessingFieldParameterDataType.Numeric", QgsProcessingParameterField, "Numeric")

# raster styling (Qgis.ShaderInterpolationMethod since 3.30, Qgis.RasterBandStatistic since 3.36)
from qgis.core import QgsColorRampShader, QgsRasterBandStats  # noqa: E402

RAMP_LINEAR = _pick("ShaderInterpolationMethod.Linear", QgsColorRampShader, "Interpolated")
STAT_MIN = _pick("RasterBandStatistic.Min", QgsRasterBandStats, "Min")
STAT_MAX = _pick("RasterBandStatistic.Max", QgsRasterBandStats, "Max")
