"""The simulated perception backbone of one detector model (torch; the ``learn`` extra).

A small fixed MLP per model turns each candidate's evidence features
(:mod:`refpts_env.perception.evidence`) into the semantic half of its query, and a fixed linear map of
a sinusoidal encoding of its measured position into the positional half::

    q = [q_pos; q_sem],   q_sem = layer_norm(W2 gelu(W1 f + b1) + b2),   q_pos = Wp pe(x, y)

The semantic half is layer-normalized (zero mean, unit variance per row, no affine), as a transformer
decoder's output is: every query has the same norm, so what a query says is its direction, and the
sum of Eq. 7 mixes directions (a weak or background query pulls a good one off course) rather than
letting the noisiest query dominate by its size.
The weights are a pure function of the model id (drawn from a numpy PCG64 stream seeded by its
hash), so every agent with the same model computes the same function: their queries live in one
space. Different models get unrelated weights, so a query of one model means nothing to another's
head. :meth:`SimulatedBackbone.checksum` fingerprints the weights; a scoring head records the
checksum of the backbone it was trained on and refuses any other.
"""

from __future__ import annotations

import hashlib
import math

import numpy as np

from refpts_env.perception.evidence import feature_width
from refpts_env.perception.queries import QueryPerceptionConfig, model_hash, require_torch

torch = require_torch()
nn = torch.nn

#: Spatial frequencies (rad/m) of the positional encoding: wavelengths from ~1,000 m down to ~2 m.
_FREQS = 2.0 * math.pi / np.geomspace(1000.0, 2.0, 8)


class SimulatedBackbone(nn.Module):
    """Evidence features and positions -> queries ``[q_pos; q_sem]`` for one model (weights fixed).

    Args:
        model_id: the detector model (``DetectorConfig.model_id``); it alone seeds the weights.
        qcfg: widths (``sem_dim``, ``appearance_dim``, ``hidden_dim``).
    """

    def __init__(self, model_id: str, qcfg: QueryPerceptionConfig) -> None:
        super().__init__()
        self.model_id = model_id
        d, h, f = qcfg.sem_dim, qcfg.hidden_dim, feature_width(qcfg)
        g = np.random.Generator(np.random.PCG64(model_hash(f"backbone/{model_id}")))

        def param(shape: tuple[int, ...], std: float) -> torch.nn.Parameter:
            w = torch.from_numpy(g.normal(0.0, std, shape).astype(np.float32))
            return nn.Parameter(w, requires_grad=False)

        # Variance-preserving scales: pre-activations and outputs of order one.
        self.w1 = param((f, h), math.sqrt(2.0 / f))
        self.b1 = param((h,), 0.1)
        self.w2 = param((h, d), math.sqrt(1.0 / h))
        self.b2 = param((d,), 0.1)
        self.wp = param((4 * _FREQS.size, d), math.sqrt(1.0 / (4 * _FREQS.size)))
        self.register_buffer("freqs", torch.from_numpy(_FREQS.astype(np.float32)), persistent=False)

    def semantic(self, feats: torch.Tensor) -> torch.Tensor:
        """(N, F) features -> (N, d) semantic halves (layer-normalized)."""
        h = torch.nn.functional.gelu(feats @ self.w1 + self.b1) @ self.w2 + self.b2
        return torch.nn.functional.layer_norm(h, (h.shape[1],))

    def positional(self, xy: torch.Tensor) -> torch.Tensor:
        """(N, 2) measured positions (sensor frame, metres) -> (N, d) positional halves."""
        ang = xy[:, :, None] * self.freqs  # (N, 2, n_freq)
        pe = torch.cat([torch.sin(ang), torch.cos(ang)], dim=2).reshape(xy.shape[0], 4 * self.freqs.shape[0])
        return pe @ self.wp

    def forward(self, feats: torch.Tensor, xy: torch.Tensor) -> torch.Tensor:
        """(N, F) features and (N, 2) positions -> (N, 2d) queries ``[q_pos; q_sem]``."""
        return torch.cat([self.positional(xy), self.semantic(feats)], dim=1)

    def checksum(self) -> str:
        """SHA-256 (hex, 16 digits) of the weights: what a trained head was trained against."""
        h = hashlib.sha256()
        for p in (self.w1, self.b1, self.w2, self.b2, self.wp):
            h.update(p.detach().numpy().tobytes())
        return h.hexdigest()[:16]
