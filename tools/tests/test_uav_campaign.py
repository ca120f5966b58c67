"""tools/uav_campaign.py: the trial plan, the table, and one real short trial through `himha sim
--uav` (the debug binary), recorded once and not run again."""

import json
import sys

import pytest

from conftest import REPO_ROOT

sys.path.insert(0, str(REPO_ROOT / "tools"))
import uav_campaign as camp  # noqa: E402


def test_every_cell_gets_its_first_trial_before_any_gets_a_second():
    p = camp.plan(["flat", "slope:10"], ["pid", "nftsmc-bf"], ["him-ha", "d0"], 3, "flat")
    per_seed = 2 * 2 * 2 + 1
    assert len(p) == 3 * per_seed
    assert [seed for _, seed, _, _ in p] == [1] * per_seed + [2] * per_seed + [3] * per_seed
    cells = [c for c, _, _, _ in p[:per_seed]]
    assert len(set(cells)) == per_seed, cells
    for cell, seed, meta, args in p:
        assert args[args.index("--seed") + 1] == str(seed)
        assert args[args.index("--scene") + 1] == meta["scene"]
        assert ("--hold-d0" in args) == (meta["quadruped"] == "d0"), (cell, args)
        assert ("--no-velocity-feed" in args) == (not meta["velocity_feed"]), (cell, args)
    ablation = [m for _, _, m, _ in p if not m["velocity_feed"]]
    assert all(m == {"scene": "flat", "controller": "nftsmc-bf", "quadruped": "him-ha",
                     "velocity_feed": False} for m in ablation) and len(ablation) == 3


def trial(cell, outcome, offset=None, vel=None, t=None, trips=()):
    return {"cell": cell, "seed": 1, "scene": "flat", "controller": "pid", "quadruped": "d0",
            "velocity_feed": True, "outcome": outcome, "landed": outcome == "landed",
            "touchdown_offset_m": offset, "touchdown_rel_vel_mps": vel, "touchdown_s": t,
            "robot_trips": list(trips), "robot_falls": 0}


def test_the_table_counts_outcomes_and_averages_only_the_landings():
    rows = camp.cells_table([
        trial("a", "landed", [0.03, 0.04], [0.0, 0.0, -0.2], 20.0),
        trial("a", "landed", [0.0, 0.01], [0.0, 0.3, -0.4], 30.0),
        trial("a", "crashed", [0.5, 0.5], [0.0, 0.0, -2.0], 10.0, trips=["fall"]),
        trial("a", "timeout"),
    ])
    assert len(rows) == 1
    r = rows[0]
    assert (r["trials"], r["landed"], r["success"]) == (4, 2, 0.5)
    assert r["outcomes"]["crashed"] == 1 and r["outcomes"]["timeout"] == 1
    assert r["offset_cm"] == pytest.approx((5.0 + 1.0) / 2)
    assert r["rel_speed_mps"] == pytest.approx((0.2 + 0.5) / 2)
    assert r["time_to_land_s"] == pytest.approx(25.0)
    assert r["robot_trips"] == 1
    md = camp.markdown(rows)
    assert "| flat | pid | D held at 0 | yes | 4 | 0.50 | 2 / 0 / 1 / 0 / 1 | 3.0 | 0.35 | 25.0 |" in md


def test_the_config_keeps_sim_toml_on_free_ports_with_absolute_paths(tmp_path):
    cfg = camp.campaign_config(REPO_ROOT / "config" / "sim.toml", tmp_path).read_text()
    assert 'address = "127.0.0.1:0"' in cfg and 'bind = "127.0.0.1:0"' in cfg
    assert "18007" not in cfg and "18080" not in cfg
    assert f'"{REPO_ROOT / "policies" / "himha_aliengo.onnx"}"' in cfg
    assert '"../' not in cfg.replace('"../recordings"', "")


def test_a_trial_runs_through_himha_sim_once_and_is_kept(himha, tmp_path):
    args = ["--out", str(tmp_path), "--himha", str(himha), "--scenes", "flat",
            "--controllers", "nftsmc-bf", "--quadruped", "d0", "--trials", "1",
            "--ablation-scene", "", "--duration", "8"]
    assert camp.main(args) == 0
    path = tmp_path / "flat_nftsmc-bf_d0" / "seed1.json"
    assert path.exists(), (tmp_path / "flat_nftsmc-bf_d0" / "seed1.log").read_text()[-3000:]
    t = json.loads(path.read_text())
    # 8 s is too short to land: the run ends with the UAV still on its way, the robot up.
    assert t["outcome"] in ("timeout", "aborted"), t
    assert t["docking_signal"] is False, "--hold-d0 did not reach the run"
    assert t["robot_falls"] == 0 and t["robot_trips"] == [], t
    assert t["link"]["imu_received"] > 0, t
    before = path.stat().st_mtime_ns
    assert camp.main(args) == 0  # nothing left to run: the table only
    assert path.stat().st_mtime_ns == before
    assert "| flat | nftsmc-bf | D held at 0 | yes | 1 | 0.00 |" in (tmp_path / "table.md").read_text()
    assert (tmp_path / "campaign.png").stat().st_size > 1000
