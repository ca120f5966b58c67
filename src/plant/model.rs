//! The physics of an Aliengo hanging on a test stand: the trunk is fixed (at a configurable
//! tilt), each of the 12 joints is driven by the Aliengo motor law and loaded by the exact static
//! gravity torque of the links below it, viscous and Coulomb friction, and stiff end stops.
//! Joint inertias are constant (rotor plus links about the joint axis at a mid pose); the
//! coupling between joints of one leg is left out, which a stand test does not need.

use nalgebra::{Rotation3, Vector3};

use crate::config::PlantConfig;
use crate::plant::Plant;
use crate::robot::joints::is_right_leg_sdk;
use crate::robot::kinematics;
use crate::robot::wire::{Imu, LowCmd, LowState, MotorState, NUM_JOINTS};

const GRAVITY_MPS2: f64 = 9.81;
// The leg geometry the controller's kinematics use.
const THIGH_LENGTH_M: f64 = kinematics::THIGH_LENGTH_M as f64;
const HIP_X_M: f64 = kinematics::HIP_X_M as f64;
const HIP_Y_M: f64 = kinematics::HIP_Y_M as f64;
const THIGH_OFFSET_Y_M: f64 = kinematics::THIGH_OFFSET_Y_M as f64;
/// Link masses (kg) and centres of mass (m, left-front leg, in the link's own frame).
const HIP_MASS_KG: f64 = 2.139;
const HIP_COM_M: [f64; 3] = [-0.02068, 0.01614, -0.00001];
const THIGH_MASS_KG: f64 = 0.771;
const THIGH_COM_M: [f64; 3] = [-0.00465, -0.02028, -0.03995];
const CALF_MASS_KG: f64 = 0.267 + 0.06;
const CALF_COM_M: [f64; 3] = [0.00216, 0.00005, -0.16667];
/// Link inertia about each joint axis (kg·m²) at a mid pose, rotors excluded.
const LINK_INERTIA_KGM2: [f64; 3] = [0.055, 0.025, 0.011];
/// Unitree's description torque limits (N·m): what the real motors deliver at most.
pub const MOTOR_TORQUE_LIMIT_NM: [f64; 3] = [35.278, 35.278, 44.4];
/// Hard end stops (the description's limits, rad), a little outside the SDK's soft limits.
const END_STOPS_RAD: [[f64; 2]; 3] = [[-1.2217, 1.2217], [-2.094, 4.189], [-2.775, -0.646]];
const END_STOP_STIFFNESS_NM_PER_RAD: f64 = 400.0;
const END_STOP_DAMPING_NMS: f64 = 4.0;
/// Coulomb friction is smoothed over this joint speed to avoid chatter at rest.
const COULOMB_SMOOTHING_RADPS: f64 = 0.02;

/// A small deterministic generator (SplitMix64) for noise and fault draws.
#[derive(Debug, Clone)]
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Rng {
        Rng(seed ^ 0x9E37_79B9_7F4A_7C15)
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Standard normal (Box–Muller).
    pub fn normal(&mut self) -> f64 {
        let u1 = self.uniform().max(1e-300);
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }
}

/// The simulated robot on its stand.
#[derive(Debug, Clone)]
pub struct StandPlant {
    q_rad: [f64; NUM_JOINTS],
    dq_radps: [f64; NUM_JOINTS],
    tau_motor_nm: [f64; NUM_JOINTS],
    inertia_kgm2: [f64; NUM_JOINTS],
    viscous_nms: f64,
    coulomb_nm: f64,
    gyro_noise_radps: f64,
    tilt_roll_rad: f64,
    tilt_pitch_rad: f64,
    cmd: LowCmd,
    /// Joints held by hand at a position (tests push a leg past its limit with this).
    held_rad: [Option<f64>; NUM_JOINTS],
    time_s: f64,
    rng: Rng,
}

