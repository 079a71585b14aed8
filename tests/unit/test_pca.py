"""The pca baseline's eigen-decomposition (model/pca.py ``principal_components``) against the
full one of the covariance: the same leading eigenvalues, subspace, s^2 and explained fraction,
for a dataset smaller than its dimension (the snapshot method, rank-deficient included) and a
larger one (the covariance's leading eigenpairs)."""

from __future__ import annotations

import numpy as np
import pytest

from trajectory_lib.model.pca import principal_components


@pytest.mark.parametrize(("n", "d", "k", "rank"), [(30, 200, 16, 30), (30, 200, 32, 27), (500, 120, 16, 120)])
def test_principal_components_are_the_full_eigen_decompositions(n, d, k, rank):
    rng = np.random.default_rng(n + k)
    R = rng.normal(size=(n, rank)) @ rng.normal(size=(rank, d)) * np.linspace(2.0, 0.1, d)
    lam, U = np.linalg.eigh(R.T @ R / n)
    lam, U = lam[::-1].clip(min=0.0), U[:, ::-1]
    top, Uk, s2, explained = principal_components(iter(np.array_split(R, 3)), n, d, k)
    assert np.allclose(top, lam[:k], rtol=1e-9, atol=1e-9 * lam[0])
    assert np.allclose(Uk.T @ Uk, np.eye(k), atol=1e-9)  # orthonormal, the completed null space too
    kept = min(k, rank)  # beyond the rank any basis of the null space is an eigenbasis
    assert np.allclose(Uk[:, :kept] @ Uk[:, :kept].T, U[:, :kept] @ U[:, :kept].T, atol=1e-8)
    assert s2 == pytest.approx(lam[k:].mean(), abs=1e-9 * lam[0])
    assert explained == pytest.approx(lam[:k].sum() / lam.sum(), rel=1e-9)
