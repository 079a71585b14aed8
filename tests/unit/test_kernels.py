"""The compiled kernels by identities: known distances, rotations and heights."""

from __future__ import annotations

import numpy as np
import pytest

from trajectory_lib.simulation import kernels


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def test_polyline_distance_identities():
    rng = np.random.default_rng(0)
    poly = np.cumsum(rng.normal(0, 0.01, (30, 3)), axis=0)
    # points on the polyline are at distance 0
    t = rng.uniform(0, 1, 29)[:, None]
    on = poly[:-1] + t * np.diff(poly, axis=0)
    assert np.abs(kernels.points_polyline_distance(on, poly)).max() < 1e-12
    # a straight polyline: the distance of an offset point is the offset (inside) or the end distance
    line = np.array([[0.0, 0, 0], [0.5, 0, 0], [1.0, 0, 0]])
    p = np.array([[0.3, 0.2, 0.0], [0.7, 0.0, -0.1], [1.3, 0.4, 0.0], [-0.3, 0.0, 0.4]])
    np.testing.assert_allclose(kernels.points_polyline_distance(p, line), [0.2, 0.1, 0.5, 0.5], atol=1e-15)
    # one vertex, and a zero-length segment, measure to the vertex
    np.testing.assert_allclose(kernels.points_polyline_distance(p[:1], line[:1]), [np.hypot(0.3, 0.2)])
    np.testing.assert_allclose(kernels.points_polyline_distance(p[:1], line[[0, 0]]), [np.hypot(0.3, 0.2)])
    with pytest.raises(ValueError, match="empty polyline"):  # not a silent 0 from memory past the end
        kernels.points_polyline_distance(p, np.zeros((0, 3)))
    # never above the distance to a dense sampling of the polyline, and within its spacing
    dense = np.vstack([a + np.linspace(0, 1, 200)[:, None] * (b - a) for a, b in zip(poly[:-1], poly[1:])])
    q = poly.mean(axis=0) + rng.normal(0, 0.02, (50, 3))
    d = kernels.points_polyline_distance(q, poly)
    sampled = np.linalg.norm(q[:, None] - dense[None], axis=2).min(axis=1)
    assert (d <= sampled + 1e-15).all() and (sampled - d).max() < 1e-3


def test_sphere_centres_and_lowest_height_follow_the_group_frames():
    rng = np.random.default_rng(1)
    n = 5
    R = np.stack([np.stack([_rot_z(a) for a in rng.uniform(-3, 3, 7)]) for _ in range(n)])
    o = rng.normal(0, 1, (n, 7, 3))
    centre = rng.normal(0, 0.1, (4, 3))
    group = np.array([-1, 0, 3, 6])
    c = kernels.sphere_centres(R, o, group, centre)
    assert np.allclose(c[:, 0], centre[0])  # the world group does not move
    for s, g in enumerate(group[1:], start=1):
        assert np.allclose(c[:, s], np.einsum("nij,j->ni", R[:, g], centre[s]) + o[:, g])
    v = rng.normal(0, 0.1, (20, 3))
    z = kernels.lowest_height(R, o, 3, v)
    assert np.allclose(z, (np.einsum("nij,vj->nvi", R[:, 3], v)[..., 2] + o[:, 3, None, 2]).min(axis=1))


def test_pair_bounds_are_sphere_gaps_and_box_gaps():
    # spheres 0 and 1 (radii 0.1, 0.2) 1 m apart; sphere 2 (0.05) above a unit box turned 30 degrees
    world_c = np.array([[[0.0, 0, 0], [1.0, 0, 0], [0.0, 0, 1.5]]])
    yaw = np.pi / 6
    boxes = np.array([[0.0, 0, 0, 0.5, 0.5, 0.5, np.cos(yaw), np.sin(yaw)]])
    start = np.array([0, 1, 2, 3])
    term_a, term_b, term_box = np.array([0, 2, 1]), np.array([1, -1, -1]), np.array([-1, 0, 0])
    term_r = np.array([0.3, 0.05, 0.2])
    got = kernels.pair_bounds(world_c, np.array([0]), np.array([0, 1, 2]), start, term_a, term_b, term_box,
                              term_r, boxes)
    # pair 2: sphere 1 at x = 1 against the box turned 30 degrees: its corner region, exactly
    local = np.array([np.cos(yaw), -np.sin(yaw)])  # (1, 0) in the box frame
    out = np.maximum(np.abs(local) - 0.5, 0)
    np.testing.assert_allclose(got[0], [1.0 - 0.3, 1.0 - 0.05, np.linalg.norm(out) - 0.2], atol=1e-15)
    # a centre inside the box: distance 0, the bound is minus the radius
    inside = kernels.pair_bounds(world_c * 0, np.array([0]), np.array([1]), start, term_a, term_b, term_box,
                                 term_r, boxes)
    np.testing.assert_allclose(inside, [[-0.05]])


def test_every_kernel_module_uses_the_digest_named_cache_and_is_in_the_planning_cache_key():
    """numba re-compiles a cached function only when its own file changes, and the kernels call
    each other across files: every module with a compiled function must be in the digest that
    names the cache folder (and point numba there before its first kernel), and in the files
    the planning task's cache key holds."""
    import re
    from pathlib import Path

    import trajectory_lib
    from tasks.trajectories import _MODULES
    from trajectory_lib.core import kernel_cache

    root = Path(trajectory_lib.__file__).parent
    compiled = {str(p.relative_to(root)) for p in root.rglob("*.py") if re.search(r"^@njit", p.read_text(), re.M)}
    assert compiled == set(kernel_cache.KERNEL_FILES)
    for rel in compiled:
        text = (root / rel).read_text()
        assert re.search(r"^kernel_cache\.use\(\)", text, re.M), rel
        assert text.index("\nkernel_cache.use()") < text.index("\n@njit"), rel
    keyed = {Path(m).resolve() for m in _MODULES if isinstance(m, Path)}
    assert {(root / rel).resolve() for rel in compiled} <= keyed


def test_the_cache_folder_follows_the_kernels_source(monkeypatch, tmp_path):
    from trajectory_lib.core import kernel_cache

    monkeypatch.setenv("TRAJECTORY_CACHE_DIR", str(tmp_path))
    kernel_cache.cache_folder.cache_clear()
    try:
        first = kernel_cache.cache_folder()
        assert first.parent == tmp_path / "numba"
        fake = tmp_path / "src"
        for rel in kernel_cache.KERNEL_FILES:
            (fake / rel).parent.mkdir(parents=True, exist_ok=True)
            (fake / rel).write_bytes((kernel_cache._ROOT / rel).read_bytes())
        monkeypatch.setattr(kernel_cache, "_ROOT", fake)
        kernel_cache.cache_folder.cache_clear()
        assert kernel_cache.cache_folder() == first  # same sources, same folder
        (fake / "robot/fk_kernel.py").write_text((fake / "robot/fk_kernel.py").read_text() + "\n# edited\n")
        kernel_cache.cache_folder.cache_clear()
        assert kernel_cache.cache_folder() != first  # one file edited: every kernel compiles afresh
    finally:
        kernel_cache.cache_folder.cache_clear()
