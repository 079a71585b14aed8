"""The data catalog: every dataset named once (``data_catalog.yaml``), resolved to paths here.

Data root precedence: an explicit ``data_root`` argument (the CLI's ``--data-root``) >
``$TRAJECTORY_DATA_ROOT`` > the catalog's ``data_root`` (relative to the catalog file).
The catalog file itself: ``$TRAJECTORY_CATALOG`` > ``data_catalog.yaml`` at the project root >
the copy packaged in the wheel (a non-editable install; its default data root is ``./data``).
"""

from __future__ import annotations

import copy
from functools import lru_cache

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

DATA_ROOT_ENV = "TRAJECTORY_DATA_ROOT"
CATALOG_ENV = "TRAJECTORY_CATALOG"
PROJECT_ROOT = Path(__file__).resolve().parents[2]
# The project's catalog in a source checkout (and an editable install); a wheel carries a copy
# as package data (trajectory_lib/resources/data_catalog.yaml is a link to it in the repository).
SOURCE_CATALOG_PATH = PROJECT_ROOT / "data_catalog.yaml"


def default_catalog_path() -> Path:
    if SOURCE_CATALOG_PATH.is_file():
        return SOURCE_CATALOG_PATH
    from importlib import resources

    return Path(str(resources.files("trajectory_lib").joinpath("resources/data_catalog.yaml")))


class CatalogError(KeyError):
    """An unknown dataset name or a missing template field."""


@dataclass(frozen=True)
class DatasetEntry:
    name: str
    layer: str
    path: str  # template relative to the data root, str.format fields
    format: str
    description: str = ""


def read_catalog_file(path: Path) -> dict[str, Any]:
    """The parsed catalog file (a fresh copy: callers may change it). Every task loads the
    catalog; parsing it with pure-Python YAML took ~30 % of a build's orchestration CPU, so the
    parse is kept per (file, modification time, size) and done by libyaml when installed."""
    st = path.stat()
    return copy.deepcopy(_parse_catalog(str(path), st.st_mtime_ns, st.st_size))


@lru_cache(maxsize=8)
def _parse_catalog(path: str, mtime_ns: int, size: int) -> dict[str, Any]:
    with open(path, encoding="utf-8") as fh:
        return yaml.load(fh, Loader=getattr(yaml, "CSafeLoader", yaml.SafeLoader))


@dataclass(frozen=True)
class Catalog:
    data_root: Path
    datasets: dict[str, DatasetEntry]
    run_defaults: dict[str, Any]
    source_file: Path
    train_defaults: dict[str, Any] = field(default_factory=dict)  # the catalog's ``train`` section
    evaluate_defaults: dict[str, Any] = field(default_factory=dict)  # the catalog's ``evaluate`` section
    generate_defaults: dict[str, Any] = field(default_factory=dict)  # the catalog's ``generate`` section

    @classmethod
    def load(cls, data_root: str | os.PathLike[str] | None = None,
             catalog_path: str | os.PathLike[str] | None = None) -> "Catalog":
        path = Path(catalog_path or os.environ.get(CATALOG_ENV) or default_catalog_path())
        raw = read_catalog_file(path)
        entries = {
            name: DatasetEntry(name=name, layer=spec["layer"], path=spec["path"],
                               format=spec["format"], description=spec.get("description", ""))
            for name, spec in raw["datasets"].items()
        }
        root = data_root or os.environ.get(DATA_ROOT_ENV) or raw.get("data_root", "data")
        root_path = Path(root).expanduser()
        if not root_path.is_absolute():
            # An explicit/env root is relative to the caller's cwd; the catalog's default to the file,
            # except for the copy inside an installed package (never write into site-packages).
            packaged = path.resolve().parent.name == "resources" and path.resolve() != SOURCE_CATALOG_PATH.resolve()
            base = Path.cwd() if (data_root or os.environ.get(DATA_ROOT_ENV) or packaged) else path.parent
            root_path = base / root_path
        return cls(data_root=root_path.resolve(), datasets=entries,
                   run_defaults=raw.get("run", {}), source_file=path.resolve(),
                   train_defaults=raw.get("train", {}) or {}, evaluate_defaults=raw.get("evaluate", {}) or {},
                   generate_defaults=raw.get("generate", {}) or {})

    def entry(self, name: str) -> DatasetEntry:
        try:
            return self.datasets[name]
        except KeyError:
            raise CatalogError(f"dataset {name!r} is not in {self.source_file}") from None

    def path(self, name: str, /, **fields: Any) -> Path:
        """Absolute path of dataset ``name`` with its template ``fields`` filled in."""
        template = self.entry(name).path
        try:
            rel = template.format(**fields)
        except KeyError as exc:
            raise CatalogError(f"dataset {name!r} needs field {exc.args[0]!r} ({template})") from None
        return self.data_root / rel
