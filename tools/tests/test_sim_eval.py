"""tools/sim_eval.py: the stairs scenarios' heading hold and their pass rule (pure functions; the
scenarios themselves run `himha sim` on a policy, see the policy card)."""

import math

import pytest

import sim_eval as S


def test_the_heading_hold_turns_back_the_short_way_within_the_limit():
    assert math.isclose(S.heading_wz(0.0, 0.1, docking=False), -0.1)   # drifted left: turn right
    assert S.heading_wz(0.0, -2.0, docking=False) == 0.5             # limited, D = 0
    assert S.heading_wz(0.0, -2.0, docking=True) == 0.2              # the docking yaw limit
    # across +-pi: 179 deg wanted, -179 deg now is 2 deg to the right of it, not 358 to the left
    wz = S.heading_wz(math.radians(179), math.radians(-179), docking=False)
    assert math.isclose(wz, -math.radians(2), abs_tol=1e-9)


def truth(xs):
    return [{"pos_m": [x, 0.0, 0.4]} for x in xs]


STAIRS_12 = {"lane_half_width_m": 2.0, "from_x_m": 1.0, "to_x_m": 9.0}   # `himha sim`'s summary


def summary(falls=0, trips=()):
    return {"ground_truth": {"falls": falls}, "trips": list(trips),
            "plant": {"scene": "stairs:12", "scene_extent": STAIRS_12}}


def test_a_run_crosses_only_past_the_last_tread_without_a_fall_or_a_trip():
    assert S.stairs_outcome(truth([0.0, 5.0, 9.4]), summary()) == \
        {"crossed": True, "furthest_m": 9.4, "fell": False}
    assert not S.stairs_outcome(truth([0.0, 5.0, 8.9]), summary())["crossed"]     # still on it
    assert not S.stairs_outcome(truth([0.0, 9.4]), summary(falls=1))["crossed"]
    tripped = S.stairs_outcome(truth([0.0, 9.4]), summary(trips=[{"cause": "joint-velocity"}]))
    assert not tripped["crossed"] and not tripped["fell"]
    assert S.stairs_outcome([], summary()) == {"crossed": False, "furthest_m": 0.0, "fell": False}
    # the end of the flight is where the summary says the terrain ends
    longer = dict(summary(), plant={"scene": "stairs:12", "scene_extent": dict(STAIRS_12, to_x_m=17.0)})
    assert not S.stairs_outcome(truth([0.0, 9.4]), longer)["crossed"]
    with pytest.raises(ValueError, match="no scene extent"):
        S.stairs_outcome(truth([0.0, 9.4]), dict(summary(), plant={"scene": "flat", "scene_extent": None}))


def test_the_docking_limits_come_from_the_deployment_config(tmp_path):
    # the shipped config: the heading hold at D = 1 stays within the deployment's yaw limit
    vx, wz = S.docking_limits()
    assert S.heading_wz(0.0, -2.0, docking=True) == wz
    # another config's limits are the ones read, not constants
    cfg = tmp_path / "robot.toml"
    cfg.write_text("[command]\ndocking_max_vx_mps = 0.25\ndocking_max_wz_radps = 0.15\n")
    assert S.docking_limits(cfg) == (0.25, 0.15)


def test_a_sideways_drift_off_the_lane_is_told_apart_from_a_fall_on_it():
    on = [(10.0, {"pos_m": [1.0, y, 0.4]}) for y in (0.0, -0.8, -1.9)]
    assert S.lane_exit(on, 10.0, STAIRS_12) == {"max_abs_y_m": 1.9, "left_lane_s": None}
    off = on + [(32.5, {"pos_m": [1.0, -2.05, 0.1]}), (33.0, {"pos_m": [1.0, -2.4, 0.07]})]
    assert S.lane_exit(off, 10.0, STAIRS_12) == {"max_abs_y_m": 2.4, "left_lane_s": 22.5}
    assert S.lane_exit([], 0.0, STAIRS_12) == {"max_abs_y_m": 0.0, "left_lane_s": None}
    # a wider lane is the summary's to say
    assert S.lane_exit(off, 10.0, dict(STAIRS_12, lane_half_width_m=3.0))["left_lane_s"] is None


def test_the_drift_after_the_walk_counts_from_where_the_robot_stopped():
    walk = [(t, {"pos_m": [0.3 * t, 0.0, 0.4]}) for t in range(0, 13)]
    stood = [(t, {"pos_m": [3.6 + 0.03 * (t - 12), 0.04 * (t - 12), 0.4]}) for t in range(13, 40)]
    assert S.standing_drift(walk + stood, 12.0)["moved_standing_m"] == pytest.approx(0.05 * 27)
    assert S.standing_drift(walk, 20.0) == {"moved_standing_m": 0.0}


def test_a_second_run_into_the_same_directory_reads_only_its_own_recording(tmp_path):
    rec = tmp_path / "recordings" / "2026-12-24"
    rec.mkdir(parents=True)
    (rec / "old.mcap").write_bytes(b"the last run")
    (tmp_path / "summary.json").write_text("{}")
    S.clear_recordings(tmp_path)
    assert not list(tmp_path.glob("**/*.mcap"))
    assert (tmp_path / "summary.json").exists()      # only recordings go
    S.clear_recordings(tmp_path / "never-run")        # nothing there: nothing to do
