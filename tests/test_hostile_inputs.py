"""Hostile-input matrix: every command x {missing, empty, truncated, text-as-LAS, zero points, NaN,
out of range, output = an input, two outputs on one path, unwritable folder, folder as file,
duplicate input} (issue 13; docs/inputs-outputs.md).

Every case must end with exit code 2 and exactly one line ``lidarcal: error: ...`` on stderr (no
traceback), leave no new file (not even a hidden temporary one) and every input byte-identical
(SHA-1 of every file of the working folder before and after). Cases run in-process through
``lidarcal.cli.main`` from the working folder; the unwritable-folder cases run in one subprocess
as the unprivileged user ``nobody`` (root may write anywhere), skipped when that is impossible.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import stat
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest

T = ["-t", "traj.out"]
CAL = ["--calibration", "cal.json"]

# (case id, category, argv); relative paths are in the working folder built by ``work``
CASES = []


def case(cid, category, *argv):
    CASES.append((cid, category, list(argv)))


# -- info ------------------------------------------------------------------------------------
case("info-missing", "missing", "info", "nope.laz")
case("info-empty", "empty", "info", "empty.laz")
case("info-truncated", "truncated", "info", "trunc.laz")
case("info-text", "text", "info", "text.laz")
case("info-zero", "zero", "info", "zero.laz")
case("info-crs", "range", "info", "s1.laz", "--crs", "EPSG:99999")
case("info-folder", "folder", "info", "adir")
case("info-duplicate", "duplicate", "info", "s1.laz", "s1.laz")
case("info-traj-missing", "missing", "info", "s1.laz", "-t", "nope.out")
# -- geometry --------------------------------------------------------------------------------
for bad, cat in (("nope.laz", "missing"), ("empty.laz", "empty"), ("trunc.laz", "truncated"),
                 ("text.laz", "text"), ("zero.laz", "zero"), ("adir", "folder")):
    case(f"geometry-{cat}", cat, "geometry", bad, "o.laz", *T)
case("geometry-traj-missing", "missing", "geometry", "s1.laz", "o.laz", "-t", "nope.out")
case("geometry-traj-text", "text", "geometry", "s1.laz", "o.laz", "-t", "text.laz")
case("geometry-gpstime-nan", "nan", "geometry", "nan_t.laz", "o.laz", *T)
for tr, cat in (("traj_empty.out", "empty"), ("traj_trunc.out", "truncated"), ("traj_nan.csv", "nan")):
    for cmd in (["geometry", "s1.laz", "o.laz"], ["calibrate", "s1.laz", "s2.laz", "--out", "c.json"],
                ["apply", *CAL, "s1.laz", "o.laz"], ["intensity", "s1.laz", "o.laz"]):
        case(f"{cmd[0]}-trajectory-{cat}", cat, *cmd, "-t", tr)
case("geometry-dt-nan", "nan", "geometry", "s1.laz", "o.laz", *T, "--dt", "nan")
case("geometry-dt-zero", "range", "geometry", "s1.laz", "o.laz", *T, "--dt", "0")
case("geometry-dt-neg", "range", "geometry", "s1.laz", "o.laz", *T, "--dt", "-1")
case("geometry-crs", "range", "geometry", "s1.laz", "o.laz", *T, "--crs", "EPSG:99999")
case("geometry-out-input", "out_is_input", "geometry", "s1.laz", "s1.laz", *T)
case("geometry-out-traj", "out_is_input", "geometry", "s1.laz", "traj.out", *T)
case("geometry-out-hardlink", "out_is_input", "geometry", "s1.laz", "hl.laz", *T)
case("geometry-out-folder", "folder", "geometry", "s1.laz", "adir", *T)
case("geometry-out-under-file", "folder", "geometry", "s1.laz", "afile/o.laz", *T)
case("geometry-out-nodir", "folder", "geometry", "s1.laz", "nodir/o.laz", *T)
case("geometry-unwritable", "unwritable", "geometry", "s1.laz", "ro/o.laz", *T)
# -- calibrate -------------------------------------------------------------------------------
CALIB = ["calibrate", "s1.laz", "s2.laz", *T]
for bad, cat in (("nope.laz", "missing"), ("empty.laz", "empty"), ("trunc.laz", "truncated"),
                 ("text.laz", "text"), ("zero.laz", "zero"), ("adir", "folder")):
    case(f"calibrate-{cat}", cat, "calibrate", "s1.laz", bad, *T, "--out", "c.json")
case("calibrate-control-missing", "missing", *CALIB, "--control", "nope.csv", "--out", "c.json")
case("calibrate-gpstime-nan", "nan", "calibrate", "s1.laz", "nan_t.laz", *T, "--out", "c.json")
case("calibrate-control-empty", "empty", *CALIB, "--control", "empty.json", "--out", "c.json")
case("calibrate-control-text", "text", *CALIB, "--control", "text.laz", "--out", "c.json")
case("calibrate-control-binary", "text", *CALIB, "--control", "s1.laz", "--out", "c.json")
case("calibrate-control-nan", "nan", *CALIB, "--control", "control_nan.csv", "--out", "c.json")
case("calibrate-option-nan", "nan", *CALIB, "--out", "c.json", "--option", "max_distance=nan")
case("calibrate-gnss-nan", "nan", *CALIB, "--out", "c.json", "--gnss-sigma", "nan,0.03")
case("calibrate-tau-nan", "nan", *CALIB, "--out", "c.json", "--gnss-tau", "nan")
case("calibrate-iterations-0", "range", *CALIB, "--out", "c.json", "--option", "iterations=0")
case("calibrate-dt-neg", "range", *CALIB, "--out", "c.json", "--option", "dt=-1")
case("calibrate-gnss-neg", "range", *CALIB, "--out", "c.json", "--gnss-sigma", "-1,0.03")
case("calibrate-tau-zero", "range", *CALIB, "--out", "c.json", "--ins-tau", "0")
case("calibrate-option-unknown", "range", *CALIB, "--out", "c.json", "--option", "bogus=1")
case("calibrate-crs", "range", *CALIB, "--out", "c.json", "--crs", "EPSG:99999")
case("calibrate-dask-spec", "range", *CALIB, "--out", "c.json", "--dask", "nonsense")
case("calibrate-dask-workers", "range", *CALIB, "--out", "c.json", "--dask", "local:0")
case("calibrate-out-traj", "out_is_input", *CALIB, "--out", "traj.out")
case("calibrate-out-control", "out_is_input", *CALIB, "--control", "control.csv", "--out", "control.csv")
case("calibrate-out-strip", "out_is_input", *CALIB, "--out", "s1.laz")
case("calibrate-report-strip", "out_is_input", *CALIB, "--out", "c.json", "--report", "s2.laz")
case("calibrate-two-outputs", "two_outputs", *CALIB, "--out", "x.json", "--report", "x.json")
case("calibrate-out-folder", "folder", *CALIB, "--out", "adir")
case("calibrate-out-under-file", "folder", *CALIB, "--out", "afile/c.json")
case("calibrate-out-nodir", "folder", *CALIB, "--out", "nodir/c.json")
case("calibrate-report-nodir", "folder", *CALIB, "--out", "c.json", "--report", "nodir/r.html")
case("calibrate-unwritable", "unwritable", *CALIB, "--out", "ro/c.json")
case("calibrate-report-unwritable", "unwritable", *CALIB, "--out", "c.json", "--report", "ro/r.html")
case("calibrate-duplicate", "duplicate", "calibrate", "s1.laz", "s1.laz", *T, "--out", "c.json")
case("calibrate-duplicate-hardlink", "duplicate", "calibrate", "s1.laz", "hl.laz", *T, "--out", "c.json")
# -- apply -----------------------------------------------------------------------------------
for bad, cat in (("nope.laz", "missing"), ("empty.laz", "empty"), ("trunc.laz", "truncated"),
                 ("text.laz", "text"), ("zero.laz", "zero"), ("adir", "folder")):
    case(f"apply-{cat}", cat, "apply", *CAL, *T, bad, "o.laz")
for cal, cat in (("nope.json", "missing"), ("empty.json", "empty"), ("cal_nan.json", "nan"),
                 ("cal_text.json", "text"), ("cal_cov1.json", "range"), ("cal_trunc.json", "truncated"),
                 ("cal_list.json", "text"), ("cal_status.json", "range")):
    case(f"apply-calibration-{Path(cal).stem}", cat, "apply", "--calibration", cal, *T, "s1.laz", "o.laz")
case("apply-gpstime-nan", "nan", "apply", *CAL, *T, "nan_t.laz", "o.laz")
case("apply-crs", "range", "apply", *CAL, *T, "s1.laz", "o.laz", "--crs", "EPSG:99999")
case("apply-out-input", "out_is_input", "apply", *CAL, *T, "s1.laz", "s1.laz")
case("apply-out-calibration", "out_is_input", "apply", *CAL, *T, "s1.laz", "cal.json")
case("apply-out-traj", "out_is_input", "apply", *CAL, *T, "s1.laz", "traj.out")
case("apply-out-hardlink", "out_is_input", "apply", *CAL, *T, "s1.laz", "hl.laz")
case("apply-sidecar-calibration", "out_is_input", "apply", "--calibration", "k.laz.covsets.json", *T, "s1.laz",
     "k.laz", "--covariance-sets")
case("apply-out-folder", "folder", "apply", *CAL, *T, "s1.laz", "adir")
case("apply-out-under-file", "folder", "apply", *CAL, *T, "s1.laz", "afile/o.laz")
case("apply-unwritable", "unwritable", "apply", *CAL, *T, "s1.laz", "ro/o.laz")
# -- quality ---------------------------------------------------------------------------------
QUAL = ["quality", "s1.laz", "s2.laz"]
for bad, cat in (("nope.laz", "missing"), ("empty.laz", "empty"), ("trunc.laz", "truncated"),
                 ("text.laz", "text"), ("zero.laz", "zero"), ("adir", "folder")):
    case(f"quality-{cat}", cat, "quality", "s1.laz", bad, "--out", "q.json")
case("quality-control-missing", "missing", *QUAL, "--control", "nope.csv", "--out", "q.json")
case("quality-gpstime-nan", "nan", "quality", "s1.laz", "nan_t.laz", *T, *CAL, "--out", "q.json")
case("quality-control-text", "text", *QUAL, "--control", "text.laz", "--out", "q.json")
case("quality-control-nan", "nan", *QUAL, "--control", "control_nan.csv", "--out", "q.json")
case("quality-maxdist-nan", "nan", *QUAL, "--out", "q.json", "--max-distance", "nan")
case("quality-line-nan", "nan", *QUAL, "--out", "q.json", "--profiles", "pdir", "--profile-line", "nan", "0", "1", "1")
case("quality-overlap-range", "range", *QUAL, "--out", "q.json", "--min-overlap", "2")
case("quality-maxpoints-0", "range", *QUAL, "--out", "q.json", "--max-points", "0")
case("quality-width-neg", "range", *QUAL, "--out", "q.json", "--profiles", "pdir", "--profile-width", "-1")
case("quality-nprofiles-0", "range", *QUAL, "--out", "q.json", "--profiles", "pdir", "--n-profiles", "0")
case("quality-out-strip", "out_is_input", *QUAL, "--out", "s1.laz")
case("quality-report-control", "out_is_input", *QUAL, "--control", "control.csv", "--report", "control.csv")
case("quality-out-calibration", "out_is_input", *QUAL, *T, *CAL, "--out", "cal.json")
case("quality-out-traj", "out_is_input", *QUAL, *T, *CAL, "--report", "traj.out")
case("quality-two-outputs", "two_outputs", *QUAL, "--out", "q.json", "--report", "q.json")
case("quality-profiles-file", "folder", *QUAL, "--out", "q.json", "--profiles", "afile")
case("quality-out-folder", "folder", *QUAL, "--out", "adir")
case("quality-report-nodir", "folder", *QUAL, "--out", "q.json", "--report", "nodir/q.html")
case("quality-unwritable", "unwritable", *QUAL, "--out", "q.json", "--report", "ro/q.html")
case("quality-duplicate", "duplicate", "quality", "s1.laz", "s1.laz", "--out", "q.json")
case("quality-corrected-duplicate", "duplicate", *QUAL, "--corrected", "s1.laz", "s1.laz", "--out", "q.json")
case("quality-corrected-count", "range", *QUAL, "--corrected", "s1.laz", "--out", "q.json")
# -- intensity -------------------------------------------------------------------------------
for bad, cat in (("nope.laz", "missing"), ("empty.laz", "empty"), ("trunc.laz", "truncated"),
                 ("text.laz", "text"), ("zero.laz", "zero"), ("adir", "folder")):
    case(f"intensity-{cat}", cat, "intensity", bad, "o.laz", *T)
INT = ["intensity", "s1.laz", "o.laz", *T]
case("intensity-gpstime-nan", "nan", "intensity", "nan_t.laz", "o.laz", *T)
case("intensity-visibility-nan", "nan", *INT, "--visibility", "nan")
case("intensity-temperature-nan", "nan", *INT, "--temperature", "nan")
case("intensity-humidity-150", "range", *INT, "--humidity", "150")
case("intensity-humidity-neg", "range", *INT, "--humidity", "-5")
case("intensity-temperature-300", "range", *INT, "--temperature", "-300")
case("intensity-pressure-0", "range", *INT, "--pressure", "0")
case("intensity-visibility-neg", "range", *INT, "--visibility", "-1")
case("intensity-wavelength-0", "range", *INT, "--wavelength", "0")
case("intensity-incidence-95", "range", *INT, "--max-incidence", "95")
case("intensity-normal-cell-neg", "range", *INT, "--normal-cell", "-1")
case("intensity-refrange-0", "range", *INT, "--reference-range", "0")
case("intensity-prf-neg", "range", *INT, "--prf", "-100")
case("intensity-out-input", "out_is_input", "intensity", "s1.laz", "s1.laz", *T)
case("intensity-out-traj", "out_is_input", "intensity", "s1.laz", "traj.out", *T)
case("intensity-out-folder", "folder", "intensity", "s1.laz", "adir", *T)
case("intensity-out-under-file", "folder", "intensity", "s1.laz", "afile/o.laz", *T)
case("intensity-unwritable", "unwritable", "intensity", "s1.laz", "ro/o.laz", *T)
# -- raster ----------------------------------------------------------------------------------
for bad, cat in (("nope.laz", "missing"), ("empty.laz", "empty"), ("trunc.laz", "truncated"),
                 ("text.laz", "text"), ("zero.laz", "zero"), ("adir", "folder")):
    case(f"raster-{cat}", cat, "raster", bad, "--dsm", "d.tif")
RAS = ["raster", "s1.laz", "--dsm", "d.tif"]
case("raster-resolution-nan", "nan", *RAS, "--resolution", "nan")
case("raster-nodata-nan", "nan", *RAS, "--nodata", "nan")
case("raster-bounds-nan", "nan", *RAS, "--bounds", "0", "0", "nan", "10")
case("raster-resolution-0", "range", *RAS, "--resolution", "0")
case("raster-resolution-neg", "range", *RAS, "--resolution", "-1")
case("raster-fill-neg", "range", *RAS, "--fill", "-1")
case("raster-radius-0", "range", *RAS, "--radius", "0")
case("raster-window-neg", "range", "raster", "s1.laz", "--ndsm", "n.tif", "--ground-window", "-5")
case("raster-bounds-inverted", "range", *RAS, "--bounds", "10", "10", "0", "0")
case("raster-crs", "range", *RAS, "--crs", "EPSG:99999")
case("raster-intensity-dim", "range", *RAS, "--intensity", "i.tif", "--intensity-dim", "bogus")
case("raster-out-input", "out_is_input", "raster", "s1.laz", "--dsm", "s1.laz")
case("raster-two-outputs", "two_outputs", *RAS, "--intensity", "d.tif")
case("raster-out-folder", "folder", "raster", "s1.laz", "--dsm", "adir")
case("raster-intensity-nodir", "folder", *RAS, "--intensity", "nodir/i.tif")
case("raster-unwritable", "unwritable", *RAS, "--intensity", "ro/i.tif")
case("raster-duplicate", "duplicate", "raster", "s1.laz", "s1.laz", "--dsm", "d.tif")
# -- classify --------------------------------------------------------------------------------
CLS = ["classify", "h.tif", "i.tif", "--training", "train.tif"]
for bad, cat in (("nope.tif", "missing"), ("empty.tif", "empty"), ("trunc.tif", "truncated"),
                 ("text.tif", "text"), ("adir", "folder")):
    case(f"classify-{cat}", cat, "classify", "h.tif", bad, "--training", "train.tif", "--out", "cl.tif")
case("classify-training-missing", "missing", "classify", "h.tif", "i.tif", "--training", "nope.tif",
     "--out", "cl.tif")
case("classify-reject-nan", "nan", *CLS, "--out", "cl.tif", "--reject", "nan")
case("classify-prior-nan", "nan", *CLS, "--out", "cl.tif", "--priors", "1=nan,2=0.5")
case("classify-reject-range", "range", *CLS, "--out", "cl.tif", "--reject", "1.5")
case("classify-prior-neg", "range", *CLS, "--out", "cl.tif", "--priors", "1=-1,2=0.5")
case("classify-out-input", "out_is_input", *CLS, "--out", "h.tif")
case("classify-out-training", "out_is_input", *CLS, "--out", "train.tif")
case("classify-signatures-input", "out_is_input", *CLS, "--out", "cl.tif", "--signatures", "i.tif")
case("classify-two-outputs", "two_outputs", *CLS, "--out", "cl.tif", "--signatures", "cl.tif")
case("classify-out-folder", "folder", *CLS, "--out", "adir")
case("classify-signatures-nodir", "folder", *CLS, "--out", "cl.tif", "--signatures", "nodir/s.json")
case("classify-unwritable", "unwritable", *CLS, "--out", "cl.tif", "--signatures", "ro/s.json")
case("classify-duplicate", "duplicate", "classify", "h.tif", "h.tif", "--training", "train.tif", "--out", "cl.tif")
# -- accuracy --------------------------------------------------------------------------------
for bad, cat in (("nope.tif", "missing"), ("empty.tif", "empty"), ("trunc.tif", "truncated"),
                 ("text.tif", "text"), ("adir", "folder")):
    case(f"accuracy-{cat}", cat, "accuracy", bad, "--check", "check.gpkg", "--json", "a.json")
case("accuracy-check-missing", "missing", "accuracy", "train.tif", "--check", "nope.gpkg", "--json", "a.json")
case("accuracy-check-text", "text", "accuracy", "train.tif", "--check", "text.laz", "--json", "a.json")
case("accuracy-check-empty", "empty", "accuracy", "train.tif", "--check", "empty.gpkg", "--json", "a.json")
case("accuracy-out-check", "out_is_input", "accuracy", "train.tif", "--check", "check.gpkg", "--json", "check.gpkg")
case("accuracy-out-classes", "out_is_input", "accuracy", "train.tif", "--check", "check.gpkg", "--json", "train.tif")
case("accuracy-out-folder", "folder", "accuracy", "train.tif", "--check", "check.gpkg", "--json", "adir")
case("accuracy-out-under-file", "folder", "accuracy", "train.tif", "--check", "check.gpkg", "--json", "afile/a.json")
case("accuracy-unwritable", "unwritable", "accuracy", "train.tif", "--check", "check.gpkg", "--json", "ro/a.json")
# -- tpu -------------------------------------------------------------------------------------
for bad, cat in (("nope.laz", "missing"), ("empty.laz", "empty"), ("trunc.laz", "truncated"),
                 ("text.laz", "text"), ("zero.laz", "zero"), ("adir", "folder")):
    case(f"tpu-{cat}", cat, "tpu", bad, "o.laz", *T, "-u", "unc.json")
TPU = ["tpu", "s1.laz", "o.laz", *T]
case("tpu-gpstime-nan", "nan", "tpu", "nan_t.laz", "o.laz", *T, "-u", "unc.json")
case("tpu-unc-missing", "missing", *TPU, "-u", "nope.json")
case("tpu-unc-empty", "empty", *TPU, "-u", "empty.json")
case("tpu-unc-text", "text", *TPU, "-u", "text.laz")
case("tpu-unc-nan", "nan", *TPU, "-u", "unc_nan.json")
case("tpu-unc-zero", "range", *TPU, "-u", "unc_zero.json")
case("tpu-unc-neg", "range", *TPU, "-u", "unc_neg.json")
case("tpu-step-nan", "nan", *TPU, "-u", "unc.json", "--covariance-sets", "--set-step", "nan")
case("tpu-step-0", "range", *TPU, "-u", "unc.json", "--covariance-sets", "--set-step", "0")
case("tpu-crs", "range", *TPU, "-u", "unc.json", "--crs", "EPSG:99999")
case("tpu-out-input", "out_is_input", "tpu", "s1.laz", "s1.laz", *T, "-u", "unc.json")
case("tpu-out-unc", "out_is_input", "tpu", "s1.laz", "unc.json", *T, "-u", "unc.json")
case("tpu-out-traj", "out_is_input", "tpu", "s1.laz", "traj.out", *T, "-u", "unc.json")
case("tpu-sidecar-unc", "out_is_input", "tpu", "s1.laz", "u.laz", *T, "-u", "u.laz.covsets.json", "--covariance-sets")
case("tpu-out-folder", "folder", "tpu", "s1.laz", "adir", *T, "-u", "unc.json")
case("tpu-out-under-file", "folder", "tpu", "s1.laz", "afile/o.laz", *T, "-u", "unc.json")
case("tpu-unwritable", "unwritable", "tpu", "s1.laz", "ro/o.laz", *T, "-u", "unc.json")
# -- trajectory (rebuild from multiple returns) ----------------------------------------------
for bad, cat in (("nope.laz", "missing"), ("empty.laz", "empty"), ("trunc.laz", "truncated"),
                 ("text.laz", "text"), ("zero.laz", "zero"), ("adir", "folder")):
    case(f"trajectory-{cat}", cat, "trajectory", bad, "--out", "rt.csv")
TRJ = ["trajectory", "s1.laz", "--out", "rt.csv"]
case("trajectory-rate-nan", "nan", *TRJ, "--rate", "nan")
case("trajectory-knots-0", "range", *TRJ, "--knot-spacing", "0")
case("trajectory-gap-neg", "range", *TRJ, "--gap", "-1")
case("trajectory-min-pulses", "range", *TRJ, "--min-pulses", "0")
case("trajectory-crs", "range", *TRJ, "--crs", "EPSG:99999")
case("trajectory-compare-missing", "missing", *TRJ, "--compare", "nope.out")
case("trajectory-out-input", "out_is_input", "trajectory", "s1.laz", "--out", "s1.laz")
case("trajectory-out-compare", "out_is_input", "trajectory", "s1.laz", "--out", "traj.out", "--compare", "traj.out")
case("trajectory-out-folder", "folder", "trajectory", "s1.laz", "--out", "adir")
case("trajectory-out-nodir", "folder", "trajectory", "s1.laz", "--out", "nodir/rt.csv")
case("trajectory-unwritable", "unwritable", "trajectory", "s1.laz", "--out", "ro/rt.csv")
case("trajectory-duplicate", "duplicate", "trajectory", "s1.laz", "s1.laz", "--out", "rt.csv")
# -- simulate --------------------------------------------------------------------------------
case("simulate-biases-missing", "missing", "simulate", "--out", "sim", "--biases", "nope.json")
case("simulate-biases-text", "text", "simulate", "--out", "sim", "--biases", "text.laz")
case("simulate-biases-empty", "empty", "simulate", "--out", "sim", "--biases", "empty.json")
case("simulate-biases-nan", "nan", "simulate", "--out", "sim", "--biases", '{"dX": NaN}')
case("simulate-biases-inf", "nan", "simulate", "--out", "sim", "--biases", '{"dr": Infinity}')
case("simulate-biases-str", "range", "simulate", "--out", "sim", "--biases", '{"dr": "abc"}')
case("simulate-seed-neg", "range", "simulate", "--out", "sim", "--seed", "-1")
case("simulate-workers-0", "range", "simulate", "--out", "sim", "--workers", "0")
case("simulate-out-file", "folder", "simulate", "--out", "afile")
case("simulate-out-under-file", "folder", "simulate", "--out", "afile/sim")
case("simulate-out-biases", "out_is_input", "simulate", "--out", "bias.json", "--biases", "bias.json")
case("simulate-out-project", "out_is_input", "simulate", "--out", ".")
case("simulate-unwritable", "unwritable", "simulate", "--out", "ro/sim")
# -- pipeline --------------------------------------------------------------------------------
case("pipeline-missing", "missing", "pipeline", "run", "nope.json")
case("pipeline-empty", "empty", "pipeline", "run", "empty.json")
case("pipeline-truncated", "truncated", "pipeline", "run", "pipe_trunc.json")
case("pipeline-laz", "text", "pipeline", "run", "s1.laz")
case("pipeline-check-laz", "text", "pipeline", "check", "s1.laz")
case("pipeline-reader-missing", "missing", "pipeline", "run", "pipe_missing.json")
case("pipeline-reader-zero", "zero", "pipeline", "run", "pipe.json", "--set", "readers.las.filename=zero.laz")
case("pipeline-reader-text", "text", "pipeline", "run", "pipe.json", "--set", "readers.las.filename=text.laz")
case("pipeline-writer-reader", "out_is_input", "pipeline", "run", "pipe_self.json")
case("pipeline-writer-set-reader", "out_is_input", "pipeline", "run", "pipe.json", "--set", "writers.las.filename=s1.laz")
case("pipeline-check-writer-reader", "out_is_input", "pipeline", "check", "pipe_self.json")
case("pipeline-metadata-input", "out_is_input", "pipeline", "run", "pipe.json", "--metadata", "pipe.json")
case("pipeline-two-outputs", "two_outputs", "pipeline", "run", "pipe.json", "--metadata", "pout.laz")
case("pipeline-metadata-nodir", "folder", "pipeline", "run", "pipe.json", "--metadata", "nodir/m.json")
case("pipeline-metadata-folder", "folder", "pipeline", "run", "pipe.json", "--metadata", "adir")
case("pipeline-folder", "folder", "pipeline", "run", "adir")
case("pipeline-unwritable", "unwritable", "pipeline", "run", "pipe.json", "--metadata", "ro/m.json")
case("pipeline-duplicate", "duplicate", "pipeline", "run", "pipe_dup.json")
# the lidarcal filters.python stages: pdalargs checked by the same rules and guard
REPO = Path(__file__).resolve().parents[1]
PINT = ["pipeline", "run", str(REPO / "pipelines" / "intensity.json"), "--backend", "embedded",
        "--set", "readers.las.filename=s1.laz", "--set", "writers.las.filename=pout.laz",
        "--set", "intensity.pdalargs.trajectory=traj.out"]
PCAL = ["pipeline", "run", str(REPO / "pipelines" / "calibrate.json"), "--backend", "embedded",
        "--set", "readers.las.filename=s1.laz", "--set", "calibrate.pdalargs.trajectory=traj.out"]
case("pipeline-stage-humidity", "range", *PINT, "--set", "intensity.pdalargs.humidity_pct=150")
case("pipeline-stage-temperature", "range", *PINT, "--set", "intensity.pdalargs.temperature_c=-300")
case("pipeline-stage-visibility-nan", "nan", *PINT, "--set", "intensity.pdalargs.visibility_km=nan")
case("pipeline-stage-traj-missing", "missing", *PINT, "--set", "intensity.pdalargs.trajectory=nope.out")
case("pipeline-stage-out-traj", "out_is_input", *PCAL, "--set", "calibrate.pdalargs.output=traj.out")
case("pipeline-stage-out-control", "out_is_input", *PCAL, "--set", "calibrate.pdalargs.control=control.csv",
     "--set", "calibrate.pdalargs.output=control.csv")
case("pipeline-stage-iterations-0", "range", *PCAL, "--set", "calibrate.pdalargs.output=c.json",
     "--set", "calibrate.pdalargs.iterations=0")
case("pipeline-stage-out-nodir", "folder", *PCAL, "--set", "calibrate.pdalargs.output=nodir/c.json")
# -- demo ------------------------------------------------------------------------------------
case("demo-out-file", "folder", "demo", "--preset", "small", "--out", "afile")
case("demo-seed-neg", "range", "demo", "--preset", "small", "--out", "dem", "--seed", "-1")
case("demo-unwritable", "unwritable", "demo", "--preset", "small", "--out", "ro/dem")
# -- argument errors are one line too ----------------------------------------------------------
case("cli-unknown-option", "range", "intensity", "s1.laz", "o.laz", *T, "--bogus")
case("cli-not-a-number", "text", "intensity", "s1.laz", "o.laz", *T, "--humidity", "wet")
case("cli-missing-argument", "missing", "calibrate", "s1.laz", "s2.laz", *T)

INPROCESS = [c for c in CASES if c[1] != "unwritable"]
UNWRITABLE = [c for c in CASES if c[1] == "unwritable"]


# -- the working folder ------------------------------------------------------------------------
def _write_vector(path, geoms, fld, values, srs_wkt):
    from osgeo import ogr, osr

    ogr.UseExceptions()
    ds = ogr.GetDriverByName("GPKG").CreateDataSource(str(path))
    srs = osr.SpatialReference()
    srs.ImportFromWkt(srs_wkt)
    lyr = ds.CreateLayer("layer", srs)
    lyr.CreateField(ogr.FieldDefn(fld, ogr.OFTInteger))
    for wkt, v in zip(geoms, values):
        f = ogr.Feature(lyr.GetLayerDefn())
        f.SetGeometry(ogr.CreateGeometryFromWkt(wkt))
        f.SetField(fld, int(v))
        lyr.CreateFeature(f)
    ds = None


def _calibration(value=0.0, status="estimated", cov=None) -> dict:
    from lidarcal.biasmodel import PARAM_NAMES

    params = {n: {"value": value, "sigma": 0.01, "status": status} for n in PARAM_NAMES}
    m = len(PARAM_NAMES)
    return {"software": "lidarcal", "kind": "calibration", "parameters": params,
            "covariance": (np.eye(m) * 1e-4).tolist() if cov is None else cov}


@pytest.fixture(scope="module")
def work(small_mission):
    """A world-readable folder (``nobody`` must read it) with good and hostile inputs."""
    import laspy
    from pyproj import CRS

    from lidarcal.raster import GridSpec, write_geotiff

    d = Path(tempfile.mkdtemp(prefix="lidarcal-hostile-", dir="/tmp"))
    os.chmod(d, 0o755)
    mission = Path(small_mission.out)
    shutil.copy(mission / "strip1.laz", d / "s1.laz")
    shutil.copy(mission / "strip2.laz", d / "s2.laz")
    shutil.copy(mission / "trajectory_sbet.out", d / "traj.out")
    shutil.copy(mission / "control.csv", d / "control.csv")
    os.link(d / "s1.laz", d / "hl.laz")
    (d / "traj_empty.out").write_bytes(b"")
    (d / "traj_trunc.out").write_bytes((d / "traj.out").read_bytes()[:1000])
    rows = (mission / "trajectory.csv").read_text().splitlines()
    for i in range(1, len(rows), 50):                   # every 50th position NaN
        f = rows[i].split(",")
        f[1] = "nan"
        rows[i] = ",".join(f)
    (d / "traj_nan.csv").write_text("\n".join(rows) + "\n")
    (d / "control_nan.csv").write_text("id,x,y,z\nA,nan,nan,50.0\nB,,,49.0\n")
    (d / "empty.laz").write_bytes(b"")
    (d / "trunc.laz").write_bytes((d / "s1.laz").read_bytes()[:3000])
    (d / "text.laz").write_text("X,Y,Z\n1,2,3\n")
    las = laspy.read(d / "s1.laz")
    zero = laspy.LasData(las.header)
    zero.points = las.points[:0]
    zero.write(d / "zero.laz")
    t = np.array(las.gps_time)
    t[::100] = np.nan                                   # a point cloud with NaN GPS times
    las.gps_time = t
    las.write(d / "nan_t.laz")
    (d / "empty.json").write_text("")
    (d / "cal.json").write_text(json.dumps(_calibration()))
    (d / "cal_nan.json").write_text(json.dumps(_calibration(float("nan"))))
    (d / "cal_text.json").write_text(json.dumps(_calibration("abc")))
    (d / "cal_cov1.json").write_text(json.dumps(_calibration(cov=[[1.0]])))
    (d / "cal_status.json").write_text(json.dumps(_calibration(status="maybe")))
    (d / "cal_trunc.json").write_text(json.dumps(_calibration())[:200])
    (d / "cal_list.json").write_text("[1, 2, 3]")
    unc = {"sensor_x": 0.02, "sensor_y": 0.02, "sensor_z": 0.04, "roll": 1e-5, "pitch": 1e-5, "yaw": 2e-5,
           "range": 0.02, "scan_angle": 1e-5}
    (d / "unc.json").write_text(json.dumps(unc))
    (d / "u.laz.covsets.json").write_text(json.dumps(unc))          # the sidecar name of output u.laz
    (d / "k.laz.covsets.json").write_text(json.dumps(_calibration()))
    (d / "unc_nan.json").write_text(json.dumps(dict(unc, range=float("nan"))))
    (d / "unc_zero.json").write_text("{}")
    (d / "unc_neg.json").write_text(json.dumps(dict(unc, range=-0.02)))
    (d / "bias.json").write_text('{"dr": 0.1}')
    wkt = CRS.from_epsg(32610).to_wkt()
    grid = GridSpec(500000.0, 5400000.0, 1.0, 30, 20, wkt)
    rng = np.random.default_rng(3)
    truth = np.ones(grid.shape, int)
    truth[:, 15:] = 2
    write_geotiff(d / "h.tif", np.choose(truth - 1, [10.0, 0.5]) + rng.normal(0, 0.5, grid.shape), grid)
    write_geotiff(d / "i.tif", np.choose(truth - 1, [30.0, 60.0]) + rng.normal(0, 3, grid.shape), grid)
    write_geotiff(d / "train.tif", truth.astype(np.uint8), grid, nodata=0)
    (d / "empty.tif").write_bytes(b"")
    (d / "text.tif").write_text("not a raster\n")
    (d / "trunc.tif").write_bytes((d / "h.tif").read_bytes()[:400])
    pts = [f"POINT({500000.5 + c} {5400019.5 - r})" for r, c in [(1, 1), (5, 20), (10, 3)]]
    _write_vector(d / "check.gpkg", pts, "class", [1, 2, 1], wkt)
    (d / "empty.gpkg").write_bytes(b"")
    pipe = {"pipeline": ["s1.laz", {"type": "writers.las", "filename": "pout.laz"}]}
    (d / "pipe.json").write_text(json.dumps(pipe))
    (d / "pipe_trunc.json").write_text(json.dumps(pipe)[:25])
    (d / "pipe_missing.json").write_text(json.dumps({"pipeline": ["nope.laz", "pout.laz"]}))
    (d / "pipe_self.json").write_text(json.dumps({"pipeline": ["s1.laz", {"type": "writers.las",
                                                                          "filename": "s1.laz"}]}))
    (d / "pipe_dup.json").write_text(json.dumps({"pipeline": ["s1.laz", "s1.laz", {"type": "filters.merge"},
                                                              "pout.laz"]}))
    (d / "adir").mkdir()
    (d / "afile").write_text("a file, not a folder\n")
    (d / "ro").mkdir()
    for p in d.rglob("*"):
        os.chmod(p, 0o755 if p.is_dir() else 0o644)
    pristine = Path(tempfile.mkdtemp(prefix="lidarcal-hostile-pristine-"))
    shutil.copytree(d, pristine, dirs_exist_ok=True, copy_function=shutil.copy2)
    ORIGINAL.clear()
    ORIGINAL.update(snapshot(d))
    ORIGINAL["__pristine__"] = str(pristine)
    yield d
    shutil.rmtree(d, ignore_errors=True)
    shutil.rmtree(pristine, ignore_errors=True)


ORIGINAL: dict = {}


def restore(d: Path) -> None:
    """Put the working folder back as the fixture made it (after a case that failed: so that one
    broken case cannot change the next ones' inputs)."""
    now = snapshot(d)
    if all(now.get(k) == v for k, v in ORIGINAL.items() if k != "__pristine__") and set(now) <= set(ORIGINAL):
        return
    pristine = Path(ORIGINAL["__pristine__"])
    for k in sorted(set(now) - set(ORIGINAL), key=len, reverse=True):
        p = d / k
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p, ignore_errors=True)
        elif p.exists() or p.is_symlink():
            p.unlink()
    for k, v in ORIGINAL.items():
        if k != "__pristine__" and v != "dir" and now.get(k) != v:
            (d / k).unlink(missing_ok=True)
            shutil.copy2(pristine / k, d / k)
    if not (d / "hl.laz").samefile(d / "s1.laz"):   # hl.laz is a hard link of s1.laz
        (d / "hl.laz").unlink()
        os.link(d / "s1.laz", d / "hl.laz")