impl StandPlant {
    pub fn new(cfg: &PlantConfig) -> StandPlant {
        let mut cmd = LowCmd::default();
        // A robot that has never been commanded does nothing: no gains, no torque.
        for m in cmd.motors.iter_mut() {
            m.mode = 0;
        }
        StandPlant {
            q_rad: std::array::from_fn(|i| cfg.initial_pose_rad.for_sdk_index(i) as f64),
            dq_radps: [0.0; NUM_JOINTS],
            tau_motor_nm: [0.0; NUM_JOINTS],
            inertia_kgm2: std::array::from_fn(|i| {
                cfg.rotor_inertia_kgm2.for_sdk_index(i) as f64 + LINK_INERTIA_KGM2[i % 3]
            }),
            viscous_nms: cfg.viscous_friction_nms as f64,
            coulomb_nm: cfg.coulomb_friction_nm as f64,
            gyro_noise_radps: cfg.gyro_noise_std_radps as f64,
            tilt_roll_rad: (cfg.tilt_roll_deg as f64).to_radians(),
            tilt_pitch_rad: (cfg.tilt_pitch_deg as f64).to_radians(),
            cmd,
            held_rad: [None; NUM_JOINTS],
            time_s: 0.0,
            rng: Rng::new(cfg.seed),
        }
    }

    pub fn set_tilt_deg(&mut self, roll_deg: f64, pitch_deg: f64) {
        self.tilt_roll_rad = roll_deg.to_radians();
        self.tilt_pitch_rad = pitch_deg.to_radians();
    }

    /// Holds joint `i` (SDK order) at `q_rad`, or releases it with `None`.
    pub fn hold_joint(&mut self, i: usize, q_rad: Option<f64>) {
        self.held_rad[i] = q_rad;
    }

    /// The command the motors follow from now on.
    pub fn apply(&mut self, cmd: &LowCmd) {
        self.cmd = *cmd;
    }

    pub fn q_rad(&self) -> [f64; NUM_JOINTS] {
        self.q_rad
    }

    pub fn dq_radps(&self) -> [f64; NUM_JOINTS] {
        self.dq_radps
    }

    pub fn tau_motor_nm(&self) -> [f64; NUM_JOINTS] {
        self.tau_motor_nm
    }

    pub fn time_s(&self) -> f64 {
        self.time_s
    }

    fn stand_rotation(&self) -> Rotation3<f64> {
        Rotation3::from_euler_angles(self.tilt_roll_rad, self.tilt_pitch_rad, 0.0)
    }

    fn motor_torque(&self, i: usize) -> f64 {
        let (q, dq) = (self.q_rad[i], self.dq_radps[i]);
        super::motor_torque(&self.cmd.motors[i], q, dq, MOTOR_TORQUE_LIMIT_NM[i % 3])
    }

    /// Gravity torques on the three joints of leg `leg` (SDK leg order), body frame.
    fn gravity_torques(&self, leg: usize, g_body: &Vector3<f64>) -> [f64; 3] {
        let right = is_right_leg_sdk(leg * 3);
        let rear = leg >= 2;
        let side = if right { -1.0 } else { 1.0 };
        let fore = if rear { -1.0 } else { 1.0 };
        let mirror = |c: [f64; 3]| Vector3::new(c[0] * fore, c[1] * side, c[2]);
        let [q0, q1, q2] = [
            self.q_rad[leg * 3],
            self.q_rad[leg * 3 + 1],
            self.q_rad[leg * 3 + 2],
        ];
        let hip_at = Vector3::new(HIP_X_M * fore, HIP_Y_M * side, 0.0);
        let r_hip = Rotation3::from_axis_angle(&Vector3::x_axis(), q0);
        let thigh_at = hip_at + r_hip * Vector3::new(0.0, THIGH_OFFSET_Y_M * side, 0.0);
        let r_thigh = r_hip * Rotation3::from_axis_angle(&Vector3::y_axis(), q1);
        let knee_at = thigh_at + r_thigh * Vector3::new(0.0, 0.0, -THIGH_LENGTH_M);
        let r_calf = r_thigh * Rotation3::from_axis_angle(&Vector3::y_axis(), q2);

        let hip_com = hip_at + r_hip * mirror(HIP_COM_M);
        let thigh_com = thigh_at + r_thigh * mirror(THIGH_COM_M);
        let calf_com = knee_at + r_calf * mirror(CALF_COM_M);
        let weight = |m: f64| g_body * m;
        let moment =
            |about: &Vector3<f64>, at: &Vector3<f64>, m: f64| (at - about).cross(&weight(m));

        let x_axis = r_hip * Vector3::x();
        let y_axis = r_thigh * Vector3::y();
        let tau_hip = (moment(&hip_at, &hip_com, HIP_MASS_KG)
            + moment(&hip_at, &thigh_com, THIGH_MASS_KG)
            + moment(&hip_at, &calf_com, CALF_MASS_KG))
        .dot(&x_axis);
        let tau_thigh = (moment(&thigh_at, &thigh_com, THIGH_MASS_KG)
            + moment(&thigh_at, &calf_com, CALF_MASS_KG))
        .dot(&y_axis);
        let tau_calf = moment(&knee_at, &calf_com, CALF_MASS_KG).dot(&y_axis);
        [tau_hip, tau_thigh, tau_calf]
    }

