from __future__ import annotations

import pytest

from trajectory_lib.core.catalog import Catalog, CatalogError
from trajectory_lib.core.config import DEFAULT_CATEGORIES, RunConfig


def test_catalog_resolves_every_dataset_under_one_root(tmp_path, monkeypatch):
    cat = Catalog.load(tmp_path)
    assert cat.data_root == tmp_path.resolve()
    p = cat.path("raw_ndjson", format="raw", category="The Eiffel Tower")
    assert p == tmp_path / "01_raw/quickdraw/raw/The Eiffel Tower.ndjson"
    for name, entry in cat.datasets.items():
        assert entry.layer and entry.format
    with pytest.raises(CatalogError):
        cat.path("no_such_dataset")
    with pytest.raises(CatalogError, match="category"):
        cat.path("raw_ndjson", format="raw")
    monkeypatch.setenv("TRAJECTORY_DATA_ROOT", str(tmp_path / "env"))
    assert Catalog.load().data_root == (tmp_path / "env").resolve()
    assert Catalog.load(tmp_path / "arg").data_root == (tmp_path / "arg").resolve()


def test_run_config_defaults_from_catalog_and_overrides():
    cfg = RunConfig.from_dict(Catalog.load().run_defaults)
    assert cfg.ingest.categories == DEFAULT_CATEGORIES and cfg.pen.tip_offset == 0.20
    assert cfg.canvas.size == 0.30 and cfg.canvas.center_xyz[:2] == (0.5, 0.0)
    new = cfg.with_overrides(ingest={"per_class": 7, "format": None})
    assert new.ingest.per_class == 7 and new.ingest.format == cfg.ingest.format
    assert new.fingerprint() != cfg.fingerprint()
    assert new.fingerprint("canvas", "pen") == cfg.fingerprint("canvas", "pen")
    with pytest.raises(ValueError, match="unknown"):
        RunConfig.from_dict({"ingest": {"percls": 3}})
    with pytest.raises(ValueError, match="sum to 1"):
        RunConfig.from_dict({"split": {"train": 0.9, "val": 0.2, "test": 0.1}})


def test_vertical_floor_is_null_or_between_the_pen_up_clearance_and_the_lift_height():
    cfg = RunConfig.from_dict(Catalog.load().run_defaults)
    assert cfg.planning.vertical_floor is None  # the one-step lift (docs/dataset.md)
    spread = cfg.with_overrides(planning={"vertical_floor": 0.006})
    assert spread.planning.vertical_floor == 0.006 and spread.fingerprint("planning") != cfg.fingerprint("planning")
    with pytest.raises(ValueError, match=r"run.planning.vertical_floor = 0.004: must lie between"):
        cfg.with_overrides(planning={"vertical_floor": 0.004})  # under the validator's 5 mm clearance
    with pytest.raises(ValueError, match=r"run.planning.vertical_floor = 0.03: must lie between"):
        cfg.with_overrides(planning={"vertical_floor": 0.03})
    with pytest.raises(ValueError, match=r"run.planning.vertical_floor = -1: must be a number > 0"):
        RunConfig.from_dict({"planning": {"vertical_floor": -1}})
