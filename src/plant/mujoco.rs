//! The whole Aliengo in MuJoCo (`assets/aliengo/aliengo.xml`, the model the trainer uses too) on a
//! [`Scene`]. Every physics step closes the motor drivers' PD law on the last command and feeds
//! the torque to the model's torque motors; the IMU block comes from the model's sensors, the
//! foot forces from its touch sensors.
//!
//! The robot starts as on the real robot: lying on the ground with the motors off. The plant
//! drops it from the model's `lying` keyframe and lets it settle with zero torque before the
//! clock starts.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use mujoco_rs::prelude::{MjData, MjModel, MjtObjBase};

use crate::config::PlantConfig;
use crate::plant::model::Rng;
use crate::plant::uav::{self, Rotors, Touch, UavStart, UavTruth};
use crate::plant::{GroundTruth, Plant, Scene, motor_torque, rpy_of_quat};
use crate::robot::wire::{Imu, LowCmd, LowState, MotorState, NUM_JOINTS};

/// `mj_version()` of the MuJoCo mujoco-rs 7.0.0 binds.
const MUJOCO_VERSION: i32 = 3_017_000;
/// Trunk origin above the ground in the `lying` keyframe, m.
const LYING_HEIGHT_M: f64 = 0.16;

/// A MuJoCo plant that could not be built.
#[derive(Debug, thiserror::Error)]
pub enum MujocoError {
    #[error("{path}: cannot read the model: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {message}")]
    Model { path: PathBuf, message: String },
    #[error("{path}: the model has no {kind} named {name:?}")]
    Missing {
        path: PathBuf,
        kind: &'static str,
        name: String,
    },
    #[error("libmujoco is version {found}, himha is built for MuJoCo 3.17.0")]
    Version { found: i32 },
}

/// Where the sensors' values sit in `sensordata`.
#[derive(Debug, Clone, Copy)]
struct SensorAt {
    quat: usize,
    gyro: usize,
    acc: usize,
    touch: [usize; 4],
}

/// The UAV's place in the model and its rotors' state.
struct UavInWorld {
    body: usize,
    /// First qpos / qvel of its free joint.
    qpos: usize,
    qvel: usize,
    feet: [usize; 4],
    frame: usize,
    plate: usize,
    rotors: Rotors,
    command: [f64; 4],
    /// Simulated time the command arrived (it lapses after `uav::COMMAND_TIMEOUT_S`).
    command_at_s: f64,
}

pub struct MujocoPlant {
    data: MjData<Arc<MjModel>>,
    uav: Option<UavInWorld>,
    scene: Scene,
    cmd: LowCmd,
    tau_nm: [f64; NUM_JOINTS],
    torque_limit_nm: [f64; NUM_JOINTS],
    sensors: SensorAt,
    dt_s: f64,
    /// Simulated time spent settling, not counted in [`Plant::time_s`].
    settled_at_s: f64,
    gyro_noise_radps: f64,
    rng: Rng,
}

const LEGS: [&str; 4] = ["FR", "FL", "RR", "RL"];

impl MujocoPlant {
    /// Loads `model` (the MJCF file), adds the scene, sets the ground friction and lets the
    /// robot settle on the ground.
    pub fn new(cfg: &PlantConfig, model: &Path, scene: Scene) -> Result<MujocoPlant, MujocoError> {
        MujocoPlant::with_uav(cfg, model, scene, None)
    }

