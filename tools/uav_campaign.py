"""The docking campaign: seeded `himha sim --uav` trials over scenes x controllers x quadruped,
one JSON per trial, a table and a bar figure (the paper's simulation experiment, ours).

    python3 tools/uav_campaign.py --out docs/campaign [--himha target/release/himha]
        [--scenes flat,slope:10,stairs:12] [--controllers pid,nftsmc-bf]
        [--quadruped him-ha,d0] [--trials 20] [--ablation-scene flat] [--duration 35]
    python3 tools/uav_campaign.py --out docs/campaign --report-only

A cell is (scene, controller, quadruped). `him-ha`: the robot honours D (it levels while
docking); `d0`: it docks (slows, holds the lease) but its policy sees D = 0
(`himha sim --hold-d0`), as a policy without the docking signal walks. The ablation runs
NFTSMC-BF on HIM-HA without himha's velocity feed (`--no-velocity-feed`) on one scene.
Trial k of a cell uses seed k (the UAV's start offset and its sensor noise), so every cell sees
the same starts.

Resumable: a trial whose JSON exists is not run again; a trial that did not produce a summary
is recorded with outcome "error" and its log kept, and rerun on the next call. Writes
OUT/<cell>/seed<k>.json (the run's `--summary-json`), OUT/<cell>/seed<k>.log, OUT/campaign.json,
OUT/table.md and OUT/campaign.png.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
OUTCOMES = ["landed", "missed", "crashed", "aborted", "timeout", "error"]


def cell_name(scene: str, controller: str, quadruped: str, velocity_feed: bool = True) -> str:
    name = f"{scene.replace(':', '')}_{controller}_{quadruped}"
    return name if velocity_feed else name + "_novel"


def plan(scenes, controllers, quadrupeds, trials, ablation_scene):
    """[(cell, args for himha sim, description)] in the order they run: every cell's trial 1,
    then every cell's trial 2, ... so a campaign cut short still covers every cell."""
    cells = []
    for scene in scenes:
        for controller in controllers:
            for q in quadrupeds:
                cells.append((scene, controller, q, True))
    if ablation_scene:
        cells.append((ablation_scene, "nftsmc-bf", "him-ha", False))
    out = []
    for seed in range(1, trials + 1):
        for scene, controller, q, feed in cells:
            args = ["--uav", controller, "--seed", str(seed), "--scene", scene]
            if q == "d0":
                args.append("--hold-d0")
            if not feed:
                args.append("--no-velocity-feed")
            out.append((cell_name(scene, controller, q, feed), seed,
                        {"scene": scene, "controller": controller, "quadruped": q,
                         "velocity_feed": feed}, args))
    return out


def campaign_config(base: Path, out: Path) -> Path:
    """`base` (config/sim.toml) with its paths made absolute and the robot's UDP ports picked
    free, so a campaign runs beside another `himha sim`; the link's port is picked free by
    `himha sim --uav` itself."""
    text = base.read_text()
    for key in ("address", "bind"):
        lines = [ln for ln in text.splitlines() if ln.startswith(f"{key} = ")]
        if len(lines) != 1:
            raise ValueError(f"{base}: expected one [robot] {key} line")
        text = text.replace(lines[0], f'{key} = "127.0.0.1:0"')
    for rel in ("../policies/", "../assets/"):
        text = text.replace(f'"{rel}', '"' + str((base.parent / rel).resolve()) + "/")
    path = out / "sim.toml"
    path.write_text(text)
    return path


