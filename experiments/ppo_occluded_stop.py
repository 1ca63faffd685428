"""PPO, CleanRL-style in one file (torch, CPU): the ego learns to stop for the hidden car on ``occluded_stop``.

Task (stated, not tuned after the fact): ``refpts/OccludedStop-v0`` with cooperative perception
(``fusion="refpts_v"``: the sender ahead shares positions and velocities of what its long-range
lidar sees, the stopped car among them). The ego follows a truck at 24 m/s, 1 s behind; the truck
swerves round a stopped car ~14 m before it. The learner is the ego and controls only its
acceleration (``action="accel"``: ``Box(-1, 1, (1,))``, -1 = the braking limit -6.5 m/s^2, +1 = the
acceleration limit 2.6 m/s^2; the lane is kept), from the flattened fused-track observation
(``observation="flat"``, 364 floats); the sender drives with the rule planner. Episodes last 12 s
(60 frames at 5 Hz; the stopped car is reached after ~6 s at 24 m/s). The env's reward is
progress (1 per frame at the speed limit) - 20 on a collision - comfort and jerk costs.

Reward shaping (training only; every number reported is the env's unshaped return). With the env's
reward alone the first design did not learn (23k steps: training collision rate still 0.7-0.96,
deterministic return 7-8 = the untrained policy's): until the ego comes to a full stop, braking
earns nothing, since a crash at 10 m/s costs what one at 24 m/s does and happens at the same
spot, after the same progress; random exploration almost never stops the car. So during training
a collision costs an extra ``impact_weight * v / 24 m/s`` (v: the ego's speed on the frame before
the impact; default 20, so a crash at 24 m/s costs 40 in all, a crash at walking pace ~20): a
slower impact is a better one, which gives braking a gradient long before it avoids the crash.
The initial action std is 0.6 (log-std -0.5) instead of CleanRL's 1.0, so the car-following
part is not drowned in noise.

The rule planner may also change lanes and drive round the stopped car; the learner cannot, so it
can approach the planner's return but, in 12 s, not reach it. The table therefore also has the rule
planner with its lane command dropped (``planner_lane_kept``): the comparable rule-based driver.

CleanRL's continuous-action PPO (GAE, clipped surrogate, value clipping, advantage normalisation,
annealed learning rate), with the observation normalisation inside the model (so the trained
policy is self-contained), rewards scaled by the running std of the discounted return, and
truncated episodes bootstrapped from their final observation. Two env processes.

Evaluation: PPO (deterministic) vs the untrained network vs the rule planner (as it is, and with
the lane kept) vs the oracle (the planner on ground truth), all through :func:`refpts_env.rollout`
on the same seeded episodes (seeds 0 .. N-1, consecutive, not chosen by outcome; training uses
seeds from 10,000 on), with mean +- standard error and paired 95 % intervals of the return
differences.

    python experiments/ppo_occluded_stop.py --total-steps 100000 --out experiments/results/ppo
"""

from __future__ import annotations

import argparse
import copy
import csv
import shlex
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from scipy import stats
from torch import nn
from torch.distributions.normal import Normal

import refpts_env  # noqa: F401 (registers the Gymnasium ids)
from refpts_env import parallel_env, rollout
from refpts_env.policies import PolicyOutput, make_policy
from refpts_env.single_agent import GymPolicy

ENV_ID = "refpts/OccludedStop-v0"
TRAIN_SEED = 10_000


def env_kwargs(args: argparse.Namespace) -> dict:
    """The training env: the learner's view (flat observation, acceleration only); safety metrics only (faster)."""
    return {
        "fusion": args.fusion,
        "duration_s": args.duration_s,
        "action": "accel",
        "observation": "flat",
        "metrics.recorders": ("safety",),
    }


class ImpactSpeedPenalty(gym.Wrapper):
    """Training-only shaping: a collision costs ``weight * v / v_ref`` more (v: speed on the frame before).

    ``info["env_reward"]`` keeps the env's own reward.
    """

    def __init__(self, env: gym.Env, weight: float, v_ref: float = 24.0) -> None:
        super().__init__(env)
        self.weight, self.v_ref, self._speed = weight, v_ref, 0.0

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self._speed = float(info["speed"])
        return obs, info

    def step(self, action):
        obs, r, term, trunc, info = self.env.step(action)
        info["env_reward"] = r
        if info["collision"]:
            r -= self.weight * self._speed / self.v_ref
        self._speed = float(info["speed"])
        return obs, r, term, trunc, info


