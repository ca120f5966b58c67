"""Render a policy's gait offscreen (MUJOCO_GL=egl) and plot its foot contacts.

    MUJOCO_GL=egl python3 -m tools.train.render CKPT --out DIR [--vx 0.5] [--wz 0] [--dock 0]
                                                [--terrain flat|slope|stairs] [--secs 6]
                                                [--step-cm CM] [--from-s S]

Writes DIR/gait_<tag>.png (a 2 x 6 sheet of frames 0.1 s apart, side view: the run's last
1.2 s, or from --from-s) and DIR/contacts_<tag>.png (each foot's contact over time) and prints
the contact fractions. --step-cm with --terrain stairs: `himha sim`'s stairs:<cm> flight from the
origin, walked holding the start heading as `evaluate stairs` does, instead of fig5's stairs.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from . import terrain as T  # noqa: E402
from .evaluate import STAIRS_HEADING_GAIN, STAIRS_WZ_MAX, Rollout, _hold_heading, _set, eval_env, load_policy  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint", type=Path)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--vx", type=float, default=0.5)
    ap.add_argument("--wz", type=float, default=0.0)
    ap.add_argument("--dock", type=float, default=0.0)
    ap.add_argument("--terrain", choices=["flat", "slope", "stairs"], default="flat")
    ap.add_argument("--secs", type=float, default=6.0)
    ap.add_argument("--tag", default=None)
    ap.add_argument("--step-cm", type=float, default=None,
                    help="with --terrain stairs: himha sim's stairs:<cm> flight instead of fig5's")
    ap.add_argument("--from-s", type=float, default=None, help="the frame sheet starts here, s (default: the last 1.2 s)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    args.out.mkdir(parents=True, exist_ok=True)
    sim_flight = args.terrain == "stairs" and args.step_cm is not None
    tag = args.tag or (f"{args.terrain}{f'{args.step_cm:g}' if sim_flight else ''}"
                       f"_vx{args.vx}_wz{args.wz}_D{int(args.dock)}")
    net = load_policy(args.checkpoint)
    if sim_flight:
        hmap, x0 = T.sim_stairs(args.step_cm / 100.0), 0.0
    else:
        hmap, x0 = (None if args.terrain == "flat" else T.fig5_terrain(args.terrain)), -1.0
    env = eval_env(1, hmap, spawn_xy=(x0, 0.0))
    states, contacts = [], []

    def sched(t, e):
        # a long flight drifts off its lane without a heading hold (`evaluate stairs` holds one)
        wz = _hold_heading(e, np.zeros(1), STAIRS_HEADING_GAIN, STAIRS_WZ_MAX[0]) if sim_flight else args.wz
        _set(e, args.vx, 0.0, wz, args.dock)

    steps = int(args.secs / 0.02)
    r = Rollout(net, env)
    orig_step = env.step

    def step_and_keep(a):
        out = orig_step(a)
        states.append(env.state[0].copy())
        contacts.append(env._last_q["contact"][0].copy())
        return out

    env.step = step_and_keep
    fallen, _, _ = r.run(steps, sched)
    m = env.models[0]
    d = mujoco.MjData(m)
    renderer = mujoco.Renderer(m, 240, 320)
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.distance = 1.6
    cam.azimuth = 90.0   # looking from the robot's left side
    cam.elevation = -12.0
    start = max(0, len(states) - 12 * 5 - 1) if args.from_s is None else min(int(args.from_s / 0.02), len(states) - 1)
    frames = []
    for k in range(12):
        i = min(start + 5 * k, len(states) - 1)
        mujoco.mj_setState(m, d, states[i], mujoco.mjtState.mjSTATE_FULLPHYSICS)
        mujoco.mj_forward(m, d)
        cam.lookat[:] = d.qpos[:3]
        renderer.update_scene(d, cam)
        frames.append(renderer.render().copy())
    renderer.close()
    sheet = np.concatenate([np.concatenate(frames[:6], 1), np.concatenate(frames[6:], 1)], 0)
    c = np.array(contacts, dtype=float)  # SDK legs FR, FL, RR, RL
    w = slice(int(1.0 / 0.02), None)
    frac = c[w].mean(0)
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        plt.imsave(args.out / f"gait_{tag}.png", sheet)
        fig, ax = plt.subplots(figsize=(8, 2.2))
        for j, leg in enumerate(["FR", "FL", "RR", "RL"]):
            ax.fill_between(np.arange(len(c)) * 0.02, j + 0.1, j + 0.1 + 0.8 * c[:, j], step="post")
        ax.set_yticks([0.5, 1.5, 2.5, 3.5], ["FR", "FL", "RR", "RL"])
        ax.set_xlabel("s")
        ax.set_title(f"foot contacts ({tag}); fractions " + ", ".join(f"{v:.2f}" for v in frac))
        fig.tight_layout()
        fig.savefig(args.out / f"contacts_{tag}.png", dpi=110)
    except ImportError:
        np.save(args.out / f"gait_{tag}.npy", sheet)
    x_final = states[-1][1]
    print(f"{tag}: fell {bool(fallen[0])}, contact fractions FR FL RR RL {np.round(frac, 2).tolist()}, "
          f"diagonals agree {np.mean((c[w, 0] == c[w, 3]) & (c[w, 1] == c[w, 2])):.2f}, "
          f"x travelled {x_final - x0:.2f} m in {args.secs} s")
    print("x every 2 s, m: " + " ".join(f"{st[1]:.2f}" for st in states[::100]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
