"""PDAL ``filters.python`` stages for lidarcal (PDAL 2.6+, python plugins 1.6).

One module per stage; each defines one function ``(ins, outs)`` that only translates between
PDAL's arrays and :mod:`lidarcal`, where all the work happens:

- :mod:`pdal_filters.calibrate`   -> ``calibrate``   (Habib Eq. 8/25: estimate the biases)
- :mod:`pdal_filters.reconstruct` -> ``reconstruct`` (Habib Eq. 13: apply a calibration)
- :mod:`pdal_filters.intensity`   -> ``intensity``   (Habib Eq. 35-36: radiometric correction)
- :mod:`pdal_filters.covariance`  -> ``covariance``  (NGA Eq. 3 linearised: per-point TPU)
- :mod:`pdal_filters.trajectory`  -> ``trajectory``  (laser positions from multiple returns)

Point a pipeline at them with ``"script": "<this folder>/calibrate.py"``; ``lidarcal
pipeline stages`` prints this folder. See docs/pdal.md.
"""