def make_train_env(args: argparse.Namespace) -> gym.Env:
    return ImpactSpeedPenalty(gym.make(ENV_ID, **env_kwargs(args)), args.impact_weight)


class LaneKept:
    """The rule planner with its lane command dropped: the rule-based driver with the learner's action space."""

    def __init__(self) -> None:
        self.planner = None

    def __call__(self, obs: dict) -> PolicyOutput:
        out = self.planner(obs)
        action = np.array(out.action, np.float32)
        action[1] = 0.0
        return PolicyOutput(action, out.plan)

    def reset(self) -> None:
        if self.planner is not None:
            self.planner.reset()


def layer_init(layer: nn.Linear, std: float = np.sqrt(2), bias: float = 0.0) -> nn.Linear:
    torch.nn.init.orthogonal_(layer.weight, std)
    torch.nn.init.constant_(layer.bias, bias)
    return layer


class RunningNorm(nn.Module):
    """Observation normalisation with running mean/variance (parallel merge), clipped to +-clip."""

    def __init__(self, n: int, clip: float = 10.0) -> None:
        super().__init__()
        self.clip = clip
        self.register_buffer("mean", torch.zeros(n, dtype=torch.float64))
        self.register_buffer("var", torch.ones(n, dtype=torch.float64))
        self.register_buffer("count", torch.tensor(1e-4, dtype=torch.float64))

    def update(self, x: torch.Tensor) -> None:
        x = x.double()
        b_mean, b_var, b_n = x.mean(0), x.var(0, unbiased=False), x.shape[0]
        delta, tot = b_mean - self.mean, self.count + b_n
        m2 = self.var * self.count + b_var * b_n + delta**2 * self.count * b_n / tot
        self.mean += delta * b_n / tot
        self.var.copy_(m2 / tot)
        self.count.copy_(tot)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        z = (x.double() - self.mean) / torch.sqrt(self.var + 1e-8)
        return z.clamp(-self.clip, self.clip).float()


