//! The UAV's flight logic with no IO: it is told what arrives (its odometry and detections,
//! himha's Imu, velocity and docking status) and asked, once a control period, for the four
//! rotor commands. The client (`uav::fly`) feeds it from the real channels; a test can feed it
//! from a plant in simulated time.

use std::collections::VecDeque;

use nalgebra::{UnitQuaternion, Vector3};
use serde::Serialize;

use crate::plant::uav as iris;
use crate::uav::attitude::{self, AttitudeGains, Mixer};
use crate::uav::law::{Law, LawGains, LawKind, PiAcquisition, Tracking, V3, velocity_force};
use crate::uav::phase::{Phase, PhaseInputs, PhaseMachine, PhaseParams, Transition};
use crate::uav::safety::{SafetyParams, SafetyPeriod, SafetyState};
use crate::uav::target::{TargetEstimate, TargetParams};

/// Every setting of the pilot; [`PilotParams::defaults`] are the ones `docs/uav-sim.md` gives.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PilotParams {
    pub law: LawKind,
    pub gains: LawGains,
    pub attitude: AttitudeGains,
    pub acquisition_kp: V3,
    pub acquisition_ki: V3,
    pub acquisition_v_max_mps: V3,
    /// The velocity loop behind the PI command, 1/s.
    pub k_v: V3,
    pub phase: PhaseParams,
    pub safety: SafetyParams,
    #[serde(skip)]
    pub target: TargetParams,
    pub velocity_feed: bool,
    /// Below this height above its take-off point the UAV climbs before it flies sideways, m.
    pub climb_first_m: f64,
    /// The docking status older than this means the robot is gone, ns.
    pub status_max_age_ns: u64,
}

impl PilotParams {
    pub fn defaults(law: LawKind) -> PilotParams {
        let m = iris::MASS_KG;
        PilotParams {
            law,
            gains: LawGains {
                mass_kg: m,
                gravity_mps2: iris::GRAVITY_MPS2,
                kp: [6.0, 6.0, 8.0],
                ki: [0.5, 0.5, 1.0],
                kd: [5.0, 5.0, 6.0],
                i_limit: [1.0; 3],
                lambda: [1.5, 1.5, 2.0],
                alpha: [1.2, 1.2, 1.5],
                beta: [0.6, 0.6, 0.6],
                p: 5,
                q: 3,
                k_d: [4.0, 4.0, 5.0],
                k_sw: [0.3, 0.3, 0.5],
                phi: [0.15; 3],
                k_b: 0.15,
                d_s_m: 0.5,
            },
            attitude: AttitudeGains {
                k_r: [12.0, 12.0, 2.5],
                k_w: [1.0, 1.0, 0.4],
                max_tilt_rad: 25f64.to_radians(),
            },
            // The integral carries a walking robot's speed (0.3 m/s needs 1 m s of it).
            acquisition_kp: [0.8, 0.8, 0.8],
            acquisition_ki: [0.3, 0.3, 0.1],
            acquisition_v_max_mps: [1.5, 1.5, 0.8],
            k_v: [1.5, 1.5, 2.0],
            phase: PhaseParams {
                delta_a_m: 1.5,
                delta_t_m: 0.8,
                descent_mps: 0.3,
                acquire_detections: 5,
                marker_lost_s: 0.5,
                blind_below_m: 0.45,
                d_s_m: 0.5,
                sp_timeout_s: 20.0,
                max_retries: 3,
                robot_down_give_up_s: 15.0,
                // An operator's hold is a decision, not a fault: a minute before going home.
                robot_held_give_up_s: 60.0,
                touchdown_speed_mps: 0.1,
                touchdown_hold_s: 0.2,
                rest_height_m: iris::REST_HEIGHT_M,
                press_m: 0.05,
            },
            safety: SafetyParams {
                window_s: 1.0,
                eps_p_m: 0.08,
                w_omega: 1.0,
                w_roll: 1.0,
                w_pitch: 1.0,
                eps_t: 0.35,
                max_gap_s: 0.2,
            },
            target: TargetParams {
                alpha: 0.5,
                beta: 0.15,
                velocity_feed: true,
            },
            velocity_feed: true,
            climb_first_m: 0.6,
            // The link sends its status at 2 Hz outside docking, 50 Hz while docking.
            status_max_age_ns: 1_200_000_000,
        }
    }
}

