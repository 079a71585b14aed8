"""Generation quality: is what a source draws recognisable, diverse, new and executable?

Table 2 scores reconstructions; this table scores *generation*, per model x source x task
(and ``task = "all"``), every drawing rendered as the pen tip draws it (evaluation/raster.py)
and named by the recogniser (evaluation/recogniser.py), which only scores. Against the real
test drawings of the task (the reference, originals only):

* ``recognised``: fraction the recogniser names as the task (real test drawings: the ceiling;
  chance: 1 / tasks);
* ``diversity``: mean pairwise distance between the source's rasters of the task over the same
  for the real test drawings (1: as varied as real drawings; 0: one drawing repeated). Distances
  are Euclidean between rasters blurred by a Gaussian of ``BLUR_SIGMA`` pixels, so a line one
  pixel off is near, not as far as no line;
* ``frechet``: the Fréchet distance between Gaussians fitted to the recogniser's features of the
  source and of the real test drawings (Heusel et al. 2017, "GANs trained by a two time-scale
  update rule", eq. 6, in the recogniser's features instead of Inception's); its floor at these
  counts is the ``real-train`` row's;
* ``nearest_train``: the median over the source's drawings of the distance to the nearest
  *train* drawing of the task (augmented copies included); ``memorisation_ratio``: that over the
  same median for the real test drawings, and ``memorising`` when it is below
  ``MEMORISATION_RATIO`` (0.9): a source that copies its training data shows here (the real
  train drawings themselves: 0);
* ``n_checked`` and ``feasible_after_repair``: the source's first drawings through the
  feasibility rules after repair (generation/generate.py ``make_robot_ready``), the fraction
  feasible and timed.

Parquet schema (``GENERATION_QUALITY``, catalog ``metric_tables`` table ``generation_quality``):
one row per model x source x task, the studied model's keys (model, model_version, run_id,
latent, recipe) on every row, the real and baseline sources' too (``source`` says what drew
them), dataset_version, the columns above, and ``recogniser_val_accuracy``: the scorer's
accuracy on the val split, repeated on every row.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pyarrow as pa

from trajectory_lib.evaluation.recogniser import Recogniser

if TYPE_CHECKING:
    import pandas as pd

BLUR_SIGMA = 1.0  # pixels
MEMORISATION_RATIO = 0.9  # below: the source's drawings sit closer to train drawings than real new drawings do
ALL = "all"

GENERATION_QUALITY = pa.schema([
    ("model", pa.string()), ("model_version", pa.int64()), ("run_id", pa.string()), ("latent", pa.int64()),
    ("recipe", pa.string()), ("dataset_version", pa.string()), ("source", pa.string()), ("task", pa.string()),
    ("n", pa.int64()), ("recognised", pa.float64()), ("diversity", pa.float64()), ("frechet", pa.float64()),
    ("nearest_train", pa.float64()), ("memorisation_ratio", pa.float64()), ("memorising", pa.bool_()),
    ("n_checked", pa.int64()), ("feasible_after_repair", pa.float64()), ("recogniser_val_accuracy", pa.float64()),
])


@dataclass
class Drawn:
    """What one source drew: rasters with their task labels, and the robot check of the first ones."""

    source: str
    label: np.ndarray  # (N,) int
    rasters: np.ndarray  # (N, S, S) float32
    feasible: dict[int, list[bool]] = field(default_factory=dict)  # label -> verdicts of the checked drawings


def blur(rasters: np.ndarray, sigma: float = BLUR_SIGMA) -> np.ndarray:
    """Separable Gaussian blur of (N, S, S) rasters (zero outside), flattened to (N, S * S)."""
    if sigma <= 0:
        return rasters.reshape(len(rasters), -1).astype(np.float64)
    r = int(np.ceil(3 * sigma))
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    k /= k.sum()
    x = rasters.astype(np.float64)
    s = x.shape[-1]
    pad = np.pad(x, ((0, 0), (r, r), (r, r)))
    rows = sum(k[i] * pad[:, i:i + s, :] for i in range(2 * r + 1))
    out = sum(k[i] * rows[:, :, i:i + s] for i in range(2 * r + 1))
    return out.reshape(len(x), -1)


def mean_pairwise(a: np.ndarray) -> float:
    """Mean Euclidean distance over distinct pairs (0 for fewer than two; exactly 0 for copies)."""
    from scipy.spatial.distance import pdist

    return float(pdist(a).mean()) if len(a) >= 2 else 0.0


def nearest(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance of each row of a to its nearest row of b."""
    from scipy.spatial.distance import cdist

    return cdist(a, b).min(1) if len(b) else np.full(len(a), np.nan)