    /// [`MujocoPlant::new`] with a quadrotor ([`uav`]) standing on the ground at `uav`.
    pub fn with_uav(
        cfg: &PlantConfig,
        model: &Path,
        scene: Scene,
        uav_start: Option<UavStart>,
    ) -> Result<MujocoPlant, MujocoError> {
        // SAFETY: a pure query of the linked library's version.
        let found = unsafe { mujoco_rs::mujoco_c::mj_version() };
        if found != MUJOCO_VERSION {
            return Err(MujocoError::Version { found });
        }
        let path = model.to_owned();
        let text = std::fs::read_to_string(model).map_err(|source| MujocoError::Read {
            path: path.clone(),
            source,
        })?;
        let bad_xml = |message: String| MujocoError::Model {
            path: path.clone(),
            message,
        };
        let mut xml = scene.compose(&text).map_err(|m| bad_xml(m.to_owned()))?;
        if let Some(start) = &uav_start {
            xml = uav::add_to_xml(&xml, start).map_err(bad_xml)?;
        }
        let mut m = MjModel::from_xml_string(&xml).map_err(|e| MujocoError::Model {
            path: path.clone(),
            message: e.to_string(),
        })?;
        let id = |m: &MjModel, kind: MjtObjBase, what: &'static str, name: &str| {
            m.name_to_id(kind, name)
                .ok_or_else(|| MujocoError::Missing {
                    path: path.clone(),
                    kind: what,
                    name: name.to_owned(),
                })
        };
        let sensor = |m: &MjModel, name: &str| -> Result<usize, MujocoError> {
            let i = id(m, MjtObjBase::mjOBJ_SENSOR, "sensor", name)?;
            Ok(m.sensor_adr()[i] as usize)
        };
        let sensors = SensorAt {
            quat: sensor(&m, "imu_quat")?,
            gyro: sensor(&m, "imu_gyro")?,
            acc: sensor(&m, "imu_acc")?,
            touch: [
                sensor(&m, "FR_touch")?,
                sensor(&m, "FL_touch")?,
                sensor(&m, "RR_touch")?,
                sensor(&m, "RL_touch")?,
            ],
        };
        // Joints and actuators in SDK order (the model's convention; checked, not assumed).
        for (leg_i, leg) in LEGS.iter().enumerate() {
            for (k, part) in ["hip", "thigh", "calf"].iter().enumerate() {
                let i = leg_i * 3 + k;
                let j = id(
                    &m,
                    MjtObjBase::mjOBJ_JOINT,
                    "joint",
                    &format!("{leg}_{part}_joint"),
                )?;
                let a = id(
                    &m,
                    MjtObjBase::mjOBJ_ACTUATOR,
                    "actuator",
                    &format!("{leg}_{part}"),
                )?;
                if m.jnt_qposadr()[j] as usize != 7 + i || a != i {
                    return Err(MujocoError::Model {
                        path: path.clone(),
                        message: format!("joint {leg}_{part} is not SDK motor {i} in the model"),
                    });
                }
            }
        }
        let lying = id(&m, MjtObjBase::mjOBJ_KEY, "keyframe", "lying")?;
        id(&m, MjtObjBase::mjOBJ_BODY, "body", "trunk")?;
        let uav_parts = match uav_start {
            None => None,
            Some(_) => {
                let geom = |name: &str| id(&m, MjtObjBase::mjOBJ_GEOM, "geom", name);
                let j = id(&m, MjtObjBase::mjOBJ_JOINT, "joint", uav::JOINT)?;
                let (qpos, qvel) = (m.jnt_qposadr()[j] as usize, m.jnt_dofadr()[j] as usize);
                // The robot's 19 qpos and 18 dofs come first, untouched.
                if qpos != 7 + NUM_JOINTS || qvel != 6 + NUM_JOINTS {
                    return Err(MujocoError::Model {
                        path: path.clone(),
                        message: format!("the UAV's free joint is at qpos {qpos}, expected 19"),
                    });
                }
                Some(UavInWorld {
                    body: id(&m, MjtObjBase::mjOBJ_BODY, "body", uav::BODY)?,
                    qpos,
                    qvel,
                    feet: [
                        geom(uav::FEET[0])?,
                        geom(uav::FEET[1])?,
                        geom(uav::FEET[2])?,
                        geom(uav::FEET[3])?,
                    ],
                    frame: geom(uav::FRAME_GEOM)?,
                    plate: geom("plate")?,
                    rotors: Rotors::default(),
                    command: [0.0; 4],
                    command_at_s: f64::NEG_INFINITY,
                })
            }
        };
        // The ground's friction is the one that counts in a foot contact (terrain priority 1).
        let ground = cfg.mujoco.ground_friction;
        let world_geoms: Vec<usize> = (0..m.geom_bodyid().len())
            .filter(|&g| m.geom_bodyid()[g] == 0)
            .collect();
        for g in world_geoms {
            m.geom_friction_mut()[g][0] = ground;
        }
        let torque_limit_nm: [f64; NUM_JOINTS] =
            std::array::from_fn(|i| m.actuator_ctrlrange()[i][1]);
        let dt_s = m.opt().timestep;
        let mut data = MjData::new(Arc::new(m));
        data.reset_keyframe(lying).map_err(|e| MujocoError::Model {
            path: path.clone(),
            message: e.to_string(),
        })?;
        // Onto the scene's ground: lift by the ground height, pitch with the ground.
        let (ground_z, pitch) = scene.start();
        {
            let qpos = data.qpos_mut();
            qpos[0] = LYING_HEIGHT_M * pitch.sin();
            qpos[1] = 0.0;
            qpos[2] = ground_z + LYING_HEIGHT_M * pitch.cos();
            qpos[3] = (pitch / 2.0).cos();
            qpos[4] = 0.0;
            qpos[5] = (pitch / 2.0).sin();
            qpos[6] = 0.0;
        }
        let mut cmd = LowCmd::default();
        // A robot that has never been commanded does nothing: no gains, no torque.
        for mc in cmd.motors.iter_mut() {
            mc.mode = 0;
        }
        let mut plant = MujocoPlant {
            data,
            uav: uav_parts,
            scene,
            cmd,
            tau_nm: [0.0; NUM_JOINTS],
            torque_limit_nm,
            sensors,
            dt_s,
            settled_at_s: 0.0,
            gyro_noise_radps: cfg.gyro_noise_std_radps as f64,
            rng: Rng::new(cfg.seed),
        };
        let settle_steps = (cfg.mujoco.settle_s / dt_s).round() as usize;
        for _ in 0..settle_steps {
            plant.step();
        }
        plant.settled_at_s = plant.data.ffi().time;
        Ok(plant)
    }

    pub fn scene(&self) -> Scene {
        self.scene
    }

    pub fn model(&self) -> &MjModel {
        self.data.model()
    }

    fn q(&self, i: usize) -> f64 {
        self.data.qpos()[7 + i]
    }

    fn dq(&self, i: usize) -> f64 {
        self.data.qvel()[6 + i]
    }

    /// Spins the UAV's rotors for one step and applies their wrench.
    fn step_uav(&mut self) {
        let Some(u) = self.uav.as_mut() else {
            return;
        };
        let now = self.data.ffi().time;
        let cmd = if now - u.command_at_s <= uav::COMMAND_TIMEOUT_S {
            u.command
        } else {
            [0.0; 4]
        };
        u.rotors.step(cmd, self.dt_s);
        let qpos = self.data.qpos();
        let qvel = self.data.qvel();
        let q = uav::quat([
            qpos[u.qpos + 3],
            qpos[u.qpos + 4],
            qpos[u.qpos + 5],
            qpos[u.qpos + 6],
        ]);
        let v = [qvel[u.qvel], qvel[u.qvel + 1], qvel[u.qvel + 2]];
        let w = uav::wrench(&u.rotors, &q, v);
        let body = u.body;
        let f = &mut self.data.xfrc_applied_mut()[body];
        f[..3].copy_from_slice(&w.force_n);
        f[3..].copy_from_slice(&w.torque_nm);
    }

    fn sensor3(&self, at: usize) -> [f64; 3] {
        let s = self.data.sensordata();
        [s[at], s[at + 1], s[at + 2]]
    }
}

