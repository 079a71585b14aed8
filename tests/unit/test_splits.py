"""The cap and the split hash the key_id in separate domains: what a cap keeps has every split."""

from __future__ import annotations

import numpy as np

from trajectory_lib.dataset.shards import split_of
from trajectory_lib.sketches.quickdraw import key_rank

FRACTIONS = {"train": 0.8, "val": 0.1, "test": 0.1}


def test_the_survivors_of_a_cap_fall_into_the_split_fractions():
    keys = [f"{5_000_000_000_000_000 + 7919 * i}" for i in range(20_000)]  # Quick, Draw!-like ids
    kept = sorted(keys, key=key_rank)[:2_000]  # a cap of 10%
    counts = np.bincount(split_of(kept, FRACTIONS), minlength=3)
    for k, p in zip(counts, FRACTIONS.values()):
        assert abs(k - 2_000 * p) <= 4 * np.sqrt(2_000 * p * (1 - p)), counts


def test_a_key_keeps_its_split_and_its_cap_rank_whatever_else_is_there():
    keys = [str(4_000_000 + i) for i in range(500)]
    alone = split_of(keys[:100], FRACTIONS)
    assert np.array_equal(split_of(keys, FRACTIONS)[:100], alone)
    small_cap = set(sorted(keys[:300], key=key_rank)[:50])
    big_cap = set(sorted(keys, key=key_rank)[:50])
    # adding data only swaps new drawings in: what stays in the cap was in it before
    assert (big_cap & set(keys[:300])) <= small_cap