def snapshot(d: Path) -> dict:
    """Every file and folder under ``d`` (hidden ones too) -> SHA-1 of its bytes ('dir' for folders)."""
    out = {}
    for root, dirs, files in os.walk(d):
        for n in dirs:
            out[os.path.relpath(os.path.join(root, n), d)] = "dir"
        for n in files:
            p = os.path.join(root, n)
            with open(p, "rb") as fh:
                out[os.path.relpath(p, d)] = hashlib.sha1(fh.read()).hexdigest()
    return out


def _record(rc, err, before, after, cid):
    """With $LIDARCAL_HOSTILE_LOG set, append the raw outcome of a case (JSON lines): how the
    before/after counts of issue 13 were measured (docs/inputs-outputs.md)."""
    log = os.environ.get("LIDARCAL_HOSTILE_LOG")
    if not log:
        return
    lines = [ln for ln in err.splitlines() if ln.strip()]
    changed = sorted(k for k in before if after.get(k) != before[k])
    rec = {"case": cid, "rc": rc, "lines": len(lines), "traceback": "Traceback" in err,
           "new": sorted(set(after) - set(before)), "changed": changed,
           "inputs_changed": [k for k in changed if k in ORIGINAL],
           "last": lines[-1][:200] if lines else ""}
    with open(log, "a") as fh:
        fh.write(json.dumps(rec) + "\n")


