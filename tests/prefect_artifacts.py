"""Read back what a flow run published as Prefect artifacts (flows/artifacts.py)."""

from __future__ import annotations

import asyncio
import json
from typing import Any


def latest_artifact(key: str) -> tuple[Any, str, Any]:
    """(the newest artifact of ``key``, the name of the flow whose run made it, its data parsed)."""
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import ArtifactFilter, ArtifactFilterKey
    from prefect.client.schemas.sorting import ArtifactSort

    async def read():
        async with get_client() as client:
            found = await client.read_artifacts(artifact_filter=ArtifactFilter(key=ArtifactFilterKey(any_=[key])),
                                                sort=ArtifactSort.CREATED_DESC, limit=1)
            assert found, f"no artifact {key}"
            run = await client.read_flow_run(found[0].flow_run_id)
            flow = await client.read_flow(run.flow_id)
            return found[0], flow.name

    artifact, flow_name = asyncio.run(read())
    data = artifact.data
    if artifact.type == "table" and isinstance(data, str):
        data = json.loads(data)
    return artifact, flow_name, data
