"""The linear baseline: per-task mean trajectory + k principal components, as a probabilistic PCA.

A CVAE that does not beat linear compression of the same size has learned nothing a closed
form could not. The ``pca`` family is that closed form, fitted on the train split in seconds
and scored by the same evaluation as the CVAEs (Table 2 rows ``pca-latent{k}``).

Model (Tipping & Bishop 1999, "Probabilistic principal component analysis", eqs. 6-7 and
the posterior of section 3.2): r = x - m_y, the residual (D = 512 x 7 values, the shards'
units) from the train mean trajectory of task y, is r = W z + e, z ~ N(0, I_k), e ~ N(0, s^2 I).
With the eigen-decomposition of the residual covariance, lambda_1 >= ... >= lambda_D and
eigenvectors U:

    s^2 = mean of lambda_{k+1..D}                     (maximum likelihood)
    W   = U_k (Lambda_k - s^2 I)^(1/2)
    q(z | x, y) = N(M^-1 W^T r, s^2 M^-1),  M = W^T W + s^2 I = Lambda_k  (diagonal)
    decode: E[x | z, y] = m_y + W z

So ``encode`` returns the posterior mean and log-variance like the CVAE's encoder, and the
evaluation's posterior sampling gives the PCA's own repeatability. With s^2 -> 0 the
mu-decode is the orthogonal projection onto the first k components.

Saved like a model (``save`` / ``load``): ``model.safetensors`` (tensors ``task_mean`` (T, D),
``W`` (D, k), ``E`` (D, k) = U_k (Lambda_k - s^2)^(1/2) Lambda_k^-1, so mu = r E, ``post_logvar`` (k,)) and a
``model.json`` sidecar of format ``trajectory_lib.pca/1`` (latent, tasks, dataset version,
eigenvalues kept, s^2, weights sha256).
"""

from __future__ import annotations

import copy
import json
import os
from dataclasses import dataclass
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from trajectory_lib.core.fileio import write_bytes_atomic
from trajectory_lib.model.formats import PCA_FORMAT, SIDECAR, WEIGHTS
from trajectory_lib.model.data import ShardBatches, split_moments


@dataclass(frozen=True)
class PCAConfig:
    latent: int  # k components
    n_tasks: int
    n_steps: int = 512
    n_joints: int = 7


class PCAModel(nn.Module):
    """Probabilistic PCA with the CVAE's interface: one_hot, encode -> (mu, logvar), decode."""

    def __init__(self, cfg: PCAConfig):
        super().__init__()
        self.cfg = cfg
        d = cfg.n_steps * cfg.n_joints
        # parameters (not trained) so that callers find the model's device the usual way
        self.task_mean = nn.Parameter(torch.zeros(cfg.n_tasks, d), requires_grad=False)
        self.W = nn.Parameter(torch.zeros(d, cfg.latent), requires_grad=False)
        self.E = nn.Parameter(torch.zeros(d, cfg.latent), requires_grad=False)  # M^-1 W^T, transposed
        self.post_logvar = nn.Parameter(torch.zeros(cfg.latent), requires_grad=False)

    def one_hot(self, label: Tensor) -> Tensor:
        return nn.functional.one_hot(label.long(), self.cfg.n_tasks).to(self.W.dtype)

    def encode(self, x: Tensor, y: Tensor) -> tuple[Tensor, Tensor]:
        r = x.reshape(len(x), -1) - y @ self.task_mean
        mu = r @ self.E
        return mu, self.post_logvar.expand_as(mu)

    def input_noise(self, x: Tensor) -> None:
        """The CVAE's interface (cvae.py): the linear decoder reads nothing of the command but its code."""
        return None

    def decode(self, z: Tensor, y: Tensor, noise: None = None) -> Tensor:
        return (y @ self.task_mean + z @ self.W.t()).reshape(len(z), self.cfg.n_steps, self.cfg.n_joints)

    def forward(self, x: Tensor, label: Tensor, generator: torch.Generator | None = None
                ) -> tuple[Tensor, Tensor, Tensor]:
        y = self.one_hot(label)
        mu, logvar = self.encode(x, y)
        eps = torch.randn(mu.shape, generator=generator, device=mu.device, dtype=mu.dtype)
        return self.decode(mu + torch.exp(0.5 * logvar) * eps, y), mu, logvar