/// What the robot's docking status says, as the pilot needs it.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RobotStatus {
    pub received_ns: u64,
    pub service: bool,
    pub mode: RobotMode,
    /// D = 1 in the policy input (held at 0 by the `--hold-d0` ablation even while docking).
    pub docking: bool,
    /// The operator holds the robot: docking requests are refused until they release it.
    pub held_by_operator: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum RobotMode {
    #[default]
    Unknown,
    /// Standing up or walking: a platform, but not one to land on.
    Moving,
    /// Docking: the UAV's request was granted (slowed to the docking limits), and neither the
    /// operator nor a lease has ended it. The only mode a landing starts or goes on in.
    Docking,
    /// Passive, sitting down, damping (a trip or an e-stop).
    Down,
}

impl RobotMode {
    pub fn from_name(mode: &str) -> RobotMode {
        match mode {
            "StandUp" | "Locomotion" => RobotMode::Moving,
            "Docking" => RobotMode::Docking,
            "Passive" | "SitDown" | "Damping" => RobotMode::Down,
            _ => RobotMode::Unknown,
        }
    }
}

/// One control period's result.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PilotOutput {
    pub motors: [f64; 4],
    pub phase: Phase,
    /// The UAV wants the robot docking (D = 1) now.
    pub want_docking: bool,
    pub transition: Option<Transition>,
    pub safety: SafetyState,
    /// Tracking error (UAV minus set point above the predicted plate), m.
    pub error_m: Option<[f64; 3]>,
}

#[derive(Debug, Clone, Copy)]
struct Pose {
    t_ns: u64,
    pos: [f64; 3],
    quat: UnitQuaternion<f64>,
}

pub struct Pilot {
    p: PilotParams,
    law: Law,
    pi: PiAcquisition,
    mixer: Mixer,
    machine: Option<PhaseMachine>,
    start_ns: u64,
    home_m: Option<[f64; 3]>,
    odometry: Option<(Pose, [f64; 3], [f64; 3])>,
    history: VecDeque<Pose>,
    target: TargetEstimate,
    coarse_m: Option<[f64; 3]>,
    marker_ns: VecDeque<u64>,
    sp: SafetyPeriod,
    status: RobotStatus,
    robot_roll_pitch: (f64, f64),
    yaw_setpoint_rad: Option<f64>,
    last_tick_ns: Option<u64>,
    pub markers_used: u64,
}

impl Pilot {
    pub fn new(p: PilotParams) -> Pilot {
        Pilot {
            p,
            law: Law::new(p.law, p.gains),
            pi: PiAcquisition::new(
                p.acquisition_kp,
                p.acquisition_ki,
                [2.0; 3],
                p.acquisition_v_max_mps,
            ),
            mixer: Mixer::new(),
            machine: None,
            start_ns: 0,
            home_m: None,
            odometry: None,
            history: VecDeque::with_capacity(128),
            target: TargetEstimate::new(TargetParams {
                velocity_feed: p.velocity_feed,
                ..p.target
            }),
            coarse_m: None,
            marker_ns: VecDeque::new(),
            sp: SafetyPeriod::new(p.safety),
            status: RobotStatus::default(),
            robot_roll_pitch: (0.0, 0.0),
            yaw_setpoint_rad: None,
            last_tick_ns: None,
            markers_used: 0,
        }
    }

    pub fn params(&self) -> &PilotParams {
        &self.p
    }

    /// Phase changes so far, with times in seconds since the first tick.
    pub fn transitions(&self) -> &[Transition] {
        self.machine.as_ref().map_or(&[], |m| &m.transitions)
    }

    pub fn on_odometry(
        &mut self,
        t_ns: u64,
        pos: [f64; 3],
        quat_wxyz: [f64; 4],
        vel: [f64; 3],
        rates: [f64; 3],
    ) {
        let pose = Pose {
            t_ns,
            pos,
            quat: iris::quat(quat_wxyz),
        };
        self.home_m.get_or_insert(pos);
        self.odometry = Some((pose, vel, rates));
        if self.history.len() == self.history.capacity() {
            self.history.pop_front();
        }
        self.history.push_back(pose);
    }

    /// The pose nearest `t_ns` in the recent history (a detection's capture time).
    fn pose_at(&self, t_ns: u64) -> Option<Pose> {
        self.history
            .iter()
            .min_by_key(|p| p.t_ns.abs_diff(t_ns))
            .copied()
    }

