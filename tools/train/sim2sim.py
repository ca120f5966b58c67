"""Sim-to-sim check: the exported ONNX on the plant's own model file with the deployment's timing.

    python3 -m tools.train.sim2sim policies/himha_aliengo.onnx [--secs 20] [--vx 0.5] [--wz 0]
                                   [--dock-at S] [--out DIR]

Unlike the training env (PD servos inside MuJoCo at 5 ms), this loads assets/aliengo/aliengo.xml
unchanged (torque motors, 1 ms physics) and runs the deployment's loop in Python: a host PD law
tau = clamp(40 (q_target - q) - 2 dq) every 2 ms, the ONNX policy every 20 ms on the observation
built from the model's IMU sensors and joint states, its targets applied one host tick (2 ms)
later, after a 2 s stiff stand-up (Kp 80, Kd 3) to the default pose and a zero history.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import mujoco
import numpy as np

from . import model as M
from . import obs as O


def run(onnx_path, secs=20.0, vx=0.5, wz=0.0, dock_at=None, dock_vx=0.3, seed=0, pd="host"):
    import onnxruntime as ort
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    sess = ort.InferenceSession(str(onnx_path), so, providers=["CPUExecutionProvider"])
    m = mujoco.MjModel.from_xml_path(str(M.MODEL_PATH))
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    lay = M.sensor_layout(m)
    lim = np.abs(m.actuator_ctrlrange[:, 1])
    dt = m.opt.timestep
    host_every = int(round(0.002 / dt))
    policy_every = 10  # host ticks
    q_start = d.qpos[7:].copy()
    # stand-up: 2 s ramp with stiff gains
    n_stand = int(2.0 / dt)
    for k in range(n_stand + int(0.5 / dt)):
        if k % host_every == 0:
            a = min(1.0, k / n_stand)
            tgt = (1 - a) * q_start + a * M.DEFAULT_POSE_SDK
            tau = np.clip(80.0 * (tgt - d.qpos[7:]) - 3.0 * d.qvel[6:], -lim, lim)
            d.ctrl[:] = tau
        mujoco.mj_step(m, d)
    hist = np.zeros((1, O.OBS_DIM * O.HISTORY_LEN))
    last_action = np.zeros((1, 12))
    target = M.DEFAULT_POSE_SDK.copy()
    pending = None
    stale_q, stale_dq = d.qpos[7:].copy(), d.qvel[6:].copy()
    rec = {"t": [], "vx": [], "vy": [], "wz": [], "est": [], "grav": [], "D": [], "contact": [], "z": []}
    n = int(secs / dt)
    fell = False
    tick = 0
    for k in range(n):
        t = k * dt
        if k % host_every == 0:
            if pending is not None:          # the policy's targets arrive one tick later
                target = pending
                pending = None
            if tick % policy_every == 0:
                dock = dock_at is not None and dock_at[0] <= t < dock_at[1]
                cmd = np.array([[dock_vx if dock else vx, 0.0, 0.0 if dock else wz]])
                quat = d.sensordata[lay.sl("imu_quat", 4)][None]
                gyro = d.sensordata[lay.sl("imu_gyro", 3)][None]
                o = O.one_step(cmd, gyro, quat, d.qpos[7:][None], d.qvel[6:][None], last_action,
                               np.array([1.0 if dock else 0.0]))
                hist = O.push_history(hist, o)
                actions, est = sess.run(["actions", "est_vel"], {"obs_history": hist.astype(np.float32)})
                a = np.clip(actions.astype(float), -100, 100)
                last_action = a
                q_pol = O.DEFAULT_POSE_POLICY + 0.5 * a[0]
                pending = np.clip(q_pol[M.POLICY_TO_SDK], M.TARGET_LIMITS_SDK[:, 0], M.TARGET_LIMITS_SDK[:, 1])
                vb = O.quat_rotate_inverse(d.qpos[3:7][None], d.qvel[0:3][None])[0]
                rec["t"].append(t)
                rec["vx"].append(vb[0])
                rec["vy"].append(vb[1])
                rec["wz"].append(d.qvel[5])
                rec["est"].append(est[0] / O.LIN_VEL_SCALE)
                rec["grav"].append(o[0, 6:9])
                rec["D"].append(1.0 if dock else 0.0)
                rec["contact"].append(d.sensordata[lay.sl("FR_touch", 4)] > 1.0)
                rec["z"].append(d.qpos[2])
            if pd == "host":
                tau = np.clip(40.0 * (target - d.qpos[7:]) - 2.0 * d.qvel[6:], -lim, lim)
            elif pd == "host-stale":   # the joint state one host tick old
                tau = np.clip(40.0 * (target - stale_q) - 2.0 * stale_dq, -lim, lim)
                stale_q, stale_dq = d.qpos[7:].copy(), d.qvel[6:].copy()
            if pd != "motor":
                d.ctrl[:] = tau
            tick += 1
        if pd == "motor":              # the drives' own PD on every physics step
            d.ctrl[:] = np.clip(40.0 * (target - d.qpos[7:]) - 2.0 * d.qvel[6:], -lim, lim)
        mujoco.mj_step(m, d)
        if d.qpos[2] < 0.15 or O.projected_gravity(d.qpos[3:7])[2] > -0.5:
            fell = True
            break
    r = {k: np.array(v) for k, v in rec.items()}
    r["fell"] = fell
    return r


def summary(r, vx, wz, settle=3.0):
    w = r["t"] > settle
    est_err = r["est"][w] - np.stack([r["vx"], r["vy"], np.zeros_like(r["vx"])], 1)[w]
    c = r["contact"][w].astype(float)
    return {"fell": bool(r["fell"]), "seconds": float(r["t"][-1]) if len(r["t"]) else 0.0,
            "command": [vx, 0.0, wz], "mean_vx": float(r["vx"][w].mean()), "mean_wz": float(r["wz"][w].mean()),
            "est_vel_rms_xy": [float(v) for v in np.sqrt(np.mean(est_err[:, :2] ** 2, 0))],
            "contact_fraction_FR_FL_RR_RL": [float(v) for v in c.mean(0)],
            "mean_base_z": float(r["z"][w].mean())}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("onnx", type=Path)
    ap.add_argument("--secs", type=float, default=20.0)
    ap.add_argument("--vx", type=float, default=0.5)
    ap.add_argument("--wz", type=float, default=0.0)
    ap.add_argument("--pd", choices=["host", "host-stale", "motor"], default="host",
                    help="host PD every 2 ms on the fresh joint state, on a state one tick old, or "
                         "the drives' PD every physics step")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    res = {}
    for name, (vx, wz) in {"forward": (args.vx, 0.0), "yaw": (0.0, 0.5), "forward_yaw": (args.vx, 0.5)}.items():
        r = run(args.onnx, args.secs, vx, wz, pd=args.pd)
        res[name] = summary(r, vx, wz)
        print(name, json.dumps(res[name]), flush=True)
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "sim2sim.json").write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
