"""The paper's Table 2 (published values) and ours in the paper's layout, for the terminal.

Paper: Table 2, "Comparison of different latent space models Accuracy and Repeatability of
different datasets (mean ± standard deviation, all values are in cm)", 8 tasks of 50,000
drawings each. The paper does not say which Quick, Draw! category each task is, so our rows are
paired with its rows by index only.
"""

from __future__ import annotations

from typing import Any

import pandas as pd

LATENTS = (16, 32, 64, 128)
# (mean, std) per task 1..8, per latent size 16, 32, 64, 128
PAPER_ACCURACY_CM = (
    ((4.84, 3.22), (3.14, 0.99), (2.44, 0.70), (2.68, 0.70)),
    ((3.15, 1.83), (2.63, 0.62), (2.15, 0.80), (2.45, 0.55)),
    ((5.11, 1.69), (4.44, 2.11), (3.09, 0.79), (3.49, 1.03)),
    ((6.38, 2.14), (4.84, 1.73), (3.50, 1.68), (4.01, 1.63)),
    ((5.28, 2.89), (3.87, 2.02), (2.64, 0.57), (3.87, 3.16)),
    ((4.24, 1.77), (3.26, 0.67), (2.85, 0.62), (3.14, 0.91)),
    ((2.30, 1.45), (2.21, 0.71), (1.78, 0.53), (2.13, 0.81)),
    ((2.61, 2.12), (2.61, 1.89), (2.08, 1.04), (2.55, 1.54)),
)
PAPER_REPEATABILITY_CM = (
    ((0.52, 0.15), (0.80, 0.81), (0.86, 0.34), (1.12, 0.27)),
    ((0.48, 0.25), (0.84, 0.34), (0.89, 0.18), (1.67, 0.84)),
    ((0.79, 0.35), (0.83, 0.56), (0.79, 0.19), (1.21, 0.19)),
    ((0.80, 0.55), (0.98, 0.41), (1.98, 3.85), (2.11, 2.53)),
    ((0.61, 0.27), (0.75, 0.26), (0.68, 0.16), (3.32, 6.28)),
    ((0.59, 0.33), (0.48, 0.17), (0.75, 0.15), (2.13, 3.18)),
    ((0.48, 0.27), (0.63, 0.44), (0.93, 0.49), (1.30, 1.14)),
    ((0.42, 0.17), (0.65, 0.47), (0.75, 0.24), (1.30, 0.57)),
)
PAPER_DRAWINGS_PER_TASK = 50_000


def paper_means() -> dict[str, dict[int, float]]:
    """The paper's mean over the 8 tasks per latent size (accuracy, repeatability)."""
    out: dict[str, dict[int, float]] = {}
    for name, table in (("accuracy", PAPER_ACCURACY_CM), ("repeatability", PAPER_REPEATABILITY_CM)):
        out[name] = {k: sum(row[i][0] for row in table) / len(table) for i, k in enumerate(LATENTS)}
    return out


def render(table2: pd.DataFrame, recipe: str = "paper", split: str = "test", title: str = "") -> Any:
    """A rich Table: task rows, Model 16..128 columns, ``ours mean ± std (paper mean ± std)``."""
    from rich.table import Table

    t = table2[(table2.recipe == recipe) & (table2.split == split) & (table2.condition == "clean")]
    latents = [k for k in LATENTS if k in set(t.latent)]
    table = Table(title=title or f"Table 2 ({recipe} recipe, {split} command paths): path accuracy and repeatability, cm "
                                 "- ours (paper)", show_lines=False)
    table.add_column("task")
    for k in latents:
        table.add_column(f"Model {k}", justify="right")
    for kind, name, cells in _layout(t, latents):
        if kind == "block":
            table.add_row(f"[bold]{name.capitalize()}[/bold]", *[""] * len(latents))
        else:
            table.add_row(name, *cells, end_section=kind == "mean")
    return table


def _layout(t: pd.DataFrame, latents: list[int]) -> Any:
    """Table 2's rows in the paper's layout, for one recipe's clean rows ``t``: ("block", name,
    []) before each of accuracy and repeatability, then ("task", "Task i (name)", cells) per
    task and ("mean", "mean over tasks", cells); a cell is ``ours mean ± std (paper mean ± std)``."""
    paper_mean = paper_means()
    tasks = list(t.sort_values("label")[["label", "task"]].drop_duplicates().itertuples(index=False))
    for block, paper, col in (("accuracy", PAPER_ACCURACY_CM, "path_accuracy_cm"),
                              ("repeatability", PAPER_REPEATABILITY_CM, "path_repeatability_cm")):
        yield "block", block, []
        for label, task in tasks:
            cells = []
            for k in latents:
                r = t[(t.label == label) & (t.latent == k)].iloc[0]
                ref = paper[label][LATENTS.index(k)] if label < len(paper) else None
                cells.append(f"{r[f'{col}_mean']:.2f} ± {r[f'{col}_std']:.2f}"
                             + (f" ({ref[0]:.2f} ± {ref[1]:.2f})" if ref else ""))
            yield "task", f"Task {label + 1} ({task})", cells
        yield "mean", "mean over tasks", [f"{t[t.latent == k][f'{col}_mean'].mean():.2f} ({paper_mean[block][k]:.2f})"
                                          for k in latents]


def data_note(tasks: list[str], train_per_task: dict[str, int], dataset_version: str) -> str:
    """One line on how our data differ from the paper's."""
    n = sorted(train_per_task.values())
    span = f"{n[0]}" if n[0] == n[-1] else f"{n[0]}-{n[-1]}"
    return (f"our data: {len(tasks)} tasks ({', '.join(tasks)}), {span} training drawings per task "
            f"(dataset {dataset_version}); the paper: 8 unnamed tasks of {PAPER_DRAWINGS_PER_TASK:,} drawings "
            "each, so rows are paired by index only")