impl Plant for MujocoPlant {
    fn apply(&mut self, cmd: &LowCmd) {
        self.cmd = *cmd;
    }

    fn step(&mut self) {
        for i in 0..NUM_JOINTS {
            self.tau_nm[i] = motor_torque(
                &self.cmd.motors[i],
                self.q(i),
                self.dq(i),
                self.torque_limit_nm[i],
            );
        }
        self.data.ctrl_mut()[..NUM_JOINTS].copy_from_slice(&self.tau_nm);
        self.step_uav();
        self.data.step();
    }

    fn dt_s(&self) -> f64 {
        self.dt_s
    }

    fn time_s(&self) -> f64 {
        self.data.ffi().time - self.settled_at_s
    }

    fn state(&mut self, tick: u32) -> LowState {
        let s = self.sensors;
        let d = self.data.sensordata();
        let quat = [d[s.quat], d[s.quat + 1], d[s.quat + 2], d[s.quat + 3]];
        let acc = self.sensor3(s.acc);
        let noise = self.gyro_noise_radps;
        let gyro = self.sensor3(s.gyro).map(|g| g + noise * self.rng.normal());
        let rpy = rpy_of_quat(quat);
        let mut st = LowState {
            imu: Imu {
                quaternion_wxyz: quat.map(|v| v as f32),
                gyroscope_radps: gyro.map(|v| v as f32),
                accelerometer_mps2: acc.map(|v| v as f32),
                rpy_rad: rpy.map(|v| v as f32),
                temperature_c: 35,
            },
            tick,
            ..LowState::default()
        };
        for (k, at) in s.touch.iter().enumerate() {
            // Normal force in N: a standing Aliengo carries about 60 N a foot, above the
            // ~40 counts the robot's own contact reading means.
            st.foot_force[k] = d[*at].round().clamp(0.0, i16::MAX as f64) as i16;
        }
        for i in 0..NUM_JOINTS {
            let (q, dq) = (self.q(i) as f32, self.dq(i) as f32);
            st.motors[i] = MotorState {
                mode: self.cmd.motors[i].mode,
                q_rad: q,
                dq_radps: dq,
                tau_est_nm: self.tau_nm[i] as f32,
                q_raw_rad: q,
                dq_raw_radps: dq,
                temperature_c: 30,
                ..MotorState::default()
            };
        }
        st
    }

