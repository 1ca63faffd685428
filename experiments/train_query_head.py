"""Train the scoring head of every detector model on simulated episodes; print held-out accuracy; save.

Query pools (every object a sensor has evidence for, clutter, and background queries:
:mod:`refpts_env.perception.evidence`) are collected from seeded SUMO episodes of the built-in
scenarios, driven by the oracle, for every sensor agent; each model's fixed backbone turns them into
queries and its head (:class:`ScoringHead`) is trained with binary cross-entropy to tell real objects
(``gt_id >= 0``) from clutter and background, on single-agent queries only (RefPtsFusion's premise:
fusion needs no training). Background queries are easy and many: a fifth of them is kept, weighted
5x. Held-out episodes (other seeds) give, per model, on the candidates (the hard part: real objects
against clutter), the accuracy at 0.5, the ROC AUC and the chance level (the majority class), and the
share of background queries the head would call detections. Then, as a diagnostic of Eq. 7, the
head's confidence on an ego query of a real object before and after adding ``lambda`` times a
homogeneous sender's query of the same object (by the sender's own confidence), or of a background
query of the same model.

Usage::

    python experiments/train_query_head.py                   # ships refpts_env/perception/weights/query_heads.npz
    python experiments/train_query_head.py --train-seeds 100 101 --heldout-seeds 900 --out /tmp/heads.npz
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from refpts_env.env import RefPtsParallelEnv
from refpts_env.perception.backbone import SimulatedBackbone
from refpts_env.perception.evidence import EvidenceModel
from refpts_env.perception.queries import QueryPerceptionConfig
from refpts_env.perception.scoring import ScoringHead, save_heads
from refpts_env.rollout import rollout
from refpts_env.scenario import load_scenario
from refpts_env.types import ObjectSet, WorldState

SHIPPED = Path(__file__).resolve().parents[1] / "refpts_env" / "perception" / "weights" / "query_heads.npz"
#: (scenario, episode length s): every sensor model appears (highway has all four).
SCENARIOS: tuple[tuple[str, float], ...] = (("highway", 30.0), ("intersection", 30.0), ("merge", 30.0))


class _Collector:
    """Stands in for an agent's detector: the env runs unchanged; the agent's candidates are recorded."""

    def __init__(self, detector: Any, evidence: EvidenceModel, rng: np.random.Generator, out: list[dict]) -> None:
        self.detector, self.evidence, self.rng, self.out = detector, evidence, rng, out
        self.frame = 0

    def detect(self, world: WorldState, agent: int, rng: np.random.Generator) -> ObjectSet:
        c = self.evidence.candidates(world, agent, self.rng)
        self.out.append(
            {
                "model": self.evidence.cfg.model_id,
                "agent": agent,
                "frame": self.frame,
                "feats": c.features,
                "xy": c.objects.pos[:, :2].astype(np.float32),
                "gt": c.objects.gt_id,
                "e": c.evidence,
                "bg": np.arange(len(c)) >= c.n_candidates,
            }
        )
        self.frame += 1
        return self.detector.detect(world, agent, rng)


def collect(qcfg: QueryPerceptionConfig, seeds: Sequence[int], tag: str) -> list[dict]:
    """Candidates of every sensor agent, frame by frame, over ``seeds`` x :data:`SCENARIOS`."""
    out: list[dict] = []
    for sc, dur in SCENARIOS:
        cfg = load_scenario(sc, duration_s=dur, fusion="refpts")
        for seed in seeds:
            env = RefPtsParallelEnv(cfg)
            try:
                for i, a in enumerate(cfg.agents):
                    dc = cfg.detector_config(a.detector)
                    if dc.kind == "sensor":
                        rng = np.random.default_rng([seed, i, 7])  # the collector's own stream
                        env.pipeline.detectors[i] = _Collector(
                            env.pipeline.detectors[i], EvidenceModel(dc, qcfg), rng, out
                        )
                start = len(out)
                rollout(env, "oracle", 1, seed, evaluate_planning=False)
                for rec in out[start:]:
                    rec["episode"] = (sc, seed)
            finally:
                env.close()
            print(f"  {tag}: {sc} seed {seed}: {sum(len(r['gt']) for r in out):,} candidates so far", flush=True)
    return out


#: Share of the background queries kept for training and evaluation (the rest is the same easy case).
BG_KEEP = 0.2


def queries(bb: SimulatedBackbone, recs: list[dict], seed: int) -> tuple[torch.Tensor, np.ndarray, np.ndarray]:
    """Semantic halves (N, d), labels (N,) and background flags (N,) of one model's rows: every candidate
    and a seeded :data:`BG_KEEP` share of the background queries (the head reads only ``q_sem``)."""
    g = np.random.default_rng(seed)
    keep = [~r["bg"] | (g.random(r["bg"].size) < BG_KEEP) for r in recs]
    with torch.inference_mode():
        q = torch.cat([bb.semantic(torch.from_numpy(r["feats"][k])) for r, k in zip(recs, keep, strict=True)])
    y = np.concatenate([(r["gt"] >= 0)[k] for r, k in zip(recs, keep, strict=True)])
    return q, y, np.concatenate([r["bg"][k] for r, k in zip(recs, keep, strict=True)])


def auc(score: np.ndarray, label: np.ndarray) -> float:
    """ROC AUC (Mann-Whitney, ties averaged)."""
    order = np.argsort(score, kind="stable")
    ranks = np.empty(score.size)
    s = score[order]
    i = 0
    while i < s.size:  # average ranks of ties
        j = i
        while j + 1 < s.size and s[j + 1] == s[i]:
            j += 1
        ranks[order[i : j + 1]] = 0.5 * (i + j) + 1.0
        i = j + 1
    n1 = int(label.sum())
    n0 = label.size - n1
    return float((ranks[label].sum() - n1 * (n1 + 1) / 2.0) / max(n1 * n0, 1))


def train_head(
    qcfg: QueryPerceptionConfig, q: torch.Tensor, y: np.ndarray, bg: np.ndarray, epochs: int, seed: int
) -> ScoringHead:
    """Binary cross-entropy on the semantic halves, background weighted 1 / :data:`BG_KEEP`; Adam."""
    torch.manual_seed(seed)
    head = ScoringHead(qcfg.sem_dim)
    x = q
    t = torch.from_numpy(y.astype(np.float32))
    w = torch.from_numpy(np.where(bg, 1.0 / BG_KEEP, 1.0).astype(np.float32))
    opt = torch.optim.Adam(head.parameters(), lr=3e-3, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, epochs)
    g = torch.Generator().manual_seed(seed)
    for _ in range(epochs):
        perm = torch.randperm(x.shape[0], generator=g)
        for k in range(0, x.shape[0], 512):
            idx = perm[k : k + 512]
            opt.zero_grad()
            loss = torch.nn.functional.binary_cross_entropy_with_logits(head(x[idx]), t[idx], weight=w[idx])
            loss.backward()
            opt.step()
        sched.step()
    return head.eval()


def confidences(head: ScoringHead, q_sem: torch.Tensor) -> np.ndarray:
    with torch.inference_mode():
        return torch.sigmoid(head(q_sem)).double().numpy()


def fusion_diagnostic(
    qcfg: QueryPerceptionConfig, bb: SimulatedBackbone, head: ScoringHead, recs: list[dict], lam: float
) -> list[dict[str, Any]]:
    """Ego confidence before/after Eq. 7 with a homogeneous sender's query of the same object, by sender confidence."""
    by_frame: dict[tuple, list[dict]] = {}
    for r in recs:
        by_frame.setdefault((r["episode"], r["frame"]), []).append(r)
    before, after, sender = [], [], []
    bg_before, bg_after = [], []
    for group in by_frame.values():
        for a in group:
            real = (a["gt"] >= 0).nonzero()[0]
            if real.size:  # the ego's real candidates, each with one background query of this frame's pools
                pool = np.concatenate([b["feats"][b["bg"]] for b in group])
                pick = np.random.default_rng(len(bg_before)).integers(0, len(pool), real.size)
                with torch.inference_mode():
                    qa = bb.semantic(torch.from_numpy(a["feats"][real]))
                    qg = bb.semantic(torch.from_numpy(pool[pick]))
                bg_before.append(confidences(head, qa))
                bg_after.append(confidences(head, qa + lam * qg))
            for b in group:
                if b is a:
                    continue
                common, ia, ib = np.intersect1d(a["gt"], b["gt"], return_indices=True)
                ok = common >= 0
                if not ok.any():
                    continue
                with torch.inference_mode():
                    qa = bb.semantic(torch.from_numpy(a["feats"][ia[ok]]))
                    qb = bb.semantic(torch.from_numpy(b["feats"][ib[ok]]))
                before.append(confidences(head, qa))
                after.append(confidences(head, qa + lam * qb))
                sender.append(confidences(head, qb))
    rows = []

    def row(label: str, b0: np.ndarray, a0: np.ndarray) -> dict[str, Any]:
        return {
            "sender_query": label,
            "pairs": int(b0.size),
            "ego_before": float(b0.mean()),
            "ego_after": float(a0.mean()),
            "detected_before": float((b0 >= qcfg.det_threshold).mean()),
            "detected_after": float((a0 >= qcfg.det_threshold).mean()),
        }

    if before:
        b0, a0, s0 = (np.concatenate(v) for v in (before, after, sender))
        for lo, hi in ((0.0, 0.3), (0.3, 0.5), (0.5, 0.8), (0.8, 0.95), (0.95, 1.01)):
            m = (s0 >= lo) & (s0 < hi)
            if m.any():
                rows.append(row(f"same object, conf [{lo:.2f}, {min(hi, 1.0):.2f})", b0[m], a0[m]))
    if bg_before:
        rows.append(row("a background query", np.concatenate(bg_before), np.concatenate(bg_after)))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--train-seeds", type=int, nargs="+", default=[100, 101, 102, 103, 104, 105])
    ap.add_argument("--heldout-seeds", type=int, nargs="+", default=[900, 901])
    ap.add_argument("--epochs", type=int, default=12)
    ap.add_argument("--lam", type=float, default=0.5, help="lambda of Eq. 7 for the fusion diagnostic")
    ap.add_argument("--out", type=Path, default=SHIPPED)
    args = ap.parse_args()
    torch.set_num_threads(1)
    qcfg = QueryPerceptionConfig()
    t0 = time.perf_counter()
    train = collect(qcfg, args.train_seeds, "train")
    held = collect(qcfg, args.heldout_seeds, "held-out")
    print(f"collected in {time.perf_counter() - t0:.0f} s")
    heads, backbones, info = {}, {}, {}
    print("\nHeld-out candidates (real objects vs clutter; background queries apart)\n")
    print("| model | train rows | held-out cand. | real share | chance | accuracy | margin | AUC | background >= thr |")
    print("|---|---|---|---|---|---|---|---|---|")
    for model in sorted({r["model"] for r in train}):
        bb = backbones[model] = SimulatedBackbone(model, qcfg).eval()
        q_tr, y_tr, bg_tr = queries(bb, [r for r in train if r["model"] == model], seed=1)
        q_ho, y_ho, bg_ho = queries(bb, [r for r in held if r["model"] == model], seed=2)
        head = heads[model] = train_head(qcfg, q_tr, y_tr, bg_tr, args.epochs, seed=0)
        conf_all = confidences(head, q_ho)
        conf, y = conf_all[~bg_ho], y_ho[~bg_ho]
        acc = float(((conf >= 0.5) == y).mean())
        chance = float(max(y.mean(), 1.0 - y.mean()))
        a = auc(conf, y)
        bg_fp = float((conf_all[bg_ho] >= qcfg.det_threshold).mean())
        info[model] = {
            "train_rows": int(y_tr.size),
            "heldout_candidates": int(y.size),
            "heldout_real_share": float(y.mean()),
            "accuracy": acc,
            "chance": chance,
            "auc": a,
            "background_detected": bg_fp,
        }
        print(
            f"| {model} | {y_tr.size:,} | {y.size:,} | {y.mean():.3f} | {chance:.3f} | {acc:.3f} | "
            f"{acc - chance:+.3f} | {a:.3f} | {bg_fp:.4f} |"
        )
    print(f"\nEq. 7 with lambda = {args.lam}: the head's confidence on an ego query of a real object before/after")
    print("adding a homogeneous sender's query (held-out frames): of the same object, by the sender's own")
    print(f"confidence, or a background query; 'detected' = confidence >= {qcfg.det_threshold}\n")
    print("| model | sender query | pairs | ego conf before | after | detected before | after |")
    print("|---|---|---|---|---|---|---|")
    for model, head in heads.items():
        rows = fusion_diagnostic(qcfg, backbones[model], head, [r for r in held if r["model"] == model], args.lam)
        info[model]["fusion_diagnostic"] = rows
        for r in rows:
            print(
                f"| {model} | {r['sender_query']} | {r['pairs']:,} | {r['ego_before']:.3f} | {r['ego_after']:.3f} | "
                f"{r['detected_before']:.3f} | {r['detected_after']:.3f} |"
            )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    info["_run"] = {"train_seeds": args.train_seeds, "heldout_seeds": args.heldout_seeds, "epochs": args.epochs}
    save_heads(args.out, qcfg, heads, backbones, info)
    print(f"\nsaved {args.out} ({args.out.stat().st_size:,} B); {time.perf_counter() - t0:.0f} s in all")
    print(
        json.dumps(
            {m: {k: round(v, 4) for k, v in i.items() if isinstance(v, float)} for m, i in info.items() if m != "_run"}
        )
    )


if __name__ == "__main__":
    main()
