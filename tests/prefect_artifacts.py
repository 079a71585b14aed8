"""Read back what a flow run published as Prefect artifacts (flows/artifacts.py). A test finds its
own runs' artifacts by the data root the run was given, not as the newest on the server, which
other tests of the session also write to."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path
from typing import Any


def _same_root(run: Any, data_root: Path) -> bool:
    given = (run.parameters or {}).get("data_root")
    return given is not None and Path(given).resolve() == data_root.resolve()


def artifacts_of(key: str, data_root: str | Path) -> list[tuple[Any, str]]:
    """Every artifact of ``key`` made by a flow run on ``data_root``, newest first, each with the
    name of the flow whose run made it."""
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import ArtifactFilter, ArtifactFilterKey
    from prefect.client.schemas.sorting import ArtifactSort

    async def read():
        async with get_client() as client:
            found = await client.read_artifacts(artifact_filter=ArtifactFilter(key=ArtifactFilterKey(any_=[key])),
                                                sort=ArtifactSort.CREATED_DESC)
            out = []
            for artifact in found:
                if artifact.flow_run_id is None:  # made outside a flow run
                    continue
                run = await client.read_flow_run(artifact.flow_run_id)
                if _same_root(run, Path(data_root)):
                    out.append((artifact, (await client.read_flow(run.flow_id)).name))
            return out

    return asyncio.run(read())


def latest_artifact(key: str, data_root: str | Path) -> tuple[Any, str, Any]:
    """(the newest artifact of ``key`` from a run on ``data_root``, the name of the flow whose run
    made it, its data parsed)."""
    found = artifacts_of(key, data_root)
    assert found, f"no artifact {key} from a run on {data_root}"
    artifact, flow_name = found[0]
    data = artifact.data
    if artifact.type == "table" and isinstance(data, str):
        data = json.loads(data)
    return artifact, flow_name, data
