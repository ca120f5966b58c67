"""A policy through the whole deployment chain: `himha sim --plant mujoco`, driven like a user would.

    python3 tools/sim_eval.py --policy policies/himha_aliengo.onnx --out DIR
                              [--himha target/release/himha] [--only flat_forward,flat_yaw,slope_dock]

Each scenario is one `himha sim` process (service + MuJoCo plant behind the robot's UDP protocol,
with its recorder on), driven through the CLI (`stand`, `walk`, `dock on/off`), then read back
from its MCAP recording: the plant's ground truth (/himha/truth), the service's state
(/himha/state) and the policy's velocity estimate (/himha/policy). Writes DIR/sim_eval.json and
keeps each run's recording and summary under DIR/<scenario>/.

- flat_forward: 20 s at vx = 0.5 m/s on flat ground; mean forward speed (world x), falls; then,
  with the command lapsed to zero, how fast the robot still moves (the run's last 9.5 s of
  Locomotion).
- flat_yaw: 10 s at wz = 0.5 rad/s; mean yaw rate.
- slope_dock: walking up a 15 degree slope (`--slope DEG`) at 0.3 m/s; D = 1 for 4 s; trunk pitch with D = 0
  against the slope, |g_x| and |g_y| from 1 s after D = 1 to its end. After the 12 s walk the
  robot stands there with a zero command until the run ends (40 s).
- stairs: `--stairs-runs` runs (default 10) on `stairs:<--step-cm>` (default 12): 10 steps up,
  10 down, 1 m ahead; each walks at 0.5 m/s for 24 s holding its start heading (below) and
  crosses if the trunk gets past the last tread (x > 9 m) without a fall or a trip.
- stairs_dock: the same walk with a docking request (`dock on`) 4 s into it, for 5 s: where the
  robot was, and mean |g_x|, |g_y| from 1 s after the request to its end.
On the stairs the walk holds its heading the way an operator would with a stick: `himha walk`
in short overlapping commands, the yaw rate proportional to the heading error the robot's own
IMU reports in `himha status` (a 4 m wide lane leaves no room for a blind gait's drift).
The first `--settle` seconds (default 2) of each walk are left out of the means (the gait
starts from a still stand). The slope and stairs scenarios report how far the trunk went
sideways and when it left the 4 m lane (`max_abs_y_m`, `left_lane_s`): a plant fall after that
is a walk off the side, not a fall on the terrain.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
from mcap.reader import make_reader

REPO = Path(__file__).resolve().parents[1]
MODE_LOCOMOTION = 2  # LocoState.mode (src/control/controller.rs Mode::Locomotion)


def gravity_xy(quat_wxyz):
    """Projected gravity (g_x, g_y) from a (w, x, y, z) quaternion, as the policy sees it."""
    w, x, y, z = quat_wxyz
    return 2.0 * (w * y - x * z), -2.0 * (w * x + y * z)


def clear_recordings(out: Path):
    """A run into the same DIR replaces the last one's recording: read_recording reads every
    MCAP file under DIR, and two runs' clocks would be read as one run."""
    for f in sorted((out / "recordings").glob("**/*.mcap")):
        f.unlink()


