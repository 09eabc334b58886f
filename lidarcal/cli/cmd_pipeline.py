"""``lidarcal pipeline``: run PDAL JSON pipelines (real PDAL when it imports, else the
embedded executor), check them, and find the installed filters.python stages."""
from __future__ import annotations

import json
import sys

from .common import add_common, progress_bar

#: pdalargs keys of the lidarcal filters.python stages that name files (pdal_filters/)
_PDALARGS_INPUTS = ("trajectory", "calibration", "control", "uncertainty")
_PDALARGS_OUTPUTS = ("output", "sets_output")


def _read_pipeline_text(path) -> None:
    """One clear line when the pipeline file is binary (e.g. a LAZ given by mistake) or not UTF-8."""
    from pathlib import Path

    from ..errors import InputError

    text = str(path)
    if text.lstrip().startswith(("{", "[")):
        return
    p = Path(text)
    if p.is_dir():
        raise InputError(f"pipeline {p} is a folder; give a PDAL JSON pipeline file")
    if not p.is_file():
        raise InputError(f"pipeline file {p} does not exist; give the path of a PDAL JSON pipeline")
    data = p.read_bytes()
    try:
        data.decode("utf-8")
    except UnicodeDecodeError:
        what = " (it is a LAS/LAZ point cloud)" if data[:4] == b"LASF" else ""
        raise InputError(f"{p} is not a JSON pipeline: it is not UTF-8 text{what}; give the pipeline's "
                         ".json file (point clouds go in its readers' filename)") from None


def _pipeline_files(stages, metadata=None, source=None, strict=True):
    """The output guard for a pipeline: readers' files and stage input files are inputs, writers'
    files, stage outputs and ``--metadata`` are outputs (checked before the pipeline runs)."""
    import json as _json

    from ..io.outputs import RunFiles

    rf = RunFiles()
    readers = []
    for s in stages:
        fn = s.options.get("filename")
        if s.type.startswith("readers.") and fn:
            readers.append(str(fn))
        elif s.type.startswith("writers.") and fn:
            rf.output(f"{s.key} filename", fn)
        if s.type == "filters.python":
            args = s.options.get("pdalargs")
            if isinstance(args, str):
                try:
                    args = _json.loads(args) if args.strip() else {}
                except ValueError:
                    args = {}
            if isinstance(args, dict):
                for k in _PDALARGS_INPUTS:
                    if isinstance(args.get(k), str) and args[k]:
                        rf.input(f"{s.key} pdalargs {k}", args[k])
                for k in _PDALARGS_OUTPUTS:
                    if isinstance(args.get(k), str) and args[k]:
                        rf.output(f"{s.key} pdalargs {k}", args[k])
    rf.input_list("reader filename", readers)
    if source is not None and not str(source).lstrip().startswith(("{", "[")):
        rf.input("pipeline", source)
    rf.output("--metadata", metadata)
    rf.check(inputs_exist=strict)
    if not strict:   # `pipeline check` of a template: its files need not exist yet
        return rf
    for s in stages:
        if s.type == "readers.las" and s.options.get("filename"):
            _check_las_header(s.options["filename"])
    return rf


def _check_las_header(path) -> None:
    """A reader's LAS/LAZ must open and hold points (read_las's rule), checked before running."""
    import laspy

    from ..errors import InputError

    try:
        with laspy.open(str(path)) as fh:
            n = fh.header.point_count
    except Exception as exc:  # laspy raises several types for non-LAS bytes
        raise InputError(f"reader filename {path} is not a readable LAS/LAZ file ({exc}); check the "
                         "file") from None
    if n == 0:
        raise InputError(f"reader filename {path} holds no points; give a point cloud with points")


def register(sub) -> None:
    p = sub.add_parser("pipeline", help="run PDAL JSON pipelines (PDAL or the embedded executor)",
                       description="Run a PDAL JSON pipeline with the PDAL Python bindings when they import, "
                                   "otherwise with lidarcal's embedded executor (readers.las, filters.merge, "
                                   "filters.range, filters.python, writers.las, writers.gdal only).")
    psub = p.add_subparsers(dest="pipeline_command", metavar="ACTION")

    r = psub.add_parser("run", help="run a pipeline")
    r.add_argument("file", help="pipeline JSON file")
    r.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override an option the PDAL way: readers.las.filename=..., stage.TAG.option=..., "
                        "TAG.option=..., TAG.pdalargs.KEY=... (repeatable)")
    r.add_argument("--backend", choices=("auto", "embedded", "pdal"), default="auto",
                   help="auto (default): PDAL when its Python bindings import, else embedded")
    r.add_argument("--metadata", default=None, help="write the stages' metadata to this JSON file")
    r.add_argument("--json", action="store_true", help="print a JSON summary")
    add_common(r)
    r.set_defaults(func=_run)

    v = psub.add_parser("check", help="parse a pipeline and check that the embedded executor can run it")
    v.add_argument("file")
    v.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    add_common(v)
    v.set_defaults(func=_check)

    s = psub.add_parser("stages", help="print the folder of the installed filters.python stages")
    add_common(s)
    s.set_defaults(func=_stages)
    p.set_defaults(func=lambda args: (p.print_help(), 1)[1])


def _run(args) -> int:
    from ..io.atomic import atomic_write_json
    from ..pipeline import run_pipeline

    from ..pipeline import parse_pipeline, pipeline_nodes

    _read_pipeline_text(args.file)
    rf = _pipeline_files(parse_pipeline(pipeline_nodes(args.file, args.overrides)), args.metadata, args.file)
    with rf.transaction():
        res = run_pipeline(args.file, overrides=args.overrides, backend=args.backend,
                           progress=None if args.no_progress else progress_bar("pipeline"))
        if args.metadata:
            atomic_write_json(args.metadata, res.metadata)
    summary = {"backend": res.backend, "points": res.count, "outputs": [str(o) for o in res.outputs]}
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(f"{res.count} points through the pipeline ({res.backend} backend)")
        for o in res.outputs:
            print(f"wrote {o}")
    return 0


def _check(args) -> int:
    from ..pipeline import parse_pipeline, pipeline_nodes
    from ..pipeline.executor import check_supported

    _read_pipeline_text(args.file)
    stages = parse_pipeline(pipeline_nodes(args.file, args.overrides))
    check_supported(stages)
    _pipeline_files(stages, source=args.file, strict=False)
    for s in stages:
        ins = ", ".join(i.key for i in s.inputs)
        print(f"{s.index:2d} {s.type:15s} {s.tag or '-':18s} <- {ins or '-'}")
    return 0


def _stages(args) -> int:
    from ..pipeline import stages_dir

    sys.stdout.write(f"{stages_dir()}\n")
    return 0
