"""Bridge between QGIS Processing and the lidarcal engine.

- :func:`ensure_engine_path` makes ``import lidarcal`` find the copy vendored inside the
  plugin folder (the installed zip) or, in a source checkout, the repository root.
- :func:`progress_for` / :func:`cancel_for` adapt ``QgsProcessingFeedback`` to the engine's
  ``progress(fraction, message)`` callable and ``cancel.check()`` token (docs/engine-api.md).
- :func:`engine_call` runs an engine call and turns ``LidarcalError`` and missing packages into
  ``QgsProcessingException`` with the engine's message (what was wrong, what to do).
"""
import importlib
import logging
import os
import sys

from qgis.core import QgsProcessingException

from . import deps

HERE = os.path.dirname(os.path.abspath(__file__))
log = logging.getLogger(__name__)


def ensure_engine_path():
    """Put the folder holding the ``lidarcal`` package on ``sys.path`` (vendored copy first)."""
    for folder in (HERE, os.path.dirname(HERE)):
        if os.path.isfile(os.path.join(folder, "lidarcal", "__init__.py")):
            if folder not in sys.path:
                sys.path.insert(0, folder)
            return folder
    return None


def engine(module, part="core"):
    """Import ``lidarcal.<module>`` after checking its packages; ImportError -> QgsProcessingException."""
    ensure_engine_path()
    try:
        deps.require(part)
    except ImportError as exc:
        raise QgsProcessingException(str(exc))
    name = "lidarcal" + ("." + module if module else "")
    try:
        return importlib.import_module(name)
    except ModuleNotFoundError as exc:
        missing_name = exc.name or str(exc)
        if missing_name == "lidarcal" or missing_name.startswith("lidarcal."):
            raise QgsProcessingException(
                "this lidarcal plugin has no engine module %s (%s); reinstall the plugin from a "
                "complete lidarcal-qgis zip" % (missing_name, exc))
        raise QgsProcessingException(deps.missing_message([missing_name.split(".")[0]]))


def progress_for(feedback, start=0.0, stop=1.0):
    """An engine progress callable that drives ``feedback`` between ``start`` and ``stop`` (0..1)."""
    state = {"last": None}

    def _progress(fraction, message=""):
        if feedback is None:
            return
        feedback.setProgress(100.0 * (start + (stop - start) * min(max(float(fraction), 0.0), 1.0)))
        if message and message != state["last"]:
            state["last"] = message
            feedback.setProgressText(str(message))
    _progress.feedback = feedback  # loops that get only the progress callable can still check cancel
    return _progress


class FeedbackCancel:
    """Engine cancel token that polls ``feedback.isCanceled()`` (lidarcal.progress.Cancel protocol)."""

    def __init__(self, feedback):
        self.feedback = feedback
        self.cancelled = False

    def cancel(self):
        self.cancelled = True

    def is_cancelled(self):
        return self.cancelled or bool(self.feedback is not None and self.feedback.isCanceled())

    def check(self):
        if self.is_cancelled():
            from lidarcal.errors import CancelledError
            raise CancelledError("cancelled by the user; nothing was written")


def cancel_for(feedback):
    return FeedbackCancel(feedback)


def engine_call(func, *args, **kwargs):
    """Call an engine function; engine errors become ``QgsProcessingException``."""
    ensure_engine_path()
    try:
        from lidarcal.errors import LidarcalError
    except ImportError:  # pragma: no cover - engine missing entirely
        LidarcalError = ()
    try:
        return func(*args, **kwargs)
    except QgsProcessingException:
        raise
    except LidarcalError as exc:
        raise QgsProcessingException(str(exc))
    except ImportError as exc:
        name = getattr(exc, "name", None) or str(exc)
        raise QgsProcessingException(deps.missing_message([name.split(".")[0]]))
