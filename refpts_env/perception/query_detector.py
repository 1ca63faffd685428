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

Torch is needed (the ``learn`` extra); importing this module without it raises an ImportError that
says what to install.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from typing import Any

import numpy as np

from refpts_env.config import ConfigError
from refpts_env.fusion.refpts import RefPtsFusion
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


def attach_query_perception(env: Any, qcfg: QueryPerceptionConfig | None = None) -> list[QueryDetector | None]:
    """Give an env's pipeline query detectors, and its fusions their ego's head (before ``reset``).

    A stopgap until the pipeline builds them from the scenario (``/work/notes/queries_integration.md``):
    every agent whose profile is a sensor gets a :class:`QueryDetector` in ``env.pipeline.detectors``;
    after each pipeline reset every agent's fusion is rebuilt with ``min_score = det_threshold`` (the
    pool rows the fused scores leave below it are no detections) and, for query detectors,
    :meth:`QueryDetector.score` as its ``scorer``. Agents of other kinds keep their detectors (no
    queries).

    Args:
        env: a :class:`~refpts_env.env.RefPtsParallelEnv`, not yet reset.
        qcfg: query-perception settings (default: :class:`QueryPerceptionConfig`).

    Returns:
        The query detector of each agent (None where the profile is not a sensor).

    Raises:
        ConfigError: the senders' ``comm.policy.min_score`` is below ``det_threshold`` (they would share
            their whole pool as reference points), or a sensor model has no trained head.
    """
    qcfg = qcfg or QueryPerceptionConfig()
    pipe, cfg = env.pipeline, env.cfg
    low = sorted({p.cfg.min_score for p in pipe.policies if p.cfg.min_score < qcfg.det_threshold})
    if low and pipe.comm_on:
        raise ConfigError(
            f"comm.policy.min_score ({low[0]:g}) is below perception.queries.det_threshold ({qcfg.det_threshold:g}): "
            "senders would share their whole query pool as reference points; raise comm.policy.min_score"
        )
    dets = query_detectors([cfg.detector_config(a.detector) for a in cfg.agents], qcfg)
    for i, d in enumerate(dets):
        if d is not None:
            pipe.detectors[i] = d
    fusion_cfg = replace(cfg.fusion, min_score=max(cfg.fusion.min_score, qcfg.det_threshold))
    reset = pipe.reset

    def reset_with_heads(streams: Any) -> None:
        reset(streams)
        for i, d in enumerate(dets):
            pipe.fusions[i] = RefPtsFusion(fusion_cfg, i, scorer=None if d is None else d.score)

    pipe.reset = reset_with_heads
    return dets
