"""Fast checks of the trainer: observation builder against tools/obs_reference.py, the simulated
observation against the model's IMU sensors, the PD servo conversion, a two-iteration training
smoke run with resume, and a real torch checkpoint through tools/export_onnx.py."""

import json

import mujoco
import numpy as np
import pytest
import torch

import export_onnx
import himha_net
import obs_reference as R
from tools.train import model as M
from tools.train import obs as O
from tools.train import terrain as T
from tools.train.env import AliengoEnv, EnvConfig
from tools.train.nets import HIMActorCritic
from tools.train.train import PPOConfig, Runner


def _random_signals(rng, n):
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return dict(quat=q, gyro=rng.normal(0, 1, (n, 3)), q_sdk=M.DEFAULT_POSE_SDK + rng.normal(0, 0.3, (n, 12)),
                dq_sdk=rng.normal(0, 5, (n, 12)), cmd=rng.uniform(-1, 1, (n, 3)),
                last=rng.normal(0, 1, (n, 12)) * np.where(rng.random((n, 1)) < 0.2, 300, 1),
                dock=(rng.random(n) < 0.5).astype(float))


def test_one_step_matches_reference():
    rng = np.random.default_rng(3)
    s = _random_signals(rng, 64)
    s["dq_sdk"][0, 2] = 4000.0  # clipped at 100 after scaling
    got = O.one_step(s["cmd"], s["gyro"], s["quat"], s["q_sdk"], s["dq_sdk"], s["last"], s["dock"])
    for i in range(64):
        want = R.one_step_obs(s["quat"][i], s["gyro"][i], s["q_sdk"][i], s["dq_sdk"][i], s["cmd"][i],
                              s["dock"][i], s["last"][i], 46)
        np.testing.assert_allclose(got[i], want, atol=1e-12)
    assert got[0, 21 + 5] == 100.0  # SDK joint 2 (FR calf) is policy joint 5


def test_history_newest_first_matches_reference():
    rng = np.random.default_rng(4)
    ref = R.History(46, 6, "zeros")
    hist = np.zeros((1, 276))
    for _ in range(9):
        o = rng.normal(size=(1, 46))
        hist = O.push_history(hist, o)
        np.testing.assert_array_equal(hist[0], ref.push(o[0]))


def test_gravity_convention():
    th = 0.3  # nose down: rotation +th about body y
    q = np.array([[np.cos(th / 2), 0, np.sin(th / 2), 0]])
    np.testing.assert_allclose(O.projected_gravity(q)[0], [np.sin(th), 0, -np.cos(th)], atol=1e-12)
    v = np.array([[1.0, 2.0, 3.0]])
    np.testing.assert_allclose(O.quat_rotate(q, O.quat_rotate_inverse(q, v)), v, atol=1e-12)
    np.testing.assert_allclose(O.quat_rotate_inverse(q, v)[0], R.rotation_matrix(q[0]).T @ v[0], atol=1e-12)


def _small_env(terrain="flat", n=4, **kw):
    cfg = EnvConfig(num_envs=n, num_models=2, terrain=terrain, levels=2, columns=["slope", "stairs_up"], **kw)
    return AliengoEnv(cfg, seed=0, nthread=1)


def test_simulated_observation_is_the_deployment_observation():
    """The env's observation equals the contract's observation of the model's own IMU sensors
    (imu_quat, imu_gyro) and joint states, as the plant would report them."""
    env = _small_env(noise_level=0.0)
    rng = np.random.default_rng(0)
    m = env.models[0]
    d = mujoco.MjData(m)
    for _ in range(5):
        a = rng.normal(0, 0.5, (env.num_envs, 12))
        hist, *_ = env.step(a)
    lay = env.layout
    for i in range(env.num_envs):
        mujoco.mj_setState(m, d, env.state[i], mujoco.mjtState.mjSTATE_FULLPHYSICS)
        mujoco.mj_forward(m, d)
        quat = d.sensordata[lay.sl("imu_quat", 4)]
        gyro = d.sensordata[lay.sl("imu_gyro", 3)]
        want = R.one_step_obs(quat, gyro, d.qpos[7:], d.qvel[6:], env.commands[i], env.docking[i],
                              env.actions[i], 46)
        np.testing.assert_allclose(hist[i, :46], want, atol=1e-9)


def test_pd_servo_is_the_clamped_pd_law():
    models, _ = M.build_models(None, 1, np.random.default_rng(0), None)
    m = models[0]
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    rng = np.random.default_rng(1)
    d.qpos[7:] += rng.normal(0, 0.4, 12)
    d.qvel[6:] = rng.normal(0, 6, 12)
    d.ctrl[:] = M.DEFAULT_POSE_SDK + rng.normal(0, 1.0, 12)
    mujoco.mj_forward(m, d)
    lim = np.array([35.278, 35.278, 44.4] * 4)
    want = np.clip(40.0 * (d.ctrl - d.qpos[7:]) - 2.0 * d.qvel[6:], -lim, lim)
    np.testing.assert_allclose(d.actuator_force, want, atol=1e-9)
    assert (np.abs(want) >= lim - 1e-9).any()  # the clamp is exercised


def test_heightmap_matches_hfield():
    tt = T.training_terrain(levels=2, columns=["slope", "stairs_up"], seed=0)
    tt.hmap.heights[:] = T.training_terrain(levels=2, columns=["slope", "stairs_up"], seed=0).hmap.heights
    models, _ = M.build_models(tt.hmap, 1, np.random.default_rng(0), None)
    m = models[0]
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    rng = np.random.default_rng(2)
    gid = np.zeros(1, np.int32)
    for _ in range(30):
        x = rng.uniform(-3, 16 + 3)
        y = rng.uniform(-3, 16 + 3)
        dist = mujoco.mj_ray(m, d, np.array([x, y, 5.0]), np.array([0, 0, -1.0]), None, 1, -1, gid)
        assert abs((5.0 - dist) - tt.hmap.height_at(x, y)) < 0.03


