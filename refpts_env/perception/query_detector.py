"""A detector whose detections come from queries: evidence -> backbone -> trained head -> threshold.

:class:`QueryDetector` has the :class:`~refpts_env.perception.detector.Detector` interface
(``detect(world, agent, rng) -> ObjectSet``): it takes the profile's query pool (candidates and
background queries: :class:`~refpts_env.perception.evidence.EvidenceModel`), computes every row's
query with its model's backbone and its confidence with its model's head in one batched torch call,
and reports the whole pool with the head's confidence as ``score`` and the query as ``query``. The
rows at or above ``det_threshold`` are the detections: the fusion keeps only those
(``fusion.min_score``), and a sender shares those above its ``min_score`` as reference points, while
its top-K queries are ranked over the whole pool (``comm.policy.top_k_min_score``), as the paper's
senders rank all their queries. :meth:`QueryDetector.score` is the same head on any queries: the
ego's fusion rescores fused (Eq. 7-8) and received queries with it, so the tracker's score follows
the head.

The scenario enables it: ``[perception.queries]`` (``load_scenario(name, perception__queries={})``)
makes :class:`~refpts_env.pipeline.FramePipeline` build one :class:`QueryDetector` per sensor agent
(:func:`query_detectors`) and give each agent's fusion its head; agents of other kinds keep their
detectors.

Torch is needed (the ``learn`` extra); importing this module without it raises an ImportError that
says what to install.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from refpts_env.perception.config import DetectorConfig
from refpts_env.perception.evidence import Candidates, EvidenceModel
from refpts_env.perception.queries import QueryPerceptionConfig, require_torch
from refpts_env.perception.scoring import QueryModels
from refpts_env.types import ObjectSet, WorldState

torch = require_torch()


class QueryDetector:
    """One agent's query-based detector.

    Args:
        cfg: the detector profile (kind ``"sensor"``).
        models: the shared bank of backbones and heads (agents of one model share its modules).

    Raises:
        ConfigError: the profile is not a sensor, or its model has no trained head.
    """

    def __init__(self, cfg: DetectorConfig, models: QueryModels) -> None:
        self.cfg = cfg
        self.qcfg = models.qcfg
        self.evidence = EvidenceModel(cfg, models.qcfg)
        self.backbone = models.backbone(cfg.model_id)
        self.head = models.head(cfg.model_id)

    def encode(self, cand: Candidates) -> tuple[np.ndarray, np.ndarray]:
        """Queries (N, 2d) float32 and head confidences (N,) float64 of every candidate."""
        n = len(cand)
        if n == 0:
            return np.zeros((0, self.qcfg.query_dim), np.float32), np.zeros(0)
        with torch.inference_mode():
            xy = torch.from_numpy(cand.objects.pos[:, :2].astype(np.float32))
            q = self.backbone(torch.from_numpy(cand.features), xy)
            conf = torch.sigmoid(self.head(q[:, self.qcfg.sem_dim :]))
        return q.numpy(), conf.double().numpy()

    def detect(self, world: WorldState, agent: int, rng: np.random.Generator) -> ObjectSet:
        """The query pool of possible agent ``agent`` in its frame, scored by the head.

        Returns:
            An :class:`ObjectSet` of ``max(pool_size, candidates)`` rows with ``score`` = head confidence
            (detections: ``score >= det_threshold``) and ``query`` = ``[q_pos; q_sem]``; ``gt_id`` -1 for
            clutter and background.
        """
        cand = self.evidence.candidates(world, agent, rng)
        q, conf = self.encode(cand)
        return cand.objects.updated(score=conf, query=q)

    def score(self, queries: np.ndarray) -> np.ndarray:
        """This model's head on any (N, 2d) queries (fused or received): (N,) confidences in [0, 1].

        Raises:
            ValueError: the queries are not ``2 * sem_dim`` wide.
        """
        d = self.qcfg.sem_dim
        if queries.ndim != 2 or queries.shape[1] != 2 * d:
            raise ValueError(f"queries must be (N, {2 * d}), got {queries.shape}")
        if queries.shape[0] == 0:
            return np.zeros(0)
        with torch.inference_mode():
            conf = torch.sigmoid(self.head(torch.from_numpy(np.ascontiguousarray(queries[:, d:], np.float32))))
        return conf.double().numpy()


def query_detectors(
    profiles: Sequence[DetectorConfig], qcfg: QueryPerceptionConfig | None = None
) -> list[QueryDetector | None]:
    """One :class:`QueryDetector` per sensor profile (None for ground-truth kinds), sharing one model bank."""
    models = QueryModels(qcfg or QueryPerceptionConfig())
    return [QueryDetector(c, models) if c.kind == "sensor" else None for c in profiles]
