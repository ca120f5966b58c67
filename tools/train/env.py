"""Vectorised Aliengo environment for HIM-HA training (MuJoCo rollout, numpy).

Policy at 50 Hz: one `mujoco.rollout` call advances every environment by 4 physics steps of
5 ms; the PD servos (Kp 40, Kd 2, torque-limited) act on every physics step. The action is
delayed by a random 0..3 physics steps (0..15 ms) per episode.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np
from mujoco import rollout

from . import model as M
from . import obs as O
from . import terrain as T


@dataclass
class RewardWeights:
    tracking_lin_vel: float = 1.0
    tracking_ang_vel: float = 0.5
    lin_vel_z: float = -2.0
    dof_acc: float = -2.5e-7
    joint_power: float = -2e-5
    base_height: float = -10.0
    action_rate: float = -0.01
    smoothness: float = -0.01
    foot_clearance: float = -0.01
    # per foot in the air while moving: (h - swing_height_m)^2, h its height above the terrain
    # under it. The body-frame clearance term above is too weak to lift a foot over a riser: the
    # swing of himha4/himha5 peaks at 9-10 cm, where their stairs stop (8.8 cm)
    feet_swing_height: float = 0.0
    # per touchdown while moving: how far (m) the swing's highest point above the terrain stayed
    # under swing_height_m. Unlike feet_swing_height it costs nothing for a swing that clears the
    # target, so standing still is not the cheaper answer to it (at -100 that term stopped D = 1)
    feet_swing_apex: float = 0.0
    collision: float = -1.0
    dof_pos_limits: float = -10.0
    # per joint, rad/s beyond dof_vel_soft x the deployment's speed limit, at the fastest of the
    # policy step's physics steps: on a riser's impact the calves pass 15.89 rad/s, and the
    # deployment trips there (a stairs run through `himha sim` ends in damping, not in a fall)
    dof_vel_limits: float = 0.0
    feet_air_time: float = 1.0
    diagonal_sync: float = 0.6
    feet_slip: float = -1.0         # sum over feet in contact of |v_foot_xy|^2: no dragging
    contact_balance: float = 0.0    # spread of the feet's contact fractions (1 s EMA); off: slow credit
    air_limit: float = -2.0         # per foot, seconds in the air beyond 0.5 s (a foot held up)
    stance_limit: float = -2.0      # per foot while moving, seconds in contact beyond 0.6 s (dragging)
    hip_pos: float = -1.0
    stand_still: float = -0.2
    # a zero command, either D: |v_xy| of the base (linear: its pull does not fade near zero, where
    # the exponential tracking reward is flat and a trot in place drifts off)
    stand_vel: float = 0.0
    # a zero command, either D: per foot in the air. Standing is four feet down: the trot in
    # place that stand_vel leaves creeps downhill on an incline (1.5-1.7 m in 25 s on 10-15
    # degrees, himha7 12250) and off `himha sim`'s 4 m lane
    stand_air: float = 0.0
    # D = 1: |v_cmd_xy - v_xy|, linear: at the docking speeds the exponential tracking reward is
    # nearly flat (0.08 m/s short of 0.3 costs 4 % of it), so levelling by slowing down paid
    dock_track: float = 0.0
    # turning in place (no horizontal command, a yaw one), either D: |w_cmd - w_z|, linear. A
    # strong stand_air (-1.5) took turning in place within 400 iterations every time: the
    # exponential yaw reward barely pulls a robot that stands still out of its standing gait
    turn_track: float = 0.0
    # walking (a horizontal command), either D: |vy_cmd - v_y| in the body frame, linear. Stuck at
    # a riser, the exponential tracking reward is near zero whatever the sideways speed, and a
    # robot that slid sideways at 0.2 m/s walked off `himha sim`'s 4 m stairs lane (himha7 14600)
    side_track: float = 0.0
    # D = 0 orientation prior against the terrain plane under the robot, not against gravity: a
    # walking robot's trunk follows the slope and only D = 1 asks for a level one
    follow_terrain: float = 0.0
    # its dead zone on |g_xy - g_ref|^2; None: r_HA's delta. A smaller one asks the trunk to follow
    # a gentle slope too (delta 0.001 leaves 1.8 degrees free, a third of a 5 degree incline)
    follow_delta: float | None = None
    # r_HA = alpha(D) max(gx^2 + gy^2 - delta, 0) + beta(D) (wx^2 + wy^2), entered with a minus
    ha_alpha0: float = 0.2
    ha_alpha1: float = 10.0
    ha_beta0: float = 0.05
    ha_beta1: float = 0.5
    ha_delta: float = 0.001
    # the tilt weight rises from alpha0 to alpha1 over the first ha_ramp_s of D = 1 (levelling is
    # asked for within 1 s): a robot need not walk level with D = 0 against a request that may come
    ha_ramp_s: float = 0.0
    # once, on a fall (not on a time-out). Dying early must not pay: the weights above sum to a
    # negative rate in hard places (himha7 16450 on the steps with D = 1, `evaluate docksteps`:
    # -4.9 per second, the critic's value under -3 in 55 % of those steps), where -3 made a fall
    # the better outcome
    termination: float = -3.0


@dataclass
class EnvConfig:
    num_envs: int = 512
    num_models: int = 8
    episode_s: float = 20.0
    terrain: str = "curriculum"          # "curriculum" or "flat"
    levels: int = 10
    columns: list = field(default_factory=lambda: list(T.TYPES_10))
    terrain_seed: int = 0
    border_m: float = T.BORDER          # flat ground around the tiles (runs up to himha5 8296: 4 m)
    # the stair tiles collide as boxes with vertical risers, as `himha sim`'s stairs (src/scene.rs);
    # off: the height field, whose 0.1 m samples make each riser a ramp (runs up to himha7)
    stair_risers: bool = False
    # what a level means, (level 1, top level); None: the legacy scale (T.Scale.legacy)
    stairs_m: tuple | None = None       # step height
    # each stair tile's tread drawn from (lowest, highest), m; None: terrain.STEP_WIDTH (0.30)
    stair_tread_m: tuple | None = None
    slope_deg: tuple | None = None      # incline of the slope tiles
    rough_m: tuple | None = None        # noise amplitude of the rough and rough-slope tiles
    # an episode placed on the flat row 0 of its column whatever its level (the level is left alone)
    flat_prob: float = 0.0
    # an episode on its curriculum tile that walks forward out of it: one heading held by a
    # proportional yaw command (legged_gym's heading mode), vx from 0.3 m/s up with D = 0 and
    # 0.1 m/s up to the docking limit with D = 1, so that the promotion distance can be met
    terrain_cmd_prob: float = 0.0
    # the same for an episode placed on a slope flank: it walks up, down or across the incline
    # along one heading at its D's speeds, instead of the random commands (a docking episode that
    # may stand still learns that a level trunk is cheapest when standing)
    flank_cmd_prob: float = 0.0
    # ... and at each later command resample (every command_resample_s, and when D flips) such a
    # walking flank episode stops with this probability: a zero command, no heading hold, for
    # the rest of the episode. Through `himha sim` the robots drift off an incline standing after
    # a walk; without this a heading-mode flank episode never stands
    flank_stop_prob: float = 0.0
    heading_gain: float = 0.5
    # a docking episode moves up only if mean |g_xy|^2 from 1 s after each request stays below this
    dock_level_tilt: float = 0.0025
    base_height_target: float = 0.34
    tracking_sigma: float = 0.15     # HIMLoco 0.25; tighter against the speed undershoot seen at 0.25
    air_time_target: float = 0.25
    swing_height_m: float = 0.13     # the foot site above the terrain under it (1.3 cm in stance)
    dof_vel_soft: float = 0.9
    # end the episode as a fall when a joint stays beyond its speed limit for trip_persist_steps
    # physics steps in a row (the deployment's supervisor: joint_velocity_persist_ms 10 = 2 steps)
    trip_joint_speed: bool = False
    trip_persist_steps: int = 2
    noise_level: float = 1.0
    max_delay_steps: int = 3
    push_interval_s: float = 16.0
    push_vel: float = 1.0
    force_interval_steps: int = 8
    force_max: float = 30.0
    randomise: bool = True
    command_resample_s: float = 10.0
    # D = 0 command ranges: start, full (the command curriculum interpolates)
    vx_start: tuple = (0.0, 0.8)      # forward first: standing must not pay
    vx_full: tuple = (-1.0, 1.0)
    vy_start: float = 0.1
    vy_full: float = 0.5
    wz_start: float = 0.3
    wz_full: float = 1.0
    # D = 1 (docking) limits, as config/aliengo.toml [command] docking_max_*
    dock_vx: tuple = (-0.1, 0.3)
    dock_vy: float = 0.1
    dock_wz: float = 0.2
    dock_episode_prob: float = 0.6
    dock_episode_prob_early: float = 0.15  # until the command curriculum starts (it walks)
    dock_on_s: tuple = (2.0, 5.0)
    dock_off_s: tuple = (2.0, 6.0)
    dock_start_prob: float = 0.3         # a docking episode that starts with D = 1
    # a docking episode placed on the flank of a slope tile (levels 1..dock_slope_max_level, any
    # heading) instead of its curriculum tile: levelling is learnt where it is hard, whatever the
    # terrain curriculum has reached; its level is left alone at its end
    dock_slope_prob: float = 0.0
    # an episode without docking requests placed there too (D = 0 all along): walking on inclines
    # with the trunk along the ground, at D = 0's speeds, beyond what the terrain curriculum reached
    slope_walk_prob: float = 0.0
    dock_slope_max_level: int = 5        # 5 of 9: 0.33 rise per metre, 18 degrees
    # a docking episode of a stairs column started at the level its D = 0 episodes reached
    # (not its own docking level, which moves up only where it levelled and so stays near the
    # flat row): requests come on steps it can climb; its level is left alone at its end
    dock_stairs_prob: float = 0.0
    # ... or, if set, at a level drawn from 1..dock_stairs_max_level (the D = 0 level of a stairs
    # column is an equilibrium of its promotions and demotions, below the steps it can climb)
    dock_stairs_max_level: int | None = None
    # ... and in this share of them each request (D 0 -> 1), once its time has come, waits until
    # the trunk pitches past riser_pitch (|g_x|: the front feet on a riser, as at `himha sim`'s
    # stairs request) or for riser_wait_s at most: such an episode starts on the tile's 2 m centre
    # platform, where a request timed by the clock alone may come before the steps
    dock_riser_prob: float = 0.0
    riser_pitch: float = 0.1            # |g_x|, 5.7 degrees
    riser_wait_s: float = 3.0
    stand_prob: float = 0.1
    straight_prob: float = 0.4
    turn_prob: float = 0.1
    # a random zero command (not a flank stop) lasts stand_cmd_s (lowest, highest) instead of
    # command_resample_s; None: command_resample_s
    stand_cmd_s: tuple | None = None
    # at a resample after a zero command, the share of the episodes (without docking requests,
    # not in heading mode) that turn in place: from four feet down the turn is what a standing
    # policy is slowest to start (himha7 6a's 13950 turned from its reset pose, not after 3 s
    # of standing)
    turn_after_stand_prob: float = 0.0
    default_start_prob: float = 0.5      # reset exactly in the default pose, at rest
    height_x: tuple = (-0.5, 0.5, 11)
    height_y: tuple = (-0.3, 0.3, 7)
    rewards: RewardWeights = field(default_factory=RewardWeights)


class AliengoEnv:
    """num_envs Aliengos. step(actions) -> (obs_history, critic_obs, rewards, dones, info)."""

    def __init__(self, cfg: EnvConfig, seed: int = 0, nthread: int = 2,
                 hmap: T.HeightMap | T.TrainingTerrain | None = None, spawn_xy=None, spawn_yaw=None):
        """cfg.terrain "custom" takes hmap (evaluation tracks; a TrainingTerrain brings its own
        collision ground and boxes); spawn_xy/spawn_yaw fix the start poses and then commands and
        D are left to the caller (external_commands)."""
        self.cfg = cfg
        self.rng = np.random.default_rng(seed)
        E = self.num_envs = cfg.num_envs
        self.external_commands = spawn_xy is not None
        self.spawn_xy = None if spawn_xy is None else np.broadcast_to(np.asarray(spawn_xy, float), (E, 2)).copy()
        self.spawn_yaw = None if spawn_yaw is None else np.broadcast_to(np.asarray(spawn_yaw, float), (E,)).copy()
        if cfg.terrain == "custom":
            self.terrain = hmap if isinstance(hmap, T.TrainingTerrain) else T.TrainingTerrain(hmap, 1, ["custom"])
        elif cfg.terrain == "flat":
            self.terrain = T.training_terrain(levels=1, columns=["flat"] * 4, flat=True, border=cfg.border_m)
        else:
            legacy = T.Scale.legacy(cfg.levels)
            self.scale = T.Scale(cfg.stairs_m or legacy.step_m, cfg.slope_deg or legacy.slope_deg,
                                 cfg.rough_m or legacy.rough_m)
            self.terrain = T.training_terrain(cfg.levels, cfg.columns, seed=cfg.terrain_seed, scale=self.scale,
                                              border=cfg.border_m, risers=cfg.stair_risers,
                                              treads=cfg.stair_tread_m)
        self.hmap = self.terrain.hmap
        # where a docking episode may be placed on a slope flank
        self.slope_cols = [i for i, k in enumerate(self.terrain.columns) if k in ("slope", "rough_slope")]
        self.stairs_col = np.array([k in ("stairs_up", "stairs_down") for k in self.terrain.columns])
        ground = self.hmap if self.terrain.collision is None else self.terrain.collision
        self.models, self.minfo = M.build_models(
            None if cfg.terrain == "flat" else ground, cfg.num_models, self.rng, M.Randomisation() if cfg.randomise else None,
            boxes=self.terrain.boxes)
        m0 = self.models[0]
        self.layout = M.sensor_layout(m0)
        self.datas = [mujoco.MjData(m0) for _ in range(nthread)]
        self.nstate = mujoco.mj_stateSize(m0, mujoco.mjtState.mjSTATE_FULLPHYSICS)
        self.nsens = m0.nsensordata
        self.control_spec = mujoco.mjtState.mjSTATE_CTRL | mujoco.mjtState.mjSTATE_QFRC_APPLIED
        self.ncontrol = m0.nu + m0.nv
        self.tau_limit = M.torque_limits(m0)
        self.q_lim = M.Q_LIMITS_SDK
        # the file's joint ranges for the soft-limit penalty (90 %)
        jr = m0.jnt_range[1:]
        mid, half = jr.mean(1), (jr[:, 1] - jr[:, 0]) / 2
        self.soft_lo, self.soft_hi = mid - 0.9 * half, mid + 0.9 * half
        self.max_ep = int(round(cfg.episode_s / (M.DT * M.DECIMATION)))
        self.dt = M.DT * M.DECIMATION
        hx = np.linspace(*cfg.height_x[:2], cfg.height_x[2])
        hy = np.linspace(*cfg.height_y[:2], cfg.height_y[2])
        gx, gy = np.meshgrid(hx, hy, indexing="ij")
        self.hpts = np.stack([gx.ravel(), gy.ravel()], 1)
        # least-squares plane z = a + b x + c y through the height samples (heading frame)
        design = np.concatenate([np.ones((len(self.hpts), 1)), self.hpts], 1)
        self.plane_fit = np.linalg.pinv(design)
        self.num_obs = O.OBS_DIM * O.HISTORY_LEN
        self.num_critic_obs = O.OBS_DIM + 3 + 3 + len(self.hpts) + 2
        # buffers
        self.state = np.zeros((E, self.nstate))
        self.out_state = np.zeros((E, M.DECIMATION, self.nstate))
        self.out_sens = np.zeros((E, M.DECIMATION, self.nsens))
        self.ctrl = np.zeros((E, M.DECIMATION, self.ncontrol))
        self.model_idx = np.zeros(E, dtype=np.int64)
        self.model_list = [m0] * E
        self.commands = np.zeros((E, 3))
        self.docking = np.zeros(E)
        self.dock_enabled = np.zeros(E, bool)
        self.dock_timer = np.zeros(E)
        self.cmd_timer = np.zeros(E)
        self.actions = np.zeros((E, 12))
        self.last_actions = np.zeros((E, 12))
        self.last_actions2 = np.zeros((E, 12))
        self.target_sdk = np.tile(M.DEFAULT_POSE_SDK, (E, 1))
        self.delay = np.zeros(E, dtype=np.int64)
        self.history = np.zeros((E, self.num_obs))
        self.ep_len = np.zeros(E, dtype=np.int64)
        self.air_time = np.zeros((E, 4))
        self.swing_apex = np.zeros((E, 4))   # highest lift above the terrain in this air phase, m
        self.last_contact = np.zeros((E, 4), bool)
        self.contact_ema = np.full((E, 4), 0.5)
        self.stance_time = np.zeros((E, 4))
        self.dq_prev = np.zeros((E, 12))
        self.dq_over_run = np.zeros((E, 12), dtype=np.int64)   # physics steps in a row beyond the limit
        self.force = np.zeros((E, 3))
        self.push_timer = np.zeros(E)
        self.level = np.zeros(E, dtype=np.int64)
        self.col = self.rng.integers(0, len(self.terrain.columns), E)
        self.origin = np.zeros((E, 2))
        self.dock_level = np.zeros(E, dtype=np.int64)   # the level of docking episodes (<= level)
        self.on_flank = np.zeros(E, bool)
        self.on_flat = np.zeros(E, bool)
        self.on_dock_stairs = np.zeros(E, bool)   # a docking episode placed on a stairs tile
        self.dock_stairs_level = np.zeros(E, dtype=np.int64)   # ... at this level
        self.riser_request = np.zeros(E, bool)    # ... whose requests wait for a riser
        self.heading_mode = np.zeros(E, bool)
        self.stopped = np.zeros(E, bool)     # a heading-mode flank episode that has stopped
        self.heading = np.zeros(E)
        self.whole = np.zeros(E, bool)     # the episode ran from its reset
        self.on_judged = None              # f(ids, up, down) for the episodes the curriculum judges
        self.max_dist = np.zeros(E)        # furthest from the start this episode (m)
        self.cmd_disp = np.zeros((E, 2))   # where the commands would have taken it (world frame, m)
        self.cmd_reach = np.zeros(E)       # the furthest of those
        self.dock_time = np.zeros(E)
        self.dock_tilt = np.zeros(E)
        self.since_dock_on = np.zeros(E)    # s since D became 1 (0 while D = 0)
        self.cmd_progress = 0.0
        self.terrain_unlocked = False
        self.max_level = 0
        self.ep_sums: dict[str, np.ndarray] = {}
        self.episode_log: dict[str, list] = {}
        self.kp = self.minfo["kp"]
        self.kd = self.minfo["kd"]
        self._key_qpos = m0.key_qpos[0].copy()
        self.reset_idx(np.arange(E))
        self.ep_len[:] = self.rng.integers(0, self.max_ep, E)  # spread the resets in time
        self.whole[:] = False   # ... so the first episodes are partial: the curriculum skips them
        self._compute_obs(np.ones(E, bool), fresh=np.arange(E))

    # ------------------------------------------------------------------ commands / docking
    def _ranges(self):
        p = self.cmd_progress
        c = self.cfg
        lerp = lambda a, b: a + p * (b - a)  # noqa: E731
        return ((lerp(c.vx_start[0], c.vx_full[0]), lerp(c.vx_start[1], c.vx_full[1])),
                lerp(c.vy_start, c.vy_full), lerp(c.wz_start, c.wz_full))

    def _resample_commands(self, ids):
        if len(ids) == 0:
            return
        n = len(ids)
        c = self.cfg
        (vx0, vx1), vy, wz = self._ranges()
        cmd = np.stack([self.rng.uniform(vx0, vx1, n), self.rng.uniform(-vy, vy, n),
                        self.rng.uniform(-wz, wz, n)], 1)
        dock = self.docking[ids] > 0.5
        if dock.any():
            k = int(dock.sum())
            cmd[dock] = np.stack([self.rng.uniform(*c.dock_vx, k), self.rng.uniform(-c.dock_vy, c.dock_vy, k),
                                  self.rng.uniform(-c.dock_wz, c.dock_wz, k)], 1)
        # 40 % walk straight (the terrain curriculum needs robots that get away from their tile's
        # centre), 10 % turn in place (rare otherwise)
        straight = self.rng.random(n) < c.straight_prob
        cmd[straight & ~dock, 2] = 0.0
        turn = (self.rng.random(n) < c.turn_prob) & ~dock
        cmd[turn, :2] = 0.0
        cmd[turn, 2] = self._turn_rates(int(turn.sum()), wz)
        small = (np.linalg.norm(cmd[:, :2], axis=1) < 0.1) & ~turn
        cmd[small, :2] = 0.0
        stand = self.rng.random(n) < c.stand_prob
        cmd[stand] = 0.0
        hm = self.heading_mode[ids]
        if c.turn_after_stand_prob > 0.0:
            was_still = ~self.commands[ids].any(1) & (self.ep_len[ids] > 0) & ~dock & ~hm
            go = was_still & (self.rng.random(n) < c.turn_after_stand_prob)
            cmd[go] = 0.0
            cmd[go, 2] = self._turn_rates(int(go.sum()), wz)
        if hm.any():  # forward along the episode's heading; the yaw rate is set every step
            lo = np.where(dock, 0.1, 0.3)[hm]
            hi = np.where(dock, c.dock_vx[1], max(vx1, 0.31))[hm]
            cmd[hm] = 0.0
            cmd[hm, 0] = self.rng.uniform(lo, hi)
        if c.flank_stop_prob > 0.0:
            # not at the episode's start (ep_len 0): a stop comes after a walk
            walked = self.heading_mode[ids] & self.on_flank[ids] & (self.ep_len[ids] > 0)
            self.stopped[ids] |= walked & (self.rng.random(n) < c.flank_stop_prob)
            cmd[self.stopped[ids]] = 0.0
        self.commands[ids] = cmd
        self.cmd_timer[ids] = c.command_resample_s
        if c.stand_cmd_s is not None:
            still = ~cmd.any(1) & ~hm & ~self.stopped[ids]
            self.cmd_timer[ids[still]] = self.rng.uniform(*c.stand_cmd_s, int(still.sum()))

    def _turn_rates(self, k, wz):
        """k yaw-rate commands for turning in place: 0.2 rad/s up to the range's wz, either way."""
        return self.rng.uniform(0.2, max(wz, 0.21), k) * self.rng.choice([-1.0, 1.0], k)

    def _update_docking(self, pitch):
        """D's schedule and the commands' resampling; pitch is each robot's g_x now."""
        if self.external_commands:
            return
        c = self.cfg
        self.dock_timer -= self.dt
        due = self.dock_enabled & (self.dock_timer <= 0)
        # a held request's timer runs on below zero: -dock_timer is how long it has waited
        wait = (due & self.riser_request & (self.docking < 0.5) & (np.abs(pitch) < c.riser_pitch)
                & (-self.dock_timer < c.riser_wait_s))
        flip = np.nonzero(due & ~wait)[0]
        # where a request on the steps finds the trunk: |g_x| as D turns on
        req = flip[self.on_dock_stairs[flip] & (self.docking[flip] < 0.5)]
        if len(req):
            self.episode_log.setdefault("dock_stairs_req_pitch", []).extend(np.abs(pitch[req]).tolist())
        if len(flip):
            self.docking[flip] = 1.0 - self.docking[flip]
            on = self.docking[flip] > 0.5
            self.dock_timer[flip] = np.where(on, self.rng.uniform(*c.dock_on_s, len(flip)),
                                             self.rng.uniform(*c.dock_off_s, len(flip)))
        self.cmd_timer -= self.dt
        resample = np.union1d(flip, np.nonzero(self.cmd_timer <= 0)[0]).astype(np.int64)
        self._resample_commands(resample)
        self._steer()

    def _steer(self):
        """Heading mode: the yaw-rate command turns the robot back to its episode's heading."""
        hm = self.heading_mode & ~self.stopped
        if not hm.any():
            return
        err = np.angle(np.exp(1j * (self.heading[hm] - self._yaw()[hm])))
        lim = np.where(self.docking[hm] > 0.5, self.cfg.dock_wz, self._ranges()[2])
        self.commands[hm, 2] = np.clip(self.cfg.heading_gain * err, -lim, lim)

    def _yaw(self):
        q = self.state[:, 4:8]
        return np.arctan2(2 * (q[:, 0] * q[:, 3] + q[:, 1] * q[:, 2]), 1 - 2 * (q[:, 2] ** 2 + q[:, 3] ** 2))

    # ------------------------------------------------------------------ reset
    def reset_idx(self, ids):
        if len(ids) == 0:
            return
        ids = np.asarray(ids)
        c = self.cfg
        n = len(ids)
        self._curriculum(ids)
        self.model_idx[ids] = self.rng.integers(0, len(self.models), n)
        for i in ids:
            self.model_list[i] = self.models[self.model_idx[i]]
        ramp = min(1.0, self.cmd_progress / 0.5)
        p_dock = c.dock_episode_prob_early + ramp * (c.dock_episode_prob - c.dock_episode_prob_early)
        self.dock_enabled[ids] = self.rng.random(n) < p_dock
        self.on_dock_stairs[ids] = False
        if c.dock_stairs_prob > 0 and c.terrain == "curriculum" and self.spawn_xy is None:
            self.on_dock_stairs[ids] = (self.dock_enabled[ids] & self.stairs_col[self.col[ids]]
                                        & (self.rng.random(n) < c.dock_stairs_prob))
            if c.dock_stairs_max_level is None:
                self.dock_stairs_level[ids] = self.level[ids]
            else:
                self.dock_stairs_level[ids] = self._placement_levels(c.dock_stairs_max_level, n)
        self.riser_request[ids] = self.on_dock_stairs[ids] & (self.rng.random(n) < c.dock_riser_prob)
        cx, cy = self.terrain.tile_centre(self.episode_level(ids), self.col[ids])
        yaw = self.rng.uniform(-np.pi, np.pi, n) if self.spawn_yaw is None else self.spawn_yaw[ids]
        if self.spawn_xy is not None:
            cx, cy = self.spawn_xy[ids, 0].copy(), self.spawn_xy[ids, 1].copy()
        elif c.terrain == "flat":
            cx = self.rng.uniform(-2, 2, n) + self.hmap.x0 + self.hmap.size_x / 2
            cy = self.rng.uniform(-2, 2, n) + self.hmap.y0 + self.hmap.size_y / 2
        else:
            cx = cx + self.rng.uniform(-0.8, 0.8, n)
            cy = cy + self.rng.uniform(-0.8, 0.8, n)
        self.on_flank[ids] = False
        self.on_flat[ids] = False
        self.heading_mode[ids] = False
        self.stopped[ids] = False
        slope_cols = self.slope_cols
        if (c.dock_slope_prob > 0 or c.slope_walk_prob > 0) and c.terrain == "curriculum" \
                and self.spawn_xy is None and slope_cols:
            p_flank = np.where(self.dock_enabled[ids], c.dock_slope_prob, c.slope_walk_prob)
            sel = (self.rng.random(n) < p_flank) & ~self.on_dock_stairs[ids]
            k = int(sel.sum())
            if k:
                lv = self._placement_levels(c.dock_slope_max_level, k)
                col = self.rng.choice(slope_cols, k)
                sx, sy = self.terrain.tile_centre(lv, col)
                sx, sy = self._flank_point(sx, sy, k)
                cx[sel], cy[sel] = sx, sy
                self.on_flank[ids[sel]] = True
        if c.terrain == "curriculum" and self.spawn_xy is None:
            # flat row 0 of the same column
            flat = ~self.on_flank[ids] & ~self.on_dock_stairs[ids] & (self.rng.random(n) < c.flat_prob)
            cx[flat] -= self.episode_level(ids[flat]) * T.TILE
            self.on_flat[ids[flat]] = True
            tile = ~self.on_flank[ids] & ~flat
            p_heading = np.where(self.on_flank[ids], c.flank_cmd_prob, np.where(tile, c.terrain_cmd_prob, 0.0))
            self.heading_mode[ids] = self.rng.random(n) < p_heading
            self.heading[ids] = yaw
        self.origin[ids] = np.stack([cx, cy], 1)
        qpos = np.tile(self._key_qpos, (n, 1))
        qpos[:, 0] = cx
        qpos[:, 1] = cy
        qpos[:, 2] = self._ground_under(cx, cy) + 0.40
        qpos[:, 3] = np.cos(yaw / 2)
        qpos[:, 4:6] = 0.0
        qpos[:, 6] = np.sin(yaw / 2)
        qvel = np.zeros((n, 18))
        perturb = self.rng.random(n) >= c.default_start_prob
        k = int(perturb.sum())
        if k:
            qpos[perturb, 7:] = M.DEFAULT_POSE_SDK + self.rng.uniform(-0.15, 0.15, (k, 12))
            qpos[perturb, 7:] = np.clip(qpos[perturb, 7:], self.q_lim[:, 0], self.q_lim[:, 1])
            qvel[perturb, :6] = self.rng.uniform(-0.3, 0.3, (k, 6))
            qvel[perturb, 6:] = self.rng.uniform(-1.0, 1.0, (k, 12))
        st = np.zeros((n, self.nstate))
        st[:, 1:20] = qpos          # FULLPHYSICS: time, qpos, qvel, act(0), ...
        st[:, 20:38] = qvel
        self.state[ids] = st
        self.actions[ids] = 0.0
        self.last_actions[ids] = 0.0
        self.last_actions2[ids] = 0.0
        self.target_sdk[ids] = M.DEFAULT_POSE_SDK
        self.delay[ids] = self.rng.integers(0, c.max_delay_steps + 1, n)
        self.history[ids] = 0.0
        self.ep_len[ids] = 0
        self.air_time[ids] = 0.0
        self.swing_apex[ids] = 0.0
        self.last_contact[ids] = True
        self.contact_ema[ids] = 0.5
        self.stance_time[ids] = 0.0
        self.dq_prev[ids] = qvel[:, 6:]
        self.dq_over_run[ids] = 0
        self.force[ids] = 0.0
        self.push_timer[ids] = self.rng.uniform(0.3, 1.0, n) * c.push_interval_s
        self.whole[ids] = True
        self.max_dist[ids] = 0.0
        self.cmd_disp[ids] = 0.0
        self.cmd_reach[ids] = 0.0
        self.dock_time[ids] = 0.0
        self.dock_tilt[ids] = 0.0
        self.since_dock_on[ids] = 0.0
        self.docking[ids] = (self.dock_enabled[ids] & (self.rng.random(n) < c.dock_start_prob)).astype(float)
        on = self.docking[ids] > 0.5
        self.dock_timer[ids] = np.where(on, self.rng.uniform(*c.dock_on_s, n), self.rng.uniform(*c.dock_off_s, n))
        if not self.external_commands:
            self._resample_commands(np.asarray(ids))

    def _flank_point(self, cx, cy, k):
        """Points on the sloped flanks of pyramid tiles centred at (cx, cy), away from the centre
        platform, the tile's border and the ridges where two flanks meet."""
        lo = T.PLATFORM / 2 + 0.3
        r = self.rng.uniform(lo, T.TILE / 2 - 0.7, k)
        t = self.rng.uniform(-1.0, 1.0, k) * (r - 0.5)
        side = self.rng.integers(0, 4, k)
        along_x = side < 2
        sign = np.where(side % 2 == 0, 1.0, -1.0)
        return (cx + np.where(along_x, sign * r, t), cy + np.where(along_x, t, sign * r))

    def _ground_under(self, x, y):
        """Highest terrain within the robot's footprint: a spawn on a slope must not put a foot
        into the ground."""
        off = np.array([-0.35, 0.0, 0.35])
        ox, oy = np.meshgrid(off, off)
        return self.hmap.height_at(np.asarray(x)[:, None] + ox.ravel(), np.asarray(y)[:, None] + oy.ravel()).max(1)

    def _placement_levels(self, max_level, n):
        """n tile levels drawn from 1..max_level (capped at the terrain's top) for episodes placed
        whatever the curriculum reached."""
        return self.rng.integers(1, min(max_level, self.terrain.levels - 1) + 1, n)

    def episode_level(self, ids):
        """The tile level of the episode an env starts: docking episodes have their own, those
        placed on a stairs tile (dock_stairs_prob) that tile's."""
        lv = np.where(self.dock_enabled[ids], self.dock_level[ids], self.level[ids])
        return np.where(self.on_dock_stairs[ids], self.dock_stairs_level[ids], lv)

    def _curriculum(self, ids):
        """Terrain levels at the end of an episode (legged_gym's rule, conditioned on D); the very
        first reset only places.

        Up: the robot got further than half a tile from its start. Down: it got less than half as
        far as its commands asked (after a fall, as if they had run on to the episode's end). A
        docking episode moves its own level, which stays at or below the env's D = 0 level, and
        moves up only if it also held the trunk level from 1 s after each request. Episodes placed
        elsewhere (a slope flank, the flat row, a docking episode placed on a stairs tile) and the
        partial first ones leave the levels alone."""
        if self.cfg.terrain in ("flat", "custom") or not hasattr(self, "_started"):
            self._started = True
            return
        c = self.cfg
        dist = self.max_dist[ids]
        up = dist > T.TILE / 2
        down = (dist < 0.5 * self.cmd_reach[ids]) & ~up
        dock = self.dock_enabled[ids]
        settled = self.dock_time[ids] > 1.0
        tilt = self.dock_tilt[ids] / np.maximum(self.dock_time[ids], 1e-6)
        up &= ~dock | ~settled | (tilt < c.dock_level_tilt)
        counted = ~(self.on_flank[ids] | self.on_flat[ids] | self.on_dock_stairs[ids]) & self.whole[ids]
        up &= counted
        down &= counted
        if self.on_judged is not None and counted.any():
            self.on_judged(ids[counted], up[counted], down[counted])
        lv = self.episode_level(ids) + up.astype(int) - down.astype(int)
        if self.terrain_unlocked:
            self.max_level = self.terrain.levels - 1
        top = lv > self.max_level
        lv = np.clip(lv, 0, self.max_level)
        if self.max_level > 0:  # solved the hardest level: a random level (legged_gym)
            lv[top] = self.rng.integers(0, self.max_level + 1, int(top.sum()))
        d0 = ids[~dock & counted]
        self.level[d0] = lv[~dock & counted]
        d1 = ids[dock & counted]
        self.dock_level[d1] = lv[dock & counted]
        self.dock_level[ids] = np.minimum(self.dock_level[ids], self.level[ids])
        for name, sel in (("d0", ~dock & counted), ("d1", dock & counted)):
            if sel.any():
                self.episode_log.setdefault(f"level_up_{name}", []).append(float(up[sel].mean()))
                self.episode_log.setdefault(f"level_down_{name}", []).append(float(down[sel].mean()))

    def level_stats(self) -> dict:
        """Mean and highest level per terrain type, for D = 0 ("lvl/") and docking ("lvl_dock/")."""
        out = {}
        kinds = np.asarray(self.terrain.columns)[self.col]
        for kind in dict.fromkeys(self.terrain.columns):
            sel = kinds == kind
            if sel.any():
                out[f"lvl/{kind}"] = float(self.level[sel].mean())
                out[f"lvl_max/{kind}"] = int(self.level[sel].max())
                out[f"lvl_dock/{kind}"] = float(self.dock_level[sel].mean())
        return out

    # ------------------------------------------------------------------ physics
    def _base_xy(self):
        return self.state[:, 1:3]

    def step(self, actions: np.ndarray):
        c = self.cfg
        E = self.num_envs
        a = np.clip(np.asarray(actions, dtype=float), -O.CLIP_ACTIONS, O.CLIP_ACTIONS)
        self.last_actions2[:] = self.last_actions
        self.last_actions[:] = self.actions
        self.actions[:] = a
        tgt = (O.DEFAULT_POSE_POLICY + 0.5 * a)[:, M.POLICY_TO_SDK]
        tgt = np.clip(tgt, M.TARGET_LIMITS_SDK[:, 0], M.TARGET_LIMITS_SDK[:, 1])
        nu = 12
        for k in range(M.DECIMATION):
            late = self.delay > k
            self.ctrl[:, k, :nu] = np.where(late[:, None], self.target_sdk, tgt)
        self.target_sdk[:] = tgt
        # disturbance force on the trunk (world frame, through the free joint's linear dofs)
        self.ctrl[:, :, nu:] = 0.0
        self.ctrl[:, :, nu:nu + 3] = self.force[:, None, :]
        rollout.rollout(self.model_list, self.datas, self.state, self.ctrl,
                        control_spec=self.control_spec, skip_checks=True, nstep=M.DECIMATION,
                        state=self.out_state, sensordata=self.out_sens, persistent_pool=True)
        self.state[:] = self.out_state[:, -1]
        self.ep_len += 1
        # pushes and disturbance resampling
        self.push_timer -= self.dt
        push = np.nonzero(self.push_timer <= 0)[0]
        if len(push):
            self.state[push, 20:22] += self.rng.uniform(-c.push_vel, c.push_vel, (len(push), 2))
            self.push_timer[push] = c.push_interval_s
        if c.force_max > 0:
            fr = (self.ep_len % c.force_interval_steps) == 0
            self.force[fr] = self.rng.uniform(-c.force_max, c.force_max, (int(fr.sum()), 3))
        q = self._quantities()
        rew, terms = self._rewards(q)
        done, timeout = self._terminations(q)
        fell = done & ~timeout
        terms["termination"] = self.cfg.rewards.termination * fell
        rew = rew + terms["termination"]
        for k, v in terms.items():
            self.ep_sums.setdefault(k, np.zeros(E))
            self.ep_sums[k] += v
        if c.trip_joint_speed:   # logged per second of episode, like the reward terms
            self.ep_sums.setdefault("speed_trip", np.zeros(E))
            self.ep_sums["speed_trip"] += self.speed_trips
        # D schedule and docking statistics
        d1 = self.docking > 0.5
        self.since_dock_on = np.where(d1, self.since_dock_on + self.dt, 0.0)
        settled = d1 & (self.since_dock_on > 1.0)   # the levelling is asked for within 1 s
        self.dock_time[settled] += self.dt
        self.dock_tilt[settled] += (q["grav"][settled, 0] ** 2 + q["grav"][settled, 1] ** 2) * self.dt
        self._track_distances(fell)
        self._update_docking(q["grav"][:, 0])
        # the estimator's targets: the next step's clean observation and body velocity
        next_clean = q["clean_obs"]
        next_vel = q["vel_b"] * O.LIN_VEL_SCALE
        ids = np.nonzero(done)[0]
        info = {"timeout": timeout.copy(), "next_clean_obs": next_clean, "next_vel": next_vel,
                "prev_xy": q["qpos"][:, :2].copy(), "prev_vel_b": q["vel_b"]}
        self._last_q = q  # this step's quantities, before any reset (for evaluation)
        if len(ids):
            self._log_episodes(ids, fell[ids])
            self.reset_idx(ids)
        fresh_mask = np.zeros(E, bool)
        fresh_mask[ids] = True
        self._compute_obs(fresh_mask, q=q)
        self.dq_prev[:] = self.state[:, 26:38]
        return self.history, self.critic_obs, rew, done, info

    def _track_distances(self, fell):
        """How far the robot got from its start and how far its commands would have taken it."""
        self.max_dist = np.maximum(self.max_dist, np.linalg.norm(self._base_xy() - self.origin, axis=1))
        yaw = self._yaw()
        cy, sy = np.cos(yaw), np.sin(yaw)
        v = self.commands
        self.cmd_disp += np.stack([cy * v[:, 0] - sy * v[:, 1], sy * v[:, 0] + cy * v[:, 1]], 1) * self.dt
        self.cmd_reach = np.maximum(self.cmd_reach, np.linalg.norm(self.cmd_disp, axis=1))
        if fell.any():
            left_s = (self.max_ep - self.ep_len[fell]) * self.dt
            self.cmd_reach[fell] += np.linalg.norm(v[fell, :2], axis=1) * left_s

    def _quantities(self, ids=None):
        s = self.state
        qpos = s[:, 1:20]
        qvel = s[:, 20:38]
        quat = qpos[:, 3:7]
        sens_last = self.out_sens[:, -1]
        lay = self.layout
        out = {"qpos": qpos, "qvel": qvel, "quat": quat}
        out["grav"] = O.projected_gravity(quat)
        out["vel_b"] = O.quat_rotate_inverse(quat, qvel[:, 0:3])
        out["omega_b"] = qvel[:, 3:6]
        out["q"] = qpos[:, 7:]
        out["dq"] = qvel[:, 6:]
        dq_sub = np.abs(self.out_state[:, :, 26:38])                  # envs, physics steps, joints
        out["dq_peak"] = dq_sub.max(1)
        out["dq_over"] = dq_sub > M.DQ_LIMITS_SDK
        touch0 = lay.adr["FR_touch"]
        out["contact"] = (self.out_sens[:, :, touch0:touch0 + 4] > 1.0).any(1)  # SDK leg order
        fp0 = lay.adr["FR_foot_pos"]
        fv0 = lay.adr["FR_foot_vel"]
        out["foot_pos"] = sens_last[:, fp0:fp0 + 12].reshape(-1, 4, 3)
        out["foot_vel"] = sens_last[:, fv0:fv0 + 12].reshape(-1, 4, 3)
        leg_touch = np.stack([self.out_sens[:, :, lay.adr[f"{l}_{p}_touch"]]
                              for l in M.SDK_LEGS for p in ("thigh", "calf")], -1)
        out["leg_contact"] = (leg_touch > 1.0).any(1).sum(1)
        out["trunk_contact"] = (self.out_sens[:, :, lay.adr["trunk_touch"]] > 1.0).any(1)
        out["ground_h"] = self.hmap.height_at(qpos[:, 0], qpos[:, 1])
        out["clean_obs"] = O.one_step(self.commands, out["omega_b"], quat, out["q"], out["dq"],
                                      self.actions, self.docking)
        return out

    def _rewards(self, q):
        w = self.cfg.rewards
        c = self.cfg
        dt = self.dt
        t = {}
        cmd = self.commands
        lin_err = np.sum((cmd[:, :2] - q["vel_b"][:, :2]) ** 2, 1)
        t["tracking_lin_vel"] = w.tracking_lin_vel * np.exp(-lin_err / c.tracking_sigma)
        yaw_err = (cmd[:, 2] - q["omega_b"][:, 2]) ** 2
        t["tracking_ang_vel"] = w.tracking_ang_vel * np.exp(-yaw_err / c.tracking_sigma)
        t["lin_vel_z"] = w.lin_vel_z * q["vel_b"][:, 2] ** 2
        g = q["grav"]
        d = self.docking
        ramp = np.clip(self.since_dock_on / w.ha_ramp_s, 0.0, 1.0) if w.ha_ramp_s > 0 else 1.0
        alpha = np.where(d > 0.5, w.ha_alpha0 + ramp * (w.ha_alpha1 - w.ha_alpha0), w.ha_alpha0)
        beta = np.where(d > 0.5, w.ha_beta1, w.ha_beta0)
        t["r_ha"] = -(alpha * np.maximum(g[:, 0] ** 2 + g[:, 1] ** 2 - w.ha_delta, 0.0)
                      + beta * (q["omega_b"][:, 0] ** 2 + q["omega_b"][:, 1] ** 2))
        if w.follow_terrain:
            g_ref = self.terrain_gravity(q)
            # a dead zone (r_HA's unless follow_delta): a trot's own pitching is free
            delta = w.ha_delta if w.follow_delta is None else w.follow_delta
            dev = np.maximum(np.sum((g[:, :2] - g_ref) ** 2, 1) - delta, 0.0)
            t["follow_terrain"] = w.follow_terrain * dev * (d < 0.5)
        t["dof_acc"] = w.dof_acc * np.sum(((q["dq"] - self.dq_prev) / dt) ** 2, 1)
        kp = self.kp[self.model_idx]
        kd = self.kd[self.model_idx]
        tau = np.clip(kp * (self.target_sdk - q["q"]) - kd * q["dq"], -self.tau_limit, self.tau_limit)
        t["joint_power"] = w.joint_power * np.sum(np.abs(tau * q["dq"]), 1)
        # base height above the terrain under the feet (mean of foot heights and the base column)
        h_ref = self.hmap.height_at(q["foot_pos"][..., 0], q["foot_pos"][..., 1]).mean(1)
        height = q["qpos"][:, 2] - h_ref
        self._height = height
        t["base_height"] = w.base_height * (height - c.base_height_target) ** 2
        t["action_rate"] = w.action_rate * np.sum((self.actions - self.last_actions) ** 2, 1)
        t["smoothness"] = w.smoothness * np.sum(
            (self.actions - 2 * self.last_actions + self.last_actions2) ** 2, 1)
        rel = q["foot_pos"] - q["qpos"][:, None, 0:3]
        rel_b = O.quat_rotate_inverse(np.repeat(q["quat"][:, None, :], 4, 1), rel)
        fv_xy = np.linalg.norm(q["foot_vel"][..., :2], axis=-1)
        t["foot_clearance"] = w.foot_clearance * np.sum((rel_b[..., 2] + 0.20) ** 2 * np.sqrt(fv_xy), 1)
        t["collision"] = w.collision * q["leg_contact"]
        walking = np.linalg.norm(cmd[:, :2], axis=1) > 0.05
        yawing = np.abs(cmd[:, 2]) > 0.1
        moving = walking | yawing
        if w.feet_swing_height or w.feet_swing_apex:
            fp = q["foot_pos"]
            lift = fp[..., 2] - self.hmap.height_at(fp[..., 0], fp[..., 1])
        if w.feet_swing_height:
            err = (lift - c.swing_height_m) ** 2 * ~q["contact"]
            t["feet_swing_height"] = w.feet_swing_height * np.sum(err, 1) * moving
        qj = q["q"]
        t["dof_pos_limits"] = w.dof_pos_limits * np.sum(
            np.clip(self.soft_lo - qj, 0, None) + np.clip(qj - self.soft_hi, 0, None), 1)
        if w.dof_vel_limits:
            over = np.clip(q["dq_peak"] - c.dof_vel_soft * M.DQ_LIMITS_SDK, 0.0, None)
            t["dof_vel_limits"] = w.dof_vel_limits * np.sum(over, 1)
        contact = q["contact"]
        filt = contact | self.last_contact
        first = (self.air_time > 0) & filt
        self.air_time += dt
        self.stance_time = np.where(contact, self.stance_time + dt, 0.0)
        t["air_limit"] = w.air_limit * np.sum(np.clip(self.air_time - 0.5, 0, None), 1)
        t["stance_limit"] = w.stance_limit * np.sum(np.clip(self.stance_time - 0.6, 0, None), 1) * moving
        t["feet_air_time"] = w.feet_air_time * np.sum((self.air_time - c.air_time_target) * first, 1) * moving
        if w.feet_swing_apex:
            self.swing_apex = np.where(contact, self.swing_apex, np.maximum(self.swing_apex, lift))
            short = np.clip(c.swing_height_m - self.swing_apex, 0.0, None) * first
            t["feet_swing_apex"] = w.feet_swing_apex * np.sum(short, 1) * moving
            self.swing_apex *= ~filt
        self.air_time *= ~filt
        self.last_contact = contact
        # trot: one diagonal pair (SDK order FR 0, FL 1, RR 2, RL 3) in stance, the other in swing
        trot = (contact[:, 0] == contact[:, 3]) & (contact[:, 1] == contact[:, 2]) & (contact[:, 0] != contact[:, 1])
        t["diagonal_sync"] = w.diagonal_sync * trot * moving
        t["feet_slip"] = w.feet_slip * np.sum(contact * fv_xy ** 2, 1)
        self.contact_ema += (contact - self.contact_ema) * (dt / 1.0)
        spread = np.sum((self.contact_ema - self.contact_ema.mean(1, keepdims=True)) ** 2, 1)
        t["contact_balance"] = w.contact_balance * spread * moving
        t["hip_pos"] = w.hip_pos * np.sum(qj[:, [0, 3, 6, 9]] ** 2, 1)
        # standing still in the default pose; not while docking, where holding the torso level
        # on an incline is what the legs' deviation is for
        t["stand_still"] = w.stand_still * np.sum(np.abs(qj - M.DEFAULT_POSE_SDK), 1) * ~moving * (d < 0.5)
        t["stand_vel"] = w.stand_vel * np.linalg.norm(q["vel_b"][:, :2], axis=1) * ~moving
        t["stand_air"] = w.stand_air * np.sum(~contact, 1) * ~moving
        t["dock_track"] = w.dock_track * np.sqrt(lin_err) * (d > 0.5)
        t["turn_track"] = w.turn_track * np.sqrt(yaw_err) * (yawing & ~walking)
        t["side_track"] = w.side_track * np.abs(cmd[:, 1] - q["vel_b"][:, 1]) * walking
        t = {k: v * dt for k, v in t.items()}
        self._lin_err = lin_err
        return sum(t.values()), t

    def terrain_gravity(self, q):
        """(g_x, g_y) a trunk parallel to the terrain plane under it would measure (E, 2).

        The plane is fitted to the height samples around the base in its heading frame; rising
        ground ahead (slope b) gives g_x = -b / sqrt(1 + b^2), like a nose-up trunk."""
        px, py = self._heading_points(q)
        coef = self.hmap.height_at(px, py) @ self.plane_fit.T
        slope = coef[:, 1:3]
        return -slope / np.sqrt(1.0 + slope ** 2)

    def _heading_points(self, q):
        yaw = 2 * np.arctan2(q["quat"][:, 3], q["quat"][:, 0])
        cy, sy = np.cos(yaw), np.sin(yaw)
        px = q["qpos"][:, None, 0] + cy[:, None] * self.hpts[None, :, 0] - sy[:, None] * self.hpts[None, :, 1]
        py = q["qpos"][:, None, 1] + sy[:, None] * self.hpts[None, :, 0] + cy[:, None] * self.hpts[None, :, 1]
        return px, py

    def _speed_trips(self, q):
        """Joints beyond their speed limit for trip_persist_steps physics steps in a row (E,)."""
        run = self.dq_over_run
        longest = np.zeros_like(run)
        for k in range(q["dq_over"].shape[1]):
            run = np.where(q["dq_over"][:, k], run + 1, 0)
            longest = np.maximum(longest, run)
        self.dq_over_run = run
        return (longest >= self.cfg.trip_persist_steps).any(1)

    def _terminations(self, q):
        timeout = self.ep_len >= self.max_ep
        if self.cfg.trip_joint_speed:
            self.speed_trips = self._speed_trips(q)
        self.fall_causes = self._fall_causes(q)   # this step's, kept through the resets (evaluation)
        fell = np.logical_or.reduce(list(self.fall_causes.values()))
        return fell | timeout, timeout & ~fell

    def _fall_causes(self, q) -> dict:
        """Each way an episode ends as a fall, per robot: the trunk touched something, tipped
        past 60 degrees, sank below 0.12 m, or (trip_joint_speed) a joint stayed too fast."""
        causes = {"trunk_contact": q["trunk_contact"], "tipped": q["grav"][:, 2] > -0.5, "low": self._height < 0.12}
        if self.cfg.trip_joint_speed:
            causes["speed_trip"] = self.speed_trips
        return causes

    def _log_episodes(self, ids, fell):
        secs = np.maximum(self.ep_len[ids], 1) * self.dt
        for k, v in self.ep_sums.items():
            self.episode_log.setdefault(k, []).append(float(np.mean(v[ids] / secs)))
            v[ids] = 0.0
        self.episode_log.setdefault("ep_len_s", []).append(float(np.mean(secs)))
        self.episode_log.setdefault("terrain_level", []).append(float(np.mean(self.level)))
        # |g_xy| (RMS from 1 s after each request) of the episodes that docked on a slope flank
        # or were placed on a stairs tile to dock
        for name, placed in (("dock_slope_gxy", self.on_flank), ("dock_stairs_gxy", self.on_dock_stairs)):
            sel = ids[placed[ids] & (self.dock_time[ids] > 1.0)]
            if len(sel):
                tilt = np.sqrt(self.dock_tilt[sel] / self.dock_time[sel])
                self.episode_log.setdefault(name, []).extend(tilt.tolist())
        # how the docking episodes on the steps end: a fall, and a fall within 1 s of a request
        st = self.on_dock_stairs[ids]
        if st.any():
            first = fell[st] & (self.docking[ids[st]] > 0.5) & (self.since_dock_on[ids[st]] <= 1.0)
            self.episode_log.setdefault("dock_stairs_fell", []).extend(fell[st].astype(float).tolist())
            self.episode_log.setdefault("dock_stairs_fell_1s", []).extend(first.astype(float).tolist())

    def pop_episode_log(self) -> dict:
        out = {k: float(np.mean(v)) for k, v in self.episode_log.items() if v}
        self.episode_log = {}
        return out

    # ------------------------------------------------------------------ observations
    def _compute_obs(self, fresh_mask, fresh=None, q=None):
        if q is None or fresh_mask.any():
            q = self._quantities()
        E = self.num_envs
        obs = O.one_step(self.commands, q["omega_b"], q["quat"], q["q"], q["dq"], self.actions,
                         self.docking, self.rng, self.cfg.noise_level)
        self.history = O.push_history(self.history, obs)
        clean = O.one_step(self.commands, q["omega_b"], q["quat"], q["q"], q["dq"], self.actions,
                           self.docking)
        px, py = self._heading_points(q)
        hs = np.clip(q["qpos"][:, 2:3] - 0.5 - self.hmap.height_at(px, py), -1, 1) * 5.0
        mi = self.model_idx
        self.critic_obs = np.concatenate([
            clean, q["vel_b"] * O.LIN_VEL_SCALE, self.force / self.cfg.force_max if self.cfg.force_max else self.force,
            hs, self.minfo["friction"][mi, None], self.minfo["payload"][mi, None]], 1)
        if self.critic_obs.shape[1] != self.num_critic_obs:
            raise AssertionError("critic observation size")
        del E

    def observations(self):
        return self.history, self.critic_obs
