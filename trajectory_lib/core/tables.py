"""Parquet tables that several runs write into: each run replaces its own rows, keyed, and keeps
everyone else's; written whole or not at all (a temporary file, then a rename)."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import pyarrow as pa


def merge_rows(new: "pd.DataFrame", path: str | os.PathLike[str], key: list[str] | tuple[str, ...] | None,
               schema: pa.Schema, meta: dict[str, Any]) -> Path:
    """``new`` written to ``path`` with ``schema`` and ``meta`` (JSON under the ``trajectory_lib``
    metadata key); the rows of an existing table whose ``key`` columns match no new row are kept.
    A table of an older format without the key columns cannot be keyed: the new rows replace it, as
    they do with ``key`` None."""
    import pandas as pd
    import pyarrow.parquet as pq

    path = Path(path)
    if key is not None and path.exists():
        old = pd.read_parquet(path)
        if set(key) <= set(old.columns):
            key = list(key)
            same = old[key].apply(tuple, axis=1).isin(set(new[key].apply(tuple, axis=1)))
            new = pd.concat([old[~same], new], ignore_index=True)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    table = pa.Table.from_pandas(new[schema.names], schema=schema, preserve_index=False)
    pq.write_table(table.replace_schema_metadata({b"trajectory_lib": json.dumps(meta).encode()}), tmp)
    os.replace(tmp, path)
    return path
