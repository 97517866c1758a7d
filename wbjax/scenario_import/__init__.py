"""Scenario import: CommonRoad XML into the project's scenario files (``wbjax scenario import``).

- :mod:`.model`: plain data of a read scenario and of the converted one; ``ScenarioImportError``.
- :mod:`.commonroad`: the XML reader, the only module that imports ``commonroad-io`` (the extra
  ``pip install "wbjax[commonroad]"``); loaded on first use by :func:`import_commonroad`.
- :mod:`.convert`: the conversion (route, ego reference point, discs, retiming, visibility), numpy.
- :mod:`.toml_out`: the scenario file writer.

See ``docs/commonroad.md``.
"""

from __future__ import annotations

from pathlib import Path

from wbjax.scenario_import.convert import ImportOptions, build
from wbjax.scenario_import.model import ImportedScenario, ScenarioImportError
from wbjax.scenario_import.toml_out import to_toml, write_toml

__all__ = [
    "INSTALL_HINT",
    "MissingExtraError",
    "ImportOptions",
    "ImportedScenario",
    "ScenarioImportError",
    "build",
    "import_commonroad",
    "read",
    "to_toml",
    "write_toml",
]

INSTALL_HINT = 'pip install "wbjax[commonroad]"'


class MissingExtraError(ImportError):
    """commonroad-io is not installed; the message says how to install the extra."""


def read(path: str | Path):
    """Reads a CommonRoad file (:func:`.commonroad.read_commonroad`).

    Raises:
        MissingExtraError: commonroad-io is absent.
        ScenarioImportError: the file cannot be imported (the message says why).
    """
    try:
        from wbjax.scenario_import.commonroad import read_commonroad
    except ImportError as exc:
        raise MissingExtraError(
            f"importing CommonRoad scenarios needs commonroad-io, an optional extra of wbjax: "
            f"{INSTALL_HINT}"
        ) from exc
    return read_commonroad(path)


def import_commonroad(path: str | Path, options: ImportOptions | None = None) -> ImportedScenario:
    """Reads a CommonRoad XML file and converts it (:func:`.convert.build`)."""
    return build(read(path), options)
