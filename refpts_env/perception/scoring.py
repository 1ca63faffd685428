"""The trained scoring head of each detector model, and the bank of backbones and heads (torch).

A head reads the semantic half of a query (Eq. 6), centred and scaled to norm ``sqrt(d)`` in float64
(scale invariant, so the sum of Eq. 7 is read by its direction and huge legal values cannot
overflow), then a small MLP gives the logit of "this candidate is a real object"::

    conf = sigmoid(l2(gelu(l1(normalize(q_sem)))))

Heads are trained by ``experiments/train_query_head.py`` on single-agent candidates of simulated
episodes (RefPtsFusion's premise: no training for fusion) and shipped in
``refpts_env/perception/weights/query_heads.npz``, read with :mod:`importlib.resources` (no network).
The file records the widths it was trained for and each model's backbone checksum; a mismatch is an
error, never a silently wrong head.
"""

from __future__ import annotations

import io
import json
import math
from collections.abc import Mapping
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from refpts_env.config import ConfigError
from refpts_env.perception.backbone import SimulatedBackbone
from refpts_env.perception.queries import QueryPerceptionConfig, require_torch

torch = require_torch()
nn = torch.nn

#: Format version of the weights file.
WEIGHTS_VERSION = 1
#: The shipped weights, inside the package.
SHIPPED_WEIGHTS = "weights/query_heads.npz"
#: Hidden width of the heads.
HEAD_HIDDEN = 32
_WIDTHS = ("sem_dim", "appearance_dim", "hidden_dim")


class ScoringHead(nn.Module):
    """Semantic half of a query -> logit of being a real object.

    Args:
        sem_dim: d, the width of the semantic half.
        hidden: hidden width.
    """

    def __init__(self, sem_dim: int, hidden: int = HEAD_HIDDEN) -> None:
        super().__init__()
        self.sem_dim = sem_dim
        self.l1 = nn.Linear(sem_dim, hidden)
        self.l2 = nn.Linear(hidden, 1)

    def normalize(self, q_sem: torch.Tensor) -> torch.Tensor:
        """Centred, scaled to norm sqrt(d), in float64 (no overflow), returned as float32."""
        x = q_sem.double()
        x = x - x.mean(dim=1, keepdim=True)
        n = torch.linalg.vector_norm(x, dim=1, keepdim=True).clamp_min(1e-300)
        return (x * (math.sqrt(self.sem_dim) / n)).float()

    def forward(self, q_sem: torch.Tensor) -> torch.Tensor:
        """(N, d) semantic halves -> (N,) logits."""
        return self.l2(torch.nn.functional.gelu(self.l1(self.normalize(q_sem)))).squeeze(1)


def save_heads(
    path: str | Path,
    qcfg: QueryPerceptionConfig,
    heads: Mapping[str, ScoringHead],
    backbones: Mapping[str, SimulatedBackbone],
    info: Mapping[str, Any] | None = None,
) -> None:
    """Write ``heads`` (by model id) with the widths and backbone checksums they were trained for.

    The arrays are float32; ``info`` (JSON-serializable: training figures) is stored beside them.
    """
    meta = {
        "version": WEIGHTS_VERSION,
        **{k: getattr(qcfg, k) for k in _WIDTHS},
        "head_hidden": HEAD_HIDDEN,
        "checksums": {m: backbones[m].checksum() for m in heads},
        "info": dict(info or {}),
    }
    arrays = {"meta": np.array(json.dumps(meta, sort_keys=True))}
    for m, h in heads.items():
        for k, v in h.state_dict().items():
            arrays[f"{m}/{k}"] = v.detach().numpy().astype(np.float32)
    np.savez_compressed(path, **arrays)


def load_weights(source: str = "") -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """``(meta, arrays)`` of a weights file: ``""`` = the shipped one, else a path.

    Raises:
        ConfigError: the file is missing, unreadable or of another format version.
    """
    try:
        if source:
            raw = Path(source).read_bytes()
        else:
            raw = resources.files("refpts_env.perception").joinpath(SHIPPED_WEIGHTS).read_bytes()
        with np.load(io.BytesIO(raw), allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        meta = json.loads(str(arrays.pop("meta")))
    except (OSError, ValueError, KeyError) as e:
        where = source or f"refpts_env/perception/{SHIPPED_WEIGHTS}"
        raise ConfigError(f"perception.queries.weights: cannot read scoring-head weights {where!r}: {e}") from e
    if meta.get("version") != WEIGHTS_VERSION:
        raise ConfigError(
            f"perception.queries.weights: format version {meta.get('version')}, expected {WEIGHTS_VERSION}"
        )
    return meta, arrays


class QueryModels:
    """Every model's backbone and head, built once: agents of one model share the same modules.

    Args:
        qcfg: the query-perception settings.
        weights: ``(meta, arrays)`` as :func:`load_weights` returns; None reads ``qcfg.weights``.

    Raises:
        ConfigError: the weights were trained for other widths.
    """

    def __init__(
        self, qcfg: QueryPerceptionConfig, weights: tuple[dict[str, Any], dict[str, np.ndarray]] | None = None
    ):
        self.qcfg = qcfg
        self.meta, self._arrays = load_weights(qcfg.weights) if weights is None else weights
        bad = [k for k in _WIDTHS if self.meta.get(k) != getattr(qcfg, k)]
        if bad:
            got = ", ".join(f"{k}={self.meta.get(k)}" for k in bad)
            raise ConfigError(
                f"perception.queries: the scoring heads were trained for {got}; train heads for this config "
                "with experiments/train_query_head.py and pass them as perception.queries.weights"
            )
        self._backbones: dict[str, SimulatedBackbone] = {}
        self._heads: dict[str, ScoringHead] = {}

    @property
    def models(self) -> tuple[str, ...]:
        """Model ids that have a trained head."""
        return tuple(sorted(self.meta["checksums"]))

    def backbone(self, model_id: str) -> SimulatedBackbone:
        """The backbone of ``model_id`` (the same module for every agent of that model)."""
        bb = self._backbones.get(model_id)
        if bb is None:
            bb = self._backbones[model_id] = SimulatedBackbone(model_id, self.qcfg).eval()
        return bb

    def head(self, model_id: str) -> ScoringHead:
        """The trained head of ``model_id``.

        Raises:
            ConfigError: no head for that model, or its backbone is not the one the head was trained on.
        """
        h = self._heads.get(model_id)
        if h is not None:
            return h
        if model_id not in self.meta["checksums"]:
            raise ConfigError(
                f"perception.queries: no trained scoring head for model {model_id!r}; "
                f"heads exist for: {', '.join(self.models)}"
            )
        if self.meta["checksums"][model_id] != self.backbone(model_id).checksum():
            raise ConfigError(
                f"perception.queries: the backbone of {model_id!r} differs from the one its head was trained on "
                "(retrain with experiments/train_query_head.py)"
            )
        h = ScoringHead(self.qcfg.sem_dim, int(self.meta["head_hidden"]))
        prefix = f"{model_id}/"
        state = {k[len(prefix) :]: torch.from_numpy(v) for k, v in self._arrays.items() if k.startswith(prefix)}
        h.load_state_dict(state)
        self._heads[model_id] = h.eval()
        return h
