"""Train a HIM-HA policy (PPO + Hybrid Internal Model) on the vectorised MuJoCo Aliengo.

    python3 -m tools.train.train --run-dir tools/train/runs/main [--num-envs 512] [--iters 3000]
                                 [--resume tools/train/runs/main/model_400.pt] [--device cpu|cuda]

Writes model_<iter>.pt (HIMLoco state-dict layout), config.json and log.jsonl in the run dir.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import signal
import sys
import time
from pathlib import Path

import numpy as np
import torch

from . import terrain as T
from .env import AliengoEnv, EnvConfig, RewardWeights
from .nets import HIMActorCritic


@dataclasses.dataclass
class PPOConfig:
    steps_per_env: int = 24
    epochs: int = 5
    minibatches: int = 4
    clip: float = 0.2
    gamma: float = 0.99
    lam: float = 0.95
    value_coef: float = 1.0
    entropy_coef: float = 0.01
    lr: float = 1e-3
    desired_kl: float = 0.01
    max_grad_norm: float = 1.0
    est_grad_norm: float = 10.0
    swap_coef: float = 1.0
    actor_hidden: tuple = (128, 64, 32)
    critic_hidden: tuple = (256, 128, 64)
    init_std: float = 0.6
    curriculum_step: float = 0.01   # command curriculum progress per iteration that tracks well
    curriculum_lin: float = 0.7     # "tracks well": lin tracking above this share of its weight
    curriculum_ang: float = 0.6     # ... and yaw tracking above this share
    std_max: float = 0.0          # > 0: clamp the action std from above after every update
    save_every: int = 50
    keep: int = 0          # > 0: keep only the newest `keep` model_<iter>.pt ...
    keep_every: int = 0    # ... and those whose iteration is a multiple of this


class Runner:
    def __init__(self, env: AliengoEnv, cfg: PPOConfig, run_dir: Path, device="cpu", make_terrain_env=None):
        self.env = env
        self.make_terrain_env = make_terrain_env  # flat -> terrain switch ("auto" terrain)
        self.cfg = cfg
        self.dev = torch.device(device)
        self.run_dir = Path(run_dir)
        self.written: dict[int, Path] = {}   # numbered checkpoints saved by this process, by iteration
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.net = HIMActorCritic(46, 6, env.num_critic_obs, 12, tuple(cfg.actor_hidden),
                                  tuple(cfg.critic_hidden), cfg.init_std).to(self.dev)
        ppo_params = [self.net.std] + list(self.net.actor.parameters()) + list(self.net.critic.parameters())
        self.opt = torch.optim.Adam(ppo_params, lr=cfg.lr)
        self.est_opt = torch.optim.Adam(self.net.estimator.parameters(), lr=cfg.lr)
        self.lr = cfg.lr
        self.iter = 0
        self.total_steps = 0
        self.wall = 0.0

    # -------------------------------------------------------------- checkpoints
    def save(self, path=None):
        path = Path(path or self.run_dir / f"model_{self.iter}.pt")
        env = self.env
        infos = {"total_steps": int(self.total_steps), "wall_s": float(self.wall), "lr": float(self.lr),
                 "cmd_progress": float(env.cmd_progress), "terrain_unlocked": bool(env.terrain_unlocked),
                 "max_level": int(env.max_level), "levels": [int(v) for v in env.level],
                 "dock_levels": [int(v) for v in env.dock_level], "cols": [int(v) for v in env.col],
                 "columns": list(env.terrain.columns),
                 "terrain": env.cfg.terrain, "actor_hidden": list(self.cfg.actor_hidden), "critic_hidden": list(self.cfg.critic_hidden)}
        tmp = path.with_name(path.name + ".tmp")   # a kill mid-write leaves the old file whole
        torch.save({"model_state_dict": self.net.state_dict(),
                    "optimizer_state_dict": self.opt.state_dict(),
                    "estimator_optimizer_state_dict": self.est_opt.state_dict(),
                    "iter": int(self.iter), "infos": infos}, tmp)
        os.replace(tmp, path)
        return path

    def checkpoint(self):
        """model_<iter>.pt and model_latest.pt (what a resume starts from); older numbered
        checkpoints pruned as cfg.keep / cfg.keep_every say."""
        path = self.save()
        self.save(self.run_dir / "model_latest.pt")
        # only what this process wrote: a checkpoint of an earlier stage (one a resume starts
        # from, or one kept in git because it was measured) is never pruned
        self.written[int(self.iter)] = path
        if self.cfg.keep > 0:
            numbered = sorted(self.written.items())
            for it, p in numbered[:-self.cfg.keep]:
                if not (self.cfg.keep_every and it % self.cfg.keep_every == 0):
                    p.unlink(missing_ok=True)
                    del self.written[it]
        return path

    def load(self, path):
        ck = torch.load(path, map_location=self.dev, weights_only=True)
        self.net.load_state_dict(ck["model_state_dict"])
        self.opt.load_state_dict(ck["optimizer_state_dict"])
        self.est_opt.load_state_dict(ck["estimator_optimizer_state_dict"])
        self.iter = int(ck["iter"])
        inf = ck.get("infos") or {}
        self.total_steps = int(inf.get("total_steps", 0))
        self.wall = float(inf.get("wall_s", 0.0))
        self.lr = float(inf.get("lr", self.cfg.lr))
        env = self.env
        env.cmd_progress = float(inf.get("cmd_progress", 0.0))
        env.terrain_unlocked = bool(inf.get("terrain_unlocked", False))
        env.max_level = int(inf.get("max_level", 0))
        lv = inf.get("levels")
        if lv:
            lv = np.asarray(lv)[: env.num_envs]
            env.level[: len(lv)] = np.clip(lv, 0, env.max_level)
        # the columns and the docking levels, if the checkpoint has them for this terrain
        if inf.get("cols") and inf.get("columns") == list(env.terrain.columns):
            cols = np.asarray(inf["cols"])[: env.num_envs]
            env.col[: len(cols)] = cols
            dl = np.asarray(inf.get("dock_levels") or [])[: env.num_envs]
            env.dock_level[: len(dl)] = np.clip(dl, 0, env.max_level)
        env.dock_level[:] = np.minimum(env.dock_level, env.level)

    # -------------------------------------------------------------- training
    def learn(self, num_iters: int, log_path: Path | None = None, quiet=False):
        c = self.cfg
        env = self.env
        E, T = env.num_envs, c.steps_per_env
        dev = self.dev
        f32 = lambda a: torch.as_tensor(a, dtype=torch.float32, device=dev)  # noqa: E731
        obs_b = torch.zeros(T, E, env.num_obs, device=dev)
        cobs_b = torch.zeros(T, E, env.num_critic_obs, device=dev)
        act_b = torch.zeros(T, E, 12, device=dev)
        logp_b = torch.zeros(T, E, device=dev)
        mu_b = torch.zeros(T, E, 12, device=dev)
        val_b = torch.zeros(T, E, device=dev)
        rew_b = torch.zeros(T, E, device=dev)
        done_b = torch.zeros(T, E, device=dev)
        nclean_b = torch.zeros(T, E, 46, device=dev)
        nvel_b = torch.zeros(T, E, 3, device=dev)
        hist, cobs = env.observations()
        logf = open(log_path, "a") if log_path else None
        for _ in range(num_iters):
            t0 = time.time()
            t_sim = 0.0
            rew_sum = 0.0
            with torch.no_grad():
                for t in range(T):
                    o = f32(hist)
                    co = f32(cobs)
                    dist = self.net.distribution(o)
                    a = dist.sample()
                    obs_b[t] = o
                    cobs_b[t] = co
                    act_b[t] = a
                    logp_b[t] = dist.log_prob(a).sum(-1)
                    mu_b[t] = dist.mean
                    v = self.net.value(co)
                    val_b[t] = v
                    ts = time.time()
                    hist, cobs, rew, done, info = env.step(a.cpu().numpy())
                    t_sim += time.time() - ts
                    r = f32(rew)
                    r += c.gamma * v * f32(info["timeout"])
                    rew_b[t] = r
                    done_b[t] = f32(done)
                    nclean_b[t] = f32(info["next_clean_obs"])
                    nvel_b[t] = f32(info["next_vel"])
                    rew_sum += float(rew.mean())
                last_v = self.net.value(f32(cobs))
                adv = torch.zeros(T, E, device=dev)
                gae = torch.zeros(E, device=dev)
                for t in reversed(range(T)):
                    nv = last_v if t == T - 1 else val_b[t + 1]
                    nonterm = 1.0 - done_b[t]
                    delta = rew_b[t] + c.gamma * nv * nonterm - val_b[t]
                    gae = delta + c.gamma * c.lam * nonterm * gae
                    adv[t] = gae
                ret = adv + val_b
            t_collect = time.time() - t0
            stats = self._update(obs_b, cobs_b, act_b, logp_b, mu_b, val_b, adv, ret, nclean_b, nvel_b)
            self.iter += 1
            self.total_steps += E * T
            dt_it = time.time() - t0
            self.wall += dt_it
            ep = env.pop_episode_log()
            self._curricula(ep)
            if (self.make_terrain_env is not None and env.cfg.terrain == "flat"
                    and env.cmd_progress >= 0.5):
                new = self.make_terrain_env()
                new.cmd_progress = env.cmd_progress
                new.terrain_unlocked = True
                self.env = env = new
                hist, cobs = env.observations()
                print(f"it {self.iter}: flat ground learnt, switching to the terrain curriculum", flush=True)
                if logf:
                    logf.write(json.dumps({"iter": self.iter, "event": "terrain_curriculum"}) + "\n")
            rec = {"iter": self.iter, "steps": self.total_steps, "wall_s": round(self.wall, 1),
                   "fps": round(E * T / dt_it), "t_sim": round(t_sim, 3), "t_collect": round(t_collect, 3),
                   "t_update": round(dt_it - t_collect, 3), "mean_step_reward": rew_sum / T,
                   "lr": self.lr, "cmd_progress": env.cmd_progress, "max_level": env.max_level,
                   **stats, **{f"ep/{k}": v for k, v in ep.items()}, **env.level_stats()}
            if logf:
                logf.write(json.dumps(rec) + "\n")
                logf.flush()
            if not quiet and (self.iter % 5 == 0 or self.iter < 5):
                print(f"it {self.iter} steps {self.total_steps} fps {rec['fps']} sim {t_sim:.2f}s "
                      f"upd {rec['t_update']:.2f}s rew {rec['mean_step_reward']:.4f} "
                      f"track {ep.get('tracking_lin_vel', float('nan')):.3f} len {ep.get('ep_len_s', float('nan')):.1f} "
                      f"vel_loss {stats['est_vel_loss']:.4f} std {stats['std']:.3f} prog {env.cmd_progress:.2f} "
                      f"lvl {ep.get('terrain_level', float('nan')):.2f}", flush=True)
            if c.save_every and self.iter % c.save_every == 0:
                self.checkpoint()
        if logf:
            logf.close()

    def _curricula(self, ep):
        env = self.env
        if "tracking_lin_vel" not in ep:
            return
        w = env.cfg.rewards
        good = (ep["tracking_lin_vel"] > self.cfg.curriculum_lin * w.tracking_lin_vel and
                ep["tracking_ang_vel"] > self.cfg.curriculum_ang * w.tracking_ang_vel and
                ep.get("ep_len_s", 0) > 15.0)
        if good:
            env.cmd_progress = min(1.0, env.cmd_progress + self.cfg.curriculum_step)
        if env.cmd_progress >= 0.5 and not env.terrain_unlocked and env.cfg.terrain != "flat":
            env.terrain_unlocked = True

    def _update(self, obs_b, cobs_b, act_b, logp_b, mu_b, val_b, adv, ret, nclean_b, nvel_b):
        c = self.cfg
        n = obs_b.shape[0] * obs_b.shape[1]
        flat = lambda x: x.reshape(n, *x.shape[2:])  # noqa: E731
        obs, cobs, act, logp_old, mu_old = flat(obs_b), flat(cobs_b), flat(act_b), flat(logp_b), flat(mu_b)
        val_old, advs, rets = flat(val_b), flat(adv), flat(ret)
        nclean, nvel = flat(nclean_b), flat(nvel_b)
        advs = (advs - advs.mean()) / (advs.std() + 1e-8)
        mb = n // c.minibatches
        sums = {"value_loss": 0.0, "surrogate": 0.0, "entropy": 0.0, "kl": 0.0, "est_vel_loss": 0.0,
                "swap_loss": 0.0}
        count = 0
        sig_old = self.net.std.detach().clamp_min(0.05).clone()  # the rollout's std
        for _ in range(c.epochs):
            perm = torch.randperm(n, device=obs.device)
            for k in range(c.minibatches):
                idx = perm[k * mb:(k + 1) * mb]
                o = obs[idx]
                # estimator step (own optimiser)
                vel_loss, swap = self.net.estimator.loss(o, nclean[idx], nvel[idx])
                self.est_opt.zero_grad()
                (vel_loss + c.swap_coef * swap).backward()
                torch.nn.utils.clip_grad_norm_(self.net.estimator.parameters(), c.est_grad_norm)
                self.est_opt.step()
                # PPO step
                dist = self.net.distribution(o)
                logp = dist.log_prob(act[idx]).sum(-1)
                ent = dist.entropy().sum(-1).mean()
                with torch.no_grad():
                    std = self.net.std.clamp_min(0.05)
                    kl = torch.sum(torch.log(std / sig_old + 1e-5) +
                                   (sig_old ** 2 + (mu_old[idx] - dist.mean) ** 2) / (2 * std ** 2) - 0.5, -1).mean()
                    if c.desired_kl:
                        if kl > 2 * c.desired_kl:
                            self.lr = max(1e-5, self.lr / 1.5)
                        elif 0 < kl < c.desired_kl / 2:
                            self.lr = min(1e-2, self.lr * 1.5)
                        for g in self.opt.param_groups:
                            g["lr"] = self.lr
                        for g in self.est_opt.param_groups:
                            g["lr"] = self.lr
                ratio = torch.exp(logp - logp_old[idx])
                a = advs[idx]
                surr = -torch.min(ratio * a, torch.clamp(ratio, 1 - c.clip, 1 + c.clip) * a).mean()
                v = self.net.value(cobs[idx])
                vc = val_old[idx] + (v - val_old[idx]).clamp(-c.clip, c.clip)
                vloss = torch.max((v - rets[idx]) ** 2, (vc - rets[idx]) ** 2).mean()
                loss = surr + c.value_coef * vloss - c.entropy_coef * ent
                self.opt.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(
                    [self.net.std] + list(self.net.actor.parameters()) + list(self.net.critic.parameters()),
                    c.max_grad_norm)
                self.opt.step()
                sums["value_loss"] += vloss.item()
                sums["surrogate"] += surr.item()
                sums["entropy"] += ent.item()
                sums["kl"] += kl.item()
                sums["est_vel_loss"] += vel_loss.item()
                sums["swap_loss"] += swap.item()
                count += 1
        if c.std_max > 0:
            with torch.no_grad():
                self.net.std.clamp_(max=c.std_max)
        out = {k: v / count for k, v in sums.items()}
        out["std"] = self.net.std.mean().item()
        return out


# Options that set one field of the environment's configuration (EnvConfig) or of its reward
# weights (EnvConfig.rewards); an option left out (None) keeps the dataclass's default.
ENV_OPTIONS = ("levels", "dock_slope_prob", "dock_episode_prob", "dock_slope_max_level", "dock_start_prob",
               "dock_stairs_prob", "dock_stairs_max_level", "dock_riser_prob",
               "slope_walk_prob", "stand_prob", "turn_prob", "flat_prob", "terrain_cmd_prob", "flank_cmd_prob",
               "flank_stop_prob",
               "dock_level_tilt", "swing_height_m", "trip_joint_speed", "stair_risers", "stairs_m", "slope_deg", "rough_m", "columns",
               "stair_tread_m", "stand_cmd_s", "turn_after_stand_prob")
REWARD_OPTIONS = ("ha_alpha1", "ha_alpha0", "ha_ramp_s", "follow_terrain", "follow_delta", "stand_vel", "stand_air",
                  "dock_track", "turn_track", "side_track", "feet_swing_height", "feet_swing_apex", "dof_vel_limits",
                  "termination")


PAIR_OPTIONS = ("stairs_m", "slope_deg", "rough_m", "stair_tread_m", "stand_cmd_s")
FLAG_OPTIONS = ("trip_joint_speed", "stair_risers")   # given without a value: on


def make_env_config(args, terrain) -> EnvConfig:
    cfg = EnvConfig(num_envs=args.num_envs, num_models=args.num_models, terrain=terrain)
    for target, names in ((cfg, ENV_OPTIONS), (cfg.rewards, REWARD_OPTIONS)):
        for name in names:
            value = getattr(args, name)
            if value is not None:
                setattr(target, name, tuple(value) if name in PAIR_OPTIONS else value)
    return cfg


def reset_levels(env: AliengoEnv, top: int, rng) -> None:
    """Every env's D = 0 level drawn in 0..top, its docking level in 0..that level."""
    top = min(top, env.terrain.levels - 1)
    env.level[:] = rng.integers(0, top + 1, env.num_envs)
    env.dock_level[:] = rng.integers(0, env.level + 1)


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run-dir", type=Path, required=True)
    ap.add_argument("--num-envs", type=int, default=512)
    ap.add_argument("--num-models", type=int, default=8, help="domain-randomised model variants")
    ap.add_argument("--terrain", choices=["auto", "curriculum", "flat"], default="auto",
                    help="auto: flat ground (a plane, fast) until the command curriculum reaches 0.5, "
                         "then the terrain curriculum")
    ap.add_argument("--levels", type=int, default=None)
    ap.add_argument("--iters", type=int, default=3000)
    ap.add_argument("--steps-per-env", type=int, default=24)
    ap.add_argument("--actor-hidden", type=int, nargs=3, default=[128, 64, 32])
    ap.add_argument("--critic-hidden", type=int, nargs=3, default=[256, 128, 64])
    ap.add_argument("--save-every", type=int, default=50)
    ap.add_argument("--keep", type=int, default=0,
                    help="keep only the newest N model_<iter>.pt (0: all); model_latest.pt is always written")
    ap.add_argument("--keep-every", type=int, default=0,
                    help="with --keep: also keep the checkpoints whose iteration is a multiple of this")
    ap.add_argument("--std-max", type=float, default=0.35,
                    help="upper bound on the action std (the deterministic policy must walk by itself)")
    ap.add_argument("--entropy-coef", type=float, default=0.005)
    ap.add_argument("--desired-kl", type=float, default=0.01, help="the adaptive learning rate's KL target")
    ap.add_argument("--dock-slope-prob", type=float, default=None,
                    help="share of docking episodes placed on a slope flank (any heading)")
    ap.add_argument("--dock-stairs-prob", type=float, default=None,
                    help="share of a stairs column's docking episodes started at the level its D = 0 episodes reached")
    ap.add_argument("--dock-stairs-max-level", type=int, default=None,
                    help="... on a stairs tile of a level drawn from 1..this instead (level 1: --stairs-m's lowest step)")
    ap.add_argument("--dock-riser-prob", type=float, default=None,
                    help="share of those whose requests wait (up to 3 s) for the trunk to pitch at a riser")
    ap.add_argument("--slope-walk-prob", type=float, default=None,
                    help="share of episodes without docking requests placed on a slope flank (D = 0 throughout)")
    ap.add_argument("--dock-episode-prob", type=float, default=None,
                    help="share of episodes with docking requests (once the command curriculum is half-way)")
    ap.add_argument("--dock-slope-max-level", type=int, default=None,
                    help="steepest slope level for the flank episodes, docking or not (0.6 / 9 rise per metre a level)")
    ap.add_argument("--dock-start-prob", type=float, default=None,
                    help="share of docking episodes that start with D = 1")
    ap.add_argument("--ha-alpha1", type=float, default=None, help="r_HA tilt weight with D = 1")
    ap.add_argument("--ha-alpha0", type=float, default=None, help="r_HA tilt weight with D = 0")
    ap.add_argument("--ha-ramp-s", type=float, default=None,
                    help="r_HA's tilt weight rises from alpha0 to alpha1 over this long after D = 1")
    ap.add_argument("--follow-terrain", type=float, default=None,
                    help="weight of the D = 0 penalty on trunk tilt against the terrain plane (negative)")
    ap.add_argument("--follow-delta", type=float, default=None,
                    help="dead zone of --follow-terrain on |g_xy - g_ref|^2 (default: r_HA's delta)")
    ap.add_argument("--stand-vel", type=float, default=None,
                    help="weight of the penalty on base speed at a zero command, either D (negative)")
    ap.add_argument("--stand-air", type=float, default=None,
                    help="weight of the penalty per foot in the air at a zero command, either D (negative)")
    ap.add_argument("--dock-track", type=float, default=None,
                    help="weight of the D = 1 penalty on the horizontal speed error, linear (negative)")
    ap.add_argument("--turn-track", type=float, default=None,
                    help="weight of the penalty on the yaw rate error when turning in place, linear, either D"
                         " (negative)")
    ap.add_argument("--side-track", type=float, default=None,
                    help="weight of the penalty on the sideways speed error when walking, linear, either D"
                         " (negative)")
    ap.add_argument("--feet-swing-height", type=float, default=None,
                    help="weight of the penalty on a swinging foot's height error above the terrain (negative)")
    ap.add_argument("--feet-swing-apex", type=float, default=None,
                    help="weight of the penalty per touchdown on how far (m) the swing's top stayed under"
                         " --swing-height-m above the terrain (negative)")
    ap.add_argument("--swing-height-m", type=float, default=None,
                    help="the swinging foot's target height above the terrain under it (m)")
    ap.add_argument("--dof-vel-limits", type=float, default=None,
                    help="weight of the penalty on joint speed beyond 0.9 x the deployment's limit (negative)")
    ap.add_argument("--termination", type=float, default=None,
                    help="reward once on a fall (negative): below the critic's values wherever the robot is, "
                         "or falling pays")
    ap.add_argument("--trip-joint-speed", action="store_true", default=None,
                    help="a joint beyond the deployment's speed limit for 10 ms ends the episode as a fall")
    ap.add_argument("--stair-risers", action="store_true", default=None,
                    help="stair tiles as boxes with vertical risers instead of the height field's ramps")
    ap.add_argument("--stand-prob", type=float, default=None, help="share of zero commands")
    ap.add_argument("--turn-prob", type=float, default=None,
                    help="share of commands that turn in place (D = 0; a zero linear command)")
    ap.add_argument("--stand-cmd-s", type=float, nargs=2, default=None, metavar=("LOWEST", "HIGHEST"),
                    help="a random zero command lasts this long, s (default: the command resample period)")
    ap.add_argument("--turn-after-stand-prob", type=float, default=None,
                    help="share of the resamples after a zero command that turn in place (D = 0)")
    ap.add_argument("--columns", nargs="+", choices=T.KINDS, default=None,
                    help="terrain type of each curriculum column (default: HIMLoco's proportions)")
    ap.add_argument("--stairs-m", type=float, nargs=2, default=None, metavar=("FIRST", "TOP"),
                    help="step height at level 1 and at the top level (default: 0.2 x level / top)")
    ap.add_argument("--stair-tread-m", type=float, nargs=2, default=None, metavar=("LOWEST", "HIGHEST"),
                    help="each stair tile's tread drawn uniformly in this range (default: 0.30 m on every tile)")
    ap.add_argument("--slope-deg", type=float, nargs=2, default=None, metavar=("FIRST", "TOP"),
                    help="incline of the slope tiles at level 1 and at the top level (default: rise 0.6 x level / top)")
    ap.add_argument("--rough-m", type=float, nargs=2, default=None, metavar=("FIRST", "TOP"),
                    help="noise amplitude of the rough tiles at level 1 and at the top level")
    ap.add_argument("--flat-prob", type=float, default=None,
                    help="share of episodes placed on the flat row of their column (levels left alone)")
    ap.add_argument("--terrain-cmd-prob", type=float, default=None,
                    help="share of episodes on their curriculum tile that walk forward along one heading")
    ap.add_argument("--flank-cmd-prob", type=float, default=None,
                    help="share of episodes on a slope flank that walk forward along one heading")
    ap.add_argument("--flank-stop-prob", type=float, default=None,
                    help="chance that such a walking flank episode stops for good at a later command resample")
    ap.add_argument("--dock-level-tilt", type=float, default=None,
                    help="a docking episode moves up only if its mean |g_xy|^2 from 1 s after each request is below this")
    ap.add_argument("--resume", type=Path, default=None)
    ap.add_argument("--reset-curriculum", action="store_true",
                    help="with --resume: start the command curriculum over (flat ground, forward first)")
    ap.add_argument("--reset-levels", type=int, default=None, metavar="N",
                    help="with --resume: terrain levels drawn anew in 0..N (a terrain whose levels mean something else)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=2, help="MuJoCo rollout threads")
    ap.add_argument("--torch-threads", type=int, default=1,
                    help="torch threads (1: robust on a shared machine; OpenMP barriers stall when a "
                         "core is taken by another process)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--quiet", action="store_true")
    return ap


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    # SIGTERM ends the run like Ctrl-C: the finally clause below saves the last iteration
    signal.signal(signal.SIGTERM, lambda *_: (_ for _ in ()).throw(KeyboardInterrupt()))
    torch.set_num_threads(args.torch_threads)
    torch.manual_seed(args.seed)
    terrain = args.terrain
    if args.resume and terrain == "auto":
        inf = torch.load(args.resume, map_location="cpu", weights_only=True).get("infos") or {}
        if inf.get("terrain") == "curriculum":
            terrain = "curriculum"
    start = "flat" if terrain == "auto" else terrain
    env_cfg = make_env_config(args, start)
    ppo = PPOConfig(steps_per_env=args.steps_per_env, actor_hidden=tuple(args.actor_hidden),
                    critic_hidden=tuple(args.critic_hidden), save_every=args.save_every,
                    keep=args.keep, keep_every=args.keep_every,
                    std_max=args.std_max, entropy_coef=args.entropy_coef, desired_kl=args.desired_kl)
    env = AliengoEnv(env_cfg, seed=args.seed, nthread=args.threads)
    switch = None
    if terrain == "auto":
        switch = lambda: AliengoEnv(make_env_config(args, "curriculum"), seed=args.seed + 1,  # noqa: E731
                                    nthread=args.threads)
    runner = Runner(env, ppo, args.run_dir, args.device, make_terrain_env=switch)
    if args.resume:
        runner.load(args.resume)
        if args.reset_curriculum:
            env.cmd_progress = 0.0
            env.terrain_unlocked = False
            env.max_level = 0
            env.level[:] = 0
        if args.reset_levels is not None:
            reset_levels(runner.env, args.reset_levels, np.random.default_rng(args.seed))
        print(f"resumed from {args.resume} at iteration {runner.iter}", flush=True)
    (args.run_dir / "config.json").write_text(json.dumps(
        {"argv": sys.argv[1:], "env": dataclasses.asdict(env_cfg), "ppo": dataclasses.asdict(ppo),
         "num_obs": env.num_obs, "num_critic_obs": env.num_critic_obs, "torch": torch.__version__},
        indent=1, default=str))
    try:
        runner.learn(args.iters, args.run_dir / "log.jsonl", quiet=args.quiet)
    finally:
        runner.checkpoint()
    return 0


if __name__ == "__main__":
    sys.exit(main())
