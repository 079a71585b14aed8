"""One seed derivation for every random stream (training batches, evaluation noise, generation)."""

from __future__ import annotations

import hashlib
import json


def seed_int(*key: int | str) -> int:
    """A 63-bit seed from a tuple of ints and strings: stable across processes and Python runs
    (unlike ``hash()``), so a resumed training or a repeated evaluation draws the same numbers."""
    return int.from_bytes(hashlib.sha256(json.dumps(key).encode()).digest()[:8], "little") >> 1
