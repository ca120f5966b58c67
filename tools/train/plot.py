"""Learning curves of a run: python3 -m tools.train.plot tools/train/runs/main [--out curves.png]"""

from __future__ import annotations

import argparse
import gzip
import json
import sys
from pathlib import Path

import numpy as np

PANELS = [
    ("mean_step_reward", "mean reward per step"),
    ("ep/tracking_lin_vel", "lin-vel tracking (per s, max 1.0)"),
    ("ep/tracking_ang_vel", "yaw tracking (per s, max 0.5)"),
    ("ep/ep_len_s", "episode length (s)"),
    ("est_vel_loss", "estimator velocity MSE (x2 units)"),
    ("ep/r_ha", "r_HA (per s)"),
    ("cmd_progress", "command curriculum (0..1)"),
    ("std", "action std"),
]
# mean terrain level per type: D = 0 levels, docking levels
LEVEL_PANELS = [("lvl/", "terrain level per type, D = 0 (mean)"),
                ("lvl_dock/", "terrain level per type, docking (mean)"),
                ("lvl_max/", "highest terrain level per type, D = 0")]
RATES = ["ep/level_up_d0", "ep/level_down_d0", "ep/level_up_d1", "ep/level_down_d1"]


def level_series(rows, prefix="lvl/") -> dict:
    """{terrain type: per-row values} for the rows' level statistics (NaN where a row has none)."""
    kinds = dict.fromkeys(k[len(prefix):] for r in rows for k in r if k.startswith(prefix))
    return {k: np.array([r.get(prefix + k, np.nan) for r in rows], dtype=float) for k in kinds}


def _smooth(ax, x, y, **kw):
    k = 15
    if len(y) > 20 and np.isfinite(y).any():
        y = np.convolve(np.nan_to_num(y, nan=np.nanmean(y)), np.ones(k) / k, mode="valid")
        x = x[k - 1:]
    ax.plot(x, y, lw=1.2, **kw)


def log_files(run: Path) -> list[Path]:
    """A run's log in order: its finished stages compressed as log_<from>-<to>.jsonl.gz (by
    their first iteration), then log.jsonl, which the trainer appends to."""
    def first_iter(p: Path) -> int:
        head = p.name[len("log_"):].split("-", 1)[0]
        return int(head) if head.isdigit() else -1
    done = sorted(run.glob("log_*.jsonl.gz"), key=first_iter)
    return done + [p for p in [run / "log.jsonl"] if p.exists()]


def load(run: Path):
    rows = []
    for f in log_files(run):
        text = gzip.decompress(f.read_bytes()).decode() if f.suffix == ".gz" else f.read_text()
        for line in text.splitlines():
            r = json.loads(line)
            if "steps" in r:
                rows.append(r)
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("run", type=Path)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    rows = load(args.run)
    steps = np.array([r["steps"] for r in rows]) / 1e6
    wall = np.array([r["wall_s"] for r in rows]) / 60
    fig, axes = plt.subplots(3, 4, figsize=(16, 8))
    axes = axes.ravel()
    for ax, (key, title) in zip(axes, PANELS):
        y = np.array([r.get(key, np.nan) for r in rows], dtype=float)
        ax.plot(steps, y, lw=0.6, color="0.6")
        if len(y) > 20:
            k = 15
            ys = np.convolve(np.nan_to_num(y, nan=np.nanmean(y)), np.ones(k) / k, mode="valid")
            ax.plot(steps[k - 1:], ys, lw=1.4)
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("M env steps", fontsize=8)
        ax.tick_params(labelsize=7)
    legacy = np.array([r.get("ep/terrain_level", np.nan) for r in rows], dtype=float)
    for ax, (prefix, title) in zip(axes[len(PANELS):], LEVEL_PANELS):
        series = level_series(rows, prefix)
        for kind, y in series.items():
            _smooth(ax, steps, y, label=kind)
        if not series and prefix == "lvl/":   # logs from before the per-type statistics
            _smooth(ax, steps, legacy, label="all envs")
        if ax.lines:
            ax.legend(fontsize=6)
        ax.set_title(title, fontsize=9)
    ax = axes[len(PANELS) + len(LEVEL_PANELS)]
    for key in RATES:
        _smooth(ax, steps, np.array([r.get(key, np.nan) for r in rows], dtype=float), label=key[3:])
    if ax.lines:
        ax.legend(fontsize=6)
    ax.set_title("share of counted episodes moving up / down", fontsize=9)
    for ax in axes[len(PANELS):]:
        ax.set_xlabel("M env steps", fontsize=8)
        ax.tick_params(labelsize=7)
    fig.suptitle(f"{args.run.name}: {rows[-1]['iter']} iterations, {steps[-1]:.1f} M steps, "
                 f"{wall[-1]:.0f} min", fontsize=10)
    fig.tight_layout()
    out = args.out or args.run / "curves.png"
    fig.savefig(out, dpi=100)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