class Sim:
    """One `himha sim` process on a scene with the recorder on, and the CLI to drive it."""

    def __init__(self, himha: Path, policy: Path, scene: str, duration_s: float, out: Path):
        self.himha, self.out = himha, out
        out.mkdir(parents=True, exist_ok=True)
        clear_recordings(out)
        self.instance = f"eval{os.getpid()}{abs(hash(scene)) % 10000}"
        text = (REPO / "config" / "sim.toml").read_text()
        text = text.replace('"../policies/himha_aliengo.onnx"', json.dumps(str(policy.resolve())))
        text = text.replace('"../assets/aliengo/aliengo.xml"',
                            json.dumps(str(REPO / "assets" / "aliengo" / "aliengo.xml")))
        text = text.replace('"../recordings"', json.dumps(str(out / "recordings")))
        text = text.replace("enabled = false                   # `himha record",
                            "enabled = true                    # `himha record")
        assert "enabled = true " in text, "config/stub.toml's [record] line changed"
        (out / "sim.toml").write_text(text)
        self.summary = out / "summary.json"
        self.log = open(out / "sim.log", "w")
        self.proc = subprocess.Popen(
            [str(himha), "sim", "--config", str(out / "sim.toml"), "--plant", "mujoco",
             "--scene", scene, "--script", "none", "--duration", str(duration_s),
             "--summary-json", str(self.summary), "--instance", self.instance, "--no-link"],
            stdout=self.log, stderr=subprocess.STDOUT)
        self.t0 = time.monotonic()
        self.wait_for(lambda s: s.get("robot_ok") is True, 30.0, "the plant to answer")

    def cli(self, *args, background=False):
        cmd = [str(self.himha), *args, "--instance", self.instance]
        if background:
            return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        return subprocess.run(cmd, capture_output=True, text=True, timeout=120)

    def status(self):
        r = self.cli("status", "--json")
        if r.returncode != 0:
            return {}
        try:
            return json.loads(r.stdout)
        except json.JSONDecodeError:
            return {}

    def wait_for(self, pred, timeout_s, what):
        t = time.monotonic()
        while time.monotonic() - t < timeout_s:
            if self.proc.poll() is not None:
                raise RuntimeError(f"himha sim ended while waiting for {what}; see {self.log.name}")
            if pred(self.status()):
                return
            time.sleep(0.1)
        raise RuntimeError(f"timed out waiting for {what}")

    def stand(self):
        r = self.cli("stand")
        assert r.returncode == 0, r.stdout
        self.wait_for(lambda s: s.get("ramp_done") is True, 15.0, "the stand-up")
        time.sleep(0.5)

    def finish(self):
        self.proc.wait(timeout=120)
        self.log.close()
        return json.loads(self.summary.read_text())


def read_recording(directory: Path):
    """The truth samples and the (time, mode, D) of every state in the run's MCAP files."""
    truth, states, estimates = [], [], []
    for f in sorted(directory.rglob("*.mcap")):
        with open(f, "rb") as fh:
            for _, channel, msg in make_reader(fh).iter_messages(
                    topics=["/himha/truth", "/himha/state", "/himha/policy"]):
                v = json.loads(msg.data)
                t = msg.log_time * 1e-9
                if channel.topic == "/himha/truth":
                    truth.append((t, v))
                elif channel.topic == "/himha/state":
                    states.append((t, v["mode"], v["docking"]))
                else:
                    estimates.append((t, v))
    truth.sort(key=lambda x: x[0])
    states.sort(key=lambda x: x[0])
    return truth, states, estimates


def window(truth, t_from, t_to):
    return [v for t, v in truth if t_from <= t <= t_to]


def falls(summary):
    """Falls the plant saw, the supervisor's trips, and the estimate's error over the run."""
    return {"plant_falls": summary["ground_truth"]["falls"], "trips": summary["trips"],
            "final_mode": summary["final_mode"],
            "estimate_rms_xy_mps": summary["velocity_estimate_error"]["rms_xy_mps"],
            "estimate_rms_mps": summary["velocity_estimate_error"]["rms_mps"]}


def flat_walk(args, out, duration_s, *walk):
    """Stands up on flat ground, runs one foreground `himha walk`, and returns the ground truth
    of the walk (less its first `--settle` seconds), the walk's exit code, its length and the
    run's summary."""
    s = Sim(args.himha, args.policy, "flat", duration_s, out)
    s.stand()
    t_walk = time.time()
    code = s.cli("walk", *walk).returncode
    t_end = time.time()
    summary = s.finish()
    truth, _, _ = read_recording(out / "recordings")
    w = window(truth, t_walk + args.settle, t_end)
    assert w, "no ground truth recorded while walking"
    return w, code, t_end - t_walk, summary