def check_outcome(rc, err: str, before: dict, after: dict, cid: str):
    _record(rc, err, before, after, cid)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2, f"{cid}: exit code {rc}, stderr {err!r}"
    assert "Traceback" not in err, f"{cid}: traceback\n{err}"
    errors = [ln for ln in lines if ln.startswith("lidarcal: error: ")]
    assert len(errors) == 1 and lines[-1] == errors[0], f"{cid}: not one error line: {lines!r}"
    # anything before it is a logged warning (e.g. dropped records), never a usage block
    assert all(ln.startswith("WARNING ") for ln in lines[:-1]), f"{cid}: extra lines {lines[:-1]!r}"
    # a deliberate message, not the last-resort line for an exception nobody foresaw
    assert "an unexpected input" not in errors[0], f"{cid}: {errors[0]}"
    new = sorted(set(after) - set(before))
    assert not new, f"{cid}: new files {new}"
    changed = sorted(k for k in before if after.get(k) != before[k])
    assert not changed, f"{cid}: inputs changed or removed {changed}"


@pytest.mark.parametrize("cid,category,argv", INPROCESS, ids=[c[0] for c in INPROCESS])
def test_hostile_input(work, cid, category, argv, monkeypatch, capsys):
    from lidarcal.cli import main

    monkeypatch.chdir(work)
    monkeypatch.setenv("LIDARCAL_PROGRESS", "")
    before = snapshot(work)
    tb = ""
    try:
        rc = main(argv + ["--no-progress"])
    except SystemExit as exc:  # argparse, if it ever escapes main
        rc = exc.code
    except Exception:          # an escaped exception is the traceback the user would see
        import traceback

        rc, tb = 99, traceback.format_exc()
    err = capsys.readouterr().err + tb
    try:
        check_outcome(rc, err, before, snapshot(work), cid)
    finally:
        restore(work)


