"""One docking run's figure, from its recording and its summary: the UAV's height above the
plate, its horizontal distance from the plate's centre, the Safety Period's two terms, and D.

    himha sim --uav nftsmc-bf --seed 2 --config SIM_WITH_RECORD.toml --summary-json run.json
    python3 tools/uav_plot.py RECORDING_DIR --summary run.json --out docs/img/uav_landing.png

Heights and distances are the plant's ground truth (`/himha/uav_truth`: the UAV's centre of mass
and the plate's top centre). The platform term is the UAV's condition on the robot, computed as
the client does from what himha publishes (`(1/T_s)∫(|ω| + |roll| + |pitch|)` over T_s, the
recorded `/himha/imu` rates and `/himha/state` attitude); the tracking term is
`sqrt((1/T_s)∫|e|²)` with e the UAV's distance from its tracking set point (δ_T above the plate)
by ground truth, so it reads close to, not exactly, what the client saw through its sensors.
Phases (take-off, tracking, landing, touchdown) come from the summary's `uav` section.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

DELTA_T_M = 0.8      # the tracking height above the plate (uav::pilot)
SP_WINDOW_S = 1.0    # T_s
EPS_P_M = 0.08
EPS_T = 0.35


def read(directory: Path) -> dict:
    """The recording's series, t in s of the UTC log time."""
    uav, imu, state = [], [], []
    files = sorted(directory.rglob("*.mcap")) if directory.is_dir() else [directory]
    if not files:
        sys.exit(f"{directory}: no .mcap files")
    for f in files:
        with open(f, "rb") as fh:
            reader = make_reader(fh, decoder_factories=[DecoderFactory()])
            for _s, ch, msg in reader.iter_messages(
                    topics=["/himha/uav_truth", "/himha/state"]):
                d = json.loads(msg.data)
                t = msg.log_time * 1e-9
                if ch.topic == "/himha/uav_truth":
                    uav.append((t, *d["pos_m"], *d["plate_pos_m"]))
                else:
                    state.append((t, d["docking"], *d["rpy_rad"][:2]))
        with open(f, "rb") as fh:
            reader = make_reader(fh, decoder_factories=[DecoderFactory()])
            for _s, _c, msg, m in reader.iter_decoded_messages(topics=["/himha/imu"]):
                w = m.angular_velocity
                imu.append((msg.log_time * 1e-9, math.sqrt(w.x * w.x + w.y * w.y + w.z * w.z)))
    if not uav:
        sys.exit(f"{directory}: no /himha/uav_truth (record a `himha sim --uav` run)")
    return {k: np.array(sorted(v)) for k, v in (("uav", uav), ("imu", imu), ("state", state))}


def windowed_mean(t: np.ndarray, x: np.ndarray, window_s: float) -> np.ndarray:
    """The mean of x over the last window_s at each sample (time-weighted, trapezoids)."""
    area = np.concatenate([[0.0], np.cumsum(0.5 * (x[1:] + x[:-1]) * np.diff(t))])
    start = np.interp(t - window_s, t, area)
    span = np.minimum(t - t[0], window_s)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(span > 0, (area - start) / span, np.nan)


def series(rec: dict) -> dict:
    u = rec["uav"]
    t = u[:, 0]
    rel = u[:, 1:4] - u[:, 4:7]
    out = {"t": t, "height_m": rel[:, 2], "horizontal_m": np.hypot(rel[:, 0], rel[:, 1])}
    e2 = rel[:, 0] ** 2 + rel[:, 1] ** 2 + (rel[:, 2] - DELTA_T_M) ** 2
    out["tracking_term_m"] = np.sqrt(windowed_mean(t, e2, SP_WINDOW_S))
    s, i = rec["state"], rec["imu"]
    if len(s) and len(i):
        w = np.interp(s[:, 0], i[:, 0], i[:, 1])
        out["t_state"] = s[:, 0]
        out["platform_term"] = windowed_mean(s[:, 0], w + np.abs(s[:, 2]) + np.abs(s[:, 3]),
                                             SP_WINDOW_S)
        out["docking"] = s[:, 1]
    # Take-off: the UAV's first 2 cm above where it stood.
    z = u[:, 3]
    up = np.nonzero(z > z[0] + 0.02)[0]
    out["takeoff_t"] = t[up[0]] if len(up) else t[0]
    return out


