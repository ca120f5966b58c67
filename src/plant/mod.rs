//! Plants: the robot's side of the protocol, for testing without a robot. Two physics models
//! sit behind one UDP server ([`server`]), which adds the robot's answering behaviour, the
//! command latency and every fault injection to either:
//!
//! - [`StandPlant`]: an Aliengo hanging on a test stand (fixed trunk, per-joint dynamics).
//! - [`MujocoPlant`]: the whole Aliengo in MuJoCo on a [`Scene`], with its ground truth.

pub mod model;
pub mod mujoco;
pub mod server;
pub mod truth;
pub mod uav;
pub mod uav_judge;
pub mod uav_sensors;

pub use crate::scene::{Scene, SceneError};
pub use model::StandPlant;
pub use mujoco::{MujocoError, MujocoPlant};
pub use server::{PlantHandle, PlantOptions, PlantStatus};
pub use truth::{
    EstimateError, EstimateErrorSummary, EstimatePairing, GroundTruth, TruthStats, TruthSummary,
};

use crate::robot::wire::{LowCmd, LowState, NUM_JOINTS};

/// One physics model of the robot behind the UDP server.
pub trait Plant: Send {
    /// The command the motor drivers follow from now on (their PD law runs every step).
    fn apply(&mut self, cmd: &LowCmd);
    /// Advances the physics by one step of [`Plant::dt_s`].
    fn step(&mut self);
    /// The physics step, s.
    fn dt_s(&self) -> f64;
    /// Simulated time since the start, s.
    fn time_s(&self) -> f64;
    /// The state frame the robot would send now (`tick` is its time stamp).
    fn state(&mut self, tick: u32) -> LowState;
    /// Joint angles, speeds and the torques the motors apply, SDK order.
    fn joints(&self) -> ([f64; NUM_JOINTS], [f64; NUM_JOINTS], [f64; NUM_JOINTS]);
    /// What really happens to the trunk and the feet, where the model knows it.
    fn truth(&self) -> Option<GroundTruth> {
        None
    }
    /// Tilts the test stand (plants without a stand refuse).
    fn set_tilt_deg(&mut self, _roll_deg: f64, _pitch_deg: f64) -> Result<(), &'static str> {
        Err("this plant has no test stand to tilt")
    }
    /// Holds a joint as if by hand (plants without a stand refuse).
    fn hold_joint(&mut self, _i: usize, _q_rad: Option<f64>) -> Result<(), &'static str> {
        Err("this plant cannot hold a joint by hand")
    }
    /// The rotor commands (speed fractions) of the UAV sharing the world; false without one.
    fn set_uav_command(&mut self, _cmd: [f64; 4]) -> bool {
        false
    }
    /// The ground truth of the UAV and the plate, where the plant has a UAV.
    fn uav_truth(&self) -> Option<uav::UavTruth> {
        None
    }
    /// A name for logs and summaries.
    fn describe(&self) -> String;
}

/// The Aliengo motor drivers' law for one joint: `tau_ff + Kp (q_des − q) + Kd (dq_des − dq)`,
/// where the PosStopF / VelStopF sentinels switch the position / velocity term off and any mode
/// other than servo gives no torque; clamped to `limit_nm`.
pub fn motor_torque(m: &crate::robot::wire::MotorCmd, q: f64, dq: f64, limit_nm: f64) -> f64 {
    use crate::robot::wire::{MODE_SERVO, POS_STOP_F, VEL_STOP_F};
    if m.mode != MODE_SERVO {
        return 0.0;
    }
    let mut tau = m.tau_nm as f64;
    if m.q_rad != POS_STOP_F {
        tau += m.kp as f64 * (m.q_rad as f64 - q);
    }
    if m.dq_radps != VEL_STOP_F {
        tau += m.kd as f64 * (m.dq_radps as f64 - dq);
    }
    tau.clamp(-limit_nm, limit_nm)
}

/// Roll, pitch, yaw (rad, Z-Y-X) of a unit quaternion (w, x, y, z), as the robot's IMU reports.
pub fn rpy_of_quat(q: [f64; 4]) -> [f64; 3] {
    let [w, x, y, z] = q;
    let roll = (2.0 * (w * x + y * z)).atan2(1.0 - 2.0 * (x * x + y * y));
    let pitch = (2.0 * (w * y - z * x)).clamp(-1.0, 1.0).asin();
    let yaw = (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z));
    [roll, pitch, yaw]
}

/// A plant that could not start.
#[derive(Debug, thiserror::Error)]
pub enum PlantError {
    #[error("plant.mujoco.scene: {0}")]
    Scene(#[from] SceneError),
    #[error(transparent)]
    Mujoco(#[from] MujocoError),
    #[error("plant: cannot bind {addr}: {source}")]
    Bind {
        addr: std::net::SocketAddr,
        source: std::io::Error,
    },
}

/// Starts the plant `cfg.plant` describes (`physics`, and for MuJoCo the model file resolved
/// against the configuration's directory and the scene) on `bind`.
pub fn spawn_configured(
    cfg: &crate::config::Config,
    bind: std::net::SocketAddr,
    opts: PlantOptions,
) -> Result<PlantHandle, PlantError> {
    let pc = &cfg.plant;
    let bound = |source| PlantError::Bind { addr: bind, source };
    match pc.physics {
        crate::config::PlantPhysics::Stub => {
            let stand = model::StandPlantAt {
                plant: StandPlant::new(pc),
                dt_s: 1.0 / pc.physics_rate_hz,
            };
            PlantHandle::spawn_plant(stand, pc, bind, opts).map_err(bound)
        }
        crate::config::PlantPhysics::Mujoco => {
            let scene: Scene = pc.mujoco.scene.parse()?;
            let plant = MujocoPlant::new(pc, &cfg.resolve(&pc.mujoco.model), scene)?;
            PlantHandle::spawn_plant(plant, pc, bind, opts).map_err(bound)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::robot::wire::{MotorCmd, POS_STOP_F, VEL_STOP_F};

    #[test]
    fn the_stop_sentinels_switch_the_terms_off_and_the_torque_is_clamped() {
        let m = MotorCmd {
            q_rad: 1.0,
            dq_radps: 2.0,
            tau_nm: 0.5,
            kp: 10.0,
            kd: 1.0,
            ..MotorCmd::SDK_DEFAULT
        };
        assert!((motor_torque(&m, 0.5, 1.0, 40.0) - (0.5 + 5.0 + 1.0)).abs() < 1e-6);
        let no_pos = MotorCmd {
            q_rad: POS_STOP_F,
            ..m
        };
        assert!((motor_torque(&no_pos, 0.5, 1.0, 40.0) - 1.5).abs() < 1e-6);
        let no_vel = MotorCmd {
            dq_radps: VEL_STOP_F,
            ..m
        };
        assert!((motor_torque(&no_vel, 0.5, 1.0, 40.0) - 5.5).abs() < 1e-6);
        assert_eq!(motor_torque(&m, -100.0, 0.0, 35.278), 35.278);
        let off = MotorCmd { mode: 0, ..m };
        assert_eq!(motor_torque(&off, 0.0, 0.0, 40.0), 0.0);
    }
}