def zero_command_drift(directory: Path, secs: float = 9.5):
    """Speed (m/s) and yaw rate (rad/s) over the last `secs` in Locomotion, after the walk's
    command has lapsed to zero: how far a robot told nothing keeps moving."""
    truth, states, _ = read_recording(directory)
    t_end = max(t for t, mode, _ in states if mode == MODE_LOCOMOTION)
    w = window(truth, t_end - secs - 0.5, t_end - 0.5)
    dt = w[-1]["sim_time_s"] - w[0]["sim_time_s"]
    p0, p1 = np.array(w[0]["pos_m"][:2]), np.array(w[-1]["pos_m"][:2])
    yaw = np.unwrap([v["rpy_rad"][2] for v in w])
    return float(np.linalg.norm(p1 - p0) / dt), float((yaw[-1] - yaw[0]) / dt)


def flat_forward(args, out):
    w, code, walk_s, summary = flat_walk(args, out, 40.0, "--vx", "0.5", "--for", "20")
    vx = (w[-1]["pos_m"][0] - w[0]["pos_m"][0]) / (w[-1]["sim_time_s"] - w[0]["sim_time_s"])
    drift, drift_yaw = zero_command_drift(out / "recordings")
    return {"command_mps": 0.5, "walk_s": round(walk_s, 2), "walk_exit": code,
            "mean_forward_speed_mps": vx,
            "zero_command_drift_mps": drift, "zero_command_yaw_radps": drift_yaw,
            "mean_vel_body_x_mps": float(np.mean([v["vel_body_mps"][0] for v in w])),
            "mean_height_m": float(np.mean([v["height_m"] for v in w])),
            "max_tilt_deg": math.degrees(max(v["tilt_rad"] for v in w)), **falls(summary)}


def flat_yaw(args, out):
    w, code, _, summary = flat_walk(args, out, 30.0, "--wz", "0.5", "--for", "10")
    yaw = np.unwrap([v["rpy_rad"][2] for v in w])
    rate = (yaw[-1] - yaw[0]) / (w[-1]["sim_time_s"] - w[0]["sim_time_s"])
    return {"command_radps": 0.5, "walk_exit": code, "mean_yaw_rate_radps": float(rate),
            "max_tilt_deg": math.degrees(max(v["tilt_rad"] for v in w)), **falls(summary)}


def slope_dock(args, out):
    slope_deg = args.slope
    s = Sim(args.himha, args.policy, f"slope:{slope_deg:g}", 40.0, out)
    s.stand()
    t_walk = time.time()
    walk = s.cli("walk", "--vx", "0.3", "--for", "12", background=True)
    time.sleep(4.0)
    t_dock = time.time()
    s.cli("dock", "on", "--lease", "10")
    time.sleep(4.0)
    t_undock = time.time()
    s.cli("dock", "off")
    walk.wait(timeout=60)
    t_end = time.time()
    summary = s.finish()
    truth, states, _ = read_recording(out / "recordings")
    before = window(truth, t_walk + args.settle, t_dock)
    docked = window(truth, t_dock + 1.0, t_undock)
    assert before and docked, "no ground truth recorded on the slope"
    g = np.array([gravity_xy(v["quat_wxyz"]) for v in docked])
    d_on = [t for t, _, d in states if d == 1]
    return {"slope_deg": slope_deg, "walk_exit": walk.returncode,
            "pitch_d0_deg_mean": math.degrees(float(np.mean([v["rpy_rad"][1] for v in before]))),
            "docking_seen_s": round(d_on[-1] - d_on[0], 2) if d_on else 0.0,
            "gx_abs_max_d1": float(np.abs(g[:, 0]).max()), "gy_abs_max_d1": float(np.abs(g[:, 1]).max()),
            "gx_abs_mean_d1": float(np.abs(g[:, 0]).mean()), "gy_abs_mean_d1": float(np.abs(g[:, 1]).mean()),
            "speed_d1_mps": float(np.mean([v["vel_body_mps"][0] for v in docked])),
            # after the walk the robot stands on the slope with a zero command until the end
            "walk_end_s": round(t_end - t_walk, 2), **lane_exit(truth, t_walk, scene_extent(summary)),
            **standing_drift(truth, t_end),
            **falls(summary)}


def docking_limits(config: Path = REPO / "config" / "aliengo.toml"):
    """(vx m/s, wz rad/s): the deployment's speed limits while docking, from its [command] table."""
    with open(config, "rb") as f:
        command = tomllib.load(f)["command"]
    return float(command["docking_max_vx_mps"]), float(command["docking_max_wz_radps"])


