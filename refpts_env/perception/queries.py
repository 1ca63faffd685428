"""Feature queries: the query-perception configuration, and counter-based embeddings.

Two kinds of queries exist:

* **Backbone queries** (:class:`QueryPerceptionConfig`, :mod:`refpts_env.perception.backbone`): a
  simulated perception backbone per detector model turns each candidate's evidence into a query
  ``[q_pos; q_sem]`` and a trained scoring head decides which candidates become detections. This
  needs torch (the ``learn`` extra); :func:`require_torch` says so when it is missing.
* **Identity queries** (``DetectorConfig.query_dim``): a fixed unit embedding per (ground-truth
  object, model) plus noise, made by the detector itself; no torch, no head (for codec and fusion
  tests).

Both rest on :func:`object_embedding`: homogeneous detectors (same ``model_id``) must see the *same*
latent for the same object, independent of any random stream, so it is a counter-based hash
(splitmix64 of object id, model hash and dimension index, then Box-Muller), fully vectorized: no
per-object Generator.
"""

from __future__ import annotations

import hashlib
import importlib
from dataclasses import dataclass
from types import ModuleType

import numpy as np

from refpts_env.config import ConfigError, check_range

#: What to install for backbone queries and the scoring head.
TORCH_HINT = (
    'query perception (the simulated backbone and its scoring head) needs torch: pip install "refpts-env[learn]"'
)


def require_torch() -> ModuleType:
    """The ``torch`` module, or an ImportError that names the extra to install.

    Raises:
        ImportError: torch is not installed (the message is :data:`TORCH_HINT`).
    """
    try:
        return importlib.import_module("torch")
    except ImportError as e:
        raise ImportError(TORCH_HINT) from e


@dataclass(frozen=True)
class QueryPerceptionConfig:
    """The simulated backbone, its evidence model and the scoring head (one config for every agent).

    Every candidate of a detector (each ground-truth object it has evidence for, and clutter) gets a
    query ``[q_pos; q_sem]`` (``2 * sem_dim`` float32) from its model's backbone; background queries
    that attend to nothing (no evidence, anywhere in the field of view) fill the pool up to
    ``pool_size``, as a DETR-style decoder always outputs its fixed number of queries. The model's
    trained head maps ``q_sem`` to a confidence; the detector reports its whole pool with those
    confidences as scores, and the rows at or above ``det_threshold`` are its detections (the fusion
    keeps only those: ``fusion.min_score``; senders share top-K queries ranked over the whole pool).
    The evidence ``e`` of a true object is the profile's own detection probability at its distance and
    visible fraction; its latent appearance is observed with noise of norm
    ``noise_floor + noise_gain * (1 / e - 1)`` (so weak evidence gives a noisy query).

    Attributes:
        sem_dim: d, the width of each half of a query (Eq. 6); queries are ``2 * sem_dim`` wide.
        appearance_dim: width of the latent appearance the backbone observes.
        hidden_dim: width of the backbone's hidden layer.
        det_threshold: pool rows whose head confidence is at least this are detections, in (0, 1).
        pool_size: queries per detector and frame: candidates, then background queries up to this many
            (more candidates than this are all kept; 0 = candidates only).
        clutter_scale: clutter candidates per frame, as a multiple of the profile's clutter and false
            positive rates (the head rejects most of them).
        noise_floor: appearance noise norm at full evidence (the appearance has unit norm).
        noise_gain: growth of the noise norm as evidence weakens.
        min_evidence: evidence is floored here before ``1 / e``.
        weights: scoring-head weights: ``""`` = the ones shipped with the package, else an ``.npz`` path
            written by ``experiments/train_query_head.py``.
    """

    sem_dim: int = 256
    appearance_dim: int = 16
    hidden_dim: int = 128
    det_threshold: float = 0.3
    pool_size: int = 100
    clutter_scale: float = 4.0
    noise_floor: float = 0.2
    noise_gain: float = 0.5
    min_evidence: float = 0.02
    weights: str = ""

    def __post_init__(self) -> None:
        p = "perception.queries."
        for name, lo, hi in (
            ("sem_dim", 1, 2048),
            ("appearance_dim", 1, 256),
            ("hidden_dim", 1, 2048),
            ("pool_size", 0, 4096),
        ):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int):
                raise ConfigError(f"{p}{name} must be an integer, got {v!r}")
            check_range(p + name, v, lo, hi)
        check_range(p + "det_threshold", self.det_threshold, 0.0, 1.0, lo_open=True, hi_open=True)
        check_range(p + "clutter_scale", self.clutter_scale, 0.0, 100.0)
        check_range(p + "noise_floor", self.noise_floor, 0.0, 100.0)
        check_range(p + "noise_gain", self.noise_gain, 0.0, 100.0)
        check_range(p + "min_evidence", self.min_evidence, 0.0, 1.0, lo_open=True)
        if not isinstance(self.weights, str):
            raise ConfigError(f"{p}weights must be a path string ('' = shipped), got {self.weights!r}")

    @property
    def query_dim(self) -> int:
        """Width of a whole query, ``2 * sem_dim``."""
        return 2 * self.sem_dim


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
