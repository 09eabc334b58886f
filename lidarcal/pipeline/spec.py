"""Reading a PDAL JSON pipeline into a graph of stages, the way PDAL does.

Follows PDAL's ``PipelineReaderJSON`` (PDAL 2.x):

- the document is ``{"pipeline": [...]}`` or a bare list;
- a string is a filename; a stage without ``type`` is a reader when it is the first stage
  or not the last one, otherwise a writer; the driver is inferred from the extension;
- a reader filename with a glob pattern (``*``, ``?``, ``[``) expands into one reader per
  matching file (sorted); a pattern matching nothing stays a single (missing) file;
- stages are chained implicitly: readers accumulate as the pending inputs, a filter takes
  all pending inputs and becomes the only pending one, a writer takes them and clears them;
- ``"inputs"`` (a tag or a list of tags) replaces the pending inputs; readers may not have
  inputs; ``"tag"`` names a stage and must be unique;
- option values that are JSON objects or arrays are passed to the stage as JSON text
  (``pdalargs`` may therefore be written as an object).

Option substitution (PDAL ``pdal pipeline --readers.las.filename=... --stage.TAG.opt=...``)
is applied to the JSON *before* parsing, for the embedded executor and for real PDAL alike, so
both backends see the same pipeline (decision: PDAL's own command line applies substitutions
after the glob expansion; here a substituted reader filename may itself be a glob).
"""
from __future__ import annotations

import copy
import glob
import json
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import InputError

READER_BY_EXT = {".las": "readers.las", ".laz": "readers.las"}
WRITER_BY_EXT = {".las": "writers.las", ".laz": "writers.las", ".tif": "writers.gdal",
                 ".tiff": "writers.gdal"}


@dataclass
class StageSpec:
    index: int
    type: str
    options: dict
    tag: str = ""
    inputs: list = field(default_factory=list)    # list of StageSpec

    @property
    def key(self) -> str:
        return self.tag or self.type

    def __repr__(self):
        return f"StageSpec({self.index}, {self.type!r}, tag={self.tag!r})"


def load_pipeline_json(source) -> list:
    """The list of stage nodes of a pipeline given as a path, JSON text, dict or list."""
    if isinstance(source, (list, dict)):
        doc = copy.deepcopy(source)
    else:
        text = None
        if isinstance(source, Path) or (isinstance(source, str) and not source.lstrip().startswith(("{", "["))):
            path = Path(source)
            if not path.is_file():
                raise InputError(f"pipeline file {path} does not exist; give the path of a PDAL JSON pipeline")
            text = path.read_text(encoding="utf-8")
            where = str(path)
        else:
            text, where = str(source), "pipeline text"
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as exc:
            raise InputError(f"{where} is not valid JSON ({exc}); fix the pipeline file") from None
    if isinstance(doc, dict):
        if "pipeline" not in doc:
            raise InputError("JSON pipeline: root element is not a pipeline; write {\"pipeline\": [ ... ]}")
        doc = doc["pipeline"]
    if not isinstance(doc, list) or not doc:
        raise InputError("JSON pipeline: 'pipeline' must be a non-empty array of stages")
    return doc


def _infer_type(filename: str, is_reader: bool) -> str:
    ext = Path(filename).suffix.lower()
    table = READER_BY_EXT if is_reader else WRITER_BY_EXT
    if ext not in table:
        role = "reader" if is_reader else "writer"
        raise InputError(
            f"JSON pipeline: cannot infer a {role} for '{filename}' from its extension; the "
            f"embedded executor knows {', '.join(sorted(table))}; give an explicit \"type\" or "
            "install PDAL (conda install -c conda-forge pdal python-pdal) for other formats")
    return table[ext]