HEADING_GAIN = 1.0          # yaw rate per radian of heading error
DOCKING_VX_MAX, DOCKING_WZ_MAX = docking_limits()
# the heading hold's own cap at D = 0 (a gentle stick), and the deployment's limit at D = 1
HEADING_WZ_MAX = (0.5, DOCKING_WZ_MAX)
WALKING_MODES = ("Locomotion", "Docking")   # `himha status --json` mode names


def heading_wz(yaw0, yaw, docking):
    """The yaw-rate command that turns the robot back to heading yaw0 (rad), within the limit."""
    err = math.atan2(math.sin(yaw0 - yaw), math.cos(yaw0 - yaw))
    lim = HEADING_WZ_MAX[1 if docking else 0]
    return max(-lim, min(lim, HEADING_GAIN * err))


def walk_holding_heading(sim, vx, secs, events=()):
    """Walks at vx for secs holding the heading the robot had at the start. Each command lasts
    0.6 s and the next one is sent after 0.3 s, so the walk never lapses between them.
    events: (seconds into the walk, callable) run once each. Returns why it ended: "done", or
    "stopped" when the service left Locomotion and Docking (a trip, damping), and the seconds
    walked."""
    st = {}
    sim.wait_for(lambda s: bool(st.update(s) or st), 5.0, "the robot's heading")
    yaw0 = st["rpy_rad"][2]
    pending = sorted(events, key=lambda e: e[0])
    t0 = time.monotonic()
    procs = []
    ended = "done"
    while time.monotonic() - t0 < secs:
        while pending and time.monotonic() - t0 >= pending[0][0]:
            pending.pop(0)[1]()
        st = sim.status()
        if not st:
            time.sleep(0.05)
            continue
        if procs and st.get("mode") not in WALKING_MODES:   # the first walk starts Locomotion
            ended = "stopped"
            break
        docking = bool(st.get("docking"))
        wz = heading_wz(yaw0, st["rpy_rad"][2], docking)
        v = min(vx, DOCKING_VX_MAX) if docking else vx
        procs.append(sim.cli("walk", "--vx", f"{v:.3f}", "--wz", f"{wz:.3f}", "--for", "0.6", background=True))
        time.sleep(0.3)
    walked_s = time.monotonic() - t0
    for p in procs:
        try:
            p.wait(timeout=5)
        except subprocess.TimeoutExpired:
            p.kill()
    return ended, walked_s


def scene_extent(summary):
    """Where the run's terrain lies (`himha sim`'s summary: lane half-width, first and last x)."""
    extent = summary["plant"].get("scene_extent")
    if extent is None:
        raise ValueError(f"the run's summary has no scene extent (scene {summary['plant'].get('scene')!r})")
    return extent


def lane_exit(truth, t0, extent):
    """How far the trunk went sideways (max |y|, m) and when (s after t0) it first left the
    scene's lane, if it did: a robot that drifts on a zero command walks off the slope's or the
    stairs' side, and the plant counts that as a fall."""
    ys = [(t - t0, abs(v["pos_m"][1])) for t, v in truth]
    out = next((t for t, y in ys if y > extent["lane_half_width_m"]), None)
    return {"max_abs_y_m": max((y for _, y in ys), default=0.0),
            "left_lane_s": None if out is None else round(out, 2)}


def standing_drift(truth, t_stop):
    """How far the trunk went (horizontal, m) after a walk's command lapsed at t_stop (s): a
    platform the UAV can land on stays where it stopped."""
    xy = [v["pos_m"][:2] for t, v in truth if t >= t_stop]
    if not xy:
        return {"moved_standing_m": 0.0}
    return {"moved_standing_m": float(max(math.dist(xy[0], p) for p in xy))}


def stairs_outcome(truth, summary):
    """Whether a stairs run crossed the flight: the trunk past the last tread, no fall, no trip."""
    x = [v["pos_m"][0] for v in truth]
    furthest = max(x) - x[0] if x else 0.0
    fell = summary["ground_truth"]["falls"] > 0
    crossed = bool(x) and max(x) > scene_extent(summary)["to_x_m"] and not fell and not summary["trips"]
    return {"crossed": crossed, "furthest_m": furthest, "fell": fell}