    /// Advances the physics by `dt_s` (one substep; keep it at or below 1 ms).
    pub fn step(&mut self, dt_s: f64) {
        let g_body = self.stand_rotation().inverse() * Vector3::new(0.0, 0.0, -GRAVITY_MPS2);
        for leg in 0..4 {
            let tau_g = self.gravity_torques(leg, &g_body);
            for k in 0..3 {
                let i = leg * 3 + k;
                if let Some(q) = self.held_rad[i] {
                    self.q_rad[i] = q;
                    self.dq_radps[i] = 0.0;
                    self.tau_motor_nm[i] = self.motor_torque(i);
                    continue;
                }
                let tau_m = self.motor_torque(i);
                self.tau_motor_nm[i] = tau_m;
                let (q, dq) = (self.q_rad[i], self.dq_radps[i]);
                let [lo, hi] = END_STOPS_RAD[k];
                let stop = if q < lo {
                    END_STOP_STIFFNESS_NM_PER_RAD * (lo - q) - END_STOP_DAMPING_NMS * dq.min(0.0)
                } else if q > hi {
                    END_STOP_STIFFNESS_NM_PER_RAD * (hi - q) - END_STOP_DAMPING_NMS * dq.max(0.0)
                } else {
                    0.0
                };
                let friction = -self.viscous_nms * dq
                    - self.coulomb_nm * (dq / COULOMB_SMOOTHING_RADPS).tanh();
                let ddq = (tau_m + tau_g[k] + friction + stop) / self.inertia_kgm2[i];
                // Semi-implicit Euler: stable for the stiff gains the motors use.
                self.dq_radps[i] = dq + ddq * dt_s;
                self.q_rad[i] = q + self.dq_radps[i] * dt_s;
            }
        }
        self.time_s += dt_s;
    }

    /// The state frame the robot would send now.
    pub fn state(&mut self, tick: u32) -> LowState {
        let rot = self.stand_rotation();
        let q = nalgebra::UnitQuaternion::from_rotation_matrix(&rot);
        let accel = rot.inverse() * Vector3::new(0.0, 0.0, GRAVITY_MPS2);
        let noise = self.gyro_noise_radps;
        let gyro: [f32; 3] = std::array::from_fn(|_| (self.rng.normal() * noise) as f32);
        let mut st = LowState {
            imu: Imu {
                quaternion_wxyz: [q.w as f32, q.i as f32, q.j as f32, q.k as f32],
                gyroscope_radps: gyro,
                accelerometer_mps2: [accel.x as f32, accel.y as f32, accel.z as f32],
                rpy_rad: [self.tilt_roll_rad as f32, self.tilt_pitch_rad as f32, 0.0],
                temperature_c: 35,
            },
            tick,
            ..LowState::default()
        };
        for i in 0..NUM_JOINTS {
            st.motors[i] = MotorState {
                mode: self.cmd.motors[i].mode,
                q_rad: self.q_rad[i] as f32,
                dq_radps: self.dq_radps[i] as f32,
                tau_est_nm: self.tau_motor_nm[i] as f32,
                q_raw_rad: self.q_rad[i] as f32,
                dq_raw_radps: self.dq_radps[i] as f32,
                temperature_c: 30,
                ..MotorState::default()
            };
        }
        st
    }
}

/// The stand behind the UDP server: one substep per `physics_rate_hz`.
pub struct StandPlantAt {
    pub plant: StandPlant,
    pub dt_s: f64,
}

impl Plant for StandPlantAt {
    fn apply(&mut self, cmd: &LowCmd) {
        self.plant.apply(cmd);
    }