_RUNNER = r"""
import io, json, sys, contextlib
from lidarcal.cli import main
out = []
for argv in json.loads(sys.argv[1]):
    buf = io.StringIO()
    with contextlib.redirect_stderr(buf), contextlib.redirect_stdout(io.StringIO()):
        try:
            rc = main(argv)
        except SystemExit as exc:
            rc = exc.code
        except BaseException as exc:
            import traceback
            traceback.print_exc(file=buf)
            rc = 99
    out.append([rc, buf.getvalue()])
print(json.dumps(out))
"""


def _as_nobody() -> list:
    if os.geteuid() != 0:
        return []          # not root: a read-only folder is read-only for this user already
    for tool in (["setpriv", "--reuid=nobody", "--regid=nogroup", "--clear-groups"], ["runuser", "-u", "nobody", "--"]):
        if shutil.which(tool[0]):
            return tool
    return None


@pytest.fixture(scope="module")
def unwritable_results(work):
    prefix = _as_nobody()
    if prefix is None:
        pytest.skip("running as root without setpriv/runuser: cannot make a folder unwritable")
    ro = work / "ro"
    os.chmod(ro, 0o555)
    mpl = tempfile.mkdtemp(prefix="lidarcal-mpl-")
    os.chmod(mpl, 0o777)
    env = dict(os.environ, MPLCONFIGDIR=mpl, HOME=mpl, LIDARCAL_PROGRESS="")
    argvs = [argv + ["--no-progress"] for _cid, _cat, argv in UNWRITABLE]
    before = snapshot(work)
    proc = subprocess.run(prefix + [sys.executable, "-c", _RUNNER, json.dumps(argvs)], cwd=work, env=env,
                          capture_output=True, text=True, timeout=300)
    after = snapshot(work)
    shutil.rmtree(mpl, ignore_errors=True)
    os.chmod(ro, 0o755)
    if proc.returncode != 0:
        if "Permission denied" in proc.stderr and not proc.stdout:
            pytest.skip(f"the unprivileged user cannot run the test interpreter: {proc.stderr[-300:]}")
        raise AssertionError(proc.stderr[-3000:])
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    return {c[0]: r for c, r in zip(UNWRITABLE, res)}, before, after