def recipe_summary(table2: pd.DataFrame, split: str = "test", compare: str | None = "train") -> Any:
    """A rich Table, one row per family: mean over tasks of path accuracy and repeatability on
    the main split (and accuracy on the compare split), with the paper's mean of the same latent
    size: whether a recipe learns, and whether it beats the pca baseline of its size."""
    from rich.table import Table

    t = table2[table2.condition == "clean"]
    paper = paper_means()
    table = Table(title=f"Families side by side: mean over tasks, cm ({split} command paths unless named)")
    for col in ("model", "recipe", "AP", "RP", f"AP {compare}" if compare else None, "paper AP / RP"):
        if col:
            table.add_column(col, justify="left" if col in ("model", "recipe") else "right")
    for (model, recipe, latent), g in sorted(t.groupby(["model", "recipe", "latent"]), key=lambda kv: (kv[0][2], kv[0][0])):
        main = g[g.split == split]
        cells = [f"{main.path_accuracy_cm_mean.mean():.2f}", f"{main.path_repeatability_cm_mean.mean():.2f}"]
        if compare:
            other = g[g.split == compare]
            cells.append(f"{other.path_accuracy_cm_mean.mean():.2f}" if len(other) else "-")
        ref = (f"{paper['accuracy'][latent]:.2f} / {paper['repeatability'][latent]:.2f}"
               if latent in paper["accuracy"] else "-")
        table.add_row(model, recipe, *cells, ref)
    return table


def rows(table2: pd.DataFrame, split: str = "test") -> list[dict[str, Any]]:
    """Table 2 as records (clean inputs, ``split``'s command paths): one per model x task, ours
    beside the paper's row of the same index and latent size (None past its 8 tasks). The values
    are table2.parquet's, unrounded."""
    t = table2[(table2.split == split) & (table2.condition == "clean")].sort_values(["latent", "model", "label"])
    out = []
    for r in t.itertuples(index=False):
        k = LATENTS.index(r.latent) if r.latent in LATENTS else None
        acc = PAPER_ACCURACY_CM[r.label][k] if k is not None and r.label < len(PAPER_ACCURACY_CM) else (None, None)
        rep = PAPER_REPEATABILITY_CM[r.label][k] if k is not None and r.label < len(PAPER_REPEATABILITY_CM) else (None, None)
        out.append({"model": r.model, "model_version": int(r.model_version), "recipe": r.recipe, "latent": int(r.latent),
                    "task": f"Task {r.label + 1} ({r.task})",
                    "path_accuracy_cm_mean": float(r.path_accuracy_cm_mean),
                    "path_accuracy_cm_std": float(r.path_accuracy_cm_std),
                    "path_repeatability_cm_mean": float(r.path_repeatability_cm_mean),
                    "path_repeatability_cm_std": float(r.path_repeatability_cm_std),
                    "paper_accuracy_cm_mean": acc[0], "paper_accuracy_cm_std": acc[1],
                    "paper_repeatability_cm_mean": rep[0], "paper_repeatability_cm_std": rep[1]})
    return out


def markdown(table2: pd.DataFrame, split: str = "test", dataset_version: str = "") -> str:
    """Table 2 in the paper's layout as Markdown, one table per recipe: task rows, Model k
    columns, ``ours mean ± std (paper mean ± std)``, accuracy then repeatability."""
    t = table2[(table2.split == split) & (table2.condition == "clean")]
    lines = [f"# Table 2: path accuracy and repeatability, cm ({split} command paths"
             + (f", dataset {dataset_version})" if dataset_version else ")"),
             "", "Ours, with the paper's value in brackets (paper rows are paired with ours by index only).", ""]
    for recipe in sorted(set(t.recipe), key=lambda r: (r == "pca", r != "paper", r)):
        g = t[t.recipe == recipe]
        latents = [k for k in LATENTS if k in set(g.latent)]
        if not latents:  # task-mean: no latent size, no Table 2 of its own
            continue
        models = ", ".join(f"{m} v{v}" for m, v in sorted(set(zip(g.model, g.model_version))))
        lines += [f"## recipe `{recipe}` ({models})", "", "| task | " + " | ".join(f"Model {k}" for k in latents) + " |",
                  "|---|" + "---:|" * len(latents)]
        for kind, name, cells in _layout(g, latents):
            lines.append(f"| **{name}** |" + " |" * len(latents) if kind == "block" else
                         f"| {name} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def noise_sweep_table(sweep: pd.DataFrame) -> Any:
    """A rich Table of the noise sweep (metrics/tables.py noise_sweep): one row per family and
    noise kind, the mean path accuracy at each level (0 = clean), cm."""
    from rich.table import Table

    split = sweep.split.iloc[0]
    levels = sorted(sweep.level.unique())
    table = Table(title=f"Noise sweep: path accuracy AP, cm, mean over the {split} command paths, against the "
                        "input noise's level (Gaussian: variance, uniform: peak; the paper's: 0.01)")
    table.add_column("model")
    table.add_column("noise")
    for v in levels:
        table.add_column("clean" if v == 0 else f"{v:g}", justify="right")
    for (model, noise), g in sweep.groupby(["model", "noise"], sort=True):
        by = dict(zip(g.level, g.path_accuracy_cm_mean))
        table.add_row(model, noise, *[f"{by[v]:.2f}" if v in by else "-" for v in levels])
    return table
