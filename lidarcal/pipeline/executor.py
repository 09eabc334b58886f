"""The embedded executor: runs a PDAL JSON pipeline without PDAL, for the project's stages only.

Scope, honestly: ``readers.las``, ``filters.merge``, ``filters.range``, ``filters.python``,
``writers.las`` and ``writers.gdal``, with the options listed in their modules. Any other stage
is refused by name, and so is an option a stage here does not implement, with a message to
install PDAL. It is a test harness and a PDAL-less fallback, not a second PDAL.

Execution: every stage runs once (results are memoised). As in PDAL (``PipelineManager``),
only the first leaf (stage no one consumes) runs, with a warning when there are several:
chain writers (a writer passes its points on) to get several outputs. A filter gets the point views of all its inputs and, except
``filters.merge``, processes each view separately, as PDAL does. Stages never modify the views
they are given, so a stage feeding two consumers hands both the same points.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import InputError
from ..progress import check, tick
from . import stage_gdal, stage_las, stage_python, stage_range
from .spec import StageSpec, parse_pipeline

log = logging.getLogger(__name__)

SUPPORTED = {
    "readers.las": stage_las.READER_OPTIONS,
    "filters.merge": stage_range.MERGE_OPTIONS,
    "filters.range": stage_range.RANGE_OPTIONS,
    "filters.python": stage_python.PYTHON_OPTIONS,
    "writers.las": stage_las.WRITER_OPTIONS,
    "writers.gdal": stage_gdal.GDAL_OPTIONS,
}
#: options every PDAL stage accepts (filter_opts / common options)
COMMON_OPTIONS = {"user_data", "log", "option_file", "where", "where_merge"}


@dataclass
class PipelineResult:
    """What a run gives back, for both backends."""

    count: int                           # points in the leaf views
    views: list                          # leaf point views: list of dict name -> numpy array
    metadata: dict = field(default_factory=dict)   # stage key (tag or type) -> list of out_metadata
    backend: str = "embedded"
    outputs: list = field(default_factory=list)    # files written by writers


def check_supported(stages: list) -> None:
    for s in stages:
        if s.type not in SUPPORTED:
            raise InputError(
                f"stage '{s.type}' is not supported by lidarcal's embedded PDAL executor (it runs "
                f"only {', '.join(sorted(SUPPORTED))}); install PDAL and its Python bindings "
                "(conda install -c conda-forge pdal python-pdal) to run this pipeline")
        extra = set(s.options) - SUPPORTED[s.type] - COMMON_OPTIONS
        if extra:
            raise InputError(
                f"{s.type}: option(s) {', '.join(sorted(extra))} not supported by the embedded "
                f"executor (it knows {', '.join(sorted(SUPPORTED[s.type]))}); remove them or install PDAL")
        if s.options.get("where"):
            raise InputError(f"{s.type}: the 'where' option is not supported by the embedded executor; "
                             "use filters.range, or install PDAL")


def run_embedded(nodes: list, base_dirs=(), progress=None, cancel=None, strict=False) -> PipelineResult:
    """Run parsed stage nodes (see :func:`lidarcal.pipeline.spec.pipeline_nodes`).

    ``strict``: filters.python outputs must have exactly their dimension's dtype and ``ins``
    must be left unmodified (the stage contract; PDAL itself casts, and so does the default).
    """
    stages = parse_pipeline(nodes)
    check_supported(stages)
    consumed = {id(i) for s in stages for i in s.inputs}
    leaves = [s for s in stages if id(s) not in consumed]
    if len(leaves) > 1:                  # PDAL PipelineManager: only the first leaf runs
        log.warning("Pipeline has multiple leaf nodes; only the first (%s) will be run, as PDAL "
                    "does: chain the writers instead (a writer passes its points on)",
                    leaves[0].tag or leaves[0].type)
        leaves = leaves[:1]
    memo, metadata, outputs = {}, {}, []
    done = [0]

    def run(stage: StageSpec) -> list:
        if id(stage) in memo:
            return memo[id(stage)]
        views = []
        for inp in stage.inputs:
            views.extend(run(inp))
        check(cancel)
        t, o = stage.type, stage.options
        log.info("running %s%s on %d view(s)", t, f" ({stage.tag})" if stage.tag else "", len(views))
        if t == "readers.las":
            out = [stage_las.read_las_view(o)]
        elif t == "filters.merge":
            out = stage_range.filter_merge(views, o)
        elif t == "filters.range":
            out = stage_range.filter_range(views, o)
        elif t == "filters.python":
            py = stage_python.PythonStage(o, base_dirs)
            out = py.run(views, strict=strict)
            if py.metadata:
                metadata.setdefault(stage.key, []).extend(py.metadata)
        elif t == "writers.las":
            out = stage_las.write_las_views(views, o)
            outputs.append(Path(o["filename"]))
        else:  # writers.gdal
            out = stage_gdal.write_gdal(views, o)
            outputs.append(Path(o["filename"]))
        memo[id(stage)] = out
        done[0] += 1
        tick(progress, done[0] / len(stages), f"{t} done")
        return out

    leaf_views, seen = [], set()
    for leaf in leaves:
        for v in run(leaf):
            if id(v) not in seen:          # writers sharing one input give one set of points
                seen.add(id(v))
                leaf_views.append(v)
    return PipelineResult(sum(v.n for v in leaf_views), [dict(v.arrays) for v in leaf_views],
                          metadata, "embedded", outputs)