def apply_overrides(nodes: list, overrides) -> list:
    """Apply ``{"readers.las.filename": "a.laz", "stage.calib.pdalargs": "{...}",
    "calib.pdalargs.trajectory": "t.out"}`` (or a list of ``key=value`` strings) to the nodes.

    Key forms: ``<type>.<option>`` (every stage of that type, PDAL's ``--readers.las.filename``),
    ``stage.<tag>.<option>`` (PDAL's ``--stage.TAG.option``), ``<tag>.<option>`` (shorthand),
    and ``<tag-or-type>.pdalargs.<key>`` to set one key of a ``filters.python`` stage's
    ``pdalargs`` (the value is parsed as JSON when it is valid JSON, else kept as text).
    """
    if not overrides:
        return nodes
    if isinstance(overrides, dict):
        items = list(overrides.items())
    else:
        items = []
        for item in overrides:
            key, sep, value = str(item).lstrip("-").partition("=")
            if not sep:
                raise InputError(f"override '{item}' has no '='; write tag.option=value")
            items.append((key, value))
    nodes = [({"filename": n} if isinstance(n, str) else copy.deepcopy(n)) for n in nodes]
    last = len(nodes) - 1
    # make inferred types explicit so that type-keyed overrides find them
    for i, n in enumerate(nodes):
        if not n.get("type") and "filename" in n:
            try:
                n["type"] = _infer_type(n["filename"], i == 0 or i != last)
            except InputError:
                pass
    for key, value in items:
        parts = key.split(".")
        sub = None
        if "pdalargs" in parts[:-1]:
            j = parts.index("pdalargs")
            target, option, sub = ".".join(parts[:j]), "pdalargs", ".".join(parts[j + 1:])
        else:
            if len(parts) < 2:
                raise InputError(f"override '{key}' names no option; write tag.option=value or type.option=value")
            target, option = ".".join(parts[:-1]), parts[-1]
        by_tag = target[len("stage."):] if target.startswith("stage.") else None
        hits = []
        for n in nodes:
            if by_tag is not None:
                if n.get("tag") == by_tag:
                    hits.append(n)
            elif n.get("tag") == target or n.get("type") == target:
                hits.append(n)
        if not hits:
            tags = sorted(n["tag"] for n in nodes if n.get("tag"))
            types = sorted({n.get("type", "") for n in nodes} - {""})
            raise InputError(f"override '{key}': no stage has tag or type '{by_tag or target}'; "
                             f"tags: {', '.join(tags) or '(none)'}; types: {', '.join(types)}")
        for n in hits:
            if sub is None:
                n[option] = value
            else:
                args = n.get("pdalargs", {})
                if isinstance(args, str):
                    args = json.loads(args) if args.strip() else {}
                try:
                    args[sub] = json.loads(value)
                except (json.JSONDecodeError, TypeError):
                    args[sub] = value
                n["pdalargs"] = args
    return nodes


def _option_value(value):
    if isinstance(value, (dict, list)):
        return json.dumps(value)
    if value is None:
        return ""
    return value


def parse_pipeline(nodes: list) -> list:
    """List of :class:`StageSpec` (with ``inputs`` wired) from the stage nodes."""
    tags, stages, pending = {}, [], []
    last = len(nodes) - 1
    for i, node in enumerate(nodes):
        if isinstance(node, str):
            node = {"filename": node}
        elif not isinstance(node, dict):
            raise InputError(f"JSON pipeline: stage {i} is neither a filename nor an object")
        node = dict(node)
        stype = node.pop("type", "") or ""
        if not isinstance(stype, str):
            raise InputError("JSON pipeline: 'type' must be specified as a string")
        filename = node.pop("filename", "")
        tag = node.pop("tag", "") or ""
        if tag in tags:
            raise InputError(f"JSON pipeline: duplicate tag '{tag}'")
        specified = []
        if "inputs" in node:
            ins = node.pop("inputs")
            ins = [ins] if isinstance(ins, str) else ins
            if not isinstance(ins, list) or not all(isinstance(t, str) for t in ins):
                raise InputError("JSON pipeline: 'inputs' must be a string or an array of strings")
            for t in ins:
                if t not in tags:
                    raise InputError(f"JSON pipeline: invalid pipeline: undefined stage tag '{t}'")
                specified.append(tags[t])
            pending = list(specified)
        options = {k: _option_value(v) for k, v in node.items() if k != "plugin"}
        if (not stype and (i == 0 or i != last)) or stype.startswith("readers."):
            if specified:
                raise InputError(f"JSON pipeline: inputs not permitted for reader '{filename}'")
            stype = stype or _infer_type(filename, True)
            # directory order, unsorted, as PDAL 2.8's FileUtils::glob (filters.merge order and
            # writers.las '#' numbers follow it)
            files = glob.glob(filename) if glob.has_magic(filename) else []
            for path in files or [filename]:
                s = StageSpec(len(stages), stype, dict(options, filename=path), tag)
                stages.append(s)
                pending.append(s)
        elif not stype or stype.startswith("writers."):
            stype = stype or _infer_type(filename, False)
            s = StageSpec(len(stages), stype, dict(options, filename=filename), tag, list(pending))
            stages.append(s)
            pending = []
        else:
            if filename:
                options["filename"] = filename
            s = StageSpec(len(stages), stype, options, tag, list(pending))
            stages.append(s)
            pending = [s]
        if tag:
            tags[tag] = s
    return stages


def pipeline_nodes(source, overrides=None) -> list:
    """Stage nodes after overrides: what both backends run."""
    return apply_overrides(load_pipeline_json(source), overrides)