    /// A marker detection captured at `t_ns`: the plate centre relative to the UAV in its body
    /// frame, and the plate's yaw relative to the UAV's.
    pub fn on_marker(&mut self, t_ns: u64, rel_body_m: [f64; 3], rel_yaw_rad: f64) {
        let Some(pose) = self.pose_at(t_ns) else {
            return;
        };
        let p = Vector3::from(pose.pos) + pose.quat * Vector3::from(rel_body_m);
        let yaw = pose.quat.euler_angles().2 + rel_yaw_rad;
        self.target.on_fix(t_ns, [p.x, p.y, p.z], yaw);
        self.marker_ns.push_back(t_ns);
        self.markers_used += 1;
    }

    /// The far-range robot detection captured at `t_ns`.
    pub fn on_robot_detection(&mut self, t_ns: u64, rel_body_m: [f64; 3]) {
        let Some(pose) = self.pose_at(t_ns) else {
            return;
        };
        let p = Vector3::from(pose.pos) + pose.quat * Vector3::from(rel_body_m);
        let p = [p.x, p.y, p.z];
        // A low-pass: the detector is coarse.
        self.coarse_m = Some(match self.coarse_m {
            None => p,
            Some(c) => std::array::from_fn(|i| c[i] + 0.3 * (p[i] - c[i])),
        });
    }

    /// himha's Imu message (its stamp, orientation w, x, y, z and gyroscope).
    pub fn on_robot_imu(&mut self, t_ns: u64, quat_wxyz: [f64; 4], gyro_radps: [f64; 3]) {
        let (roll, pitch) = crate::link::calm::roll_pitch(quat_wxyz);
        self.robot_roll_pitch = (roll, pitch);
        self.sp.push_platform(t_ns, gyro_radps, roll, pitch);
    }

    /// himha's velocity estimate (trunk frame), stamped `t_ns`.
    pub fn on_robot_velocity(&mut self, t_ns: u64, v_body_mps: [f64; 3]) {
        let (roll, pitch) = self.robot_roll_pitch;
        self.target.on_robot_velocity(t_ns, v_body_mps, roll, pitch);
    }

    pub fn on_status(&mut self, s: RobotStatus) {
        self.status = s;
    }

    fn robot_ok(&self, now_ns: u64) -> bool {
        now_ns.saturating_sub(self.status.received_ns) <= self.p.status_max_age_ns
            && self.status.service
            && matches!(self.status.mode, RobotMode::Moving | RobotMode::Docking)
    }