def run_trial(himha: Path, out: Path, cell: str, seed: int, meta: dict, args: list,
              duration_s: float, config: Path) -> dict:
    d = out / cell
    d.mkdir(parents=True, exist_ok=True)
    path, log = d / f"seed{seed}.json", d / f"seed{seed}.log"
    summary = d / f"seed{seed}.summary.json"
    instance = f"camp{os.getpid()}"
    cmd = [str(himha), "sim", "--config", str(config), "--plant", "mujoco",
           "--duration", str(duration_s), "--summary-json", str(summary),
           "--instance", instance, *args]
    t0 = time.monotonic()
    with open(log, "w") as fh:
        try:
            rc = subprocess.run(cmd, stdout=fh, stderr=subprocess.STDOUT,
                                timeout=duration_s + 120).returncode
        except subprocess.TimeoutExpired:
            rc = None
    wall = time.monotonic() - t0
    trial = {"cell": cell, "seed": seed, **meta, "exit": rc, "wall_s": round(wall, 1)}
    if rc is None or not summary.exists():
        trial["outcome"] = "error"
        trial["why"] = f"himha sim {'timed out' if rc is None else f'exit {rc}'}, no summary"
        return trial  # not written: the next call runs it again
    s = json.loads(summary.read_text())
    summary.unlink()
    trial.update(trial_from_summary(s))
    path.write_text(json.dumps(trial, indent=1) + "\n")
    return trial


def trial_from_summary(s: dict) -> dict:
    """What the table needs from one run's summary."""
    u = s.get("uav") or {}
    truth = s.get("ground_truth") or {}
    return {
        "outcome": u.get("outcome", "error"),
        "landed": bool(u.get("landed")),
        "why": u.get("why"),
        "touchdown_s": u.get("touchdown_s"),
        "touchdown_offset_m": u.get("touchdown_offset_m"),
        "touchdown_rel_vel_mps": u.get("touchdown_rel_vel_mps"),
        "plate_tilt_deg": u.get("plate_tilt_deg"),
        "docking_signal": u.get("docking_signal"),
        "velocity_feed_used": u.get("velocity_feed"),
        "aborts": len(u.get("aborts") or []),
        "link": u.get("link"),
        "robot_trips": [t.get("cause") for t in s.get("trips") or []],
        "robot_falls": truth.get("falls"),
        # Wall time the plant paused its world for stalls of the machine (0 on a quiet one).
        "plant_paused_s": (s.get("plant") or {}).get("paused_s"),
    }


def load_trials(out: Path) -> list:
    trials = []
    for p in sorted(out.glob("*/seed*.json")):
        if p.name.endswith(".summary.json"):
            continue
        try:
            trials.append(json.loads(p.read_text()))
        except json.JSONDecodeError:
            print(f"{p}: not JSON, left out", file=sys.stderr)
    return trials


def _mean(xs):
    xs = [x for x in xs if x is not None and math.isfinite(x)]
    return sum(xs) / len(xs) if xs else None


def cells_table(trials: list) -> list:
    """One row per cell: trials, outcomes, success rate, and over the landed trials the mean
    touchdown offset (cm), the mean speed relative to the plate at contact (m/s) and the mean
    time from take-off to touchdown (s); robot trips and falls over all trials."""
    by = {}
    for t in trials:
        by.setdefault(t["cell"], []).append(t)
    rows = []
    for cell, ts in by.items():
        landed = [t for t in ts if t.get("landed")]
        counts = {o: sum(t.get("outcome") == o for t in ts) for o in OUTCOMES}
        off = [math.hypot(*t["touchdown_offset_m"]) * 100 for t in landed
               if t.get("touchdown_offset_m")]
        spd = [math.sqrt(sum(v * v for v in t["touchdown_rel_vel_mps"])) for t in landed
               if t.get("touchdown_rel_vel_mps")]
        rows.append({
            "cell": cell, "scene": ts[0]["scene"], "controller": ts[0]["controller"],
            "quadruped": ts[0]["quadruped"], "velocity_feed": ts[0]["velocity_feed"],
            "trials": len(ts), "landed": len(landed),
            "success": len(landed) / len(ts),
            "outcomes": counts,
            "offset_cm": _mean(off), "rel_speed_mps": _mean(spd),
            "time_to_land_s": _mean([t.get("touchdown_s") for t in landed]),
            "robot_trips": sum(len(t.get("robot_trips") or []) for t in ts),
            "robot_falls": sum(t.get("robot_falls") or 0 for t in ts),
        })
    rows.sort(key=lambda r: (r["scene"], r["controller"], r["quadruped"], not r["velocity_feed"]))
    return rows