@pytest.mark.parametrize("terrain", ["flat", "curriculum"])
def test_training_smoke_and_resume(tmp_path, terrain):
    env = _small_env(terrain)
    cfg = PPOConfig(steps_per_env=8, save_every=0)
    runner = Runner(env, cfg, tmp_path)
    runner.learn(2, tmp_path / "log.jsonl", quiet=True)
    assert runner.iter == 2
    ck = runner.save()
    assert ck.name == "model_2.pt"
    lines = [json.loads(x) for x in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert [r["iter"] for r in lines] == [1, 2]
    assert all(np.isfinite(r["value_loss"]) and np.isfinite(r["est_vel_loss"]) for r in lines)
    before = {k: v.clone() for k, v in runner.net.state_dict().items()}
    r2 = Runner(_small_env(terrain), cfg, tmp_path)
    r2.load(ck)
    assert r2.iter == 2 and r2.total_steps == 2 * 8 * 4
    for k, v in r2.net.state_dict().items():
        assert torch.equal(v, before[k]), k
    r2.learn(1, None, quiet=True)
    assert r2.iter == 3


def test_checkpoint_layout_and_export(tmp_path):
    env = _small_env()
    runner = Runner(env, PPOConfig(steps_per_env=4, save_every=0), tmp_path)
    runner.learn(1, None, quiet=True)
    ck = runner.save(tmp_path / "model_1.pt")
    sd = torch.load(ck, weights_only=True)["model_state_dict"]
    assert list(sd)[0] == "std"
    for k in himha_net.param_names() + ["estimator.target.0.weight", "estimator.proto.weight", "critic.0.weight"]:
        assert k in sd, k
    assert sd["estimator.proto.weight"].shape == (32, 16)
    out = tmp_path / "p.onnx"
    _, meta = export_onnx.export(ck, out)
    assert meta["variant"] == "himha" and meta["obs_dim"] == 46 and meta["history_len"] == 6
    net: HIMActorCritic = runner.net
    rng = np.random.default_rng(0)
    for _ in range(5):
        x = rng.normal(0, 0.7, 276).astype(np.float32)
        with torch.no_grad():
            xt = torch.from_numpy(x)[None]
            a_ref = net.act_mean(xt)[0].numpy()
            v_ref = net.estimator(xt)[0][0].numpy()
        a, v = himha_net.run_onnxruntime(out, x)
        np.testing.assert_allclose(a, a_ref, atol=2e-5)
        np.testing.assert_allclose(v, v_ref, atol=2e-5)


def test_table1_tracks_follow_the_protocol():
    hs, _ = T.track("stairs")
    h = hs.heights[hs.heights.shape[0] // 2]
    x = hs.x0 + np.arange(len(h)) * hs.res
    for lv in (0, 4, 9):
        seg = h[(x >= lv * 8.0) & (x < lv * 8.0 + 2.0)]
        steps = np.diff(seg)
        rises = steps[steps > 1e-9]
        np.testing.assert_allclose(rises, 0.10 + 0.01 * lv, atol=1e-9)
    hl, _ = T.track("slopes")
    h = hl.heights[0]
    x = hl.x0 + np.arange(len(h)) * hl.res
    for lv in (0, 3):
        m = (x >= lv * 8.0 + 0.5) & (x < lv * 8.0 + 1.5)
        grad = np.diff(h[m]) / hl.res
        np.testing.assert_allclose(grad, np.tan(0.15 + 0.05 * lv), rtol=1e-6)
    assert h[np.argmin(np.abs(x - 80.0))] < 1e-9   # back to the ground at the end


def test_evaluation_protocols_run(tmp_path):
    from tools.train import evaluate as V
    env = _small_env()
    runner = Runner(env, PPOConfig(steps_per_env=4, save_every=0), tmp_path)
    ck = runner.save(tmp_path / "model_0.pt")
    net = V.load_policy(ck)
    e = V.eval_env(2, T.fig5_terrain("stairs"), spawn_xy=(-0.7, 0.0))
    fallen, fall_step, tr = V.Rollout(net, e).run(5, lambda t, env: V._set(env, 0.5, 0, 0, float(t >= 3)),
                                                  ["grav", "xy", "est_vel"])
    assert tr["grav"].shape == (5, 2, 3) and tr["est_vel"].shape == (5, 2, 3)
    assert np.all(e.docking == 1.0)


def test_a_rollout_says_what_ended_each_fall(tmp_path):
    """A robot upside down at the start falls at the first step, and the rollout names the cause
    (the trunk past 60 degrees); a standing one does not fall."""
    from tools.train import evaluate as V
    runner = Runner(_small_env(), PPOConfig(steps_per_env=4, save_every=0), tmp_path)
    net = V.load_policy(runner.save(tmp_path / "model_0.pt"))
    e = V.eval_env(2)
    e.state[1, 4:8] = [0.0, 1.0, 0.0, 0.0]      # qpos quaternion (w, x, y, z): rolled over
    rollout = V.Rollout(net, e)
    fallen, fall_step, _ = rollout.run(3, lambda t, env: V._set(env))
    assert list(fallen) == [False, True] and fall_step[1] == 0
    assert rollout.fall_causes[0] is None and "tipped" in rollout.fall_causes[1]


def _spied_probe(tmp_path, monkeypatch, look, doctor=None):
    """evaluate with an untrained policy and its rollouts spied on: seen gets (t, look(env)) at
    each schedule call; doctor(out) may rewrite a rollout's traces."""
    from tools.train import evaluate as V
    runner = Runner(_small_env(), PPOConfig(steps_per_env=4, save_every=0), tmp_path)
    net = V.load_policy(runner.save(tmp_path / "model_0.pt"))
    seen = []
    run = V.Rollout.run

    def spy(self, steps, schedule, record=None):
        def sched(t, e):
            schedule(t, e)
            seen.append((t, look(e)))
        out = run(self, steps, sched, record)
        if doctor is not None:
            doctor(out)
        return out

    monkeypatch.setattr(V.Rollout, "run", spy)
    return V, net, seen


def test_the_turn_after_stand_probe_stands_then_turns_and_measures_the_turn_only(tmp_path, monkeypatch):
    """evaluate walk's yaw_0.5_after_stand: a zero command for still_s, then 0.5 rad/s; its yaw rate
    is the mean from settle_s after the turn command (a robot that stays standing reports 0)."""
    def turning_late(out):
        out[2]["omega_b"][:] = 9.0              # before the window: not counted
        out[2]["omega_b"][15:, :, 2] = 0.4      # from settle_s (0.1 s) after the command at 0.2 s

    V, net, seen = _spied_probe(tmp_path, monkeypatch, lambda e: float(e.commands[0, 2]), turning_late)
    res = V.eval_turn_after_stand(net, n=2, still_s=0.2, secs=0.4, settle_s=0.1)
    assert {t for t, _ in seen} == set(range(31))   # the last one sets up a step not run
    assert all(wz == (0.0 if t < 10 else 0.5) for t, wz in seen)
    assert res["runs"] == 2 and np.isclose(res["mean_wz"], 0.4) and np.isclose(res["min_run_mean_wz"], 0.4)


def test_the_standing_probe_stops_the_walk_and_reports_the_drift(tmp_path, monkeypatch):
    """evaluate stand: the walk's command lapses to zero and stays there; what the probe reports
    is measured over the standing part only."""
    V, net, seen = _spied_probe(tmp_path, monkeypatch, lambda e: (float(e.commands[0, 0]), float(e.docking[0])))
    res = V.eval_slope_stand(net, tmp_path, n=2, deg=10.0, walk_s=0.2, stand_s=5.2)
    stop = 10
    assert all(vx == 0.3 for t, (vx, _) in seen if t < stop) and all(vx == 0.0 for t, (vx, _) in seen if t >= stop)
    assert all(d == 0.0 for t, (_, d) in seen if t < 200)
    saved = json.loads((tmp_path / "stand_10.json").read_text())
    assert saved == res and res["runs"] == 2 and 0 <= res["falls_standing"] <= res["falls"] <= 2
    assert res["max_moved_standing_m"] >= res["mean_moved_standing_m"] >= 0.0
    assert np.isfinite(res["mean_speed_standing_mps"])
    assert 0.0 <= res["four_feet_down_frac_standing"] <= 1.0


def test_the_slope_probe_says_when_where_and_how_level_each_fall_was(tmp_path, monkeypatch):
    """evaluate slope: besides how many fell, each fall's time, place and the trunk's tilt 0.2 s
    before it (a level trunk rolled over, or a tilt that grew)."""
    def one_falls(out):
        fallen, fall_step, tr = out
        fallen[:] = [False, True]
        fall_step[:] = [-1, 40]                     # 0.8 s in
        tr["grav"][30, 1] = [0.03, -0.04, -0.998]   # 0.2 s before: level
        tr["xy"][40, 1] = [2.5, -0.3]

    V, net, _ = _spied_probe(tmp_path, monkeypatch, lambda e: None, one_falls)
    res = V.eval_slope(net, tmp_path, n=2, deg=10.0)
    assert res["falls"] == 1
    assert [{k: v for k, v in f.items() if k != "cause"} for f in res["fell"]] == \
        [{"robot": 1, "t_s": 0.8, "x_m": 2.5, "y_m": -0.3, "abs_gxy_0.2s_before": 0.05}]
    assert json.loads((tmp_path / "slope_10.json").read_text())["fell"] == res["fell"]


def test_the_stairs_probe_has_himha_sims_stairs_scene():
    """evaluate stairs' terrain is src/scene.rs's stairs:12: from x = 1 m, treads of 0.4 m at
    1..=10 steps up and 9..=0 down, a 4 m wide lane of solid boxes with the floor beside it;
    the ground MuJoCo collides with is where the height map says."""
    tt = T.sim_stairs(0.12)
    env = AliengoEnv(EnvConfig(num_envs=1, num_models=1, terrain="custom", randomise=False), seed=0, nthread=1,
                     hmap=tt, spawn_xy=(0.0, 0.0), spawn_yaw=0.0)
    m, d = env.models[0], mujoco.MjData(env.models[0])
    mujoco.mj_forward(m, d)
    for x, y, want in ((0.5, 0.0, 0.0), (1.2, 0.0, 0.12), (4.8, 1.9, 1.20), (5.1, -1.9, 1.08),
                       (8.8, 0.0, 0.0), (9.5, 0.0, 0.0), (3.0, 2.2, 0.0), (3.0, -2.2, 0.0)):
        assert abs(_ground_z(m, d, x, y) - want) < 1e-3, (x, y)
        assert abs(float(tt.hmap.height_at(np.array([x]), np.array([y]))[0]) - want) < 1e-6, (x, y)


def test_the_stairs_probe_walks_himha_sims_walk_and_judges_a_crossing(tmp_path, monkeypatch):
    """evaluate stairs: 0.5 m/s holding the start heading (the yaw command against its error);
    with dock, D = 1 at the docking limit from 4 s for 5 s. Crossed is past the last
    tread without a fall; a robot past |y| = 2 m has left the lane."""
    def two_robots(out):
        fallen, fall_step, tr = out
        fallen[:] = [False, True]
        fall_step[:] = [-1, 300]                   # robot 1 falls during the request
        tr["xy"][:] = 0.0
        tr["xy"][-1, 0] = [9.2, 0.1]               # robot 0 ends past the last tread
        tr["xy"][250, 1] = [2.0, 2.3]              # robot 1 beside the stairs, then falls
        tr["xy"][-1, 1] = [9.5, 0.0]               # and after its restart: not counted

    look = lambda e: (float(e.commands[0, 0]), float(e.commands[0, 2]), float(e.docking[0]),  # noqa: E731
                      float(_yaw_of(e)), float(e.spawn_yaw[0]))
    V, net, seen = _spied_probe(tmp_path, monkeypatch, look, two_robots)
    res = V.eval_stairs(net, tmp_path, n=2, step_m=0.12, dock=True)
    assert res["crossed"] == 1 and res["falls"] == 1 and res["left_lane"] == 1
    assert np.isclose(res["mean_furthest_m"], (9.2 + 2.0) / 2)
    assert res["standing_through_request"] == 1
    assert 0.0 < abs(seen[0][1][4]) <= 0.05      # the start heading, a little off the lane's
    for t, (vx, wz, d, yaw, yaw0) in seen:
        docking = 200 <= t < 450
        assert d == float(docking) and vx == (0.3 if docking else 0.5)
        lim = 0.2 if docking else 0.5
        assert np.isclose(wz, np.clip(yaw0 - yaw, -lim, lim), atol=1e-9)
    assert json.loads((tmp_path / "stairs_dock_12.json").read_text()) == res


def test_the_drift_probe_walks_straight_holding_the_heading_and_reports_metres_to_the_side(tmp_path, monkeypatch):
    """evaluate walk's forward_0.5_heading_held: 0.5 m/s, the yaw command against the heading
    error (capped at 0.5 rad/s); each robot's end y minus its start y, + to its left."""
    def drifting(out):
        tr = out[2]
        tr["xy"][:] = 0.0
        tr["xy"][0, :, 1] = [0.1, -0.2]
        tr["xy"][-1, :, 0] = [7.0, 8.0]
        tr["xy"][-1, :, 1] = [-0.5, 0.3]

    look = lambda e: (float(e.commands[0, 0]), float(e.commands[0, 2]), float(_yaw_of(e)))  # noqa: E731
    V, net, seen = _spied_probe(tmp_path, monkeypatch, look, drifting)
    res = V.eval_lateral_drift(net, n=2, secs=0.4)
    assert np.allclose(res["lateral_drift_m"], [-0.6, 0.5]) and np.isclose(res["mean_lateral_drift_m"], -0.05)
    assert np.isclose(res["mean_x_m"], 7.5) and res["falls"] == 0
    assert len(seen) >= 20                       # 0.4 s of policy steps
    for _, (vx, wz, yaw) in seen:
        assert vx == 0.5 and np.isclose(wz, np.clip(-yaw, -0.5, 0.5), atol=1e-9)


def _yaw_of(env):
    from tools.train import evaluate as V
    return V._yaw(env)[0]


def test_sim2sim_runs_the_deployment_loop():
    from tools.train import sim2sim
    r = sim2sim.run(REPO_ROOT_POLICY, secs=0.3, vx=0.5)
    assert len(r["t"]) == 15  # 50 Hz for 0.3 s
    assert r["grav"].shape == (15, 3) and np.all(np.isfinite(r["est"]))


from conftest import REPO_ROOT as _ROOT  # noqa: E402

REPO_ROOT_POLICY = _ROOT / "policies" / "himha_test.onnx"


def _tile_level(hmap, x):
    """The curriculum level (tile row) under world x."""
    return ((x - hmap.x0 - T.BORDER) // T.TILE).astype(int)


def test_docking_episodes_placed_on_slope_flanks():
    """With dock_slope_prob 1 every docking episode starts on the sloped flank of a slope tile,
    clear of the ground, and its end leaves the terrain curriculum's level alone."""
    cols = ["slope", "stairs_up", "rough_slope"]
    cfg = EnvConfig(num_envs=32, num_models=1, terrain="curriculum", levels=4, columns=cols,
                    dock_episode_prob=1.0, dock_episode_prob_early=1.0, dock_slope_prob=1.0,
                    dock_slope_max_level=3, randomise=False)
    env = AliengoEnv(cfg, seed=1, nthread=1)
    assert env.on_flank.all() and env.dock_enabled.all()
    x, y = env.state[:, 1], env.state[:, 2]
    h = env.hmap
    grad = np.hypot(h.height_at(x + 0.05, y) - h.height_at(x - 0.05, y),
                    h.height_at(x, y + 0.05) - h.height_at(x, y - 0.05)) / 0.1
    assert (grad > 0.1).all(), grad                     # on a flank, not on the platform
    col = ((y - h.y0 - T.BORDER) // T.TILE).astype(int)
    lv = _tile_level(h, x)
    assert set(np.array(cols)[col]) <= {"slope", "rough_slope"}
    assert ((lv >= 1) & (lv <= 3)).all()
    assert (env.state[:, 3] - env._ground_under(x, y) >= 0.399).all()
    env.level[:] = 2
    env.max_level = 3
    env.reset_idx(np.arange(32))
    assert (env.level == 2).all()
    # the robots stand there in the default pose without falling over at once (a spawn into the
    # ground ends within a few steps; later, a zero action may sink on the steepest rough flank)
    for _ in range(10):
        _, _, _, done, _ = env.step(np.zeros((32, 12)))
    assert (env.ep_len == 10).all(), "a robot placed on a slope fell at once"


def test_docking_episodes_on_stairs_start_at_the_d_0_level():
    """With dock_stairs_prob 1 a docking episode of a stairs column starts on the tile its D = 0
    episodes reached (not on its own docking level), on the steps it walks into; its end leaves
    both levels alone. Docking episodes of other columns keep their own level. With
    dock_stairs_max_level the tile's level is drawn from 1..max instead."""
    cols = ["stairs_up", "stairs_down", "slope"]
    cfg = EnvConfig(num_envs=48, num_models=1, terrain="curriculum", levels=6, columns=cols,
                    dock_episode_prob=1.0, dock_episode_prob_early=1.0, dock_stairs_prob=1.0,
                    flat_prob=1.0, randomise=False)
    env = AliengoEnv(cfg, seed=3, nthread=1)
    env.level[:] = 4
    env.dock_level[:] = 1
    env.max_level = 5
    env.whole[:] = True
    env.max_dist[:] = 8.0            # far enough to be promoted, were it judged
    env.reset_idx(np.arange(48))
    stairs = env.stairs_col[env.col]
    assert stairs.any() and (~stairs).any()
    assert (env.on_dock_stairs == stairs).all()
    assert (env.level == 4).all() and (env.dock_level == 1).all()   # left alone at the end
    x = env.state[:, 1]
    h = env.hmap
    lv = _tile_level(h, x)
    assert (lv[stairs] == 4).all(), lv[stairs]       # the D = 0 level, not the flat row
    assert (lv[~stairs] == 0).all(), lv[~stairs]     # flat_prob 1 puts the others on the flat row
    # the stairs go on around the start: within 2 m of it the ground is stepped
    y = env.state[:, 2]
    ring = [h.height_at(x + dx, y) for dx in (-2.0, -1.0, 1.0, 2.0)]
    assert (np.ptp(np.stack(ring), axis=0)[stairs] > 0.05).all()
    # with dock_stairs_max_level, at a level drawn from 1..max whatever the D = 0 level
    cfg.dock_stairs_max_level = 2
    env = AliengoEnv(cfg, seed=3, nthread=1)
    env.level[:] = 4
    env.reset_idx(np.arange(48))
    lv = _tile_level(h, env.state[:, 1])
    stairs = env.stairs_col[env.col]
    assert set(lv[stairs]) == {1, 2}, lv[stairs]
    assert (env.level == 4).all()


def test_requests_on_the_steps_wait_for_a_riser():
    """With dock_riser_prob 1 a docking episode on a stairs tile keeps D = 0 past its request's
    time while the trunk is level, turns D on as soon as the trunk pitches past riser_pitch
    (either way), and after riser_wait_s regardless; docking episodes elsewhere are not held.
    Where the requests found the trunk and how the episodes on the steps ended are logged."""
    cols = ["stairs_up", "slope"]
    cfg = EnvConfig(num_envs=16, num_models=1, terrain="curriculum", levels=4, columns=cols,
                    dock_episode_prob=1.0, dock_episode_prob_early=1.0, dock_start_prob=0.0,
                    dock_stairs_prob=1.0, dock_stairs_max_level=3, dock_riser_prob=1.0, randomise=False)
    env = AliengoEnv(cfg, seed=2, nthread=1)
    stairs = env.stairs_col[env.col]
    assert stairs.any() and (~stairs).any()
    assert (env.riser_request == stairs).all() and (env.docking == 0).all()
    env.dock_timer[:] = 0.0
    level = np.zeros(16)
    env._update_docking(level)
    assert (env.docking[stairs] == 0).all() and (env.docking[~stairs] == 1).all()
    pitched = np.where(np.arange(16) % 2 == 0, 0.15, -0.15)
    held = stairs.copy()
    held[:8] = False             # the first eight pitch now, the others stay level
    env._update_docking(np.where(held, 0.0, pitched))
    assert (env.docking[stairs & ~held] == 1).all() and (env.docking[held] == 0).all()
    assert env.pop_episode_log()["dock_stairs_req_pitch"] == pytest.approx(0.15)
    for _ in range(int(cfg.riser_wait_s / env.dt) + 2):
        env._update_docking(level)
    assert (env.docking[held] == 1).all()
    # a step's episode log says how the episodes on the steps ended
    env.reset_idx(np.arange(16))
    env.step(np.zeros((16, 12)))
    env._log_episodes(np.arange(16), np.arange(16) < 4)
    log = env.pop_episode_log()
    assert log["dock_stairs_fell"] == pytest.approx(np.mean((np.arange(16) < 4)[stairs]))
    assert log["dock_stairs_fell_1s"] == 0.0      # D = 0 on each at that moment


def test_episodes_without_docking_walk_on_slope_flanks_with_d_0():
    """slope_walk_prob places the episodes that have no docking request on the slope flanks, and
    they keep D = 0 there; dock_slope_prob alone leaves them on their curriculum tiles."""
    cols = ["slope", "stairs_up", "rough_slope"]
    base = dict(num_envs=16, num_models=1, terrain="curriculum", levels=4, columns=cols,
                dock_episode_prob=0.0, dock_episode_prob_early=0.0, dock_slope_max_level=3, randomise=False)
    env = AliengoEnv(EnvConfig(**base, dock_slope_prob=1.0), seed=1, nthread=1)
    assert not env.on_flank.any()
    env = AliengoEnv(EnvConfig(**base, slope_walk_prob=1.0), seed=1, nthread=1)
    assert env.on_flank.all() and not env.dock_enabled.any()
    ref = env.terrain_gravity(env._quantities())
    assert (np.linalg.norm(ref, axis=1) > 0.05).all(), ref   # sloped ground under every robot
    for _ in range(200):
        env.step(np.zeros((16, 12)))
        assert (env.docking == 0.0).all()


def test_terrain_plane_reference_follows_the_slope():
    """The D = 0 orientation prior's reference is the gravity a trunk parallel to the ground would
    measure: nose-up facing uphill, nose-down facing downhill, rolled when the slope is to one side.
    With D = 0 a trunk parallel to the incline costs nothing and a level one does; with D = 1 the
    prior is off (r_HA asks for level)."""
    hmap = T.fig5_terrain("slope", 10.0)
    yaws = np.array([0.0, np.pi, np.pi / 2])
    cfg = EnvConfig(num_envs=3, num_models=1, terrain="custom", randomise=False, default_start_prob=1.0)
    cfg.rewards.follow_terrain = -10.0
    env = AliengoEnv(cfg, seed=0, nthread=1, hmap=hmap, spawn_xy=(4.0, hmap.y0 + hmap.size_y / 2), spawn_yaw=yaws)
    q = env._quantities()
    ref = env.terrain_gravity(q)
    s = np.sin(np.radians(10.0))
    assert np.allclose(ref, [[-s, 0.0], [s, 0.0], [0.0, s]], atol=0.01), ref
    env.docking[:] = 0.0
    parallel = dict(q, grav=np.concatenate([ref, -np.sqrt(1 - (ref ** 2).sum(1, keepdims=True))], 1))
    level = dict(q, grav=np.tile([0.0, 0.0, -1.0], (3, 1)))
    assert np.allclose(env._rewards(parallel)[1]["follow_terrain"], 0.0)
    dead_zone = cfg.rewards.ha_delta
    assert np.allclose(env._rewards(level)[1]["follow_terrain"], -10.0 * (s ** 2 - dead_zone) * env.dt, rtol=0.05)
    env.docking[:] = 1.0
    assert np.allclose(env._rewards(level)[1]["follow_terrain"], 0.0)
    # its own dead zone, when given, replaces r_HA's: a trunk 2 degrees off the plane is free
    # under r_HA's (1.8 degrees) only just, and pays under a 1 degree one
    env.docking[:] = 0.0
    two_deg = np.radians(2.0)
    off = dict(q, grav=np.concatenate([ref + [[np.sin(two_deg), 0.0]] * 3, -np.ones((3, 1))], 1))
    cfg.rewards.follow_delta = np.sin(np.radians(1.0)) ** 2
    small = env._rewards(off)[1]["follow_terrain"]
    assert np.allclose(small, -10.0 * (np.sin(two_deg) ** 2 - cfg.rewards.follow_delta) * env.dt, rtol=0.05), small
    cfg.rewards.follow_delta = 0.01
    assert np.allclose(env._rewards(off)[1]["follow_terrain"], 0.0)


def test_zero_command_penalises_base_speed_for_either_d():
    """A robot told to stand that still moves pays for its speed, docking or not; a walking one
    does not."""
    cfg = EnvConfig(num_envs=4, num_models=1, terrain="flat", randomise=False, default_start_prob=1.0)
    cfg.rewards.stand_vel = -1.0
    env = AliengoEnv(cfg, seed=0, nthread=1)
    q = env._quantities()
    vel = np.zeros((4, 3))
    vel[:, 0] = 0.2
    env.commands[:] = [[0, 0, 0], [0, 0, 0], [0.5, 0, 0], [0, 0, 0.5]]
    env.docking[:] = [0.0, 1.0, 0.0, 1.0]
    terms = env._rewards(dict(q, vel_b=vel))[1]
    assert np.allclose(terms["stand_vel"], [-0.2 * env.dt, -0.2 * env.dt, 0.0, 0.0])


def test_zero_command_penalises_every_foot_in_the_air_for_either_d():
    """Told to stand, a robot pays per foot off the ground, docking or not (a trot in place
    creeps downhill); a walking or turning one does not."""
    cfg = EnvConfig(num_envs=4, num_models=1, terrain="flat", randomise=False, default_start_prob=1.0)
    cfg.rewards.stand_air = -0.5
    env = AliengoEnv(cfg, seed=0, nthread=1)
    q = env._quantities()
    contact = np.array([[True, False, False, True], [True, True, True, True],
                        [True, False, False, True], [False, True, True, False]])
    env.commands[:] = [[0, 0, 0], [0, 0, 0], [0.5, 0, 0], [0, 0, 0.5]]
    env.docking[:] = [1.0, 0.0, 0.0, 1.0]
    terms = env._rewards(dict(q, contact=contact))[1]
    assert np.allclose(terms["stand_air"], [-1.0 * env.dt, 0.0, 0.0, 0.0])


def test_docking_pays_for_its_speed_error_linearly():
    """With D = 1 a robot 0.1 m/s short of its command pays 0.1 x the weight (an exponential
    reward would barely notice); with D = 0 the term is off."""
    cfg = EnvConfig(num_envs=3, num_models=1, terrain="flat", randomise=False, default_start_prob=1.0)
    cfg.rewards.dock_track = -2.0
    env = AliengoEnv(cfg, seed=0, nthread=1)
    q = env._quantities()
    vel = np.zeros((3, 3))
    vel[:, 0] = [0.2, 0.3, 0.2]
    env.commands[:] = [[0.3, 0, 0], [0.3, 0, 0], [0.3, 0, 0]]
    env.docking[:] = [1.0, 1.0, 0.0]
    terms = env._rewards(dict(q, vel_b=vel))[1]
    assert np.allclose(terms["dock_track"], [-0.2 * env.dt, 0.0, 0.0])


def test_turning_in_place_pays_for_its_yaw_rate_error_linearly():
    """A robot told to turn in place at 0.5 rad/s that stands still pays 0.5 x the weight, with
    either D; one that turns at the command pays nothing, nor does a walking one."""
    cfg = EnvConfig(num_envs=4, num_models=1, terrain="flat", randomise=False, default_start_prob=1.0)
    cfg.rewards.turn_track = -2.0
    env = AliengoEnv(cfg, seed=0, nthread=1)
    q = env._quantities()
    omega = np.zeros((4, 3))
    omega[:, 2] = [0.0, 0.0, 0.5, 0.0]
    env.commands[:] = [[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0.5], [0.5, 0, 0.5]]
    env.docking[:] = [0.0, 1.0, 0.0, 0.0]
    terms = env._rewards(dict(q, omega_b=omega))[1]
    assert np.allclose(terms["turn_track"], [-1.0 * env.dt, -1.0 * env.dt, 0.0, 0.0])


def test_walking_pays_for_its_sideways_speed_error_linearly():
    """A robot told to walk forward that slides sideways at 0.2 m/s pays 0.2 x the weight, with
    either D; one that walks straight pays nothing, nor does one turning in place or standing."""
    cfg = EnvConfig(num_envs=5, num_models=1, terrain="flat", randomise=False, default_start_prob=1.0)
    cfg.rewards.side_track = -2.0
    env = AliengoEnv(cfg, seed=0, nthread=1)
    q = env._quantities()
    vel = np.zeros((5, 3))
    vel[:, 1] = [-0.2, 0.2, 0.0, -0.2, -0.2]
    env.commands[:] = [[0.5, 0, 0], [0.3, 0, 0], [0.5, 0, 0], [0, 0, 0.5], [0, 0, 0]]
    env.docking[:] = [0.0, 1.0, 0.0, 0.0, 0.0]
    terms = env._rewards(dict(q, vel_b=vel))[1]
    assert np.allclose(terms["side_track"], [-0.4 * env.dt, -0.4 * env.dt, 0.0, 0.0, 0.0])


def test_a_robot_that_stood_is_told_to_turn_in_place_and_its_stand_is_short():
    """With turn_after_stand_prob 1, every episode past its start whose command was zero turns in
    place at its next command (0.2 rad/s or more); a zero command lasts stand_cmd_s, the others the
    resample period."""
    cfg = EnvConfig(num_envs=64, num_models=1, terrain="flat", randomise=False, stand_prob=0.5,
                    turn_prob=0.0, turn_after_stand_prob=1.0, stand_cmd_s=(2.0, 4.0))
    env = AliengoEnv(cfg, seed=0, nthread=1)
    ids = np.arange(64)
    env.docking[:] = 0.0
    env.dock_enabled[:] = False
    env.heading_mode[:] = False
    env.ep_len[:] = 100
    env.commands[:] = 0.0
    env.commands[32:, 0] = 0.5
    env._resample_commands(ids)
    turned = env.commands[:32]
    assert np.all(turned[:, :2] == 0.0) and np.all(np.abs(turned[:, 2]) >= 0.2)
    assert np.allclose(env.cmd_timer[:32], cfg.command_resample_s)
    still = ~(env.commands[32:] != 0.0).any(1)
    assert still.any() and (~still).any()
    assert np.all((env.cmd_timer[32:][still] >= 2.0) & (env.cmd_timer[32:][still] <= 4.0))
    assert np.allclose(env.cmd_timer[32:][~still], cfg.command_resample_s)


def test_a_swinging_foot_pays_for_its_height_error_above_the_terrain_under_it():
    """A foot in the air at the target height above the ground under it pays nothing, one lower
    pays its squared shortfall, over a step as on flat ground; feet in contact and robots without
    a command pay nothing."""
    cfg = EnvConfig(num_envs=3, num_models=1, terrain="custom", randomise=False, default_start_prob=1.0)
    cfg.rewards.feet_swing_height = -10.0
    hmap = T.fig5_terrain("stairs")
    env = AliengoEnv(cfg, seed=0, nthread=1, hmap=hmap, spawn_xy=(0.0, 0.0), spawn_yaw=0.0)
    q = env._quantities()
    feet = np.zeros((3, 4, 3))
    feet[:, :, 0] = 0.3                        # on the flat before the steps
    ground = float(env.hmap.height_at(np.array([2.6]), np.array([0.0]))[0])
    assert ground > 0.05                       # x = 2.6 m is on a step
    feet[0, 0] = [2.6, 0.0, ground + 0.13]     # env 0: FR swings at the target above the step
    feet[1, 0] = [2.6, 0.0, ground + 0.03]     # env 1: FR swings 10 cm short of it
    feet[2, 0] = [0.3, 0.0, 0.03]              # env 2: the same shortfall, but no command
    contact = np.ones((3, 4), bool)
    contact[:, 0] = False
    env.commands[:] = [[0.5, 0, 0], [0.5, 0, 0], [0, 0, 0]]
    terms = env._rewards(dict(q, foot_pos=feet, contact=contact))[1]
    np.testing.assert_allclose(terms["feet_swing_height"], [0.0, -10.0 * 0.1 ** 2 * env.dt, 0.0], atol=1e-9)


def test_a_touchdown_pays_for_how_far_its_swing_stayed_under_the_target_height():
    """At touchdown a foot pays the shortfall (m) of its swing's highest point above the ground
    under it: nothing for a swing that cleared the target over a step, 5 cm short pays 0.05; a
    robot standing on all four feet pays nothing, nor one without a command."""
    cfg = EnvConfig(num_envs=4, num_models=1, terrain="custom", randomise=False, default_start_prob=1.0)
    cfg.rewards.feet_swing_apex = -50.0
    hmap = T.fig5_terrain("stairs")
    env = AliengoEnv(cfg, seed=0, nthread=1, hmap=hmap, spawn_xy=(0.0, 0.0), spawn_yaw=0.0)
    q = env._quantities()
    ground = float(env.hmap.height_at(np.array([2.6]), np.array([0.0]))[0])
    assert ground > 0.05                       # x = 2.6 m is on a step
    env.commands[:] = [[0.5, 0, 0], [0.5, 0, 0], [0.5, 0, 0], [0, 0, 0]]
    swinging = np.array([True, True, False, True])   # env 2 stands on all four feet
    top = np.array([0.13, 0.08, 0.0, 0.08])          # the swing's highest lift above the ground

    def step(lift_m, in_air):
        feet = np.zeros((4, 4, 3))
        feet[:, :, 0] = 0.3
        feet[:, 0] = [2.6, 0.0, 0.0]
        feet[:, 0, 2] = ground + lift_m
        contact = np.ones((4, 4), bool)
        contact[:, 0] = ~(swinging & in_air)
        return env._rewards(dict(q, foot_pos=feet, contact=contact))[1]["feet_swing_apex"]

    for lift in (0.5 * top, top, 0.5 * top):         # lift-off, the top, coming down
        assert np.all(step(lift, True) == 0.0)        # nothing is paid in the air
    paid = step(np.full(4, 0.013), False)            # touchdown on the step
    np.testing.assert_allclose(paid, [0.0, -50.0 * 0.05 * env.dt, 0.0, 0.0], atol=1e-9)
    assert np.all(step(np.full(4, 0.013), False) == 0.0)   # once per touchdown


def test_joint_speed_beyond_the_deployments_limit_is_paid_for_at_its_fastest_physics_step():
    """The calf's limit is 15.89 rad/s (config/aliengo.toml): 0.9 of it is free; the excess of
    the fastest of the 4 physics steps is paid, per joint and either sign."""
    cfg = EnvConfig(num_envs=2, num_models=1, terrain="flat", randomise=False, default_start_prob=1.0)
    cfg.rewards.dof_vel_limits = -1.0
    env = AliengoEnv(cfg, seed=0, nthread=1)
    assert M.DQ_LIMITS_SDK[2] == pytest.approx(15.89)
    env.out_state[:] = 0.0
    env.out_state[0, 1, 26 + 2] = -16.0           # env 0: FR calf, one physics step, backwards
    env.out_state[0, 3, 26 + 2] = 5.0
    env.out_state[1, :, 26 + 1] = 0.9 * 20.0      # env 1: FR thigh at 0.9 of its limit: free
    q = env._quantities()
    terms = env._rewards(q)[1]
    np.testing.assert_allclose(terms["dof_vel_limits"], [-(16.0 - 0.9 * 15.89) * env.dt, 0.0], atol=1e-9)


def test_a_joint_beyond_its_speed_limit_for_10_ms_ends_the_episode_as_the_supervisor_would():
    """Two physics steps in a row beyond the limit end it, also across two policy steps; one
    alone, or two apart, does not; without trip_joint_speed nothing ends."""
    cfg = EnvConfig(num_envs=4, num_models=1, terrain="flat", randomise=False, default_start_prob=1.0,
                    trip_joint_speed=True)
    env = AliengoEnv(cfg, seed=0, nthread=1)
    calf = 26 + 2
    env.out_state[:] = 0.0
    env.out_state[0, 1:3, calf] = 16.5            # 2 in a row
    env.out_state[1, 1, calf] = -16.5             # 1 alone
    env.out_state[1, 3, calf] = -16.5             # ... and 1 more, 2 apart
    env.out_state[2, 3, calf] = 16.5              # the last physics step: continues below
    env.out_state[3, :, 26] = 19.9                # a hip under its 20 rad/s
    q = env._quantities()
    env._rewards(q)
    done, timeout = env._terminations(q)
    assert list(done & ~timeout) == [True, False, False, False]
    env.out_state[:] = 0.0
    env.out_state[2, 0, calf] = 16.5              # env 2's second in a row, across the boundary
    env.out_state[1, 0, calf] = -16.5             # env 1: its run ended at step 3 ... continues
    q = env._quantities()
    env._rewards(q)
    done, timeout = env._terminations(q)
    assert list(done & ~timeout) == [False, True, True, False]
    off = AliengoEnv(EnvConfig(num_envs=1, num_models=1, terrain="flat", randomise=False,
                               default_start_prob=1.0), seed=0, nthread=1)
    off.out_state[:] = 0.0
    off.out_state[0, :, calf] = 30.0
    q = off._quantities()
    off._rewards(q)
    assert not (off._terminations(q)[0]).any()


def test_tilt_weight_ramps_up_over_the_first_second_of_docking():
    """Right after D = 1 a tilted trunk costs what it does with D = 0, half-way through the ramp
    the mean of both weights, after it the full D = 1 weight; the ramp restarts with each request."""
    cfg = EnvConfig(num_envs=3, num_models=1, terrain="flat", randomise=False, default_start_prob=1.0)
    w = cfg.rewards
    w.ha_alpha0, w.ha_alpha1, w.ha_beta0, w.ha_beta1, w.ha_delta, w.ha_ramp_s = 0.0, 100.0, 0.0, 0.0, 0.0, 1.0
    env = AliengoEnv(cfg, seed=0, nthread=1)
    env.commands[:] = 0.0
    env.docking[:] = 1.0
    env.since_dock_on[:] = [0.0, 0.5, 2.0]
    q = env._quantities()
    tilted = dict(q, grav=np.tile([0.1, 0.0, -np.sqrt(0.99)], (3, 1)))
    assert np.allclose(env._rewards(tilted)[1]["r_ha"], -np.array([0.0, 50.0, 100.0]) * 0.01 * env.dt)
    env.step(np.zeros((3, 12)))
    assert np.allclose(env.since_dock_on, [0.02, 0.52, 2.02])
    env.docking[:] = 0.0
    env.step(np.zeros((3, 12)))
    assert np.all(env.since_dock_on == 0.0)


def test_targets_are_clamped_where_the_deployment_clamps_them():
    """The training environment clamps joint targets to the deployment's target limits (the SDK
    range, 2 x stop_margin_rad inside the mechanical stops, from config/aliengo.toml): a policy
    that learnt to push its calf targets up to the SDK's -0.611 would be cut off at -0.746 on the
    robot."""
    import tomllib
    j = tomllib.loads((_ROOT / "config" / "aliengo.toml").read_text())["joints"]
    m = 2 * j["stop_margin_rad"]
    left = [(max(lo, mlo + m), min(hi, mhi - m)) for (lo, hi), (mlo, mhi) in
            [(j["hip_limits_rad"], j["mech_hip_limits_rad"]), (j["thigh_limits_rad"], j["mech_thigh_limits_rad"]),
             (j["calf_limits_rad"], j["mech_calf_limits_rad"])]]
    right = [(-left[0][1], -left[0][0])] + left[1:]
    want = np.array(right + left + right + left)   # SDK order FR, FL, RR, RL
    np.testing.assert_allclose(M.TARGET_LIMITS_SDK, want, atol=1e-9)
    cfg = EnvConfig(num_envs=2, num_models=1, terrain="flat", randomise=False, default_start_prob=1.0)
    env = AliengoEnv(cfg, seed=0, nthread=1)
    env.step(np.full((2, 12), 100.0))   # every target pushed past its upper limit
    np.testing.assert_allclose(env.target_sdk, np.tile(want[:, 1], (2, 1)))
    assert np.isclose(env.target_sdk[0, 2], -0.746)


def test_training_options_set_their_fields_and_leave_the_rest_alone():
    """Each environment option of `train` lands in the field of the same name; options left out
    keep EnvConfig's defaults (a resumed run is not silently reconfigured)."""
    from tools.train import train as TR
    base = TR.make_env_config(TR.parser().parse_args(["--run-dir", "x"]), "flat")
    assert base == EnvConfig(num_envs=base.num_envs, num_models=base.num_models, terrain="flat")
    scalars = [n for n in TR.ENV_OPTIONS + TR.REWARD_OPTIONS
               if n not in TR.PAIR_OPTIONS + TR.FLAG_OPTIONS + ("columns",)]
    argv = ["--run-dir", "x"]
    for i, name in enumerate(scalars):
        argv += ["--" + name.replace("_", "-"), str(i + 2)]
    argv += ["--" + name.replace("_", "-") for name in TR.FLAG_OPTIONS]
    for i, name in enumerate(TR.PAIR_OPTIONS):
        argv += ["--" + name.replace("_", "-"), str(i + 0.5), str(i + 1.5)]
    argv += ["--columns", "rough", "stairs_up"]
    cfg = TR.make_env_config(TR.parser().parse_args(argv), "flat")
    for i, name in enumerate(scalars):
        target = cfg if name in TR.ENV_OPTIONS else cfg.rewards
        assert getattr(target, name) == i + 2, name
    for i, name in enumerate(TR.PAIR_OPTIONS):
        assert getattr(cfg, name) == (i + 0.5, i + 1.5), name
    assert cfg.columns == ["rough", "stairs_up"]
    for name in TR.FLAG_OPTIONS:
        assert getattr(cfg, name) is True and getattr(base, name) is False, name


# ----------------------------------------------------------------------------- the open curriculum

def _tile(tt, level, col):
    n = int(round(T.TILE / T.RES))
    nb = int(round(T.BORDER / T.RES))
    return tt.hmap.heights[nb + col * n: nb + (col + 1) * n, nb + level * n: nb + (level + 1) * n]


def _ground_z(model, data, x, y):
    """Height of the first terrain surface straight below (x, y), by a ray from 5 m up."""
    gid = np.zeros(1, np.int32)
    dist = mujoco.mj_ray(model, data, np.array([x, y, 5.0]), np.array([0.0, 0.0, -1.0]), None, 1, -1, gid)
    return 5.0 - dist


def test_stair_risers_are_vertical_and_the_treads_where_the_height_map_says():
    """--stair-risers: on both stair kinds the ground MuJoCo collides with is at the height map's
    tread heights mid-tread, and a riser is a step within 2 cm (the height field's is a 0.1 m
    ramp); the height map that answers queries is the same as without risers."""
    kw = dict(num_envs=2, num_models=1, terrain="curriculum", levels=3, columns=["stairs_up", "stairs_down"],
              randomise=False, stairs_m=(0.05, 0.20))
    env = AliengoEnv(EnvConfig(stair_risers=True, **kw), seed=0, nthread=1)
    ramp = AliengoEnv(EnvConfig(**kw), seed=0, nthread=1)
    np.testing.assert_array_equal(env.hmap.heights, ramp.hmap.heights)
    assert env.terrain.boxes is not None and ramp.terrain.boxes is None
    m, d = env.models[0], mujoco.MjData(env.models[0])
    mr, dr = ramp.models[0], mujoco.MjData(ramp.models[0])
    mujoco.mj_forward(m, d)
    mujoco.mj_forward(mr, dr)
    for lv, col in ((2, 0), (2, 1), (1, 0)):
        cx, cy = env.terrain.tile_centre(lv, col)
        for j in (0, 3, 7):                     # mid-tread of ring j (0 = outermost), on the -x side
            x = cx - T.TILE / 2 + T.STEP_WIDTH * (j + 0.5)
            want = float(env.hmap.height_at(np.array([x]), np.array([cy + 0.31]))[0])
            assert abs(_ground_z(m, d, x, cy + 0.31) - want) < 1e-3, (lv, col, j)
        # the riser between ring 2 and ring 3: 1 cm either side of it
        xr = cx - T.TILE / 2 + T.STEP_WIDTH * 3
        outer, inner = _ground_z(m, d, xr - 0.01, cy + 0.31), _ground_z(m, d, xr + 0.01, cy + 0.31)
        step = float(env.scale.at(lv, 3)["step"])
        assert abs(abs(inner - outer) - step) < 1e-3, (lv, col, inner, outer)
        ramp_jump = abs(_ground_z(mr, dr, xr + 0.01, cy + 0.31) - _ground_z(mr, dr, xr - 0.01, cy + 0.31))
        assert ramp_jump < 0.5 * step, (lv, col, ramp_jump)
    # the height field's drop to a pit's floor stays under the outer ring: at the tile's edge the
    # ground is the border's height
    cx, cy = env.terrain.tile_centre(1, 0)
    assert abs(_ground_z(m, d, cx - T.TILE / 2 + 0.02, cy + 0.31)) < 1e-3
    assert abs(_ground_z(m, d, cx - T.TILE / 2 - 0.02, cy + 0.31)) < 1e-3
    # tiles of other kinds collide where the height map says
    tt = T.training_terrain(3, ["slope", "stairs_up"], scale=T.Scale((0.05, 0.2), (3, 25), (0.01, 0.05)), risers=True)
    n, nb = int(round(T.TILE / T.RES)), int(round(T.BORDER / T.RES))
    slope_rows = slice(nb, nb + n)
    np.testing.assert_array_equal(tt.collision.heights[slope_rows], tt.hmap.heights[slope_rows])
    assert tt.hmap.heights[slope_rows].max() > 0.1


def test_stair_treads_drawn_per_tile_are_where_the_risers_are():
    """--stair-tread-m: each stair tile has its own tread in the range; the collision ground has its
    risers a whole step high at that tile's multiples of the tread (and none mid-tread), the height
    map agrees mid-tread, and the slope tiles are the same as without the option."""
    kw = dict(num_envs=2, num_models=1, terrain="curriculum", levels=4, columns=["slope", "stairs_up", "stairs_down"],
              randomise=False, stairs_m=(0.05, 0.20), slope_deg=(3.0, 25.0), stair_risers=True)
    env = AliengoEnv(EnvConfig(stair_tread_m=(0.25, 0.45), **kw), seed=0, nthread=1)
    plain = AliengoEnv(EnvConfig(**kw), seed=0, nthread=1)
    treads = env.terrain.treads[1:, 1:]
    assert ((treads >= 0.25) & (treads <= 0.45)).all() and np.ptp(treads) > 0.02, treads
    assert (plain.terrain.treads[1:, 1:] == T.STEP_WIDTH).all() and (env.terrain.treads[:, 0] == 0).all()
    n, nb = int(round(T.TILE / T.RES)), int(round(T.BORDER / T.RES))
    np.testing.assert_array_equal(env.hmap.heights[nb:nb + n], plain.hmap.heights[nb:nb + n])
    m, d = env.models[0], mujoco.MjData(env.models[0])
    mujoco.mj_forward(m, d)
    for lv in (1, 3):
        for col in (1, 2):
            tread = env.terrain.treads[lv, col]
            step = float(env.scale.at(lv, 4)["step"])
            cx, cy = env.terrain.tile_centre(lv, col)
            for j in (1, 2, 4):                 # the riser into ring j, on the -x side
                xr = cx - T.TILE / 2 + tread * j
                jump = abs(_ground_z(m, d, xr + 0.01, cy + 0.31) - _ground_z(m, d, xr - 0.01, cy + 0.31))
                assert abs(jump - step) < 1e-3, (lv, col, j, tread, jump)
                xm = xr + tread / 2             # mid-tread: flat, at the height map's height
                flat = abs(_ground_z(m, d, xm + 0.05, cy + 0.31) - _ground_z(m, d, xm - 0.05, cy + 0.31))
                assert flat < 1e-6, (lv, col, j, flat)
                want = float(env.hmap.height_at(np.array([xm]), np.array([cy + 0.31]))[0])
                assert abs(_ground_z(m, d, xm, cy + 0.31) - want) < 1e-3, (lv, col, j)


def test_terrain_scale_says_what_a_level_is():
    """Stairs from 5 cm at level 1 to 20 cm at the top, slopes to 25 degrees, rough ground with
    its noise amplitude; level 0 flat; without a scale, the legacy one (0.20 m x level / top)."""
    cols = ["stairs_up", "stairs_down", "slope", "rough"]
    sc = T.Scale(step_m=(0.05, 0.20), slope_deg=(3.0, 25.0), rough_m=(0.01, 0.05))
    tt = T.training_terrain(levels=10, columns=cols, seed=0, scale=sc)
    for lv, step in ((1, 0.05), (5, 0.05 + 4 / 8 * 0.15), (9, 0.20)):
        for col in (0, 1):
            rises = np.abs(np.diff(_tile(tt, lv, col)[40]))
            np.testing.assert_allclose(rises[rises > 1e-9].max(), step, atol=1e-9)
        grad = np.abs(np.diff(_tile(tt, lv, 2)[40, 5:25])) / T.RES
        want = np.tan(np.radians(3.0)) + (lv - 1) / 8 * (np.tan(np.radians(25.0)) - np.tan(np.radians(3.0)))
        np.testing.assert_allclose(grad, want, rtol=1e-6)
    rough = _tile(tt, 9, 3)
    assert 0.04 < np.abs(rough).max() <= 0.05 and abs(rough.mean()) < 0.01
    assert np.all(_tile(tt, 0, 0) == 0) and np.all(_tile(tt, 0, 3) == 0)
    legacy = T.training_terrain(levels=10, columns=cols, seed=0, scale=T.Scale.legacy(10))
    np.testing.assert_allclose(legacy.hmap.heights, T.training_terrain(levels=10, columns=cols, seed=0).hmap.heights,
                               atol=1e-12)
    # the environment builds its terrain from its configuration's scale
    env = AliengoEnv(EnvConfig(num_envs=2, num_models=1, terrain="curriculum", levels=10, columns=cols,
                               stairs_m=(0.05, 0.20), slope_deg=(3.0, 25.0), rough_m=(0.01, 0.05),
                               randomise=False), seed=0, nthread=1)
    np.testing.assert_allclose(env.hmap.heights, tt.hmap.heights)


def _curriculum_env(n=8, **kw):
    cfg = EnvConfig(num_envs=n, num_models=1, terrain="curriculum", levels=10,
                    columns=["stairs_up", "slope"], randomise=False, **kw)
    env = AliengoEnv(cfg, seed=0, nthread=1)
    env.terrain_unlocked = True
    env.max_level = 9
    return env


def test_levels_move_by_legged_gyms_rule_conditioned_on_d():
    """Up past half a tile; down under half the commanded distance; a docking episode moves its
    own level, only up if it held the trunk level, never above the env's D = 0 level; episodes
    placed on a flank or the flat row leave the levels alone."""
    env = _curriculum_env(8)
    ids = np.arange(8)
    env.level[:] = 4
    env.dock_level[:] = [2, 2, 2, 2, 2, 2, 4, 2]
    env.dock_enabled[:] = [False, False, False, True, True, True, True, False]
    env.max_dist[:] = [4.5, 3.0, 1.0, 4.5, 4.5, 1.0, 4.5, 4.5]
    env.cmd_reach[:] = [6.0, 5.0, 6.0, 3.0, 3.0, 6.0, 3.0, 6.0]
    env.dock_time[:] = 3.0
    env.dock_tilt[:] = [0, 0, 0, 0.001 * 3, 0.01 * 3, 0, 0, 0]
    env.on_flank[:] = False
    env.on_flat[:] = False
    env.on_flank[7] = True
    env.whole[:] = False                         # the first, partial episodes do not count
    env._curriculum(ids)
    assert (env.level == 4).all() and env.pop_episode_log() == {}
    env.whole[:] = True
    env._curriculum(ids)
    assert list(env.level) == [5, 4, 3, 4, 4, 4, 4, 4]
    #  D = 0: up, stays (3 m of a 5 m command), down; docking: up (levelled), stays (tilted),
    #  down, capped at the D = 0 level; on a flank: unchanged
    assert list(env.dock_level) == [2, 2, 2, 3, 2, 1, 4, 2]
    log = env.pop_episode_log()
    assert np.isclose(log["level_up_d0"], 1 / 3) and np.isclose(log["level_down_d0"], 1 / 3)
    assert np.isclose(log["level_up_d1"], 2 / 4) and np.isclose(log["level_down_d1"], 1 / 4)
    # the docking level follows the D = 0 level down
    env.dock_enabled[:] = False
    env.on_flank[:] = False
    env.max_dist[:] = 0.0
    env.cmd_reach[:] = 6.0
    env._curriculum(ids)
    assert (env.level == [4, 3, 2, 3, 3, 3, 3, 3]).all() and (env.dock_level <= env.level).all()


def test_a_fall_counts_the_commanded_distance_to_the_episodes_end():
    env = _curriculum_env(2)
    env.commands[:] = [[0.5, 0.0, 0.0], [0.5, 0.0, 0.0]]
    env.cmd_disp[:] = 0.0
    env.cmd_reach[:] = 0.0
    env.ep_len[:] = env.max_ep - 500          # 10 s left
    env.origin[:] = env.state[:, 1:3] - [3.0, 4.0]
    env.max_dist[:] = [1.0, 6.0]
    env._track_distances(np.array([True, False]))
    np.testing.assert_allclose(env.cmd_reach, [0.5 * env.dt + 0.5 * 10.0, 0.5 * env.dt])
    np.testing.assert_allclose(env.max_dist, [5.0, 6.0])    # the furthest it got


def test_terrain_commands_walk_forward_along_one_heading():
    """terrain_cmd_prob 1: every episode on its curriculum tile walks forward (from 0.3 m/s with
    D = 0, 0.1-0.3 with D = 1), no side step, and its yaw command turns it back to its heading."""
    env = _curriculum_env(64, terrain_cmd_prob=1.0, stand_prob=0.5, dock_episode_prob=0.5,
                          dock_episode_prob_early=0.5, dock_start_prob=1.0, slope_walk_prob=0.3)
    env.cmd_progress = 1.0
    env.reset_idx(np.arange(64))
    hm = env.heading_mode
    assert (hm == ~env.on_flank).all() and hm.sum() > 20
    d1 = env.docking > 0.5
    assert (env.commands[hm & ~d1, 0] >= 0.3).all() and (env.commands[hm & ~d1, 0] <= 1.0).all()
    assert (env.commands[hm & d1, 0] >= 0.1).all() and (env.commands[hm & d1, 0] <= 0.3).all()
    assert (env.commands[hm, 1] == 0).all()
    env.heading[:] = env._yaw() + 0.3           # to its left: turn left, at most the limit
    env._steer()
    want = np.where(d1, np.minimum(0.5 * 0.3, env.cfg.dock_wz), 0.5 * 0.3)
    np.testing.assert_allclose(env.commands[hm, 2], want[hm], atol=1e-9)
    off = _curriculum_env(16)
    assert not off.heading_mode.any()


def test_flank_commands_walk_the_incline_along_one_heading():
    """flank_cmd_prob 1: every episode placed on a slope flank walks forward along one heading,
    a docking one at 0.1-0.3 m/s (it is not left to stand still while it levels)."""
    env = _curriculum_env(64, flank_cmd_prob=1.0, stand_prob=1.0, dock_episode_prob=0.5,
                          dock_episode_prob_early=0.5, dock_start_prob=1.0, dock_slope_prob=1.0,
                          slope_walk_prob=1.0)
    env.cmd_progress = 1.0
    env.reset_idx(np.arange(64))
    assert env.on_flank.all()
    assert env.heading_mode.all()
    d1 = env.docking > 0.5
    assert d1.sum() > 10 and (~d1).sum() > 10
    assert (env.commands[d1, 0] >= 0.1).all() and (env.commands[d1, 0] <= 0.3).all()
    assert (env.commands[~d1, 0] >= 0.3).all()
    assert (env.commands[:, 1] == 0).all()
    # without it, flank episodes keep the random commands (here all zero: stand_prob 1)
    off = _curriculum_env(64, stand_prob=1.0, dock_slope_prob=1.0, slope_walk_prob=1.0)
    off.reset_idx(np.arange(64))
    assert off.on_flank.all() and not off.heading_mode.any()
    assert (off.commands == 0).all()


def test_walking_flank_episodes_stop_after_a_walk_and_stay_stopped():
    """flank_stop_prob 1: at the start a flank episode walks along its heading; at its next
    command resample it stops (a zero command, and no heading hold turns it), and stays stopped
    at later resamples; without the option it walks on."""
    for p_stop, stops in ((1.0, True), (0.0, False)):
        env = _curriculum_env(16, flank_cmd_prob=1.0, flank_stop_prob=p_stop, stand_prob=0.0,
                              dock_episode_prob=0.0, dock_episode_prob_early=0.0,
                              dock_slope_prob=1.0, slope_walk_prob=1.0)
        env.cmd_progress = 1.0
        env.reset_idx(np.arange(16))
        assert env.heading_mode.all() and (env.commands[:, 0] >= 0.3).all()   # walking at first
        env.ep_len[:] = 500                                                    # 10 s later
        env.heading[:] = env._yaw() + 0.5                                      # off its heading
        for _ in range(2):
            env._resample_commands(np.arange(16))
            env._steer()
            if stops:
                assert env.stopped.all() and (env.commands == 0).all()
            else:
                assert not env.stopped.any() and (env.commands[:, 0] >= 0.3).all()
                assert (env.commands[:, 2] > 0).all()                          # turning back
        env.reset_idx(np.arange(16))
        assert not env.stopped.any() and (env.commands[:, 0] >= 0.3).all()     # a new episode walks


def test_flat_share_starts_on_the_flat_row_and_leaves_levels_alone():
    env = _curriculum_env(16, flat_prob=1.0)
    env.whole[:] = True
    env.level[:] = 6
    env.dock_level[:] = 3
    env.max_dist[:] = 0.0
    env.cmd_reach[:] = 6.0
    env.reset_idx(np.arange(16))
    assert env.on_flat.all()
    x = env.state[:, 1]
    assert ((x > 0.0) & (x < T.TILE)).all(), x       # row 0
    assert np.all(env.hmap.height_at(env.state[:, 1], env.state[:, 2]) == 0.0)
    env.reset_idx(np.arange(16))
    assert (env.level == 6).all() and (env.dock_level == 3).all()


def test_level_statistics_are_logged_per_type_and_resumed(tmp_path):
    env = _curriculum_env(8)
    env.level[:] = [1, 2, 3, 4, 5, 6, 7, 8]
    env.dock_level[:] = [0, 1, 2, 3, 4, 5, 6, 7]
    env.col[:] = [0, 0, 0, 0, 1, 1, 1, 1]
    st = env.level_stats()
    assert st == {"lvl/stairs_up": 2.5, "lvl_max/stairs_up": 4, "lvl_dock/stairs_up": 1.5,
                  "lvl/slope": 6.5, "lvl_max/slope": 8, "lvl_dock/slope": 5.5}
    runner = Runner(env, PPOConfig(steps_per_env=4, save_every=0), tmp_path)
    runner.learn(1, tmp_path / "log.jsonl", quiet=True)
    rec = json.loads((tmp_path / "log.jsonl").read_text().splitlines()[-1])
    assert {"lvl/stairs_up", "lvl_dock/slope", "lvl_max/slope"} <= set(rec)
    levels, dock, cols = env.level.copy(), env.dock_level.copy(), env.col.copy()
    ck = runner.save()
    r2 = Runner(_curriculum_env(8), PPOConfig(steps_per_env=4, save_every=0), tmp_path)
    r2.env.col[:] = 1 - cols
    r2.load(ck)
    assert (r2.env.level == levels).all() and (r2.env.dock_level == dock).all() and (r2.env.col == cols).all()
    from tools.train import plot
    assert plot.main([str(tmp_path), "--out", str(tmp_path / "c.png")]) == 0
    assert (tmp_path / "c.png").stat().st_size > 10_000
    series = plot.level_series(plot.load(tmp_path), "lvl_dock/")
    assert set(series) == {"stairs_up", "slope"} and len(series["slope"]) == 1


def test_a_runs_log_reads_its_compressed_stages_in_order_then_the_live_log(tmp_path):
    """Finished stages kept as log_<from>-<to>.jsonl.gz come first, by their first iteration
    (9 before 10, not as text), then log.jsonl."""
    import gzip
    from tools.train import plot
    def rows(*its):
        return "".join(json.dumps({"iter": i, "steps": i}) + "\n" for i in its).encode()
    (tmp_path / "log_10-11.jsonl.gz").write_bytes(gzip.compress(rows(10, 11)))
    (tmp_path / "log_9-9.jsonl.gz").write_bytes(gzip.compress(rows(9)))
    (tmp_path / "log.jsonl").write_bytes(rows(12))
    assert [r["iter"] for r in plot.load(tmp_path)] == [9, 10, 11, 12]
    (tmp_path / "log.jsonl").unlink()             # a stage just archived, none running
    assert [r["iter"] for r in plot.load(tmp_path)] == [9, 10, 11]


def test_reset_levels_draws_d0_and_docking_levels():
    from tools.train import train as TR
    env = _curriculum_env(200)
    TR.reset_levels(env, 2, np.random.default_rng(0))
    assert set(env.level) == {0, 1, 2} and (env.dock_level <= env.level).all() and env.dock_level.max() == 2


def test_checkpoints_pruned_and_latest_written(tmp_path):
    """--keep 2 --keep-every 4 with a checkpoint every iteration: the two newest, the multiples
    of 4 and model_latest.pt (the last iteration) stay; no temporary file is left. A numbered
    checkpoint this run did not write (an earlier stage's, kept on purpose) is left alone."""
    (tmp_path / "model_0.pt").write_bytes(b"an earlier stage's checkpoint")
    runner = Runner(_small_env(), PPOConfig(steps_per_env=2, save_every=1, keep=2, keep_every=4), tmp_path)
    runner.learn(9, None, quiet=True)
    assert sorted(p.name for p in tmp_path.glob("model_*")) == [
        "model_0.pt", "model_4.pt", "model_8.pt", "model_9.pt", "model_latest.pt"]
    assert (tmp_path / "model_0.pt").read_bytes() == b"an earlier stage's checkpoint"
    assert torch.load(tmp_path / "model_latest.pt", weights_only=True)["iter"] == 9
    assert not list(tmp_path.glob("*.tmp"))


def test_train_command_line_runs_resumes_and_keeps_the_terrain_options(tmp_path):
    """The command line end to end, in a subprocess (bounded): a short run with the open-curriculum
    options, then a resume from model_latest.pt with its levels drawn anew."""
    import subprocess
    import sys
    run = tmp_path / "run"
    common = [sys.executable, "-m", "tools.train.train", "--run-dir", str(run), "--num-envs", "4",
              "--num-models", "1", "--terrain", "curriculum", "--levels", "3", "--steps-per-env", "4",
              "--threads", "1", "--torch-threads", "1", "--save-every", "1", "--keep", "1", "--quiet",
              "--columns", "rough", "stairs_up", "--stairs-m", "0.05", "0.2", "--slope-deg", "3", "25",
              "--rough-m", "0.01", "0.05", "--flat-prob", "0.1", "--terrain-cmd-prob", "0.5",
              "--dock-level-tilt", "0.002"]
    env = {**__import__("os").environ, "OMP_NUM_THREADS": "1"}
    r = subprocess.run(common + ["--iters", "2"], cwd=_ROOT, capture_output=True, text=True, timeout=240, env=env)
    assert r.returncode == 0, r.stderr[-2000:]
    cfg = json.loads((run / "config.json").read_text())["env"]
    assert cfg["columns"] == ["rough", "stairs_up"] and cfg["stairs_m"] == [0.05, 0.2] and cfg["flat_prob"] == 0.1
    r = subprocess.run(common + ["--iters", "1", "--resume", str(run / "model_latest.pt"), "--reset-levels", "1"],
                       cwd=_ROOT, capture_output=True, text=True, timeout=240, env=env)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "at iteration 2" in r.stdout
    # --keep 1 prunes its own checkpoints only: the first stage's last (model_2) stays
    assert sorted(p.name for p in run.glob("model_*")) == ["model_2.pt", "model_3.pt", "model_latest.pt"]
    rows = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
    assert [x["iter"] for x in rows] == [1, 2, 3] and "lvl/stairs_up" in rows[-1]


def test_terrain_probe_judges_whole_episodes_per_type(tmp_path):
    """evaluate terrain: every robot's first whole episode on its level's tile is judged once, per
    type, with the run's own terrain scale."""
    from tools.train import evaluate as V
    runner = Runner(_small_env(), PPOConfig(steps_per_env=4, save_every=0), tmp_path)
    net = V.load_policy(runner.save(tmp_path / "model_0.pt"))
    run_cfg = {"columns": ["rough", "stairs_up", "rough"], "levels": 4, "stairs_m": [0.05, 0.2]}
    res = V.eval_terrain(net, tmp_path, run_cfg, levels=(2,), per_type=2)
    row = res["levels"]["2"]
    assert set(row) == {"terrain", "rough", "stairs_up"}
    assert np.isclose(row["terrain"]["step"], 0.125)
    for kind in ("rough", "stairs_up"):
        assert row[kind]["runs"] == 2 and 0 <= row[kind]["up"] + row[kind]["down"] <= 1
    assert set(res["highest_passed"]) == {"rough", "stairs_up"}
    saved = json.loads((tmp_path / "terrain.json").read_text())
    assert saved["per_type"] == 2 and saved["run_config"] is None and saved["stair_tread_m"] == T.STEP_WIDTH


def test_dock_steps_probe_places_docking_episodes_as_the_run_does(tmp_path):
    """evaluate docksteps: the run's docking episodes on its stairs columns' tiles, levels
    1..its --dock-stairs-max-level; every robot's first episode is counted once, in one of five
    outcomes; a run without stairs is refused."""
    from tools.train import evaluate as V
    runner = Runner(_small_env(), PPOConfig(steps_per_env=4, save_every=0), tmp_path)
    net = V.load_policy(runner.save(tmp_path / "model_0.pt"))
    run_cfg = {"columns": ["rough", "stairs_up", "stairs_down"], "levels": 4, "stairs_m": [0.05, 0.2],
               "dock_stairs_max_level": 2, "trip_joint_speed": True, "no_longer_a_field": 1,
               "rewards": {"ha_alpha1": 500.0}}
    res = V.eval_dock_steps(net, tmp_path, run_cfg, n=12, secs=1.0)
    assert set(res["columns"]) == {"stairs_up", "stairs_down"} and res["trip_joint_speed"] is True
    total = 0
    for rows in res["columns"].values():
        assert set(rows) <= {"1", "2"}
        for r in rows.values():
            outcomes = sum(r[k] for k in ("fell_before_request", "fell_within_1s", "fell_later_d1",
                                          "fell_later_d0", "up"))
            assert outcomes == r["episodes"]
            total += r["episodes"]
    assert total == 12
    assert json.loads((tmp_path / "docksteps.json").read_text())["robots"] == 12
    assert res["termination"] == -3.0                 # the run's weight (its default here)
    assert res["D0"]["steps"] + res["D1"]["steps"] > 0
    for dd in ("D0", "D1"):
        if res[dd]["steps"]:
            assert 0.0 <= res[dd]["share_value_below_termination"] <= 1.0
    with pytest.raises(ValueError, match="no stairs"):
        V.eval_dock_steps(net, tmp_path, {"columns": ["rough"]}, n=2, secs=0.1)


def test_terrain_probe_says_which_run_config_its_levels_come_from(tmp_path, monkeypatch, capsys):
    """A checkpoint copied out of its run has no config.json beside it: the probe says it falls
    back to the default curriculum (its levels mean other steps and slopes) and records that."""
    from tools.train import evaluate as V
    runner = Runner(_small_env(), PPOConfig(steps_per_env=4, save_every=0), tmp_path)
    ck = runner.save(tmp_path / "model_0.pt")
    seen = {}
    monkeypatch.setattr(V, "eval_terrain", lambda net, out, run_cfg, *a, **kw: seen.update(cfg=run_cfg, **kw))
    V.main(["terrain", str(ck), "--out", str(tmp_path / "a")])
    assert seen == {"cfg": {}, "source": None, "tread_m": T.STEP_WIDTH}
    assert "default curriculum" in capsys.readouterr().err
    cfg = tmp_path / "run.json"
    cfg.write_text(json.dumps({"env": {"columns": ["rough"], "stairs_m": [0.05, 0.2]}}))
    V.main(["terrain", str(ck), "--out", str(tmp_path / "b"), "--run-config", str(cfg), "--stair-tread-m", "0.4"])
    assert seen == {"cfg": {"columns": ["rough"], "stairs_m": [0.05, 0.2]}, "source": str(cfg), "tread_m": 0.4}
    assert capsys.readouterr().err == ""


def test_evaluate_all_reads_the_run_config_once(tmp_path, monkeypatch, capsys):
    """`evaluate all` on a checkpoint without its run's config.json: the terrain and docksteps
    probes share one reading of it, and the fallback is reported once, not once per probe."""
    from tools.train import evaluate as V
    runner = Runner(_small_env(), PPOConfig(steps_per_env=4, save_every=0), tmp_path)
    ck = runner.save(tmp_path / "model_0.pt")
    for name in ("eval_walk", "eval_slope", "eval_slope_stand", "eval_fig5", "eval_stairs", "eval_table1"):
        monkeypatch.setattr(V, name, lambda *a, **kw: None)
    seen = []
    monkeypatch.setattr(V, "eval_terrain", lambda net, out, run_cfg, *a, **kw: seen.append(("terrain", kw["source"])))
    monkeypatch.setattr(V, "eval_dock_steps", lambda net, out, run_cfg, **kw: seen.append(("docksteps", kw["source"])))
    V.main(["all", str(ck), "--out", str(tmp_path / "a")])
    assert seen == [("terrain", None), ("docksteps", None)]
    assert capsys.readouterr().err.count("default curriculum") == 1


def test_speed_trips_end_evaluation_runs_as_the_supervisor_would(tmp_path, monkeypatch):
    """--speed-trips: the evaluation envs end a run whose joint stays beyond its speed limit, and
    the result says that it was judged so."""
    from tools.train import evaluate as V
    monkeypatch.setitem(V.SUPERVISOR, "trip_joint_speed", True)
    e = V.eval_env(2)
    e.out_state[:] = 0.0
    e.out_state[1, :, 26 + 2] = 20.0           # robot 1's FR calf beyond 15.89 rad/s
    q = e._quantities()
    e._rewards(q)
    done, timeout = e._terminations(q)
    assert list(done & ~timeout) == [False, True]
    # and the fall report says so: the supervisor's trip, not a fall of the trunk
    assert list(e.fall_causes["speed_trip"]) == [False, True] and not e.fall_causes["tipped"].any()
    runner = Runner(_small_env(), PPOConfig(steps_per_env=4, save_every=0), tmp_path)
    net = V.load_policy(runner.save(tmp_path / "model_0.pt"))
    res = V.eval_terrain(net, tmp_path, {"columns": ["rough"], "levels": 2}, levels=(1,), per_type=1)
    assert res["trip_joint_speed"] is True


def test_the_ground_reaches_further_than_an_episode_walks():
    """A robot at the centre of a corner tile walking 20 s at 1 m/s away from the tiles stays on
    the height field (past it there is no ground): the border is wider than 20 m minus half a
    tile, on every side."""
    env = _curriculum_env(2)
    h = env.hmap
    tiles_x, tiles_y = env.terrain.levels * T.TILE, len(env.terrain.columns) * T.TILE
    reach = 20.0 * 1.0 - (T.TILE / 2 - 0.8)   # spawned 0.8 m off the centre toward the edge
    assert -h.x0 >= reach and -h.y0 >= reach
    assert h.x0 + h.size_x - tiles_x >= reach and h.y0 + h.size_y - tiles_y >= reach
    assert env.cfg.border_m == T.BORDER
    assert np.all(h.height_at(np.array([h.x0 + 0.05]), np.array([h.y0 + 0.05])) == 0.0)


def test_the_probes_slope_is_wide_enough_for_a_drifting_gait():
    """The slope probe's robot starts at y = 0 and walks 15 s. A gait drifting 0.5 rad in yaw on
    a zero yaw command goes about 2 m sideways in that time (himha7 9250 and 11050 did): the
    slope runs 5 m to either side, the same incline there as on the start line."""
    h = T.fig5_terrain("slope", 10.0)
    x = np.array([2.0, 5.0, 8.0])
    for y in (-5.0, 5.0):
        np.testing.assert_allclose(h.height_at(x, np.full(3, y)), h.height_at(x, np.zeros(3)), atol=1e-9)
    assert h.y0 <= -5.0 and h.y0 + h.size_y >= 5.0
