"""lidarcal QGIS plugin: Processing provider and a workflow dialog around the lidarcal engine.

QGIS calls :func:`classFactory`. Nothing here imports the engine or its packages (numpy,
laspy, ...): a QGIS without them still loads the plugin, and the algorithms say which
package is missing and how to install it (the "Install missing packages" algorithm and
button, docs/qgis.md "Dependencies").
"""


def _add_packages_dir():
    # Before anything imports laspy: the folder the installer writes to
    # (<profile>/python/lidarcal-packages) goes first on sys.path.
    try:
        from . import deps
        deps.add_packages_dir()
    except Exception:  # pragma: no cover - never keep the plugin from loading
        pass


_add_packages_dir()


def classFactory(iface):  # noqa: N802 (QGIS name)
    _add_packages_dir()
    from .plugin import LidarcalPlugin
    return LidarcalPlugin(iface)