@pytest.mark.parametrize("cid,category,argv", UNWRITABLE, ids=[c[0] for c in UNWRITABLE])
def test_unwritable_folder(unwritable_results, cid, category, argv):
    results, before, after = unwritable_results
    rc, err = results[cid]
    check_outcome(rc, err, before, after, cid)
    assert "ro" in err and ("cannot write" in err or "ermission" in err), err


def test_matrix_covers_every_command_and_category():
    from lidarcal.cli import build_parser

    commands = {c[2][0] for c in CASES}
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    assert set(sub.choices) <= commands, f"commands without hostile cases: {set(sub.choices) - commands}"
    cats = {c[1] for c in CASES}
    assert cats >= {"missing", "empty", "truncated", "text", "zero", "nan", "range", "out_is_input",
                    "two_outputs", "unwritable", "folder", "duplicate"}
    assert len({c[0] for c in CASES}) == len(CASES)


# -- the guard and the transaction themselves ----------------------------------------------------
def test_transaction_renames_all_outputs_together_or_none(tmp_path):
    from lidarcal.io.atomic import atomic_write_text, output_transaction

    (tmp_path / "a.txt").write_text("old a")
    with pytest.raises(RuntimeError):
        with output_transaction():
            atomic_write_text(tmp_path / "a.txt", "new a")
            atomic_write_text(tmp_path / "b.txt", "new b")
            assert (tmp_path / "a.txt").read_text() == "old a" and not (tmp_path / "b.txt").exists()
            raise RuntimeError("second output failed")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt"]
    assert (tmp_path / "a.txt").read_text() == "old a"
    with output_transaction():
        atomic_write_text(tmp_path / "a.txt", "new a")
        atomic_write_text(tmp_path / "b.txt", "new b")
    assert (tmp_path / "a.txt").read_text() == "new a" and (tmp_path / "b.txt").read_text() == "new b"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt", "b.txt"]