def frechet(f1: np.ndarray, f2: np.ndarray) -> float:
    """||m1 - m2||^2 + Tr(C1 + C2 - 2 (C1 C2)^(1/2)) of Gaussians fitted to two feature sets;
    the trace of the square root from the eigenvalues of C1^(1/2) C2 C1^(1/2) (symmetric PSD)."""
    if len(f1) < 2 or len(f2) < 2:
        return float("nan")
    m1, m2 = f1.mean(0), f2.mean(0)
    c1, c2 = np.cov(f1, rowvar=False), np.cov(f2, rowvar=False)
    w, v = np.linalg.eigh(c1)
    s1 = (v * np.sqrt(np.clip(w, 0, None))) @ v.T
    cross = np.sqrt(np.clip(np.linalg.eigvalsh(s1 @ c2 @ s1), 0, None)).sum()
    return max(0.0, float(((m1 - m2) ** 2).sum() + np.trace(c1) + np.trace(c2) - 2 * cross))  # >= 0 up to rounding


@dataclass(frozen=True)
class Reference:
    """The real test drawings (blurred, features) and the train drawings (blurred), per task."""

    tasks: list[str]
    test_label: np.ndarray
    test_blur: np.ndarray
    test_features: np.ndarray
    train_label: np.ndarray
    train_blur: np.ndarray
    test_nearest_train: np.ndarray  # each real test drawing's distance to its nearest train drawing

    def nearest_train(self, blurred: np.ndarray, label: np.ndarray) -> np.ndarray:
        out = np.empty(len(blurred))
        for k in np.unique(label):
            out[label == k] = nearest(blurred[label == k], self.train_blur[self.train_label == k])
        return out


def reference(rec: Recogniser, test: Drawn, train_label: np.ndarray, train_rasters: np.ndarray) -> Reference:
    ref = Reference(list(rec.tasks), test.label, blur(test.rasters), rec.scores(test.rasters)[1], train_label,
                    blur(train_rasters), np.zeros(0))
    object.__setattr__(ref, "test_nearest_train", ref.nearest_train(ref.test_blur, ref.test_label))  # once, not per source
    return ref


def quality_rows(drawn: Drawn, ref: Reference, rec: Recogniser, keys: dict) -> list[dict]:
    """The rows of one source (module docstring): one per task it drew and one ``all``."""
    logits, feats = rec.scores(drawn.rasters)
    hit = logits.argmax(1) == drawn.label
    blurred = blur(drawn.rasters)
    near = ref.nearest_train(blurred, drawn.label)
    near_test = ref.test_nearest_train
    rows, diversities = [], []
    for k in np.unique(drawn.label):
        mine, theirs = drawn.label == k, ref.test_label == k
        base = mean_pairwise(ref.test_blur[theirs])
        div = mean_pairwise(blurred[mine]) / base if base > 0 else float("nan")
        diversities.append(div)
        checked = drawn.feasible.get(int(k), [])
        rows.append(_row(keys, drawn.source, ref.tasks[k], int(mine.sum()), float(hit[mine].mean()), div,
                         frechet(feats[mine], ref.test_features[theirs]), near[mine], near_test[theirs], checked,
                         rec))
    checked = [v for k in sorted(drawn.feasible) for v in drawn.feasible[k]]
    rows.append(_row(keys, drawn.source, ALL, len(hit), float(hit.mean()), float(np.nanmean(diversities)) if np.isfinite(diversities).any() else float("nan"),
                     frechet(feats, ref.test_features), near, near_test, checked, rec))
    return rows


def _row(keys: dict, source: str, task: str, n: int, recognised: float, diversity: float, fd: float,
         near: np.ndarray, near_test: np.ndarray, checked: list[bool], rec: Recogniser) -> dict:
    med, med_test = float(np.median(near)), float(np.median(near_test))
    ratio = med / med_test if med_test > 0 else float("nan")
    return {**keys, "source": source, "task": task, "n": n, "recognised": recognised, "diversity": diversity,
            "frechet": fd, "nearest_train": med, "memorisation_ratio": ratio,
            "memorising": bool(ratio < MEMORISATION_RATIO), "n_checked": len(checked),
            "feasible_after_repair": float(np.mean(checked)) if checked else float("nan"),
            "recogniser_val_accuracy": float(rec.info.get("val_accuracy", float("nan")))}


QUALITY_KEY = ["model", "run_id", "dataset_version", "source"]
FORMAT = "trajectory_lib.generation_quality/1"


def write_quality(rows: list[dict], path: str | os.PathLike[str], merge: bool = True) -> Path:
    """The rows as Parquet (GENERATION_QUALITY); with ``merge``, an existing table keeps its rows
    of other (model, run, dataset version, source) keys. Atomic (temporary file, rename)."""
    import pandas as pd

    from trajectory_lib.core.tables import merge_rows

    return merge_rows(pd.DataFrame(rows, columns=GENERATION_QUALITY.names), path, QUALITY_KEY if merge else None,
                      GENERATION_QUALITY,
                      {"format": FORMAT, "table": "generation_quality"})


def summary(rows: list[dict]) -> "pd.DataFrame":
    """The printed table: one line per source (task ``all``), recognised also as the worst task's."""
    import pandas as pd

    df = pd.DataFrame(rows)
    per = df[df.task != ALL].groupby("source", sort=False).recognised.min().rename("worst task")
    out = df[df.task == ALL].set_index("source")[["n", "recognised", "diversity", "frechet", "memorisation_ratio",
                                                  "feasible_after_repair"]].join(per)
    return out.reset_index()
