"""Which trained version carries the ``champion`` alias: the promotion rule and its record.

Rule (``RULE``): a challenger becomes champion when its family has no champion, when the
champion's task list differs from the dataset's (its labels would mean other categories), or
when the challenger's mean path accuracy (ISO 9283 as the paper applies it, cm) on the command
paths of the *published* dataset's validation split is lower than the champion's, both computed
on the same commands and the same posterior noise by the scorer the caller gives (the flows pass
evaluation/run.py ``path_accuracy_score``: the model package does not import the evaluation,
which imports it). Path accuracy does not depend on the training loss, so a paper-loss
and a task-space model are measured with one yardstick. Ties keep the champion. The decision,
both scores and the rule are recorded on the challenger's MLflow run (tags ``promotion.*``,
metrics ``promotion_*``).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

RULE = ("promote if there is no champion, the champion's tasks differ from the dataset's, or the challenger's "
        "mean path accuracy (cm) on the published dataset's val command paths is lower than the champion's "
        "(ties keep the champion)")


def champion_or_none(latent: int, recipe: str, uri: str, data_format: str = "simplified") -> dict[str, Any] | None:
    """The family's champion, None when it has none (any other registry error is raised)."""
    from mlflow.exceptions import MlflowException

    from trajectory_lib.model.registry import get_champion, is_missing, model_name

    try:
        return get_champion(model_name(latent, recipe, data_format), uri)
    except MlflowException as exc:
        if is_missing(exc):
            return None
        raise


def trained_on(name: str, dataset_version: str, uri: str) -> list[int]:
    """Versions of ``name`` trained on ``dataset_version`` (a challenger that lost counts: the
    nightly retrain does not train it again)."""
    from mlflow.exceptions import MlflowException

    from trajectory_lib.model.registry import mlflow_client, is_missing

    try:
        versions = mlflow_client(uri).search_model_versions(f"name='{name}'")
    except MlflowException as exc:
        if is_missing(exc):
            return []
        raise
    return sorted(int(v.version) for v in versions if v.tags.get("dataset_version") == dataset_version)


def decide(name: str, version: int, uri: str, score: Callable[[str], float]) -> dict[str, Any]:
    """The rule applied to ``name`` v``version`` against ``name@champion``, ``score(model_uri)``
    being the mean path accuracy (cm) on the published dataset's val command paths (lower is
    better); recorded on the challenger's run. Returns {promote, reason, rule, challenger_score,
    champion_version, champion_score}."""
    from mlflow.exceptions import MlflowException

    from trajectory_lib.model.registry import CHAMPION, TaskMismatch, mlflow_client, is_missing

    client = mlflow_client(uri)
    try:
        champ = client.get_model_version_by_alias(name, CHAMPION)
    except MlflowException as exc:
        if not is_missing(exc):
            raise  # trouble reaching the registry is not "no champion"
        champ = None
    challenger = score(f"models:/{name}/{version}")
    out: dict[str, Any] = {"rule": RULE, "challenger_version": int(version), "challenger_score": challenger,
                           "champion_version": int(champ.version) if champ else None, "champion_score": None}
    if champ is None:
        out.update(promote=True, reason="no champion yet")
    elif int(champ.version) == int(version):
        out.update(promote=False, reason="already the champion", champion_score=challenger)
    else:
        try:
            out["champion_score"] = score(f"models:/{name}/{champ.version}")
        except TaskMismatch as exc:  # the champion was trained on another task list
            out.update(promote=True, reason=f"the champion cannot score this dataset: {exc}")
        else:
            better = challenger < out["champion_score"]
            out.update(promote=better, reason=(f"val path accuracy {challenger:.3f} cm "
                                               f"{'<' if better else '>='} champion v{champ.version}'s "
                                               f"{out['champion_score']:.3f} cm"))
    run_id = client.get_model_version(name, str(version)).run_id
    for k in ("promote", "reason", "rule", "champion_version"):
        client.set_tag(run_id, f"promotion.{k}", str(out[k]))
    client.log_metric(run_id, "promotion_challenger_score", float(challenger))
    if out["champion_score"] is not None:
        client.log_metric(run_id, "promotion_champion_score", float(out["champion_score"]))
    return out


def set_champion(name: str, version: int, uri: str) -> None:
    """Move the alias (the registry's promotion: no files are copied)."""
    from trajectory_lib.model.registry import CHAMPION, mlflow_client

    mlflow_client(uri).set_registered_model_alias(name, CHAMPION, str(version))


def version_is(name: str, version: int, run_id: str, uri: str) -> bool:
    """Whether the registry holds ``name`` v``version`` made by ``run_id``."""
    from mlflow.exceptions import MlflowException

    from trajectory_lib.model.registry import mlflow_client, is_missing

    try:
        return mlflow_client(uri).get_model_version(name, str(version)).run_id == run_id
    except MlflowException as exc:
        if is_missing(exc):
            return False
        raise