def test_guard_refuses_symlinked_and_hardlinked_outputs(tmp_path):
    from lidarcal.errors import InputError
    from lidarcal.io.outputs import guard

    src = tmp_path / "in.laz"
    src.write_bytes(b"x")
    (tmp_path / "link.laz").symlink_to(src)
    os.link(src, tmp_path / "hard.laz")
    for out in ("link.laz", "hard.laz", "sub/../in.laz"):
        (tmp_path / "sub").mkdir(exist_ok=True)
        with pytest.raises(InputError, match="input"):
            guard(inputs=[("input", str(src))], outputs=[("output", str(tmp_path / out))])
    guard(inputs=[("input", str(src))], outputs=[("output", str(tmp_path / "new.laz"))])


def test_options_ranges_closed_form():
    from lidarcal.errors import InputError
    from lidarcal.options import AtmosphereOptions, IntensityOptions, validate

    assert AtmosphereOptions(humidity_pct=100.0).humidity_pct == 100.0
    assert AtmosphereOptions(temperature_c=-273.0).temperature_c == -273.0
    for kw in ({"humidity_pct": 100.5}, {"humidity_pct": -0.1}, {"temperature_c": -273.15},
               {"pressure_kpa": 0.0}, {"visibility_km": float("nan")}, {"wavelength_um": float("inf")}):
        with pytest.raises(InputError):
            AtmosphereOptions(**kw)
    with pytest.raises(InputError, match="max_incidence_deg"):
        IntensityOptions(max_incidence_deg=90.0)
    assert validate({"iterations": "3", "resolution": "0.5"}) == {"iterations": 3, "resolution": 0.5}
    with pytest.raises(InputError, match="whole number"):
        validate({"iterations": 2.5})
    with pytest.raises(InputError, match="out of range"):
        validate({"position_sigma_m": (0.02, -0.01, 0.03)})


