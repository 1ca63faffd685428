"""The simulated backbone, the trained scoring heads and query perception in the env (torch needed)."""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from refpts_env.comm.message import Fields  # noqa: E402
from refpts_env.config import ConfigError  # noqa: E402
from refpts_env.env import RefPtsParallelEnv  # noqa: E402
from refpts_env.frame import FrameRecord  # noqa: E402
from refpts_env.perception import PROFILES, Detector  # noqa: E402
from refpts_env.perception.backbone import SimulatedBackbone  # noqa: E402
from refpts_env.perception.evidence import EvidenceModel, object_appearance  # noqa: E402
from refpts_env.perception.queries import QueryPerceptionConfig  # noqa: E402
from refpts_env.perception.query_detector import QueryDetector  # noqa: E402
from refpts_env.perception.scoring import QueryModels, load_weights  # noqa: E402
from refpts_env.pipeline import FramePipeline  # noqa: E402
from refpts_env.rng import SeedStreams  # noqa: E402
from refpts_env.scenario import load_scenario, scenario_path  # noqa: E402
from refpts_env.types import ObjectSet, WorldState  # noqa: E402

QCFG = QueryPerceptionConfig()
D = QCFG.sem_dim


@pytest.fixture(scope="module")
def models() -> QueryModels:
    return QueryModels(QCFG)


