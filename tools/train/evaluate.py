"""Evaluate a checkpoint in the training environment (faster than real time, deterministic actions).

    python3 -m tools.train.evaluate walk   CKPT --out DIR   # flat tracking, yaw, gait, estimator
    python3 -m tools.train.evaluate slope  CKPT --out DIR [--slope-deg 5 10 15]   # D = 0 / D = 1 uphill
    python3 -m tools.train.evaluate stand  CKPT --out DIR [--slope-deg 10 15]     # stands after the walk
    python3 -m tools.train.evaluate fig5   CKPT --out DIR   # the paper's Fig. 5 protocol
    python3 -m tools.train.evaluate table1 CKPT --out DIR [--runs 32]   # the Table I tracks
    python3 -m tools.train.evaluate terrain CKPT --out DIR [--levels 1 3 5 7 9]  # the curriculum's rule
    python3 -m tools.train.evaluate stairs CKPT --out DIR [--step-cm 12]   # `himha sim`'s stairs walk
    python3 -m tools.train.evaluate docksteps CKPT --out DIR   # the run's docking episodes on the steps
    python3 -m tools.train.evaluate all    CKPT --out DIR

Each writes <name>.json (and .npz traces) in DIR. The evaluation model is the nominal one (no
randomisation), without observation noise, pushes or disturbance forces; the action delay is
0 or 1 physics step (0-5 ms), the deployment's latency. With --speed-trips a joint beyond the
deployment's speed limit for 10 ms ends a run as a fall, as the deployment's supervisor ends the
walk (probes before `himha6` ran without it).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from . import model as M
from . import obs as O
from . import terrain as T
from .env import AliengoEnv, EnvConfig, RewardWeights
from .nets import HIMActorCritic

PAPER_TABLE1 = {  # the paper's Table I (HIM-HA and baselines), from the training spec
    "RMA": (5.3, 4.2, 40.180, 33.552, 0.49, 0.40),
    "WTW": (5.1, 4.2, 36.443, 31.044, 0.46, 0.38),
    "WBC": (8.4, 7.7, 65.554, 59.338, 0.82, 0.78),
    "HIM-HA w/o r_HA": (7.4, 6.1, 57.784, 44.271, 0.71, 0.57),
    "HIM-HA w/o curriculum": (5.9, 4.6, 49.665, 31.935, 0.60, 0.41),
    "HIM-HA": (8.8, 7.9, 71.602, 67.339, 0.87, 0.79),
}


def load_policy(path, device="cpu") -> HIMActorCritic:
    ck = torch.load(path, map_location=device, weights_only=True)
    sd = ck["model_state_dict"]
    ah = tuple(int(sd[f"actor.{i}.weight"].shape[0]) for i in (0, 2, 4))
    ch = tuple(int(sd[f"critic.{i}.weight"].shape[0]) for i in (0, 2, 4))
    net = HIMActorCritic(46, 6, int(sd["critic.0.weight"].shape[1]), 12, ah, ch)
    net.load_state_dict(sd)
    net.eval()
    return net


# the evaluation env's supervisor (main sets it from --speed-trips)
SUPERVISOR = {"trip_joint_speed": False}


def eval_env(n, hmap=None, spawn_xy=(0.0, 0.0), spawn_yaw=0.0, seed=0, randomise=False) -> AliengoEnv:
    cfg = EnvConfig(num_envs=n, num_models=4 if randomise else 1, terrain="custom" if hmap is not None else "flat",
                    noise_level=0.0, max_delay_steps=1, push_interval_s=1e9, force_max=0.0,
                    randomise=randomise, default_start_prob=1.0, episode_s=1e6, **SUPERVISOR)
    env = AliengoEnv(cfg, seed=seed, nthread=2, hmap=hmap, spawn_xy=spawn_xy, spawn_yaw=spawn_yaw)
    return env


def _yaw(env):
    q = env.state[:, 4:8]
    return np.arctan2(2 * (q[:, 0] * q[:, 3] + q[:, 1] * q[:, 2]), 1 - 2 * (q[:, 2] ** 2 + q[:, 3] ** 2))


def _hold_heading(env, yaw0, gain, lim):
    """A proportional yaw-rate command (rad/s) back to the heading yaw0, capped at lim."""
    err = yaw0 - _yaw(env)
    return np.clip(gain * np.arctan2(np.sin(err), np.cos(err)), -lim, lim)


class Rollout:
    """Run the deterministic policy; commands/D set by a callback per policy step."""

    def __init__(self, net, env):
        self.net = net
        self.env = env

    def run(self, steps, schedule, record=None):
        env = self.env
        fallen = np.zeros(env.num_envs, bool)
        fall_step = np.full(env.num_envs, -1)
        self.fall_causes = [None] * env.num_envs   # what ended each robot's first fall
        hist, _ = env.observations()
        # the first observation must see the schedule's first command
        schedule(0, env)
        env.history[:] = 0.0
        env._compute_obs(np.ones(env.num_envs, bool))
        hist = env.history
        traces = {k: [] for k in (record or [])}
        for t in range(steps):
            with torch.no_grad():
                o = torch.as_tensor(hist, dtype=torch.float32)
                a = self.net.act_mean(o).numpy()
                vel = self.net.estimator(o)[0].numpy() / O.LIN_VEL_SCALE
            hist, _, _, done, info = env.step(a)
            q = env._last_q
            new_fall = done & ~fallen
            fall_step[new_fall] = t
            for i in np.flatnonzero(new_fall):
                self.fall_causes[i] = [k for k, v in env.fall_causes.items() if v[i]]
            fallen |= done
            for k in traces:
                if k == "est_vel":
                    traces[k].append(vel)
                elif k == "true_vel":
                    traces[k].append(info["prev_vel_b"])
                elif k == "yaw":
                    traces[k].append(_yaw(env))
                elif k == "xy":
                    traces[k].append(info["prev_xy"])
                else:
                    traces[k].append(np.array(q[k], dtype=float))
            schedule(t + 1, env)
        return fallen, fall_step, {k: np.array(v) for k, v in traces.items()}


def fall_report(fall_step, tr, causes=None, before_s=0.2):
    """When and how each fallen robot fell, from a rollout's "grav" and "xy" traces: the time (s),
    where the trunk was, its tilt before_s earlier (a level trunk that then falls was rolled
    over by its legs or the terrain, not tipped by a tilt that grew) and, given the rollout's
    causes, what ended the run (AliengoEnv._fall_causes: a speed trip is the supervisor's)."""
    back = int(round(before_s / 0.02))
    report = []
    for i in np.flatnonzero(fall_step >= 0):
        t = int(fall_step[i])
        g = tr["grav"][max(t - back, 0), i]
        report.append({"robot": int(i), "t_s": round(t * 0.02, 2),
                       "x_m": round(float(tr["xy"][t, i, 0]), 2), "y_m": round(float(tr["xy"][t, i, 1]), 2),
                       f"abs_gxy_{before_s:g}s_before": round(float(np.hypot(g[0], g[1])), 3)})
        if causes is not None:
            report[-1]["cause"] = causes[i]
    return report


def _set(env, vx=0.0, vy=0.0, wz=0.0, d=0.0):
    env.commands[:, 0] = vx
    env.commands[:, 1] = vy
    env.commands[:, 2] = wz
    env.docking[:] = d


# `himha sim`'s stairs walk (tools/sim_eval.py): the heading held by a proportional yaw command,
# capped at 0.5 rad/s and, while docking, at the deployment's limits (EnvConfig's dock_* mirror them)
STAIRS_VX = 0.5
STAIRS_HEADING_GAIN = 1.0          # rad/s per rad of heading error
DOCK_VX_MAX, DOCK_WZ_MAX = EnvConfig.dock_vx[1], EnvConfig.dock_wz
STAIRS_WZ_MAX = (0.5, DOCK_WZ_MAX)
STAIRS_END_X_M = T.SIM_STAIRS_GAP_M + 2 * T.SIM_TREADS_PER_SIDE * T.SIM_TREAD_M   # past the last tread


def eval_walk(net, out: Path, n=8, secs=20.0):
    res = {}
    steps = int(secs / 0.02)
    for name, (vx, wz) in {"forward_0.5": (0.5, 0.0), "yaw_0.5": (0.0, 0.5), "forward_0.5_yaw_0.5": (0.5, 0.5),
                           "forward_1.0": (1.0, 0.0), "stand": (0.0, 0.0), "dock_0.3": (0.3, 0.0)}.items():
        env = eval_env(n, spawn_yaw=0.0)
        d = 1.0 if name.startswith("dock") else 0.0
        sched = lambda t, e: _set(e, vx, 0.0, wz, d)  # noqa: E731
        fallen, _, tr = Rollout(net, env).run(steps, sched, ["vel_b", "omega_b", "contact", "est_vel", "grav"])
        w = slice(int(5 / 0.02), None)  # after 5 s
        vb = tr["vel_b"][w]
        c = tr["contact"][w].astype(float)  # SDK legs FR, FL, RR, RL
        trot = np.mean((c[..., 0] == c[..., 3]) & (c[..., 1] == c[..., 2]))
        est_err = tr["est_vel"][w] - vb
        res[name] = {
            "command": [vx, 0.0, wz], "D": d, "falls": int(fallen.sum()), "runs": n,
            "mean_vx": float(vb[..., 0].mean()), "mean_vy": float(vb[..., 1].mean()),
            "mean_wz": float(tr["omega_b"][w][..., 2].mean()),
            "vx_err": float(abs(vb[..., 0].mean() - vx)), "wz_err": float(abs(tr["omega_b"][w][..., 2].mean() - wz)),
            "contact_fraction_FR_FL_RR_RL": [float(v) for v in c.mean((0, 1))],
            "diagonal_pairs_agree": float(trot),
            "est_vel_rms_xyz": [float(v) for v in np.sqrt(np.mean(est_err ** 2, (0, 1)))],
            "mean_abs_gx_gy": [float(np.abs(tr["grav"][w][..., 0]).mean()), float(np.abs(tr["grav"][w][..., 1]).mean())],
        }
        print(name, json.dumps(res[name]), flush=True)
    # a docking request while walking (what a UAV does): 3 s at 0.5 m/s with D = 0, then D = 1
    # at the docking limit; its speed and feet from 5 s after the request
    env = eval_env(n, spawn_yaw=0.0)
    sw = int(3 / 0.02)
    sched = lambda t, e: _set(e, 0.5 if t < sw else 0.3, 0.0, 0.0, 0.0 if t < sw else 1.0)  # noqa: E731
    fallen, _, tr = Rollout(net, env).run(sw + steps, sched, ["vel_b", "contact"])
    w = slice(sw + int(5 / 0.02), None)
    res["dock_0.3_after_walk"] = {
        "command": [0.3, 0.0, 0.0], "D": 1.0, "falls": int(fallen.sum()), "runs": n,
        "mean_vx": float(tr["vel_b"][w][..., 0].mean()),
        "contact_fraction_FR_FL_RR_RL": [float(v) for v in tr["contact"][w].astype(float).mean((0, 1))]}
    print("dock_0.3_after_walk", json.dumps(res["dock_0.3_after_walk"]), flush=True)
    # a walk's command lapses: 0.5 m/s for 5 s, then a zero command (what `himha sim` does between
    # phases); how fast the base still moves from 3 s after the stop
    for d in (0.0, 1.0):
        env = eval_env(n, spawn_yaw=0.0)
        stop = int(5 / 0.02)
        sched = lambda t, e: _set(e, (0.5 if d < 0.5 else 0.3) if t < stop else 0.0, 0.0, 0.0, d)  # noqa: E731
        fallen, _, tr = Rollout(net, env).run(steps, sched, ["vel_b"])
        speed = np.linalg.norm(tr["vel_b"][stop + 150:, :, :2], axis=-1)
        name = f"stop_after_walk_D{d:g}"
        res[name] = {"D": d, "falls": int(fallen.sum()), "runs": n, "mean_speed_mps": float(speed.mean()),
                     "max_run_mean_speed_mps": float(speed.mean(0).max())}
        print(name, json.dumps(res[name]), flush=True)
    res["forward_0.5_heading_held"] = eval_lateral_drift(net, n)
    print("forward_0.5_heading_held", json.dumps(res["forward_0.5_heading_held"]), flush=True)
    res["yaw_0.5_after_stand"] = eval_turn_after_stand(net, n, secs=secs)
    print("yaw_0.5_after_stand", json.dumps(res["yaw_0.5_after_stand"]), flush=True)
    (out / "walk.json").write_text(json.dumps(res, indent=1))
    return res


def eval_lateral_drift(net, n=8, secs=16.0):
    """Walking straight at 0.5 m/s with the heading held (as `himha sim`'s stairs walk does, on
    flat ground): how far each robot ends up to its side (m, + left). A drift of a few cm/s that
    the tracking reward hardly sees takes a robot off a 4 m stairs lane."""
    env = eval_env(n, spawn_yaw=0.0)
    sched = lambda t, e: _set(e, STAIRS_VX, 0.0, _hold_heading(e, 0.0, STAIRS_HEADING_GAIN, STAIRS_WZ_MAX[0]))  # noqa: E731
    fallen, _, tr = Rollout(net, env).run(int(secs / 0.02), sched, ["xy"])
    dy = tr["xy"][-1, :, 1] - tr["xy"][0, :, 1]
    return {"command": [STAIRS_VX, 0.0, 0.0], "secs": secs, "falls": int(fallen.sum()), "runs": n,
            "mean_x_m": float((tr["xy"][-1, :, 0] - tr["xy"][0, :, 0]).mean()),
            "lateral_drift_m": [float(v) for v in dy], "mean_lateral_drift_m": float(dy.mean())}


def eval_turn_after_stand(net, n=8, still_s=3.0, secs=20.0, settle_s=5.0):
    """An operator's `stand`, then `walk --wz 0.5`: a turn in place from four feet down, which a
    policy can start from its reset pose and still not after standing a while. The yaw rate from
    settle_s after the turn command."""
    env = eval_env(n, spawn_yaw=0.0)
    still = int(still_s / 0.02)
    sched = lambda t, e: _set(e, 0.0, 0.0, 0.0 if t < still else 0.5, 0.0)  # noqa: E731
    fallen, _, tr = Rollout(net, env).run(still + int(secs / 0.02), sched, ["omega_b"])
    wz = tr["omega_b"][still + int(settle_s / 0.02):, :, 2]
    return {"command": [0.0, 0.0, 0.5], "D": 0.0, "falls": int(fallen.sum()), "runs": n,
            "mean_wz": float(wz.mean()), "min_run_mean_wz": float(wz.mean(0).min())}


def slope_env(n: int, deg: float) -> AliengoEnv:
    """n robots on flat ground 0.7 m before the foot of a `deg` degree slope (Fig. 5's map)."""
    return eval_env(n, T.fig5_terrain("slope", deg), spawn_xy=(0.8, 0.0))   # the slope starts at x = 1.5 m


def eval_slope(net, out: Path, n=8, deg=15.0):
    """Walk up a slope of `deg` degrees; D = 1 from 6 s to 12 s at the docking speed limit (0.3 m/s)."""
    env = slope_env(n, deg)
    t_on, t_off = int(6 / 0.02), int(12 / 0.02)

    def sched(t, e):
        dock = t_on <= t < t_off
        _set(e, 0.3 if dock else 0.5, 0.0, 0.0, 1.0 if dock else 0.0)

    rollout = Rollout(net, env)
    fallen, fall_step, tr = rollout.run(int(15 / 0.02), sched, ["grav", "vel_b", "xy"])
    g = tr["grav"]
    on_slope = tr["xy"][..., 0] > 2.0   # all four feet past the foot of the slope
    dock_w = slice(t_on + 50, t_off)   # from 1 s after D = 1
    pre_w = slice(t_on - 100, t_on)
    res = {"slope_deg": deg, "runs": n, "falls": int(fallen.sum()),
           "frac_on_slope_during_dock": float(on_slope[dock_w].mean()),
           "D0_mean_pitch_deg_before_dock": float(np.degrees(np.arcsin(np.clip(g[pre_w][..., 0], -1, 1))).mean()),
           "D1_max_abs_gx_after_1s": float(np.abs(g[dock_w][..., 0]).max()),
           "D1_max_abs_gy_after_1s": float(np.abs(g[dock_w][..., 1]).max()),
           "D1_mean_abs_gx_after_1s": float(np.abs(g[dock_w][..., 0]).mean()),
           "D1_frac_steps_gx_gy_below_0.05": float(((np.abs(g[dock_w][..., 0]) < 0.05) & (np.abs(g[dock_w][..., 1]) < 0.05)).mean()),
           "D1_mean_vx": float(tr["vel_b"][dock_w][..., 0].mean()),
           # sideways drift on a zero yaw command (the map is terrain.FIG5_WIDTH_M wide)
           "max_abs_y_m": float(np.abs(tr["xy"][..., 1]).max()),
           "fell": fall_report(fall_step, tr, rollout.fall_causes)}
    print("slope", json.dumps(res), flush=True)
    tag = "" if deg == 15.0 else f"_{deg:g}"
    np.savez_compressed(out / f"slope{tag}_trace.npz", grav=g.astype(np.float32), x=tr["xy"][..., 0].astype(np.float32))
    (out / f"slope{tag}.json").write_text(json.dumps(res, indent=1))
    return res


def eval_slope_stand(net, out: Path, n=8, deg=15.0, walk_s=12.0, stand_s=25.0):
    """`himha sim`'s slope_dock schedule: walk up at 0.3 m/s for walk_s seconds (D = 1 from 4 s to
    8 s), then a zero command for stand_s seconds. A landing needs the platform to stay where it
    stopped: how fast the trunk still moves from 5 s after the stop, and how far it went."""
    env = slope_env(n, deg)
    stop = int(walk_s / 0.02)

    def sched(t, e):
        _set(e, 0.3 if t < stop else 0.0, 0.0, 0.0, 1.0 if 200 <= t < 400 else 0.0)

    rollout = Rollout(net, env)
    fallen, fall_step, tr = rollout.run(stop + int(stand_s / 0.02), sched, ["xy", "vel_b", "yaw", "contact", "grav"])
    still = slice(stop + 250, None)
    speed = np.linalg.norm(tr["vel_b"][still][..., :2], axis=-1)
    moved = np.linalg.norm(tr["xy"][-1] - tr["xy"][stop], axis=-1)
    yaw = np.unwrap(tr["yaw"][stop:], axis=0)
    res = {"slope_deg": deg, "runs": n, "falls": int(fallen.sum()),
           "falls_standing": int(np.sum(fall_step >= stop)),
           "mean_speed_standing_mps": float(speed.mean()),
           "max_run_mean_speed_standing_mps": float(speed.mean(0).max()),
           "max_moved_standing_m": float(moved.max()), "mean_moved_standing_m": float(moved.mean()),
           "max_abs_yaw_change_standing_rad": float(np.abs(yaw[-1] - yaw[0]).max()),
           # standing is four feet down; a trot in place is what creeps
           "four_feet_down_frac_standing": float((tr["contact"][still].sum(-1) == 4).mean()),
           # `himha sim`'s scene is a 4 m wide lane: past |y| = 2 m its robot walks off the side
           "max_abs_y_m": float(np.abs(tr["xy"][..., 1]).max()),
           "fell": fall_report(fall_step, tr, rollout.fall_causes)}
    print("stand", json.dumps(res), flush=True)
    (out / f"stand_{deg:g}.json").write_text(json.dumps(res, indent=1))
    return res


def eval_fig5(net, out: Path, n=8):
    """Fig. 5: walk from flat ground onto steps or a slope; D = 1 at policy step 200, 0 at 300."""
    res = {}
    traces = {}
    for kind in ("flat", "slope", "stairs"):
        env = eval_env(n, T.fig5_terrain(kind), spawn_xy=(0.8, 0.0))  # the terrain starts at 1.5 m

        def sched(t, e):
            dock = 200 <= t < 300
            _set(e, 0.3 if dock else 0.5, 0.0, 0.0, 1.0 if dock else 0.0)

        fallen, _, tr = Rollout(net, env).run(450, sched, ["grav", "xy"])
        gz = tr["grav"][..., 2]
        traces[kind] = gz.mean(1)
        res[kind] = {"falls": int(fallen.sum()), "runs": n,
                     "mean_gz_steps_150_200": float(gz[150:200].mean()),
                     "mean_gz_steps_250_300": float(gz[250:300].mean()),
                     "min_gz_steps_250_300": float(gz[250:300].min()),
                     "mean_gz_steps_350_450": float(gz[350:].mean()),
                     "x_at_step_200": float(tr["xy"][200, :, 0].mean())}
        print("fig5", kind, json.dumps(res[kind]), flush=True)
    np.savez_compressed(out / "fig5_gz.npz", **{k: v.astype(np.float32) for k, v in traces.items()})
    (out / "fig5.json").write_text(json.dumps(res, indent=1))
    try:
        _plot_fig5(traces, out / "fig5_gz.png")
    except ImportError:
        pass
    return res


def eval_stairs(net, out: Path, n=16, step_m=0.12, secs=24.0, dock=False, seed=0):
    """`himha sim`'s stairs:<cm> scene and walk (sim_eval's stairs, with dock=True its
    stairs_dock): 10 steps up and 10 down on a 4 m lane from 1 m ahead, walked at 0.5 m/s for
    secs holding the start heading. A robot crosses if its trunk gets past the last tread without
    a fall; it leaves the lane past |y| = 2 m, where the stairs end in a drop. dock: a request
    4 s into the walk, for 5 s, at the docking limits; mean |g_x|, |g_y| from 1 s after it, of
    the robots standing until its end. The robots start up to 0.1 m and 0.05 rad off the
    origin and its heading (seeded), as `himha sim`'s robot stands up a little off it."""
    rng = np.random.default_rng(seed)
    yaw0 = rng.uniform(-0.05, 0.05, n)
    env = eval_env(n, T.sim_stairs(step_m), spawn_xy=rng.uniform(-0.1, 0.1, (n, 2)), spawn_yaw=yaw0)
    t_on, t_off = int(4 / 0.02), int(9 / 0.02)

    def sched(t, e):
        docking = dock and t_on <= t < t_off
        wz = _hold_heading(e, yaw0, STAIRS_HEADING_GAIN, STAIRS_WZ_MAX[int(docking)])
        _set(e, DOCK_VX_MAX if docking else STAIRS_VX, 0.0, wz, float(docking))

    steps = int(secs / 0.02)
    rollout = Rollout(net, env)
    fallen, fall_step, tr = rollout.run(steps, sched, ["xy", "grav"])
    # what each robot did before it fell (the env then starts it again)
    alive = np.arange(steps)[:, None] < np.where(fall_step >= 0, fall_step + 1, steps)[None, :]
    x = np.where(alive, tr["xy"][..., 0], -np.inf)
    out_of_lane = alive & (np.abs(tr["xy"][..., 1]) > T.SIM_LANE_M / 2)
    crossed = ~fallen & (x.max(0) > STAIRS_END_X_M)
    res = {"step_m": step_m, "runs": n, "crossed": int(crossed.sum()), "falls": int(fallen.sum()),
           "mean_furthest_m": float(x.max(0).mean()),
           "left_lane": int(out_of_lane.any(0).sum()),
           "max_abs_y_m": float(np.abs(np.where(alive, tr["xy"][..., 1], 0.0)).max()),
           "fell": fall_report(fall_step, tr, rollout.fall_causes)}
    if dock:
        w = slice(t_on + 50, t_off)
        up = (fall_step < 0) | (fall_step >= t_off)
        g = np.abs(tr["grav"][w][:, up])
        res.update({"mean_x_at_request_m": float(tr["xy"][t_on, alive[t_on], 0].mean()) if alive[t_on].any() else None,
                    "standing_through_request": int(up.sum()),
                    "D1_mean_abs_gx_after_1s": float(g[..., 0].mean()) if up.any() else None,
                    "D1_mean_abs_gy_after_1s": float(g[..., 1].mean()) if up.any() else None})
    name = f"stairs{'_dock' if dock else ''}_{step_m * 100:g}"
    print(name, json.dumps(res), flush=True)
    (out / f"{name}.json").write_text(json.dumps(res, indent=1))
    return res


def _plot_fig5(traces, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7, 3.2))
    for k, v in traces.items():
        ax.plot(np.arange(len(v)), v, label=k)
    ax.axvspan(200, 300, color="0.85", label="D = 1")
    ax.set_xlabel("policy step (50 Hz)")
    ax.set_ylabel("g_z (−1 = level)")
    ax.legend(loc="lower left")
    ax.set_ylim(-1.005, -0.85)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def eval_table1(net, out: Path, runs=32, max_s=140.0):
    """Table I: 10 levels of 8 m; vx 0.8, every 5 s D = 1 and vx 0.3 for 3 s. Heading is held by a
    proportional yaw-rate command (as an operator would steer)."""
    res = {}
    for kind in ("stairs", "slopes"):
        hmap, _ = T.track(kind, width=8.0)
        rng = np.random.default_rng(7)
        env = eval_env(runs, hmap, spawn_xy=np.stack([rng.uniform(-1.5, -0.5, runs), rng.uniform(-0.3, 0.3, runs)], 1),
                       spawn_yaw=rng.uniform(-0.1, 0.1, runs), seed=11, randomise=True)

        def sched(t, e):
            ts = t * 0.02
            dock = (ts % 8.0) >= 5.0  # 5 s walking, then 3 s docking
            head = np.clip(-0.5 * e.state[:, 2], -0.4, 0.4)    # back towards the track's centre line
            wz = _hold_heading(e, head, 2.0, 0.5)
            e.commands[:, 0] = 0.3 if dock else 0.8
            e.commands[:, 1] = 0.0
            e.commands[:, 2] = wz
            e.docking[:] = 1.0 if dock else 0.0

        t0 = time.time()
        fallen, fall_step, tr = Rollout(net, env).run(int(max_s / 0.02), sched, ["xy"])
        x = tr["xy"][..., 0]
        disp = np.array([x[fall_step[i] if fall_step[i] >= 0 else -1, i] for i in range(runs)])
        disp = np.clip(disp, 0.0, 80.0)
        level = np.minimum(np.floor(disp / 8.0) + 1, 10)
        res[kind] = {"runs": runs, "mean_level": float(level.mean()), "mean_displacement_m": float(disp.mean()),
                     "success_rate": float(np.mean(disp >= 56.0)), "falls": int(fallen.sum()),
                     "wall_s": round(time.time() - t0, 1),
                     "levels": [int(v) for v in level], "displacements": [round(float(v), 2) for v in disp]}
        print("table1", kind, json.dumps({k: v for k, v in res[kind].items() if k not in ("levels", "displacements")}),
              flush=True)
    res.update(SUPERVISOR)
    res["paper"] = {k: dict(zip(["level_stairs", "level_slopes", "disp_stairs", "disp_slopes", "success_stairs",
                                 "success_slopes"], v)) for k, v in PAPER_TABLE1.items()}
    (out / "table1.json").write_text(json.dumps(res, indent=1))
    return res