def test_dropped_control_points_counted(small_mission):
    """NaN and out-of-strip control points: counted (ids too) for the warning and the metadata."""
    from lidarcal.cli.common import dropped_control
    from lidarcal.io.control import ControlPoints
    from lidarcal.io.las import read_las

    s = read_las(Path(small_mission.out) / "strip1.laz")
    c = s.xyz[[0, s.n // 2]]
    xyz = np.vstack([c, [[np.nan, c[0, 1], c[0, 2]], [c[0, 0] + 5000.0, c[0, 1], c[0, 2]],
                         [c[1, 0], c[1, 1], np.nan]]])
    cp = ControlPoints(np.array(["a", "b", "nan_x", "far", "nan_z"]), xyz)
    d = dropped_control(cp, [s])
    assert d["control_total"] == 5 and d["control_nan"] == 2 and d["control_outside"] == 1
    assert d["control_nan_ids"] == ["nan_x", "nan_z"] and d["control_outside_ids"] == ["far"]
    assert "3 of 5 control points are not used" in d["message"]


def test_pipeline_outputs_staged_until_metadata_written(work, tmp_path, monkeypatch, capsys):
    """A good pipeline run still writes its writer output and the metadata (renamed together)."""
    from lidarcal.cli import main

    monkeypatch.chdir(work)
    pipe = tmp_path / "p.json"
    pipe.write_text(json.dumps({"pipeline": [str(work / "s1.laz"),
                                             {"type": "writers.las", "filename": str(tmp_path / "o.laz")}]}))
    rc = main(["pipeline", "run", str(pipe), "--backend", "embedded", "--metadata", str(tmp_path / "m.json"),
               "--no-progress"])
    assert rc == 0, capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.json", "o.laz", "p.json"]


# -- the Processing algorithms: QgsProcessingException, nothing written ---------------------------
QGIS_CASES = [
    ("dsm-duplicate", "dsm", {"STRIPS": ["s1.laz", "s1.laz"], "OUTPUT": "d.tif"}),
    ("dsm-cell-nan", "dsm", {"STRIPS": ["s1.laz"], "CELL": float("nan"), "OUTPUT": "d.tif"}),
    ("dsm-out-input", "dsm", {"STRIPS": ["s1.laz", "s2.laz"], "OUTPUT": "s2.laz"}),
    ("dsm-out-nodir", "dsm", {"STRIPS": ["s1.laz"], "OUTPUT": "nodir/d.tif"}),
    ("classify-out-input", "classify", {"RASTERS": ["h.tif", "i.tif"], "TRAINING_RASTER": "train.tif",
                                        "OUTPUT": "h.tif"}),
    ("accuracy-out-under-file", "accuracy", {"CLASSIFICATION": "train.tif", "REFERENCE_RASTER": "train.tif",
                                             "OUTPUT": "afile/r.html"}),
]


@pytest.mark.parametrize("cid,alg,params", QGIS_CASES, ids=[c[0] for c in QGIS_CASES])
def test_processing_algorithms_refuse(work, cid, alg, params, monkeypatch):
    pytest.importorskip("qgis.core")
    sys.path.insert(0, str(REPO / "tests"))
    sys.path.insert(0, str(REPO))
    import qgis_harness
    from qgis.core import QgsProcessingException

    qgis_harness.start_qgis()
    import processing
    import qgis_plugin
    from qgis.core import QgsApplication

    plug = None
    if QgsApplication.processingRegistry().providerById("lidarcal") is None:
        plug = qgis_plugin.classFactory(qgis_harness.StubIface())
        plug.initGui()
    monkeypatch.chdir(work)
    absolute = {k: ([str(work / p) for p in v] if isinstance(v, list) else
                    (str(work / v) if isinstance(v, str) else v)) for k, v in params.items()}
    before = snapshot(work)
    try:
        with pytest.raises(QgsProcessingException) as exc:
            processing.run("lidarcal:" + alg, absolute)
        msg = str(exc.value)
        assert "\n" not in msg.strip() and "Traceback" not in msg, msg
        after = snapshot(work)
        assert sorted(set(after) - set(before)) == [] and all(after.get(k) == v for k, v in before.items())
    finally:
        restore(work)
        if plug is not None:   # leave the registry as found: test_qgis_plugin registers its own provider
            plug.unload()


def test_quality_counts_dropped_control_points(work, tmp_path, monkeypatch, capsys, caplog):
    """Control points with NaN or outside the strips: one warning and counts in quality.json."""
    from lidarcal.cli import main

    rows = (work / "control.csv").read_text().splitlines()
    (tmp_path / "ctrl.csv").write_text("\n".join(rows[:4] + ["BADNAN,,5455347.4,49.0", "FAR,1000.0,1000.0,49.0"])
                                       + "\n")
    monkeypatch.chdir(work)
    rc = main(["quality", "s1.laz", "s2.laz", "--control", str(tmp_path / "ctrl.csv"),
               "--out", str(tmp_path / "q.json"), "--max-points", "2000", "--no-progress"])
    assert rc == 0, capsys.readouterr().err
    q = json.loads((tmp_path / "q.json").read_text())
    d = q["control_before"]["dropped"]
    assert d["control_total"] == 5 and d["control_nan_ids"] == ["BADNAN"] and "FAR" in d["control_outside_ids"]
    assert any("control points are not used" in w for w in q["warnings"])
    assert any("control points are not used" in r.getMessage() for r in caplog.records)


def test_calibrate_counts_dropped_control_points_and_pairs(work, tmp_path, monkeypatch, capsys, caplog):
    """The same counts in calibration.json (inputs.dropped) and one warning (a cheap calibration:
    one iteration on few tiles; the numbers are not the point here)."""
    from lidarcal.cli import main

    rows = (work / "control.csv").read_text().splitlines()
    (tmp_path / "ctrl.csv").write_text("\n".join(rows[:4] + ["BADNAN,,5455347.4,49.0", "FAR,1000.0,1000.0,49.0"])
                                       + "\n")
    monkeypatch.chdir(work)
    fast = ["iterations=1", "max_tiles_per_pair=3", "nuisance=False", "max_points_per_pair=3000", "min_pairs=20"]
    rc = main(["calibrate", "s1.laz", "s2.laz", *T, "--control", str(tmp_path / "ctrl.csv"),
               "--out", str(tmp_path / "c.json"), "--no-progress"] + [a for o in fast for a in ("--option", o)])
    assert rc == 0, capsys.readouterr().err
    d = json.loads((tmp_path / "c.json").read_text())["inputs"]["dropped"]
    assert (d["control_total"], d["control_nan"], d["control_nan_ids"]) == (5, 1, ["BADNAN"])
    assert "FAR" in d["control_outside_ids"]
    assert d["pairs"]["candidates"] == 1 and d["pairs"]["used"] + d["pairs"]["without_correspondences"] == 1
    assert sum("control points are not used" in r.getMessage() for r in caplog.records) == 1


def test_verbose_adds_the_traceback_and_still_ends_in_one_error_line(work, monkeypatch, capsys):
    from lidarcal.cli import main

    monkeypatch.chdir(work)
    assert main(["geometry", "s1.laz", "s1.laz", *T, "-v"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert any(ln.startswith("Traceback") for ln in err)
    assert err[-1].startswith("lidarcal: error: output s1.laz is the input file s1.laz")