def _feats(n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    g = np.random.default_rng(seed)
    f = g.normal(size=(n, 16 + 7 + 2)).astype(np.float32)
    return torch.from_numpy(f), torch.from_numpy(g.uniform(-60, 60, (n, 2)).astype(np.float32))


def test_same_model_same_weights_other_model_other_space() -> None:
    a1, a2 = SimulatedBackbone("lidar_pointpillars", QCFG), SimulatedBackbone("lidar_pointpillars", QCFG)
    b = SimulatedBackbone("camera_fcos3d", QCFG)
    assert a1.checksum() == a2.checksum() != b.checksum()
    f, xy = _feats(50, 0)
    with torch.inference_mode():
        qa1, qa2, qb = a1(f, xy), a2(f, xy), b(f, xy)
    assert qa1.shape == (50, 2 * D) and qa1.dtype == torch.float32
    assert torch.equal(qa1, qa2)  # one function: homogeneous agents share the query space
    sa, sb = qa1[:, D:] - qa1[:, D:].mean(1, keepdim=True), qb[:, D:] - qb[:, D:].mean(1, keepdim=True)
    cos = torch.nn.functional.cosine_similarity(sa, sb, dim=1)
    assert cos.abs().mean() < 0.2  # another model: unrelated directions for the same evidence


def test_weights_ship_with_the_package_and_match_the_backbones(models: QueryModels) -> None:
    meta, arrays = load_weights("")
    assert meta["sem_dim"] == D and set(meta["checksums"]) == {
        "camera_fcos3d",
        "lidar_centerpoint",
        "lidar_pointpillars",
        "radar_ars408",
    }
    assert all(v.dtype == np.float32 for v in arrays.values())
    for m in models.models:
        assert models.head(m) is models.head(m)  # one module per model, shared
    with pytest.raises(ConfigError, match="no trained scoring head for model 'nope'"):
        models.head("nope")
    with pytest.raises(ConfigError, match="trained for sem_dim=256"):
        QueryModels(replace(QCFG, sem_dim=128))


def test_appearance_noise_grows_as_evidence_weakens() -> None:
    ev = EvidenceModel(PROFILES["lidar_short"], QCFG)
    dist = np.array([5.0, 40.0, 58.0, 70.0])
    e = ev.evidence_of(dist, np.ones(4))
    assert np.all(np.diff(e) < 0) and e[0] > 0.9 and e[-1] < 0.1  # the profile's detection probability
    sigma = QCFG.noise_floor + QCFG.noise_gain * (1 / np.maximum(e, QCFG.min_evidence) - 1)
    assert np.all(np.diff(sigma) > 0)
    a = object_appearance(np.array([5, 5, 6]), np.array([0, 0, 0]), 16)
    np.testing.assert_array_equal(a[0], a[1])  # a pure function of the object
    assert abs(np.linalg.norm(a[2]) - 1) < 1e-6 and a[0] @ a[2] > 0.3  # same class: related looks


class _Collect:
    """Records each sensor agent's candidates while the env runs its own detectors."""

    def __init__(self, det: Any, ev: EvidenceModel, out: list[tuple[str, Any]], seed: int) -> None:
        self.det, self.ev, self.out, self.rng = det, ev, out, np.random.default_rng(seed)

    def detect(self, world: WorldState, agent: int, rng: np.random.Generator) -> ObjectSet:
        self.out.append((self.ev.cfg.model_id, self.ev.candidates(world, agent, self.rng)))
        return self.det.detect(world, agent, rng)


@pytest.fixture(scope="module")
def heldout() -> list[tuple[str, Any]]:
    """Candidates of seeds the heads never saw (training uses 100-105, held-out 900-901)."""
    out: list[tuple[str, Any]] = []
    from refpts_env.rollout import rollout

    for sc in ("highway", "intersection"):
        env = RefPtsParallelEnv(sc, duration_s=12.0, fusion="refpts")
        try:
            for i, a in enumerate(env.cfg.agents):
                dc = env.cfg.detector_config(a.detector)
                env.pipeline.detectors[i] = _Collect(env.pipeline.detectors[i], EvidenceModel(dc, QCFG), out, 40 + i)
            rollout(env, "oracle", 1, 4242, evaluate_planning=False)
        finally:
            env.close()
    return out


def _conf_labels(
    models: QueryModels, recs: list[tuple[str, Any]], model: str, head_of: str, background: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """Head confidences and labels of one model's candidates (or, with ``background``, its background queries)."""
    bb, head = models.backbone(model), models.head(head_of)
    rows = [(x, slice(x.n_candidates, None) if background else slice(0, x.n_candidates)) for m, x in recs if m == model]
    with torch.inference_mode():
        q = torch.cat([bb.semantic(torch.from_numpy(x.features[r])) for x, r in rows])
        conf = torch.sigmoid(head(q)).numpy()
    return conf, np.concatenate([x.objects.gt_id[r] >= 0 for x, r in rows])


def _auc(s: np.ndarray, y: np.ndarray) -> float:
    pos, neg = s[y], s[~y]
    return float((pos[:, None] > neg[None, :]).mean() + 0.5 * (pos[:, None] == neg[None, :]).mean())


def test_trained_heads_beat_chance_on_heldout_episodes(models: QueryModels, heldout: list) -> None:
    """On every model: accuracy at 0.5 at least 0.10 above chance (the majority class) and ROC AUC >= 0.9.

    Measured on these episodes (seed 4242; candidates: real objects against clutter), accuracy / chance /
    AUC: camera_fcos3d 0.890 / 0.560 / 0.967, lidar_centerpoint 0.924 / 0.761 / 0.965, lidar_pointpillars
    0.893 / 0.639 / 0.944, radar_ars408 0.922 / 0.631 / 0.940; the margins sit below the weakest of them.
    Background queries the head would call detections: under 1 %.
    """
    for model in models.models:
        conf, y = _conf_labels(models, heldout, model, model)
        assert y.size > 150 and 0 < y.mean() < 1
        acc = ((conf >= 0.5) == y).mean()
        chance = max(y.mean(), 1 - y.mean())
        print(model, y.size, round(float(acc), 3), round(float(chance), 3), round(_auc(conf, y), 3))
        assert acc >= chance + 0.10, (model, acc, chance)
        assert _auc(conf, y) >= 0.9, model
        bg, _ = _conf_labels(models, heldout, model, model, background=True)
        assert bg.size > 1000 and (bg >= QCFG.det_threshold).mean() < 0.01, model


def test_a_head_reads_only_its_own_models_queries(models: QueryModels, heldout: list) -> None:
    """The lidar_short head on lidar_long queries (another model) is close to chance."""
    own = _auc(*_conf_labels(models, heldout, "lidar_centerpoint", "lidar_centerpoint"))
    other = _auc(*_conf_labels(models, heldout, "lidar_centerpoint", "lidar_pointpillars"))
    assert own >= 0.9 and other < own - 0.2


def test_query_detector_scores_are_the_head_and_survive_huge_values(models: QueryModels) -> None:
    env = RefPtsParallelEnv("highway", duration_s=2.0)
    try:
        env.reset(seed=1)
        world = env.world
    finally:
        env.close()
    qd = QueryDetector(PROFILES["lidar_short"], models)
    d1 = qd.detect(world, 0, np.random.default_rng(5))
    d2 = qd.detect(world, 0, np.random.default_rng(5))
    assert len(d1) == QCFG.pool_size and d1.query.shape == (len(d1), 2 * D) and d1.query.dtype == np.float32
    det = d1.score >= QCFG.det_threshold  # the detections among the pool
    assert 3 < det.sum() < 30 and (d1.gt_id[det] >= 0).mean() > 0.7
    np.testing.assert_array_equal(d1.score, d2.score)  # same stream, same detections, bit for bit
    np.testing.assert_array_equal(d1.query, d2.query)
    np.testing.assert_allclose(qd.score(d1.query), d1.score, rtol=0, atol=1e-6)  # score() is the same head
    big = np.full((2, 2 * D), np.finfo(np.float32).max, np.float32)
    big[1, D::2] *= -1
    s = qd.score(big)
    assert np.isfinite(s).all() and ((s >= 0) & (s <= 1)).all()
    with pytest.raises(ValueError, match="queries must be"):
        qd.score(d1.query[:, :D])


# --- query perception in the scenario ------------------------------------------------------------


def test_the_scenario_key_builds_query_detectors_and_gives_each_fusion_its_head(tmp_path: Any) -> None:
    """``[perception.queries]`` (TOML) gives every sensor agent a QueryDetector, its fusion the head."""
    toml = tmp_path / "q.toml"
    toml.write_text(scenario_path("intersection").read_text() + "\n[perception.queries]\ndet_threshold = 0.35\n")
    cfg = load_scenario(toml, policy={"min_score": 0.5})
    assert cfg.perception.queries == QueryPerceptionConfig(det_threshold=0.35)
    cfg = replace(cfg, agents=(*cfg.agents[:-1], replace(cfg.agents[-1], detector="gt")))  # one non-sensor agent
    pipe = FramePipeline(cfg)
    ego, s1, s2 = pipe.detectors
    assert isinstance(ego, QueryDetector) and isinstance(s1, QueryDetector)
    assert type(s2) is Detector and pipe.scorers[2] is None  # ground-truth kinds keep their detector, no head
    assert ego.cfg.model_id == "lidar_centerpoint" and s1.cfg.model_id == "lidar_pointpillars"
    assert ego.backbone.checksum() != s1.backbone.checksum()
    assert pipe.scorers[0] == ego.score and pipe.scorers[1] == s1.score
    assert pipe.fusion_cfg.min_score == 0.35  # pool rows below the threshold are no detections
    pipe.reset(SeedStreams(3))
    assert [f.scorer for f in pipe.fusions] == [ego.score, s1.score, None]
    # Agents of one model share its modules (one query space); the Python route builds the same thing.
    same = FramePipeline(load_scenario("intersection", perception__queries={}))
    d = same.detectors
    assert all(isinstance(x, QueryDetector) for x in d) and d[1].backbone is d[2].backbone and d[1].head is d[2].head
    assert d[0].backbone is not d[1].backbone and same.fusion_cfg.min_score == QCFG.det_threshold
    plain = FramePipeline(load_scenario("intersection"))
    assert all(type(x) is Detector for x in plain.detectors) and plain.scorers == [None] * 3


def test_senders_min_score_below_the_detection_threshold_is_refused() -> None:
    with pytest.raises(
        ConfigError, match=r"comm\.policy\.min_score \(0\.1\) is below perception\.queries\.det_threshold"
    ):
        load_scenario("intersection", policy={"min_score": 0.1}, perception__queries={})
    with pytest.raises(ConfigError, match=r"comm\.policy\.min_score \(0\.5\) is below .*det_threshold \(0\.6\)"):
        load_scenario("intersection", perception__queries={"det_threshold": 0.6})
    load_scenario("intersection", policy={"min_score": 0.3}, perception__queries={})  # at the threshold: fine
    load_scenario("intersection", policy={"min_score": 0.1}, perception__queries={}, comm__enabled=False)  # no V2V
    load_scenario("intersection", policy={"min_score": 0.1})  # no query perception: any min_score


def _homogeneous(k: int, seconds: float = 5.0) -> RefPtsParallelEnv:
    cfg = load_scenario("intersection", duration_s=seconds, fusion="refpts", perception__queries={})
    cfg = replace(
        cfg,
        agents=tuple(replace(a, detector="lidar_long") for a in cfg.agents),
        comm=replace(cfg.comm, policy=replace(cfg.comm.policy, top_k_queries=k, top_k_min_score=0.0)),
    )
    return RefPtsParallelEnv(cfg)


def _frames(env: RefPtsParallelEnv, seed: int) -> list[FrameRecord]:
    out = []
    env.reset(seed=seed)
    while env.agents:
        out.append(env.record)
        env.step({a: np.zeros(env.action_space(a).shape, np.float32) for a in env.agents})
    return out


@pytest.fixture(scope="module")
def runs() -> dict[str, list[FrameRecord]]:
    """Seeded 5 s homogeneous intersection episodes: K = 10 twice, K = 0 once."""
    out = {}
    for name, k in (("a", 10), ("b", 10), ("k0", 0)):
        env = _homogeneous(k)
        try:
            assert all(isinstance(d, QueryDetector) for d in env.pipeline.detectors)
            out[name] = _frames(env, 7)
        finally:
            env.close()
    return out


def test_same_seed_same_run_bit_for_bit(runs: dict[str, list[FrameRecord]]) -> None:
    a, b = runs["a"], runs["b"]
    assert len(a) == len(b) > 10
    for ra, rb in zip(a, b, strict=True):  # torch seeded from the env's streams: bit for bit
        for fa, fb in zip(ra.agents, rb.agents, strict=True):
            for name in ("pos", "score", "gt_id", "query"):
                assert getattr(fa.detections, name).tobytes() == getattr(fb.detections, name).tobytes()
                assert getattr(fa.fused.objects, name).tobytes() == getattr(fb.fused.objects, name).tobytes()
            assert fa.tracks.objects.score.tobytes() == fb.tracks.objects.score.tobytes()
            assert [m.objects.query is None or m.objects.query.tobytes() for m in fa.sent] == [
                m.objects.query is None or m.objects.query.tobytes() for m in fb.sent
            ]


def test_k_changes_the_egos_fused_detections(runs: dict[str, list[FrameRecord]]) -> None:
    a, k0 = [r.agents[0] for r in runs["a"]], [r.agents[0] for r in runs["k0"]]
    fused = sum(f.fused.stats.n_queries_fused for f in a)
    assert fused > 0 and sum(f.fused.stats.n_queries_fused for f in k0) == 0
    # The ego's own detections are the same with and without queries; what it fuses is not.
    assert all(x.detections.score.tobytes() == y.detections.score.tobytes() for x, y in zip(a, k0, strict=True))
    differ = [x.fused.objects.score.tobytes() != y.fused.objects.score.tobytes() for x, y in zip(a, k0, strict=True)]
    assert sum(differ) >= 3
    assert a[-1].fused.objects.query is not None  # the fused queries reach the fusion result
    assert all((f.fused.objects.score >= QCFG.det_threshold).all() for f in a)  # fused detections: >= threshold


def test_records_hold_the_detections_not_the_pool(runs: dict[str, list[FrameRecord]]) -> None:
    n_det = []
    for rec in runs["a"]:
        for f in rec.agents:
            d = f.detections
            assert (d.score >= QCFG.det_threshold).all() and len(d) < QCFG.pool_size
            assert d.query.shape == (len(d), QCFG.query_dim)
            n_det.append(len(d))
    assert np.mean(n_det) > 1 and max(n_det) >= 5  # detections, not an empty record


def test_senders_top_k_queries_and_their_bytes_in_the_episode(runs: dict[str, list[FrameRecord]]) -> None:
    """Each sender's query message carries its K = 10 most confident pool rows (ranked over the whole pool,
    so some score below the sharing threshold), and the bytes the ego was due are the codec's exact count."""
    env = _homogeneous(10)
    codec = env.pipeline.codec
    env.close()
    below = 0
    for rec in runs["a"][1:]:
        due = 0
        for s, f in enumerate(rec.agents):
            qmsgs = [m for m in f.sent if m.fields & Fields.QUERY]
            assert len(qmsgs) == 1 and len(qmsgs[0].objects) == 10
            q = qmsgs[0].objects
            assert q.query.shape == (10, QCFG.query_dim) and (np.diff(q.score) <= 0).all()
            main = [m for m in f.sent if not m.fields & Fields.QUERY]
            assert all((m.objects.score >= 0.5).all() and m.objects.query is None for m in main)
            below += int((q.score < 0.5).sum())
            if s:
                due += sum(
                    codec.message_bytes(len(m.objects), m.fields, QCFG.query_dim if m.fields & Fields.QUERY else 0)
                    for m in f.sent
                )
        assert rec.agents[0].comm["payload_bytes_due"] == due
    assert below > 0
