import json
import math

import numpy as np
import pytest

import obs_reference as R
from conftest import REPO_ROOT

FIXTURE = REPO_ROOT / "tests" / "fixtures" / "obs_sequence.json"


def _quat_axis_angle(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return np.concatenate([[math.cos(angle / 2)], math.sin(angle / 2) * axis])


def test_level_gives_minus_z():
    np.testing.assert_allclose(R.projected_gravity([1, 0, 0, 0]), [0, 0, -1])
    np.testing.assert_allclose(R.projected_gravity([-1, 0, 0, 0]), [0, 0, -1])


@pytest.mark.parametrize("theta", [0.1, 0.4, -0.3, 1.2])
def test_pitch_and_roll_signs(theta):
    # nose down by theta = rotation +theta about body y: gx = +sin(theta), gz = -cos(theta)
    g = R.projected_gravity(_quat_axis_angle([0, 1, 0], theta))
    np.testing.assert_allclose(g, [math.sin(theta), 0, -math.cos(theta)], atol=1e-12)
    # rotation +theta about body x (left side up): gravity gains -y
    g = R.projected_gravity(_quat_axis_angle([1, 0, 0], theta))
    np.testing.assert_allclose(g, [0, -math.sin(theta), -math.cos(theta)], atol=1e-12)


def test_yaw_does_not_change_gravity():
    for yaw in (0.3, 2.0, -2.9):
        np.testing.assert_allclose(R.projected_gravity(_quat_axis_angle([0, 0, 1], yaw)), [0, 0, -1],
                                   atol=1e-12)
    q_tilt = R._quat_from_rpy(0.2, -0.1, 0.0)
    g0 = R.projected_gravity(q_tilt)
    for yaw in (1.0, -2.5):
        np.testing.assert_allclose(R.projected_gravity(R._quat_from_rpy(0.2, -0.1, yaw)), g0, atol=1e-12)


def test_formula_equals_rotation_matrix_transpose():
    rng = np.random.default_rng(0)
    for _ in range(50):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        want = R.rotation_matrix(q).T @ np.array([0, 0, -1.0])
        np.testing.assert_allclose(R.projected_gravity(q), want, atol=1e-12)
        np.testing.assert_allclose(R.projected_gravity(-q), want, atol=1e-12)
        assert abs(np.linalg.norm(R.projected_gravity(q)) - 1) < 1e-12


def test_permutation():
    perm = R.SDK_TO_POLICY
    assert perm == [3, 4, 5, 0, 1, 2, 9, 10, 11, 6, 7, 8]
    assert [perm[p] for p in perm] == list(range(12))  # its own inverse
    sdk_names = ["FR_hip", "FR_thigh", "FR_calf", "FL_hip", "FL_thigh", "FL_calf",
                 "RR_hip", "RR_thigh", "RR_calf", "RL_hip", "RL_thigh", "RL_calf"]
    policy_names = [sdk_names[i] for i in perm]
    assert policy_names == ["FL_hip", "FL_thigh", "FL_calf", "FR_hip", "FR_thigh", "FR_calf",
                            "RL_hip", "RL_thigh", "RL_calf", "RR_hip", "RR_thigh", "RR_calf"]
    v = np.arange(12) * 10.0
    np.testing.assert_array_equal(R.sdk_to_policy(v), [30, 40, 50, 0, 10, 20, 90, 100, 110, 60, 70, 80])


def _state(**kw):
    s = dict(quat_wxyz=[1, 0, 0, 0], gyro=[0, 0, 0], q_sdk=list(np.asarray(R.DEFAULT_JOINT_POS_POLICY)[R.SDK_TO_POLICY]),
             dq_sdk=[0] * 12, command=[0, 0, 0], docking=0, action_out_policy=[0] * 12)
    s.update(kw)
    return s


def test_one_step_layout():
    q_sdk = np.asarray(R.DEFAULT_JOINT_POS_POLICY)[R.SDK_TO_POLICY] + np.arange(12) * 0.01
    dq_sdk = np.arange(12) + 1.0
    last = np.linspace(-1, 1, 12)
    obs = R.one_step_obs([1, 0, 0, 0], [0.4, -0.8, 1.2], q_sdk, dq_sdk, [0.5, -0.25, 1.0], 1, last, 46)
    assert obs.shape == (46,)
    np.testing.assert_allclose(obs[0:3], [1.0, -0.5, 0.25])
    np.testing.assert_allclose(obs[3:6], [0.1, -0.2, 0.3])
    np.testing.assert_allclose(obs[6:9], [0, 0, -1])
    np.testing.assert_allclose(obs[9:21], (np.arange(12) * 0.01)[R.SDK_TO_POLICY])
    np.testing.assert_allclose(obs[21:33], 0.05 * dq_sdk[R.SDK_TO_POLICY])
    np.testing.assert_allclose(obs[33:45], last)  # already policy order, not permuted
    assert obs[45] == 1.0
    obs45 = R.one_step_obs([1, 0, 0, 0], [0.4, -0.8, 1.2], q_sdk, dq_sdk, [0.5, -0.25, 1.0], 1, last, 45)
    np.testing.assert_array_equal(obs45, obs[:45])


def test_clipping():
    dq = np.zeros(12)
    dq[2] = 3000.0   # FR_calf in SDK order -> policy index 5
    dq[10] = -2600.0  # RL_thigh -> policy index 7
    last = np.zeros(12)
    last[0] = 250.0
    obs = R.one_step_obs([1, 0, 0, 0], [0, 0, 0], np.asarray(R.DEFAULT_JOINT_POS_POLICY)[R.SDK_TO_POLICY],
                         dq, [0, 0, 0], 0, last, 46)
    assert obs[21 + 5] == 100.0 and obs[21 + 7] == -100.0
    assert obs[33] == 100.0
    assert np.max(np.abs(obs)) == 100.0


def test_history_newest_first_and_starts():
    n = 46
    a, b, c = (np.full(n, v) for v in (1.0, 2.0, 3.0))
    h = R.History(n, 6, "zeros")
    h.push(a)
    h.push(b)
    buf = h.push(c)
    np.testing.assert_array_equal(buf[0:n], c)
    np.testing.assert_array_equal(buf[n:2 * n], b)
    np.testing.assert_array_equal(buf[2 * n:3 * n], a)
    np.testing.assert_array_equal(buf[3 * n:], 0.0)
    h = R.History(n, 6, "first")
    np.testing.assert_array_equal(h.push(a), np.tile(a, 6))
    buf = h.push(b)
    np.testing.assert_array_equal(buf[:n], b)
    np.testing.assert_array_equal(buf[n:], np.tile(a, 5))
    for _ in range(10):
        buf = h.push(c)
    np.testing.assert_array_equal(buf, np.tile(c, 6))
    with pytest.raises(ValueError):
        R.History(n, 6, "oldest_first")


def test_last_action_is_previous_step_output():
    acts = [np.full(12, 0.1), np.full(12, 0.2), np.full(12, 500.0), np.full(12, 0.4)]
    steps = [_state(action_out_policy=list(a)) for a in acts]
    out = R.run_sequence(steps, 46)
    np.testing.assert_array_equal(out[0][0][33:45], 0.0)
    np.testing.assert_array_equal(out[1][0][33:45], 0.1)
    np.testing.assert_array_equal(out[2][0][33:45], 0.2)
    np.testing.assert_array_equal(out[3][0][33:45], 100.0)  # clipped action fed back


def test_fixture_is_regenerated_by_script():
    committed = json.loads(FIXTURE.read_text())
    fresh = R.build_fixture()
    assert committed.keys() == fresh.keys()
    assert len(committed["sequences"]) == 4
    for cs, fs in zip(committed["sequences"], fresh["sequences"]):
        assert (cs["obs_dim"], cs["history_len"], cs["history_start"]) == \
            (fs["obs_dim"], fs["history_len"], fs["history_start"])
        for c, f in zip(cs["steps"], fs["steps"]):
            for k in ("quat_wxyz", "gyro", "q_sdk", "dq_sdk", "command", "docking", "action_out_policy"):
                assert c[k] == f[k]
            np.testing.assert_allclose(c["expected_history"], f["expected_history"], rtol=0, atol=1e-12)
            np.testing.assert_allclose(c["expected_obs"], f["expected_obs"], rtol=0, atol=1e-12)


def test_fixture_properties():
    d = json.loads(FIXTURE.read_text())
    assert d["sdk_to_policy"] == R.SDK_TO_POLICY
    assert d["default_joint_pos_rad_policy"] == R.DEFAULT_JOINT_POS_POLICY
    assert d["scales"] == {"command": [2.0, 2.0, 0.25], "ang_vel": 0.25, "dof_pos": 1.0, "dof_vel": 0.05}
    combos = {(s["obs_dim"], s["history_start"]) for s in d["sequences"]}
    assert combos == {(46, "zeros"), (46, "first"), (45, "zeros"), (45, "first")}
    for seq in d["sequences"]:
        n, h = seq["obs_dim"], seq["history_len"]
        steps = seq["steps"]
        assert len(steps) >= 20
        docking = [s["docking"] for s in steps]
        assert docking[0] == 0 and 1 in docking and docking[-1] == 0
        assert len({tuple(s["command"]) for s in steps}) >= 3
        assert any(abs(v) == 100.0 for s in steps for v in s["expected_obs"])
        for s in steps:
            assert len(s["expected_history"]) == h * n and len(s["expected_obs"]) == n
            assert abs(np.linalg.norm(s["quat_wxyz"]) - 1) < 1e-6
            assert len(set(s["q_sdk"])) == 12  # distinct per joint
            np.testing.assert_array_equal(s["expected_history"][:n], s["expected_obs"])
        # newest first: the previous step's observation sits in the second slot
        for prev, cur in zip(steps, steps[1:]):
            np.testing.assert_array_equal(cur["expected_history"][n:2 * n], prev["expected_obs"])
        first = steps[0]["expected_history"]
        if seq["history_start"] == "zeros":
            assert first[n:] == [0.0] * ((h - 1) * n)
        else:
            assert first == steps[0]["expected_obs"] * h
        # non-zero yaw somewhere: a level-ish quaternion with a large z component
        assert any(abs(s["quat_wxyz"][3]) > 0.3 for s in steps)
        if n == 46:
            np.testing.assert_array_equal([s["expected_obs"][45] for s in steps], docking)


def test_fixture_catches_a_wrong_permutation():
    # feeding the joints without permutation must change the observation of every step
    d = json.loads(FIXTURE.read_text())
    seq = d["sequences"][0]
    for s in seq["steps"]:
        wrong = list(np.asarray(s["q_sdk"])[R.SDK_TO_POLICY])  # pre-permuted = applied twice
        o = R.one_step_obs(s["quat_wxyz"], s["gyro"], wrong, s["dq_sdk"], s["command"], s["docking"],
                           np.zeros(12), seq["obs_dim"])
        assert np.max(np.abs(o[9:21] - np.asarray(s["expected_obs"][9:21]))) > 1e-3