def stairs_run(args, out, dock):
    s = Sim(args.himha, args.policy, f"stairs:{args.step_cm:g}", 40.0, out)
    s.stand()
    marks = {}

    def dock_on():
        marks["on"] = time.time()
        s.cli("dock", "on", "--lease", "10")

    def dock_off():
        marks["off"] = time.time()
        s.cli("dock", "off")

    on_s, off_s = 4.0, 9.0
    events = [(on_s, dock_on), (off_s, dock_off)] if dock else []
    t_walk = time.time()
    ended, walked_s = walk_holding_heading(s, 0.5, 24.0, events)
    summary = s.finish()
    truth, _, _ = read_recording(out / "recordings")
    walked = window(truth, t_walk, time.time())
    res = {"walk": ended, "walked_s": round(walked_s, 2), **stairs_outcome(walked, summary),
           **lane_exit(truth, t_walk, scene_extent(summary)), **falls(summary)}
    # the levelling counts only if the robot was still walking when the request ended
    if dock and "off" in marks:
        at = window(truth, marks["on"] - 0.05, marks["on"] + 0.05)
        docked = window(truth, marks["on"] + 1.0, marks["off"])
        res["request_x_m"] = at[0]["pos_m"][0] if at else None
        extent = scene_extent(summary)
        res["request_on_steps"] = bool(at) and extent["from_x_m"] < at[0]["pos_m"][0] < extent["to_x_m"]
        if docked:
            g = np.array([gravity_xy(v["quat_wxyz"]) for v in docked])
            res["gx_abs_mean_d1"] = float(np.abs(g[:, 0]).mean())
            res["gy_abs_mean_d1"] = float(np.abs(g[:, 1]).mean())
            res["speed_d1_mps"] = float(np.mean([v["vel_body_mps"][0] for v in docked]))
    return res


def stairs_runs(args, out, dock):
    runs = []
    for i in range(args.stairs_runs):
        r = stairs_run(args, out / f"run{i}", dock)
        print(f"  run {i}: {json.dumps(r)}", flush=True)
        runs.append(r)
    res = {"step_cm": args.step_cm, "runs": len(runs), "crossed": sum(r["crossed"] for r in runs),
           "falls": sum(r["fell"] for r in runs), "per_run": runs}
    if dock:
        on = [r for r in runs if r.get("request_on_steps") and "gx_abs_mean_d1" in r]
        res["requests_on_steps"] = len(on)
        if on:
            res["gx_abs_mean_d1"] = float(np.mean([r["gx_abs_mean_d1"] for r in on]))
            res["gy_abs_mean_d1"] = float(np.mean([r["gy_abs_mean_d1"] for r in on]))
    return res


SCENARIOS = {"flat_forward": flat_forward, "flat_yaw": flat_yaw, "slope_dock": slope_dock,
             "stairs": lambda args, out: stairs_runs(args, out, dock=False),
             "stairs_dock": lambda args, out: stairs_runs(args, out, dock=True)}
DEFAULT_SCENARIOS = ("flat_forward", "flat_yaw", "slope_dock")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--himha", type=Path, default=REPO / "target" / "release" / "himha")
    ap.add_argument("--only", default=",".join(DEFAULT_SCENARIOS), help=f"of {', '.join(SCENARIOS)}")
    ap.add_argument("--settle", type=float, default=2.0)
    ap.add_argument("--slope", type=float, default=15.0, help="slope_dock's incline, degrees")
    ap.add_argument("--step-cm", type=float, default=12.0, help="the stairs scenarios' step height, cm")
    ap.add_argument("--stairs-runs", type=int, default=10, help="runs of each stairs scenario")
    args = ap.parse_args(argv)
    if not args.himha.exists():
        sys.exit(f"{args.himha} does not exist: build it with `cargo build --release`")
    results = {}
    for name in args.only.split(","):
        print(f"== {name}", flush=True)
        results[name] = SCENARIOS[name](args, args.out / name)
        print(json.dumps(results[name], indent=1), flush=True)
    (args.out / "sim_eval.json").write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
