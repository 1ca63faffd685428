"""Synthetic feature queries: a fixed unit embedding per (ground-truth object, model).

Homogeneous detectors (same ``model_id``) must produce the *same* embedding for the
same object, independent of any random stream, so it is a counter-based hash
(splitmix64 of object id, model hash and dimension index, then Box-Muller), fully
vectorized: no per-object Generator.
"""

from __future__ import annotations

import hashlib

import numpy as np

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_ID_MUL = np.uint64(0xD6E8FEB86659FD93)


def model_hash(model_id: str) -> int:
    """A 64-bit hash of a model id string (stable across runs and platforms)."""
    return int.from_bytes(hashlib.sha256(model_id.encode()).digest()[:8], "little")


def _splitmix64(x: np.ndarray) -> np.ndarray:
    z = x + _GOLDEN
    z = (z ^ (z >> np.uint64(30))) * _M1
    z = (z ^ (z >> np.uint64(27))) * _M2
    return z ^ (z >> np.uint64(31))


def object_embedding(gt_ids: np.ndarray, model: int, dim: int) -> np.ndarray:
    """(N, dim) float32 unit vectors, a pure function of (id, model, dim).

    Args:
        gt_ids: (N,) non-negative integer object ids.
        model: 64-bit model hash (see :func:`model_hash`).
        dim: embedding dimension (> 0).
    """
    ids = np.asarray(gt_ids, dtype=np.int64).astype(np.uint64)
    with np.errstate(over="ignore"):
        key = ids * _ID_MUL ^ np.uint64(model)
        h = _splitmix64(key[:, None] + np.arange(dim, dtype=np.uint64)[None, :] * _GOLDEN)
    u1 = ((h >> np.uint64(32)).astype(np.float64) + 0.5) * (1.0 / 4294967296.0)
    u2 = ((h & np.uint64(0xFFFFFFFF)).astype(np.float64) + 0.5) * (1.0 / 4294967296.0)
    g = np.sqrt(-2.0 * np.log(u1)) * np.cos(2.0 * np.pi * u2)
    g /= np.linalg.norm(g, axis=1, keepdims=True)
    return g.astype(np.float32)


def noisy_queries(emb: np.ndarray, noise_std: float, rng: np.random.Generator) -> np.ndarray:
    """Embeddings plus isotropic noise of expected relative norm ``noise_std``, renormalized."""
    if noise_std <= 0.0 or emb.shape[0] == 0:
        return emb
    d = emb.shape[1]
    q = emb + rng.normal(0.0, noise_std / np.sqrt(d), emb.shape).astype(np.float32)
    q /= np.maximum(np.linalg.norm(q, axis=1, keepdims=True), 1e-12)
    return q


def random_queries(n: int, dim: int, rng: np.random.Generator) -> np.ndarray:
    """(n, dim) float32 random unit vectors (false alarms: they match no object)."""
    g = rng.normal(size=(n, dim))
    g /= np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-12)
    return g.astype(np.float32)