def eval_terrain(net, out: Path, run_cfg: dict, levels=(1, 3, 5, 7, 9), per_type=16, nthread=1, source=None,
                 tread_m: float = T.STEP_WIDTH):
    """The terrain curriculum's rule at fixed levels: per terrain type of the run's curriculum
    (its columns and scale from run_cfg, a config.json "env"), per_type robots start on the tile
    of each level, each walks one whole episode forward along a heading (the --terrain-cmd-prob
    episodes, D = 0, vx 0.3-1.0), and the rule says up, down or stay. A type "passes" a level when
    at least half of its robots would move up. Every stair tile has the tread tread_m, whatever
    treads the run drew (so that probes of different runs compare)."""
    kinds = list(dict.fromkeys(run_cfg.get("columns") or T.TYPES_10))
    n = per_type * len(kinds)
    risers = bool(run_cfg.get("stair_risers", False))
    # source: the run config the curriculum came from (None: EnvConfig's defaults)
    res = {"levels": {}, "per_type": per_type, "stair_risers": risers, "stair_tread_m": tread_m, "run_config": source,
           **SUPERVISOR}
    for lv in levels:
        cfg = EnvConfig(num_envs=n, num_models=1, terrain="curriculum", levels=int(run_cfg.get("levels", 10)),
                        columns=kinds, stairs_m=run_cfg.get("stairs_m"), slope_deg=run_cfg.get("slope_deg"),
                        rough_m=run_cfg.get("rough_m"), terrain_cmd_prob=1.0, dock_episode_prob=0.0,
                        dock_episode_prob_early=0.0, stand_prob=0.0, noise_level=0.0, max_delay_steps=1,
                        push_interval_s=1e9, force_max=0.0, randomise=False, default_start_prob=1.0,
                        stair_risers=risers, stair_tread_m=(tread_m, tread_m), **SUPERVISOR)
        env = AliengoEnv(cfg, seed=lv, nthread=nthread)
        env.cmd_progress, env.terrain_unlocked, env.max_level = 1.0, True, cfg.levels - 1
        env.col[:] = np.repeat(np.arange(len(kinds)), per_type)
        env.level[:] = min(lv, cfg.levels - 1)
        env.reset_idx(np.arange(n))
        env.whole[:] = True
        env.ep_len[:] = 0
        outcome = {}

        def judged(ids, up, down, env=env, outcome=outcome):
            for i, u, d in zip(ids, up, down):
                outcome.setdefault(int(i), (bool(u), bool(d), bool(env.ep_len[i] < env.max_ep), float(env.max_dist[i])))

        env.on_judged = judged
        hist, _ = env.observations()
        for _ in range(env.max_ep + 1):
            with torch.no_grad():
                a = net.act_mean(torch.as_tensor(hist, dtype=torch.float32)).numpy()
            hist, *_ = env.step(a)
            if len(outcome) == n:
                break
        row = {}
        for ci, kind in enumerate(kinds):
            o = np.array([outcome[i] for i in range(ci * per_type, (ci + 1) * per_type) if i in outcome], float)
            row[kind] = {"runs": len(o), "up": float(o[:, 0].mean()), "down": float(o[:, 1].mean()),
                         "falls": float(o[:, 2].mean()), "mean_furthest_m": float(o[:, 3].mean())}
        res["levels"][str(lv)] = {"terrain": {k: round(v, 4) for k, v in env.scale.at(lv, cfg.levels).items()}, **row}
        print(f"level {lv}", json.dumps(res["levels"][str(lv)]), flush=True)
    res["highest_passed"] = {k: max([int(lv) for lv, row in res["levels"].items() if row[k]["up"] >= 0.5], default=0)
                             for k in kinds}
    print("highest level passed", json.dumps(res["highest_passed"]), flush=True)
    (out / "terrain.json").write_text(json.dumps(res, indent=1))
    return res