class Agent(nn.Module):
    """Actor-critic MLPs (64-64 tanh) over normalised observations; diagonal Gaussian actions."""

    def __init__(self, n_obs: int, n_act: int) -> None:
        super().__init__()
        self.norm = RunningNorm(n_obs)

        def mlp(out: int, std: float) -> nn.Sequential:
            return nn.Sequential(
                layer_init(nn.Linear(n_obs, 64)),
                nn.Tanh(),
                layer_init(nn.Linear(64, 64)),
                nn.Tanh(),
                layer_init(nn.Linear(64, out), std=std),
            )

        self.critic = mlp(1, 1.0)
        self.actor_mean = mlp(n_act, 0.01)
        self.actor_logstd = nn.Parameter(torch.full((1, n_act), -0.5))

    def get_value(self, x: torch.Tensor) -> torch.Tensor:
        return self.critic(self.norm(x))

    def get_action_and_value(self, x: torch.Tensor, action: torch.Tensor | None = None) -> tuple:
        z = self.norm(x)
        mean = self.actor_mean(z)
        dist = Normal(mean, self.actor_logstd.expand_as(mean).exp())
        if action is None:
            action = dist.sample()
        return action, dist.log_prob(action).sum(1), dist.entropy().sum(1), self.critic(z)

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Deterministic action (the mean) for one flat observation, for evaluation."""
        with torch.no_grad():
            return self.actor_mean(self.norm(torch.as_tensor(obs, dtype=torch.float32)[None]))[0].numpy()


class ReturnScaler:
    """Scale rewards by the running std of the discounted return (gymnasium's NormalizeReward, per env)."""

    def __init__(self, n_envs: int, gamma: float) -> None:
        self.gamma, self.ret = gamma, np.zeros(n_envs)
        self.mean, self.var, self.count = 0.0, 1.0, 1e-4

    def __call__(self, r: np.ndarray, done: np.ndarray) -> np.ndarray:
        self.ret = self.ret * self.gamma + r
        b_mean, b_var, n = self.ret.mean(), self.ret.var(), len(r)
        delta, tot = b_mean - self.mean, self.count + n
        self.var = (self.var * self.count + b_var * n + delta**2 * self.count * n / tot) / tot
        self.mean, self.count = self.mean + delta * n / tot, tot
        self.ret[done] = 0.0
        return r / np.sqrt(self.var + 1e-8)


def evaluate(args: argparse.Namespace, policies: dict, seeds: int, first: int = 0) -> list[dict]:
    """Every policy on the same seeded episodes (ego driven by it, the sender by the planner), as runner rows."""
    env = parallel_env("occluded_stop", fusion=args.fusion, duration_s=args.duration_s)
    rows = []
    try:
        for label, spec in policies.items():
            if isinstance(spec, LaneKept):
                spec.planner = make_policy("planner", env.cfg, "ego")
            for r in rollout(env, {"ego": spec}, episodes=seeds, seed=first, evaluate_planning=False):
                rows.append({"policy": label, **{k: v for k, v in r.items() if k != "policy"}})
    finally:
        env.close()
    return rows


def column(rows: list[dict], name: str) -> str:
    """The runner's column for a metric: ``name`` itself or ``name`` with its unit (``min_ttc`` -> ``min_ttc_s``)."""
    keys = rows[0].keys()
    return name if name in keys else next(k for k in keys if k.startswith(name + "_"))


def summary(rows: list[dict], labels: list[str], references: tuple[str, ...]) -> list[dict]:
    """Per policy: mean +- s.e. of the main metrics; paired 95 % t-intervals of the return vs each reference."""
    by = {lab: sorted((r for r in rows if r["policy"] == lab), key=lambda r: r["seed"]) for lab in labels}
    out = []
    for lab in labels:
        rs = by[lab]
        ret = np.array([r["return"] for r in rs])
        line = {"policy": lab, "episodes": len(rs)}
        for key in ("return", "collisions", "progress_m", "min_ttc", "hard_brakes"):
            v = np.array([r[column(rs, key)] for r in rs], float)
            v = v[np.isfinite(v)]
            line[key] = float(v.mean()) if v.size else float("nan")
            line[key + "_se"] = float(v.std(ddof=1) / np.sqrt(v.size)) if v.size > 1 else float("nan")
        for ref in references:
            d = ret - np.array([r["return"] for r in by[ref]])
            half = stats.t.ppf(0.975, len(d) - 1) * d.std(ddof=1) / np.sqrt(len(d)) if len(d) > 1 else float("nan")
            line[f"return_minus_{ref}"] = float(d.mean())
            line[f"return_minus_{ref}_ci95"] = float(half)
        out.append(line)
    return out


def markdown(table: list[dict], references: tuple[str, ...]) -> str:
    refs = " | ".join(f"return − {r} (paired 95 % CI)" for r in references)
    head = (
        "| policy | return | collisions / episode | progress (m) | min TTC (s; mean where defined) | hard brakes | "
        f"{refs} |\n"
        f"|---|---|---|---|---|---|{'---|' * len(references)}\n"
    )
    lines = []
    for t in table:
        diffs = " | ".join(f"{t[f'return_minus_{r}']:+.1f} ± {t[f'return_minus_{r}_ci95']:.1f}" for r in references)
        lines.append(
            f"| {t['policy']} | {t['return']:.1f} ± {t['return_se']:.1f} | {t['collisions']:.2f} | "
            f"{t['progress_m']:.0f} ± {t['progress_m_se']:.0f} | {t['min_ttc']:.2f} | {t['hard_brakes']:.1f} | "
            f"{diffs} |"
        )
    return head + "\n".join(lines) + "\n"


def plot(log: list[dict], baselines: dict[str, float], path: Path, eval_seeds: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = np.array([r["step"] for r in log])
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(steps, [r["train_return"] for r in log], color="0.6", lw=1, label="PPO, training episodes (sampled)")
    ev = [(r["step"], r["eval_return"]) for r in log if np.isfinite(r["eval_return"])]
    if ev:
        ax.plot(*zip(*ev, strict=True), "o-", color="C0", label=f"PPO, deterministic ({eval_seeds} held-out seeds)")
    for (name, value), c in zip(baselines.items(), ("C3", "C2", "C4", "C1"), strict=False):
        ax.axhline(value, ls="--", color=c, lw=1, label=f"{name} (same seeds)")
    ax.set_xlabel("environment steps (frames)")
    ax.set_ylabel("episode return")
    ax.set_title("occluded_stop, refpts_v: PPO on the ego's acceleration")
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--total-steps", type=int, default=100_000)
    p.add_argument("--num-envs", type=int, default=2)
    p.add_argument("--num-steps", type=int, default=512, help="steps per env per rollout")
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--gamma", type=float, default=0.99)
    p.add_argument("--gae-lambda", type=float, default=0.95)
    p.add_argument("--minibatches", type=int, default=8)
    p.add_argument("--epochs", type=int, default=10)
    p.add_argument("--clip", type=float, default=0.2)
    p.add_argument("--ent-coef", type=float, default=0.0)
    p.add_argument("--vf-coef", type=float, default=0.5)
    p.add_argument("--max-grad-norm", type=float, default=0.5)
    p.add_argument("--impact-weight", type=float, default=20.0, help="shaping: extra collision cost at 24 m/s")
    p.add_argument("--fusion", default="refpts_v")
    p.add_argument("--duration-s", type=float, default=12.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--eval-every", type=int, default=5, help="iterations between held-out evaluations")
    p.add_argument("--eval-seeds", type=int, default=5, help="held-out seeds for the curve (from 1000)")
    p.add_argument("--episodes", type=int, default=20, help="episodes of the final table (seeds 0..N-1)")
    p.add_argument("--out", type=Path, default=Path("experiments/results/ppo"))
    args = p.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(args.seed)
    torch.set_num_threads(1)
    t_start = time.perf_counter()

    envs = gym.vector.AsyncVectorEnv(
        [lambda: make_train_env(args)] * args.num_envs,
        autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
    )
    n_obs, n_act = envs.single_observation_space.shape[0], envs.single_action_space.shape[0]
    agent = Agent(n_obs, n_act)
    untrained = copy.deepcopy(agent)
    opt = torch.optim.Adam(agent.parameters(), lr=args.lr, eps=1e-5)
    gym_view = gym.make(ENV_ID, **env_kwargs(args))  # never reset: GymPolicy reads its observation/action transforms
    scaler = ReturnScaler(args.num_envs, args.gamma)

    N, T = args.num_envs, args.num_steps
    batch = N * T
    iterations = max(1, args.total_steps // batch)
    obs_buf = torch.zeros((T, N, n_obs))
    act_buf = torch.zeros((T, N, n_act))
    logp_buf, rew_buf, done_buf, val_buf = (torch.zeros((T, N)) for _ in range(4))

    next_obs, _ = envs.reset(seed=TRAIN_SEED + args.seed)
    next_obs = torch.as_tensor(next_obs, dtype=torch.float32)
    next_done = torch.zeros(N)
    ep_ret, ep_coll = np.zeros(N), np.zeros(N, bool)
    log: list[dict] = []
    step = 0
    for it in range(1, iterations + 1):
        opt.param_groups[0]["lr"] = args.lr * (1.0 - (it - 1) / iterations)
        agent.norm.update(next_obs)
        finished: list[tuple[float, bool]] = []
        for t in range(T):
            step += N
            obs_buf[t], done_buf[t] = next_obs, next_done
            with torch.no_grad():
                action, logp, _, value = agent.get_action_and_value(next_obs)
            val_buf[t], act_buf[t], logp_buf[t] = value.flatten(), action, logp
            o, r, term, trunc, info = envs.step(action.numpy())
            done = term | trunc
            env_r = np.asarray(info.get("env_reward", np.zeros(N)), float)  # logged: the env's own return
            if done.any():  # an ended env's last info is in final_info (info is its reset's)
                env_r = np.where(done, np.asarray(info["final_info"]["env_reward"], float), env_r)
            ep_ret += env_r
            ep_coll |= np.asarray(info.get("collision", np.zeros(N, bool)), bool)
            scaled = scaler(r, done)
            if trunc.any():  # bootstrap time-limit truncations from the final observation
                final = np.stack([info["final_obs"][i] for i in np.flatnonzero(trunc)])
                with torch.no_grad():
                    v = agent.get_value(torch.as_tensor(final, dtype=torch.float32)).flatten().numpy()
                scaled[trunc] += args.gamma * v
            for i in np.flatnonzero(done):
                finished.append((float(ep_ret[i]), bool(ep_coll[i] or info["final_info"]["collision"][i])))
                ep_ret[i], ep_coll[i] = 0.0, False
            rew_buf[t] = torch.as_tensor(scaled, dtype=torch.float32)
            next_obs = torch.as_tensor(o, dtype=torch.float32)
            next_done = torch.as_tensor(done, dtype=torch.float32)
            agent.norm.update(next_obs)

        with torch.no_grad():  # GAE
            next_value = agent.get_value(next_obs).flatten()
            adv = torch.zeros_like(rew_buf)
            last = torch.zeros(N)
            for t in reversed(range(T)):
                nonterminal = 1.0 - (next_done if t == T - 1 else done_buf[t + 1])
                nv = next_value if t == T - 1 else val_buf[t + 1]
                delta = rew_buf[t] + args.gamma * nv * nonterminal - val_buf[t]
                adv[t] = last = delta + args.gamma * args.gae_lambda * nonterminal * last
            ret = adv + val_buf

        b_obs, b_act = obs_buf.reshape(batch, n_obs), act_buf.reshape(batch, n_act)
        b_logp, b_adv, b_ret, b_val = logp_buf.reshape(-1), adv.reshape(-1), ret.reshape(-1), val_buf.reshape(-1)
        mb = batch // args.minibatches
        gen = torch.Generator().manual_seed(args.seed * 100_003 + it)
        for _ in range(args.epochs):
            perm = torch.randperm(batch, generator=gen)
            for start in range(0, batch, mb):
                idx = perm[start : start + mb]
                _, logp, entropy, v = agent.get_action_and_value(b_obs[idx], b_act[idx])
                ratio = (logp - b_logp[idx]).exp()
                a = b_adv[idx]
                a = (a - a.mean()) / (a.std() + 1e-8)
                pg = torch.max(-a * ratio, -a * ratio.clamp(1 - args.clip, 1 + args.clip)).mean()
                v = v.flatten()
                v_clip = b_val[idx] + (v - b_val[idx]).clamp(-args.clip, args.clip)
                v_loss = 0.5 * torch.max((v - b_ret[idx]) ** 2, (v_clip - b_ret[idx]) ** 2).mean()
                loss = pg - args.ent_coef * entropy.mean() + args.vf_coef * v_loss
                opt.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(agent.parameters(), args.max_grad_norm)
                opt.step()

        eval_ret = float("nan")
        if it % args.eval_every == 0 or it == iterations:
            rows = evaluate(args, {"ppo": GymPolicy(agent.act, gym_view)}, args.eval_seeds, first=1000)
            eval_ret = float(np.mean([r["return"] for r in rows]))
        tr = [f[0] for f in finished]
        log.append(
            {
                "iteration": it,
                "step": step,
                "episodes": len(tr),
                "train_return": float(np.mean(tr)) if tr else float("nan"),
                "train_collision_rate": float(np.mean([f[1] for f in finished])) if finished else float("nan"),
                "eval_return": eval_ret,
                "std": float(agent.actor_logstd.detach().exp().mean()),
                "wall_s": time.perf_counter() - t_start,
            }
        )
        e = log[-1]
        print(
            f"iter {it:3d}/{iterations} step {step:6d}  train return {e['train_return']:6.1f} "
            f"(collisions {e['train_collision_rate']:.2f}, {len(tr)} ep)  eval {eval_ret:6.1f}  "
            f"std {e['std']:.2f}  {e['wall_s']:.0f} s",
            flush=True,
        )
    envs.close()
    train_s = time.perf_counter() - t_start

    policies = {
        "ppo": GymPolicy(agent.act, gym_view),
        "untrained": GymPolicy(untrained.act, gym_view),
        "planner": "planner",
        "planner_lane_kept": LaneKept(),
        "oracle": "oracle",
    }
    curve_base = evaluate(args, {k: v for k, v in policies.items() if k != "ppo"}, args.eval_seeds, first=1000)
    baselines = {
        k: float(np.mean([r["return"] for r in curve_base if r["policy"] == k])) for k in policies if k != "ppo"
    }
    rows = evaluate(args, policies, args.episodes, first=0)
    references = ("untrained", "planner_lane_kept", "planner")
    table = summary(rows, list(policies), references)
    gym_view.close()

    keys = ["policy", "seed", "return", "frames", "collisions", "progress_m", column(rows, "min_ttc"), "hard_brakes"]
    with (args.out / "eval_episodes.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, keys, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    with (args.out / "eval_table.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, list(table[0]))
        w.writeheader()
        w.writerows(table)
    with (args.out / "learning_curve.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, list(log[0]))
        w.writeheader()
        w.writerows(log)
    plot(log, baselines, args.out / "learning_curve.png", args.eval_seeds)
    md = markdown(table, references)
    cmd = "python " + " ".join(shlex.quote(a) for a in sys.argv)
    (args.out / "eval_table.md").write_text(
        f"Seeds 0-{args.episodes - 1}, {args.duration_s:g} s episodes, fusion {args.fusion}; "
        f"{step} training steps in {train_s / 60:.1f} min ({args.num_envs} env processes).\n\n{md}"
    )
    (args.out / "command.txt").write_text(cmd + "\n")
    torch.save(agent.state_dict(), args.out / "ppo_agent.pt")
    print(md)
    print(f"training {train_s / 60:.1f} min; outputs in {args.out}")


if __name__ == "__main__":
    main()