    fn step(&mut self) {
        self.plant.step(self.dt_s);
    }

    fn dt_s(&self) -> f64 {
        self.dt_s
    }

    fn time_s(&self) -> f64 {
        self.plant.time_s()
    }

    fn state(&mut self, tick: u32) -> LowState {
        self.plant.state(tick)
    }

    fn joints(&self) -> ([f64; NUM_JOINTS], [f64; NUM_JOINTS], [f64; NUM_JOINTS]) {
        (
            self.plant.q_rad(),
            self.plant.dq_radps(),
            self.plant.tau_motor_nm(),
        )
    }

    fn set_tilt_deg(&mut self, roll_deg: f64, pitch_deg: f64) -> Result<(), &'static str> {
        self.plant.set_tilt_deg(roll_deg, pitch_deg);
        Ok(())
    }

    fn hold_joint(&mut self, i: usize, q_rad: Option<f64>) -> Result<(), &'static str> {
        self.plant.hold_joint(i, q_rad);
        Ok(())
    }

    fn describe(&self) -> String {
        format!(
            "stub plant (an Aliengo on a test stand, roll {:.1}°, pitch {:.1}°)",
            self.plant.tilt_roll_rad.to_degrees(),
            self.plant.tilt_pitch_rad.to_degrees()
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::robot::wire::MotorCmd;

    fn plant() -> StandPlant {
        StandPlant::new(&PlantConfig {
            gyro_noise_std_radps: 0.0,
            ..PlantConfig::default()
        })
    }

    #[test]
    fn an_unpowered_leg_comes_to_rest_where_gravity_balances() {
        let mut p = StandPlant::new(&PlantConfig {
            gyro_noise_std_radps: 0.0,
            coulomb_friction_nm: 0.0,
            viscous_friction_nms: 0.3,
            ..PlantConfig::default()
        });
        for i in 0..NUM_JOINTS {
            p.q_rad[i] = [0.0, 0.8, -1.5][i % 3];
        }
        for _ in 0..40_000 {
            p.step(0.0005);
        }
        let g = p.stand_rotation().inverse() * Vector3::new(0.0, 0.0, -GRAVITY_MPS2);
        for leg in 0..4 {
            let tau_g = p.gravity_torques(leg, &g);
            for k in 0..3 {
                let i = leg * 3 + k;
                let at_stop = p.q_rad[i] > END_STOPS_RAD[k][1] - 0.05;
                assert!(p.dq_radps[i].abs() < 1e-2, "joint {i} still moving");
                assert!(
                    at_stop || tau_g[k].abs() < 0.05,
                    "joint {i}: gravity {}",
                    tau_g[k]
                );
            }
            // Mirror symmetry: left and right legs hang as mirror images.
        }
        assert!((p.q_rad[0] + p.q_rad[3]).abs() < 1e-6);
        assert!((p.q_rad[1] - p.q_rad[4]).abs() < 1e-6);
    }

    #[test]
    fn motor_side_pd_reaches_its_target_against_gravity() {
        let mut p = plant();
        let mut cmd = LowCmd::default();
        for i in 0..NUM_JOINTS {
            cmd.motors[i] = MotorCmd {
                q_rad: [0.0, 0.8, -1.5][i % 3],
                dq_radps: 0.0,
                kp: 80.0,
                kd: 3.0,
                ..MotorCmd::SDK_DEFAULT
            };
        }
        p.apply(&cmd);
        for _ in 0..6000 {
            p.step(0.0005);
        }
        for i in 0..NUM_JOINTS {
            let err = p.q_rad[i] - [0.0, 0.8, -1.5][i % 3];
            assert!(err.abs() < 0.05, "joint {i} error {err}");
        }
    }

    #[test]
    fn tilted_stand_shows_in_the_imu() {
        let mut p = plant();
        p.set_tilt_deg(0.0, 15.0);
        let st = p.state(0);
        let [w, x, y, z] = st.imu.quaternion_wxyz.map(|v| v as f64);
        let gx = 2.0 * (w * y - x * z);
        assert!((gx - 15f64.to_radians().sin()).abs() < 1e-5, "gx {gx}");
        assert!(
            (st.imu.accelerometer_mps2[2] as f64 - 9.81 * 15f64.to_radians().cos()).abs() < 1e-4
        );
    }
}
