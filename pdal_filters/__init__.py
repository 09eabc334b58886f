"""PDAL ``filters.python`` stages for lidarcal (PDAL 2.5-2.8, python plugins 1.6).

One script per stage, each a few lines that call one engine function of
:mod:`lidarcal.pipeline.stages` with ``(ins, pdalargs, spatialreference)`` and copy the
returned arrays into ``outs`` and the metadata into ``out_metadata``:

- ``calibrate.py``   -> ``calibrate``   (Habib Eq. 8/25: estimate the biases)
- ``reconstruct.py`` -> ``reconstruct`` (Habib Eq. 13: apply a calibration)
- ``intensity.py``   -> ``intensity``   (Habib Eq. 35-36: radiometric correction)
- ``covariance.py``  -> ``covariance``  (NGA Eq. 3 linearised: per-point TPU, NGA App. B sets)
- ``trajectory.py``  -> ``trajectory``  (laser positions rebuilt from multiple-return pulses)

Point a pipeline at them with ``"script": "<this folder>/calibrate.py"``; ``lidarcal
pipeline stages`` prints this folder. PDAL compiles a script under its ``module`` name, so
the scripts import ``lidarcal`` (never a path of their own): install lidarcal into the Python
that PDAL embeds, or put it on PYTHONPATH (docs/pdal.md).
"""
