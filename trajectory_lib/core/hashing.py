"""Deterministic per-drawing hashes, one domain per use.

The per-class cap and the train/val/test split both hash the key_id. With one hash for both,
whatever survives a cap (the smallest hashes) would all land in one split. Each use therefore
hashes ``domain + NUL + key_id``, which makes the two orders independent while each stays a
pure function of the key_id: adding drawings never reshuffles the cap's choice, and a key_id
never changes split (in both formats, which share key_ids).
"""

from __future__ import annotations

import hashlib

CAP_DOMAIN = "trajectory_lib/cap"
SPLIT_DOMAIN = "trajectory_lib/split"


def key_hash64(domain: str, key_id: str) -> int:
    """First 8 bytes of sha256(domain NUL key_id), big-endian."""
    return int.from_bytes(hashlib.sha256(f"{domain}\0{key_id}".encode()).digest()[:8], "big")


def key_unit(domain: str, key_id: str) -> float:
    """key_hash64 mapped to [0, 1)."""
    return key_hash64(domain, key_id) / 2.0 ** 64


def settings_key(settings: dict) -> str:
    """A short stable digest of JSON-able settings (folder names of cached results)."""
    import json

    return hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:10]