    fn joints(&self) -> ([f64; NUM_JOINTS], [f64; NUM_JOINTS], [f64; NUM_JOINTS]) {
        (
            std::array::from_fn(|i| self.q(i)),
            std::array::from_fn(|i| self.dq(i)),
            self.tau_nm,
        )
    }

    fn truth(&self) -> Option<GroundTruth> {
        let qpos = self.data.qpos();
        let qvel = self.data.qvel();
        let quat = [qpos[3], qpos[4], qpos[5], qpos[6]];
        let rot = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
            quat[0], quat[1], quat[2], quat[3],
        ));
        let v_world = nalgebra::Vector3::new(qvel[0], qvel[1], qvel[2]);
        let v_body = rot.inverse() * v_world;
        let up = rot * nalgebra::Vector3::z();
        let d = self.data.sensordata();
        Some(GroundTruth {
            time_s: self.time_s(),
            pos_m: [qpos[0], qpos[1], qpos[2]],
            quat_wxyz: quat,
            vel_world_mps: [qvel[0], qvel[1], qvel[2]],
            vel_body_mps: [v_body.x, v_body.y, v_body.z],
            // A free joint's angular velocity is in the body frame already.
            ang_vel_body_radps: [qvel[3], qvel[4], qvel[5]],
            rpy_rad: rpy_of_quat(quat),
            tilt_rad: up.z.clamp(-1.0, 1.0).acos(),
            height_m: qpos[2] - self.scene.ground_height_m(qpos[0]),
            q_rad: std::array::from_fn(|i| qpos[7 + i]),
            foot_force_n: self.sensors.touch.map(|at| d[at]),
        })
    }

    fn set_uav_command(&mut self, cmd: [f64; 4]) -> bool {
        let now = self.data.ffi().time;
        match self.uav.as_mut() {
            Some(u) => {
                u.command = cmd.map(|c| {
                    if c.is_finite() {
                        c.clamp(0.0, 1.0)
                    } else {
                        0.0
                    }
                });
                u.command_at_s = now;
                true
            }
            None => false,
        }
    }

    fn uav_truth(&self) -> Option<UavTruth> {
        let u = self.uav.as_ref()?;
        let qpos = self.data.qpos();
        let qvel = self.data.qvel();
        let p = &qpos[u.qpos..u.qpos + 7];
        let v = &qvel[u.qvel..u.qvel + 6];
        let mut feet = [Touch::Nothing; 4];
        let mut frame = Touch::Nothing;
        let bodies = self.model().geom_bodyid();
        for c in self.data.contact() {
            let [g1, g2] = [c.geom[0] as usize, c.geom[1] as usize];
            let other = |g: usize| {
                if g == u.plate {
                    Touch::Plate
                } else if bodies[g] == 0 {
                    Touch::Ground
                } else {
                    Touch::Robot
                }
            };
            for (mine, theirs) in [(g1, g2), (g2, g1)] {
                if let Some(k) = u.feet.iter().position(|&f| f == mine) {
                    feet[k] = other(theirs);
                } else if mine == u.frame {
                    frame = other(theirs);
                }
            }
        }
        // The plate's top centre and its velocity (trunk velocity plus ω × r).
        let tq = uav::quat([qpos[3], qpos[4], qpos[5], qpos[6]]);
        let r = tq * nalgebra::Vector3::new(0.0, 0.0, uav::PLATE_TOP_M);
        let w_world = tq * nalgebra::Vector3::new(qvel[3], qvel[4], qvel[5]);
        let plate_v = nalgebra::Vector3::new(qvel[0], qvel[1], qvel[2]) + w_world.cross(&r);
        Some(UavTruth {
            time_s: self.time_s(),
            pos_m: [p[0], p[1], p[2]],
            quat_wxyz: [p[3], p[4], p[5], p[6]],
            vel_world_mps: [v[0], v[1], v[2]],
            ang_vel_body_radps: [v[3], v[4], v[5]],
            rotor_speed_radps: u.rotors.speed_radps,
            command: u.command,
            feet,
            frame,
            plate_pos_m: [qpos[0] + r.x, qpos[1] + r.y, qpos[2] + r.z],
            plate_quat_wxyz: [qpos[3], qpos[4], qpos[5], qpos[6]],
            plate_vel_mps: [plate_v.x, plate_v.y, plate_v.z],
        })
    }

    fn describe(&self) -> String {
        match self.uav {
            Some(_) => format!("MuJoCo plant (scene {}, with a UAV)", self.scene),
            None => format!("MuJoCo plant (scene {})", self.scene),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::robot::wire::MotorCmd;

    fn model_path() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/aliengo/aliengo.xml")
    }

    fn plant(scene: &str) -> MujocoPlant {
        let cfg = PlantConfig {
            gyro_noise_std_radps: 0.0,
            ..PlantConfig::default()
        };
        MujocoPlant::new(&cfg, &model_path(), scene.parse().unwrap()).unwrap()
    }

    fn hold(p: &mut MujocoPlant, q: [f64; 3], kp: f32, kd: f32, seconds: f64) {
        let mut cmd = LowCmd::default();
        for i in 0..NUM_JOINTS {
            cmd.motors[i] = MotorCmd {
                q_rad: q[i % 3] as f32,
                dq_radps: 0.0,
                kp,
                kd,
                ..MotorCmd::SDK_DEFAULT
            };
        }
        p.apply(&cmd);
        for _ in 0..(seconds / p.dt_s()) as usize {
            p.step();
        }
    }

    #[test]
    fn the_dropped_robot_lies_on_its_belly_with_the_clock_at_zero() {
        let mut p = plant("flat");
        let t = p.truth().unwrap();
        assert!(p.time_s().abs() < 1e-9);
        // Trunk box half height 0.056: resting on the floor.
        assert!((0.045..0.075).contains(&t.height_m), "{t:?}");
        assert!(t.tilt_rad < 0.05, "{t:?}");
        let st = p.state(0);
        assert!(st.motors[..12].iter().all(|m| m.tau_est_nm == 0.0));
        // Folded legs: calves near their stop.
        assert!(t.q_rad[2] < -2.5 && t.q_rad[2] > -2.8, "{:?}", t.q_rad);
    }

    #[test]
    fn the_imu_reports_the_trunk_as_the_truth_sees_it() {
        let mut p = plant("slope:15");
        let t = p.truth().unwrap();
        let st = p.state(0);
        let pitch = st.imu.rpy_rad[1] as f64;
        assert!(
            (pitch - t.rpy_rad[1]).abs() < 0.2f64.to_radians(),
            "{pitch} vs {t:?}"
        );
        // Lying on the incline, nose uphill: the trunk is pitched by the slope, nose up.
        assert!(
            (pitch + 15f64.to_radians()).abs() < 1f64.to_radians(),
            "{pitch}"
        );
        let g: f64 = st
            .imu
            .accelerometer_mps2
            .iter()
            .map(|a| (*a as f64).powi(2))
            .sum();
        assert!(
            (g.sqrt() - 9.81).abs() < 0.1,
            "{:?}",
            st.imu.accelerometer_mps2
        );
    }

    #[test]
    fn the_motor_law_holds_the_stand_pose_and_reports_the_torque_it_applies() {
        let mut p = plant("flat");
        hold(&mut p, [0.0, 0.8, -1.5], 80.0, 3.0, 3.0);
        let t = p.truth().unwrap();
        assert!((0.30..0.40).contains(&t.height_m), "{t:?}");
        // The torque of a step is the law on the state the step starts from.
        let (q, dq, _) = p.joints();
        p.step();
        let (_, _, tau) = p.joints();
        let st = p.state(0);
        for i in 0..NUM_JOINTS {
            let law = 80.0 * ([0.0, 0.8, -1.5][i % 3] - q[i]) - 3.0 * dq[i];
            assert!((tau[i] - law.clamp(-44.4, 44.4)).abs() < 1e-5, "joint {i}");
            assert_eq!(st.motors[i].tau_est_nm, tau[i] as f32);
        }
        assert!(t.contacts().iter().all(|c| *c), "{:?}", t.foot_force_n);
        assert!(st.foot_force.iter().all(|f| *f > 20), "{:?}", st.foot_force);
    }

    #[test]
    fn every_scene_loads_with_the_robot_lying_in_front_of_its_terrain() {
        for name in [
            "stairs:15",
            "track:stairs",
            "track:slopes",
            "slope:-10",
            "slope:30",
        ] {
            let p = plant(name);
            let t = p.truth().unwrap();
            assert!((0.045..0.075).contains(&t.height_m), "{name}: {t:?}");
            // Terrain ahead, where the scene says it is.
            let ahead = p.scene().ground_height_m(crate::scene::START_GAP_M + 0.2);
            assert!(name.starts_with("slope") || ahead > 0.02, "{name}: {ahead}");
        }
    }

    #[test]
    fn the_terrain_in_mujoco_is_where_the_scene_definition_puts_it() {
        // What a trainer reimplements is checked against what MuJoCo collides with.
        for name in [
            "stairs:12",
            "track:stairs",
            "track:slopes",
            "slope:15",
            "slope:-25",
        ] {
            let mut p = plant(name);
            let scene = p.scene();
            let trunk = p.model().name_to_id(MjtObjBase::mjOBJ_BODY, "trunk");
            let mut x = -2.9;
            while x < 80.5 {
                // Between treads the ground steps; a ray exactly there may hit either side.
                let frac = ((x - crate::scene::START_GAP_M) / 0.4).fract().abs();
                if (0.05..0.95).contains(&frac) {
                    let (geom, d) =
                        p.data
                            .ray(&[x, 0.3, 10.0], &[0.0, 0.0, -1.0], None, true, trunk, None);
                    assert!(geom.is_some(), "{name}: nothing under x = {x}");
                    let z = 10.0 - d;
                    let want = scene.ground_height_m(x);
                    assert!(
                        (z - want).abs() < 2e-3,
                        "{name}: x {x}: MuJoCo {z}, definition {want}"
                    );
                }
                x += 0.13;
            }
        }
    }

    #[test]
    fn a_missing_model_or_part_is_named() {
        let cfg = PlantConfig::default();
        let e = MujocoPlant::new(&cfg, Path::new("/nonexistent.xml"), Scene::Flat)
            .err()
            .unwrap();
        assert!(e.to_string().contains("/nonexistent.xml"), "{e}");
        let dir = std::env::temp_dir().join(format!("himha-mj-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let bad = dir.join("bad.xml");
        let text = std::fs::read_to_string(model_path()).unwrap();
        std::fs::write(&bad, text.replace("name=\"imu_gyro\"", "name=\"gyro\"")).unwrap();
        let e = MujocoPlant::new(&cfg, &bad, Scene::Flat).err().unwrap();
        assert!(e.to_string().contains("imu_gyro"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}

#[cfg(test)]
mod uav_tests {
    use super::*;

    fn plant_with_uav(x_m: f64, y_m: f64) -> MujocoPlant {
        let cfg = PlantConfig {
            gyro_noise_std_radps: 0.0,
            ..PlantConfig::default()
        };
        let model = Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/aliengo/aliengo.xml");
        let start = UavStart {
            x_m,
            y_m,
            ground_z_m: 0.0,
            yaw_rad: 0.3,
        };
        MujocoPlant::with_uav(&cfg, &model, Scene::Flat, Some(start)).unwrap()
    }

    /// Puts the UAV at `pos` at rest, level, rotors turning at `thrust_n` each.
    fn place(p: &mut MujocoPlant, pos: [f64; 3], thrust_n: f64) {
        let u = p.uav.as_mut().unwrap();
        u.rotors = Rotors::at_thrust(thrust_n);
        let (qa, va) = (u.qpos, u.qvel);
        let qpos = p.data.qpos_mut();
        qpos[qa..qa + 7].copy_from_slice(&[pos[0], pos[1], pos[2], 1.0, 0.0, 0.0, 0.0]);
        p.data.qvel_mut()[va..va + 6].fill(0.0);
    }

    fn run(p: &mut MujocoPlant, cmd: [f64; 4], seconds: f64) {
        for _ in 0..(seconds / p.dt_s()).round() as usize {
            p.set_uav_command(cmd);
            p.step();
        }
    }

    #[test]
    fn the_uav_stands_on_the_ground_beside_the_robot_which_keeps_its_indices() {
        let mut p = plant_with_uav(-1.5, 1.0);
        let t = p.uav_truth().unwrap();
        assert_eq!(t.feet, [Touch::Ground; 4], "{t:?}");
        assert!((t.pos_m[2] - uav::REST_HEIGHT_M).abs() < 2e-3, "{t:?}");
        assert!((t.pos_m[0] + 1.5).abs() < 1e-3 && (t.pos_m[1] - 1.0).abs() < 1e-3);
        // The robot still lies where it did, its joints where the plant reads them.
        let r = p.truth().unwrap();
        assert!((0.045..0.075).contains(&r.height_m), "{r:?}");
        assert!(r.q_rad[2] < -2.5, "{:?}", r.q_rad);
        // The plate is 6.2 cm above the trunk origin, level with it.
        assert!((t.plate_pos_m[2] - r.pos_m[2] - uav::PLATE_TOP_M).abs() < 2e-3);
        // Motors off: it stays put.
        run(&mut p, [0.0; 4], 0.5);
        let t2 = p.uav_truth().unwrap();
        assert!((t2.pos_m[2] - t.pos_m[2]).abs() < 1e-3, "{t2:?}");
    }

    #[test]
    fn hover_thrust_holds_the_uav_still_in_the_air() {
        let mut p = plant_with_uav(-1.5, 1.0);
        place(&mut p, [-1.5, 1.0, 1.0], uav::hover_thrust_n());
        let hover = [uav::command_for_thrust(uav::hover_thrust_n()); 4];
        run(&mut p, hover, 1.0);
        let t = p.uav_truth().unwrap();
        assert!((t.pos_m[2] - 1.0).abs() < 1e-3, "{t:?}");
        assert!(t.vel_world_mps.iter().all(|v| v.abs() < 2e-3), "{t:?}");
        assert!(t.ang_vel_body_radps.iter().all(|w| w.abs() < 1e-6), "{t:?}");
        assert_eq!(t.feet, [Touch::Nothing; 4]);
    }

    #[test]
    fn a_thrust_step_lifts_the_uav_as_the_motor_lag_says() {
        let mut p = plant_with_uav(-1.5, 1.0);
        place(&mut p, [-1.5, 1.0, 1.0], uav::hover_thrust_n());
        let (w0, w1) = (
            uav::command_for_thrust(uav::hover_thrust_n()) * uav::MAX_ROTOR_SPEED_RADPS,
            0.85 * uav::MAX_ROTOR_SPEED_RADPS,
        );
        // The analytic vertical speed: ω(t) = w1 + (w0 − w1) e^(−t/τ_up), a = (4 k ω² − m g) / m.
        let (mut v, dt) = (0.0, 1e-5);
        let mut want = Vec::new();
        for i in 1..=(0.2 / dt) as usize {
            let t = i as f64 * dt;
            let w = w1 + (w0 - w1) * (-t / uav::MOTOR_TAU_UP_S).exp();
            v += (4.0 * uav::MOTOR_CONSTANT * w * w / uav::MASS_KG - uav::GRAVITY_MPS2) * dt;
            if i % 1000 == 0 {
                want.push(v);
            }
        }
        for (k, v_want) in want.iter().enumerate() {
            run(&mut p, [0.85; 4], 0.01);
            let t = p.uav_truth().unwrap();
            let v = t.vel_world_mps[2];
            // 1 ms physics steps against the exact lag: a few per cent early on, drag later.
            assert!(
                (v - v_want).abs() < 0.03 * v_want.abs() + 2e-3,
                "at {} ms: {v} m/s, lag model {v_want}",
                (k + 1) * 10
            );
            if k == 0 {
                // After 10 ms the rotors are at 1 − e^(−0.8) of the step.
                let frac = (t.rotor_speed_radps[0] - w0) / (w1 - w0);
                assert!((frac - (1.0 - (-0.8f64).exp())).abs() < 1e-6, "{frac}");
            }
        }
    }

    #[test]
    fn a_lapsed_command_stops_the_rotors_and_a_dropped_uav_lands_on_the_plate() {
        let mut p = plant_with_uav(-1.5, 1.0);
        let r = p.truth().unwrap();
        // Above the lying robot's plate, rotors at hover, then no more commands.
        place(
            &mut p,
            [r.pos_m[0], r.pos_m[1], r.pos_m[2] + 0.35],
            uav::hover_thrust_n(),
        );
        for _ in 0..1500 {
            p.step();
        }
        let t = p.uav_truth().unwrap();
        assert!(t.rotor_speed_radps.iter().all(|w| *w < 1.0), "{t:?}");
        assert_eq!(t.feet, [Touch::Plate; 4], "{t:?}");
        let at = t.in_plate_frame(t.pos_m);
        assert!((at[2] - uav::REST_HEIGHT_M).abs() < 3e-3, "{at:?}");
        assert!(at[0].abs() < 0.01 && at[1].abs() < 0.01, "{at:?}");
    }
}