    /// The rotor commands for now.
    pub fn tick(&mut self, now_ns: u64) -> PilotOutput {
        let dt_s = self
            .last_tick_ns
            .map_or(0.0, |t| (now_ns.saturating_sub(t) as f64 * 1e-9).min(0.05));
        self.last_tick_ns = Some(now_ns);
        let idle = PilotOutput {
            motors: [0.0; 4],
            phase: Phase::Acquisition,
            want_docking: false,
            transition: None,
            safety: self.sp.state(),
            error_m: None,
        };
        let Some((pose, vel, rates)) = self.odometry else {
            return idle;
        };
        if self.machine.is_none() {
            self.start_ns = now_ns;
            self.machine = Some(PhaseMachine::new(self.p.phase, 0.0));
        }
        let t_s = (now_ns - self.start_ns) as f64 * 1e-9;
        let window_ns = (self.p.phase.marker_lost_s * 1e9) as u64;
        while self
            .marker_ns
            .front()
            .is_some_and(|t| now_ns.saturating_sub(*t) > window_ns)
        {
            self.marker_ns.pop_front();
        }
        let predicted = self.target.predict(now_ns);
        let robot_ok = self.robot_ok(now_ns);
        let machine = self.machine.as_mut().unwrap_or_else(|| unreachable!());
        let h_sp = machine.height_setpoint_m(t_s);
        let phase_before = machine.phase();
        let set_point = predicted.map(|(p, v)| ([p[0], p[1], p[2] + h_sp], v));
        let error =
            set_point.map(|(sp, _)| std::array::from_fn::<f64, 3, _>(|i| pose.pos[i] - sp[i]));
        if let (Phase::Tracking | Phase::Landing, Some(e)) = (phase_before, error) {
            self.sp.push_error(now_ns, e);
        }
        let safety = self.sp.state();
        let inputs = PhaseInputs {
            t_s,
            recent_detections: self.marker_ns.len() as u32,
            marker_age_s: self
                .marker_ns
                .back()
                .map(|t| now_ns.saturating_sub(*t) as f64 * 1e-9),
            horizontal_error_m: predicted
                .map(|(p, _)| ((pose.pos[0] - p[0]).powi(2) + (pose.pos[1] - p[1]).powi(2)).sqrt()),
            height_above_plate_m: predicted.map(|(p, _)| pose.pos[2] - p[2]),
            relative_vz_mps: vel[2] - predicted.map_or(0.0, |(_, v)| v[2]),
            safety_period: safety.both(),
            robot_ok,
            robot_docking: robot_ok && self.status.mode == RobotMode::Docking,
            robot_held: self.status.held_by_operator,
        };
        let transition = machine.update(&inputs);
        let phase = machine.phase();
        if let Some(tr) = transition {
            match tr.to {
                Phase::Tracking => {
                    self.law.reset();
                    self.sp.reset_tracking();
                }
                Phase::Acquisition => self.pi.reset(),
                _ => {}
            }
        }
        let h_sp = machine.height_setpoint_m(t_s);
        let yaw_now = pose.quat.euler_angles().2;
        let yaw_sp = *self.yaw_setpoint_rad.get_or_insert(yaw_now);
        let g = self.p.gains;
        let force: Option<V3> = match phase {
            Phase::Landed => None,
            Phase::Acquisition | Phase::GaveUp => {
                let home = self.home_m.unwrap_or(pose.pos);
                // The marker, once seen, is better than the coarse detector.
                let seen = predicted
                    .filter(|_| !self.marker_ns.is_empty())
                    .map(|(p, _)| p);
                let goal = match (phase, seen.or(self.coarse_m)) {
                    (Phase::Acquisition, Some(c)) => [c[0], c[1], c[2] + self.p.phase.delta_a_m],
                    // Nothing seen yet, or given up: hold above the take-off point or here.
                    (Phase::Acquisition, None) => {
                        [home[0], home[1], home[2] + self.p.phase.delta_a_m]
                    }
                    _ => [pose.pos[0], pose.pos[1], pose.pos[2].max(home[2] + 0.5)],
                };
                let mut v_cmd = self.pi.velocity(goal, pose.pos, dt_s);
                // Clear the ground (and the robot) before flying sideways.
                let up = ((pose.pos[2] - home[2]) / self.p.climb_first_m).clamp(0.0, 1.0);
                v_cmd[0] *= up;
                v_cmd[1] *= up;
                Some(velocity_force(
                    g.mass_kg,
                    g.gravity_mps2,
                    self.p.k_v,
                    v_cmd,
                    vel,
                ))
            }
            Phase::Tracking | Phase::Landing => match predicted {
                Some((p, v)) => {
                    let e = std::array::from_fn(|i| {
                        pose.pos[i] - if i == 2 { p[2] + h_sp } else { p[i] }
                    });
                    let e_dot = std::array::from_fn(|i| vel[i] - v[i]);
                    Some(self.law.force(
                        &Tracking {
                            e,
                            e_dot,
                            target_acc: [0.0; 3],
                        },
                        dt_s,
                    ))
                }
                None => Some(velocity_force(
                    g.mass_kg,
                    g.gravity_mps2,
                    self.p.k_v,
                    [0.0; 3],
                    vel,
                )),
            },
        };
        // Face the way the plate faces while over it (the gear then fits its 40 cm width),
        // turning at most 30 deg/s.
        if matches!(phase, Phase::Tracking | Phase::Landing) {
            let want = self.target.yaw_rad;
            let d = (want - yaw_sp + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU)
                - std::f64::consts::PI;
            let step = 30f64.to_radians() * dt_s;
            self.yaw_setpoint_rad = Some(yaw_sp + d.clamp(-step, step));
        }
        let motors = match force {
            None => [0.0; 4],
            Some(f) => {
                let yaw = self.yaw_setpoint_rad.unwrap_or(yaw_now);
                let (q_d, thrust) =
                    attitude::attitude_for_force(f, yaw, self.p.attitude.max_tilt_rad, &pose.quat);
                let torque = attitude::attitude_torque(&self.p.attitude, &q_d, &pose.quat, rates);
                self.mixer.commands(thrust, torque)
            }
        };
        PilotOutput {
            motors,
            phase,
            want_docking: matches!(phase, Phase::Tracking | Phase::Landing),
            transition,
            safety,
            error_m: error,
        }
    }
}