class TaskMeanModel(nn.Module):
    """The per-task mean trajectory as a model, from a fitted baseline: every code decodes to m_y
    and the posterior is a point at 0. It scores what knowing only the task gives, whatever the
    input (noise included): the floor an encoder must beat."""

    def __init__(self, pca: PCAModel):
        super().__init__()
        self.pca = pca

    def one_hot(self, label: Tensor) -> Tensor:
        return self.pca.one_hot(label)

    def encode(self, x: Tensor, y: Tensor) -> tuple[Tensor, Tensor]:
        mu = torch.zeros((len(x), self.pca.cfg.latent), dtype=y.dtype, device=y.device)
        return mu, torch.full_like(mu, -80.0)  # sigma e^-40: sampled codes are the point 0

    def input_noise(self, x: Tensor) -> None:
        return None

    def decode(self, z: Tensor, y: Tensor, noise: None = None) -> Tensor:
        return self.pca.decode(torch.zeros_like(z), y)


# fits made in this process, by (shard folder, dataset version, latent, split): a dataset version
# never changes, and the main job fits the same baseline twice (the pca family, then the
# generation study's baselines; ~11 s each on 2 cores)
_FITTED: dict[tuple[str, str, int, str], PCAModel] = {}


def fit_pca(manifest_path: str | os.PathLike[str], latent: int, split: str = "train") -> PCAModel:
    """Fit the baseline on a split of a shard manifest (``fit_pca_on``); a copy of this process's
    earlier fit of the same dataset version, latent and split when there is one."""
    path = Path(manifest_path).resolve()
    key = (str(path.parent), json.loads(path.read_text())["dataset_version"], int(latent), split)
    if key not in _FITTED:
        with ShardBatches(manifest_path, split, 256) as data:
            _FITTED.clear()  # one at a time: a 128-component baseline holds ~7 MB
            _FITTED[key] = fit_pca_on(data, latent)
    return copy.deepcopy(_FITTED[key])


def fit_pca_on(data: ShardBatches, latent: int) -> PCAModel:
    """Fit the baseline on an open split: task means, then the leading eigenpairs of the
    residual covariance (``principal_components``)."""
    n_steps, n_joints = data.sample_shape
    mean_flat, (lam_top, U, s2, explained) = residual_components(data, latent)
    tasks, version = data.tasks, data.dataset_version
    lam_k = np.maximum(lam_top, s2 + 1e-12)
    model = PCAModel(PCAConfig(latent, len(tasks), n_steps, n_joints))
    with torch.no_grad():
        model.task_mean.copy_(torch.as_tensor(mean_flat))
        model.W.copy_(torch.as_tensor(U * np.sqrt(lam_k - s2)))
        model.E.copy_(torch.as_tensor(U * (np.sqrt(lam_k - s2) / lam_k)))
        model.post_logvar.copy_(torch.as_tensor(np.log(np.maximum(s2, 1e-30) / lam_k)))
    model.meta = {"tasks": tasks, "dataset_version": version, "eigenvalues": lam_top.tolist(), "noise_var": s2,
                  "explained": explained}
    return model.eval()