def run_env_config(run_cfg: dict, **over) -> EnvConfig:
    """The run's environment (a config.json "env") with over's fields set; fields this trainer
    no longer has are left out."""
    names = {f.name for f in dataclasses.fields(EnvConfig)}
    rw_names = {f.name for f in dataclasses.fields(RewardWeights)}
    env = {k: tuple(v) if isinstance(v, list) and k != "columns" else v
           for k, v in run_cfg.items() if k in names and k != "rewards"}
    rewards = RewardWeights(**{k: v for k, v in run_cfg.get("rewards", {}).items() if k in rw_names})
    return EnvConfig(**{**env, **over}, rewards=rewards)


def eval_dock_steps(net, out: Path, run_cfg: dict, n=120, secs=20.0, nthread=1, source=None, seed=0):
    """The docking episodes on the steps as the run places them (--dock-stairs-prob and its
    --dock-stairs-max-level, --dock-riser-prob): the run's own environment (randomised models,
    noise, pushes, its supervisor), its stairs columns only, every episode a docking one on a
    stairs tile. Each robot's first episode, per column and level: how many fell before its
    first request, within 1 s of it, later (with D = 1, or with D = 0 once the request had
    ended), and how many were up at the end; |g_x| at the first request; which joints tripped;
    with D = 0 and D = 1, the reward per second and the critic's value, and how often that value
    is below the reward of a fall (where falling pays)."""
    kinds = [k for k in dict.fromkeys(run_cfg.get("columns") or T.TYPES_10) if k in ("stairs_up", "stairs_down")]
    if not kinds:
        raise ValueError("the run's curriculum has no stairs columns")
    top = run_cfg.get("dock_stairs_max_level") or 5
    cfg = run_env_config(run_cfg, num_envs=n, num_models=min(4, int(run_cfg.get("num_models", 4))), columns=kinds,
                         terrain="curriculum", dock_episode_prob=1.0, dock_episode_prob_early=1.0,
                         dock_stairs_prob=1.0, dock_stairs_max_level=top, episode_s=secs)
    env = AliengoEnv(cfg, seed=seed, nthread=nthread)
    env.cmd_progress, env.terrain_unlocked, env.max_level = 1.0, True, cfg.levels - 1
    env.reset_idx(np.arange(n))
    env.whole[:] = True
    col, level = env.col.copy(), env.dock_stairs_level.copy()
    req_t = np.where(env.docking > 0.5, 0.0, np.nan)
    pitch = np.where(env.docking > 0.5, np.abs(env._quantities()["grav"][:, 0]), np.nan)
    end_t, fell, d_end = np.full(n, np.nan), np.zeros(n, bool), np.zeros(n)
    tripped = {}
    hist, crit = env.observations()
    before = env.docking.copy()
    values, rates = {0: [], 1: []}, {0: [], 1: []}   # the critic's value, the reward per second, by D
    for k in range(int(secs / env.dt) + 1):
        with torch.no_grad():
            a = net.act_mean(torch.as_tensor(hist, dtype=torch.float32)).numpy()
            v = net.value(torch.as_tensor(crit, dtype=torch.float32)).numpy()
        hist, crit, rew, done, info = env.step(a)
        t = (k + 1) * env.dt
        first = np.isnan(end_t)
        for dd in (0, 1):
            m = first & ((before > 0.5) == bool(dd))
            values[dd].extend(v[m].tolist())
            rates[dd].extend((rew[m] / env.dt).tolist())
        new = first & ~done & (env.docking > 0.5) & (before < 0.5) & np.isnan(req_t)
        req_t[new] = t
        pitch[new] = np.abs(env._last_q["grav"][new, 0])
        for i in np.nonzero(first & done)[0]:
            end_t[i], fell[i], d_end[i] = t, not info["timeout"][i], before[i]
            for j in np.nonzero(env._last_q["dq_over"][i].any(0))[0] if fell[i] else ():
                tripped[M.SDK_JOINTS[j]] = tripped.get(M.SDK_JOINTS[j], 0) + 1
        before = env.docking.copy()
        if not np.isnan(end_t).any():
            break
    no_req = np.isnan(req_t)
    early = fell & (no_req | (end_t < np.nan_to_num(req_t, nan=np.inf)))
    in_1s = fell & ~early & (end_t <= req_t + 1.0)
    res = {"run_config": source, "robots": n, "secs": secs, "levels": f"1..{top}", "columns": {},
           "tripped_joints": tripped, "trip_joint_speed": cfg.trip_joint_speed,
           "dock_riser_prob": cfg.dock_riser_prob, "termination": cfg.rewards.termination}
    # where the critic's value is below the fall's reward, a fall is the better outcome
    for dd in (0, 1):
        v, r = np.array(values[dd]), np.array(rates[dd])
        seen = len(v) > 0
        res[f"D{dd}"] = {"steps": len(v), "mean_reward_per_s": float(r.mean()) if seen else None,
                         "mean_value": float(v.mean()) if seen else None,
                         "share_value_below_termination": float((v < cfg.rewards.termination).mean()) if seen else None}
    for ci, kind in enumerate(kinds):
        rows = {}
        for lv in range(1, top + 1):
            m = (col == ci) & (level == lv)
            if not m.any():
                continue
            p = pitch[m & ~no_req]
            rows[str(lv)] = {"episodes": int(m.sum()), "fell_before_request": int((early & m).sum()),
                             "fell_within_1s": int((in_1s & m).sum()),
                             "fell_later_d1": int((fell & m & ~early & ~in_1s & (d_end > 0.5)).sum()),
                             "fell_later_d0": int((fell & m & ~early & ~in_1s & (d_end < 0.5)).sum()),
                             "up": int((m & ~fell).sum()),
                             "mean_abs_gx_at_request": float(p.mean()) if len(p) else None}
        res["columns"][kind] = rows
    print("docksteps", json.dumps(res), flush=True)
    (out / "docksteps.json").write_text(json.dumps(res, indent=1))
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("what", choices=["walk", "slope", "stand", "fig5", "table1", "terrain", "stairs", "docksteps",
                                     "all"])
    ap.add_argument("checkpoint", type=Path)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--runs", type=int, default=32, help="Table I runs per track")
    ap.add_argument("--slope-deg", type=float, nargs="+", default=[15.0],
                    help="inclines of the slope protocol, degrees")
    ap.add_argument("--step-cm", type=float, nargs="+", default=[12.0],
                    help="step heights of the stairs protocol (`himha sim`'s stairs:<cm>), cm")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--levels", type=int, nargs="+", default=[1, 3, 5, 7, 9], help="levels of the terrain probe")
    ap.add_argument("--per-type", type=int, default=16, help="robots per terrain type and level (terrain probe)")
    ap.add_argument("--run-config", type=Path, default=None,
                    help="the run's config.json for the terrain probe (default: beside the checkpoint)")
    ap.add_argument("--stair-risers", action="store_true",
                    help="the terrain probe's stair tiles with vertical risers, whatever the run used")
    ap.add_argument("--stair-tread-m", type=float, default=T.STEP_WIDTH,
                    help="the terrain probe's stair tread, m (`himha sim`'s stairs: 0.40)")
    ap.add_argument("--speed-trips", action="store_true",
                    help="a joint beyond the deployment's speed limit for 10 ms ends a run as a fall")
    args = ap.parse_args(argv)
    SUPERVISOR["trip_joint_speed"] = args.speed_trips
    torch.set_num_threads(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)
    net = load_policy(args.checkpoint)
    if args.what in ("terrain", "docksteps", "all"):  # read once: `all` warns once when it is missing
        run_cfg, source = _run_config(args, args.what)
    if args.what in ("walk", "all"):
        eval_walk(net, args.out)
    if args.what in ("slope", "all"):
        for deg in args.slope_deg:
            eval_slope(net, args.out, deg=deg)
    if args.what in ("stand", "all"):
        for deg in args.slope_deg:
            eval_slope_stand(net, args.out, deg=deg)
    if args.what in ("fig5", "all"):
        eval_fig5(net, args.out)
    if args.what in ("stairs", "all"):
        for cm in args.step_cm:
            eval_stairs(net, args.out, step_m=cm / 100.0)
            eval_stairs(net, args.out, step_m=cm / 100.0, dock=True)
    if args.what in ("table1", "all"):
        eval_table1(net, args.out, args.runs)
    if args.what in ("terrain", "all"):
        eval_terrain(net, args.out, run_cfg, args.levels, args.per_type, args.threads, source=source,
                     tread_m=args.stair_tread_m)
    if args.what in ("docksteps", "all"):
        eval_dock_steps(net, args.out, run_cfg, nthread=args.threads, source=source)
    return 0


def _run_config(args, what):
    """The run's environment (config.json beside the checkpoint, or --run-config) and where it
    came from."""
    cfg_path = args.run_config or args.checkpoint.parent / "config.json"
    if cfg_path.exists():
        run_cfg, source = json.loads(cfg_path.read_text())["env"], str(cfg_path)
    else:
        # a checkpoint copied out of its run: its levels would mean other steps and slopes
        print(f"evaluate {what}: no {cfg_path}: the default curriculum's columns and scales, not the "
              "run's (give --run-config)", file=sys.stderr)
        run_cfg, source = {}, None
    if args.stair_risers:
        run_cfg["stair_risers"] = True
    return run_cfg, source


if __name__ == "__main__":
    sys.exit(main())