def plot(sr: dict, uav: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    # The client's take-off clock (the phases are timed from it), else the lift-off seen.
    t0 = uav["takeoff_utc_ns"] * 1e-9 if uav.get("takeoff_utc_ns") else sr["takeoff_t"]
    phases = dict(uav.get("phase_start_s") or {})
    if uav.get("touchdown_s") is not None:
        phases["touchdown"] = uav["touchdown_s"]
    fig, ax = plt.subplots(4, 1, figsize=(8, 8), sharex=True)
    tt = sr["t"] - t0
    ax[0].plot(tt, sr["height_m"], color="tab:blue")
    ax[0].axhline(DELTA_T_M, color="grey", ls=":", lw=1)
    ax[0].set_ylabel("UAV above plate (m)")
    ax[1].plot(tt, sr["horizontal_m"], color="tab:blue")
    ax[1].set_ylabel("horizontal error (m)")
    ax[1].set_ylim(0, min(3.0, float(np.nanmax(sr["horizontal_m"])) * 1.05 + 0.05))
    # The term is about tracking at δ_T: from the descent on the set point moves down.
    track = np.where(tt < phases.get("landing", np.inf), sr["tracking_term_m"], np.nan)
    ax[2].plot(tt, track, label="tracking term (m, truth)", color="tab:blue")
    ax[2].axhline(EPS_P_M, color="tab:blue", ls="--", lw=1, label=f"ε_p {EPS_P_M} m")
    if "platform_term" in sr:
        ax[2].plot(sr["t_state"] - t0, sr["platform_term"], label="platform term", color="tab:red")
        ax[2].axhline(EPS_T, color="tab:red", ls="--", lw=1, label=f"ε_t {EPS_T}")
    ax[2].set_ylim(0, 1.0)
    ax[2].set_ylabel(f"Safety Period\n(T_s {SP_WINDOW_S:.0f} s)")
    ax[2].legend(fontsize=7, loc="upper right")
    if "docking" in sr:
        ax[3].step(sr["t_state"] - t0, sr["docking"], where="post", color="k")
    ax[3].set_ylabel("D")
    ax[3].set_ylim(-0.1, 1.1)
    ax[3].set_xlabel("s after take-off")
    shown = {k: v for k, v in phases.items() if k not in ("acquisition", "landed")}
    aborts = [(a["t_s"], a["reason"]) for a in uav.get("aborts") or []]
    for a in ax:
        for ts in shown.values():
            a.axvline(ts, color="green", lw=0.8, alpha=0.6)
        for ts, _ in aborts:
            a.axvline(ts, color="tab:red", lw=0.8, ls="--", alpha=0.6)
    top = ax[0].get_ylim()[1]
    for name, ts in shown.items():
        ax[0].text(ts, top * 0.95, f" {name}", fontsize=7, va="top", color="green")
    for ts, why in aborts:
        ax[0].text(ts, top * 0.80, f" abort: {why}", fontsize=7, va="top", color="tab:red")
    lo = -2.0
    hi = (phases.get("touchdown") or tt[-1]) + 4.0
    ax[0].set_xlim(lo, min(hi, tt[-1]))
    fig.suptitle(f"himha sim --uav {uav.get('controller')} --seed {uav.get('seed')}: "
                 f"{uav.get('outcome')}", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("recording", type=Path, help="an MCAP file or a directory of them")
    ap.add_argument("--summary", type=Path, required=True, help="the run's --summary-json")
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args(argv)
    uav = json.loads(a.summary.read_text()).get("uav")
    if not uav:
        sys.exit(f"{a.summary}: no uav section (a `himha sim --uav` run's summary)")
    sr = series(read(a.recording))
    plot(sr, uav, a.out)
    print(a.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