def residual_components(data: ShardBatches, k: int) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray, float, float]]:
    """(each task's mean trajectory flattened (T, D), ``principal_components`` of the residuals
    from it) of an open split, in the shards' units."""
    n_steps, n_joints = data.sample_shape
    _, _, task_mean = split_moments(data)
    mean_flat = task_mean.reshape(len(data.tasks), -1)
    d = n_steps * n_joints
    if k >= d:
        raise ValueError(f"{k} components must be below the data dimension {d}")
    residuals = (x.numpy().reshape(len(x), -1).astype(np.float64) - mean_flat[label.numpy()]
                 for x, label in data.epoch(0, 0, shuffle=False))
    return mean_flat, principal_components(residuals, data.n_samples, d, k)


def principal_components(residuals: Iterable[np.ndarray], n: int, d: int, k: int
                         ) -> tuple[np.ndarray, np.ndarray, float, float]:
    """The k leading eigenpairs of C = R^T R / n, the covariance of n residual rows of length d
    (streamed as float64 batches), without C's full eigen-decomposition (3584^2: 10-20 s on one
    core). Returns (lambda_1..k descending (k,), U_k (d, k) orthonormal, s^2 = the mean of
    lambda_{k+1..d}, the fraction lambda_1..k / trace C).

    n <= d (a small dataset): the eigenvectors of the n x n Gram matrix G = R R^T give C's, u =
    R^T v / sqrt(mu) with lambda = mu / n (the snapshot method; C has rank <= n, its other
    eigenvalues are 0, and U_k is completed by an orthonormal basis of the rest). n > d: C is
    accumulated and only its k largest eigenpairs are computed. s^2 needs no other eigenvalue:
    the trace of C is their sum."""
    if n <= d:
        R = np.concatenate(list(residuals))
        mu, V = np.linalg.eigh(R @ R.T)
        mu, V = mu[::-1].clip(min=0.0), V[:, ::-1]
        r = min(int((mu > mu[0] * 1e-12).sum()), k)  # the rank, at most k
        U = R.T @ (V[:, :r] / np.sqrt(mu[:r]))
        if r < k:  # the null space: any orthonormal basis of U_r's complement (Householder QR)
            Q = np.linalg.qr(np.concatenate([U, np.eye(d)[:, :k]], axis=1))[0]
            U = np.concatenate([U, Q[:, r:k]], axis=1)
        lam = np.concatenate([mu[:r], np.zeros(k - r)]) / n
        trace = float(np.einsum("ij,ij->", R, R)) / n
    else:
        import scipy.linalg

        cov = np.zeros((d, d))
        for r_batch in residuals:
            cov += r_batch.T @ r_batch
        cov /= n
        lam, U = scipy.linalg.eigh(cov, subset_by_index=[d - k, d - 1])
        lam, U = lam[::-1].clip(min=0.0), U[:, ::-1]
        trace = float(np.trace(cov))
    s2 = max(trace - float(lam.sum()), 0.0) / (d - k)
    return lam, np.ascontiguousarray(U), s2, float(lam.sum() / max(trace, 1e-30))


def save(model: PCAModel, out_dir: str | os.PathLike[str]) -> tuple[Path, Path]:
    """``model.safetensors`` + ``model.json`` (format ``trajectory_lib.pca/1``), both atomic."""
    from safetensors.torch import save as st_save

    from trajectory_lib.core.fileio import sha256_file, write_json_atomic

    out = Path(out_dir)
    weights = out / WEIGHTS
    write_bytes_atomic(weights, st_save({k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}))
    side = {"format": PCA_FORMAT, "model_config": model.cfg.__dict__, **getattr(model, "meta", {}),
            "weights_sha256": sha256_file(weights)}
    return weights, write_json_atomic(side, out / SIDECAR)


def load(weights_path: str | os.PathLike[str], meta: dict[str, Any], device: str | torch.device = "cpu") -> PCAModel:
    from safetensors.torch import load_file

    model = PCAModel(PCAConfig(**meta["model_config"]))
    model.load_state_dict(load_file(str(weights_path), device=str(device)))
    model.meta = {k: v for k, v in meta.items() if k not in ("format", "model_config", "weights_sha256")}
    return model.to(device).eval()