def markdown(rows: list) -> str:
    def f(x, nd=2):
        return "–" if x is None else f"{x:.{nd}f}"
    lines = ["| scene | controller | quadruped | velocity feed | trials | success | "
             "landed / missed / crashed / aborted / timeout | offset (cm) | speed at contact (m/s) "
             "| time to land (s) | robot trips, falls |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        o = r["outcomes"]
        lines.append(
            f"| {r['scene']} | {r['controller']} | {'HIM-HA (D honoured)' if r['quadruped'] == 'him-ha' else 'D held at 0'} "
            f"| {'yes' if r['velocity_feed'] else 'no'} | {r['trials']} | {r['success']:.2f} | "
            f"{o['landed']} / {o['missed']} / {o['crashed']} / {o['aborted']} / {o['timeout']} | "
            f"{f(r['offset_cm'], 1)} | {f(r['rel_speed_mps'])} | {f(r['time_to_land_s'], 1)} | "
            f"{r['robot_trips']}, {r['robot_falls']} |")
    return "\n".join(lines) + "\n"


def figure(rows: list, path: Path) -> None:
    """Success rate per cell, grouped by scene, as the paper's bar figure."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    labels = [f"{r['scene']}\n{r['controller']}\n{'HIM-HA' if r['quadruped'] == 'him-ha' else 'D=0'}"
              + ("" if r["velocity_feed"] else "\nno vel. feed") for r in rows]
    colours = ["tab:blue" if r["quadruped"] == "him-ha" else "tab:orange" for r in rows]
    fig, ax = plt.subplots(figsize=(max(6, 1.1 * len(rows)), 4))
    bars = ax.bar(range(len(rows)), [r["success"] for r in rows], color=colours)
    for b, r in zip(bars, rows):
        ax.text(b.get_x() + b.get_width() / 2, b.get_height() + 0.02,
                f"{r['landed']}/{r['trials']}", ha="center", fontsize=8)
    ax.set_xticks(range(len(rows)), labels, fontsize=7)
    ax.set_ylim(0, 1.1)
    ax.set_ylabel("landing success rate")
    ax.set_title("himha sim --uav: landings on the walking Aliengo")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def report(out: Path) -> list:
    rows = cells_table(load_trials(out))
    (out / "campaign.json").write_text(json.dumps(rows, indent=1) + "\n")
    (out / "table.md").write_text(markdown(rows))
    if rows:
        figure(rows, out / "campaign.png")
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--himha", type=Path, default=REPO / "target" / "release" / "himha")
    ap.add_argument("--config", type=Path, default=REPO / "config" / "sim.toml")
    ap.add_argument("--scenes", default="flat,slope:10,stairs:12")
    ap.add_argument("--controllers", default="pid,nftsmc-bf")
    ap.add_argument("--quadruped", default="him-ha,d0")
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--ablation-scene", default="flat", help="'' for none")
    ap.add_argument("--duration", type=float, default=35.0)
    ap.add_argument("--max-runs", type=int, default=0, help="stop after this many new trials")
    ap.add_argument("--report-only", action="store_true")
    a = ap.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    if not a.report_only:
        if not a.himha.exists():
            print(f"{a.himha}: no such file (cargo build --release)", file=sys.stderr)
            return 2
        quads = a.quadruped.split(",")
        bad = [q for q in quads if q not in ("him-ha", "d0")]
        if bad:
            print(f"--quadruped: {bad} (him-ha, d0)", file=sys.stderr)
            return 2
        config = campaign_config(a.config, a.out)
        runs = 0
        for cell, seed, meta, args in plan(a.scenes.split(","), a.controllers.split(","),
                                           quads, a.trials, a.ablation_scene):
            if (a.out / cell / f"seed{seed}.json").exists():
                continue
            if a.max_runs and runs >= a.max_runs:
                break
            t = run_trial(a.himha, a.out, cell, seed, meta, args, a.duration, config)
            runs += 1
            print(f"{cell} seed {seed}: {t['outcome']} ({t.get('why') or ''}) {t['wall_s']} s",
                  flush=True)
    rows = report(a.out)
    print(markdown(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
