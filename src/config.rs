//! Typed configuration. Every section has Aliengo defaults; the shipped files spell them out.
//! Unknown keys, wrong types and out-of-range values are refused with the file and the key.

use std::fmt::Write as _;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::robot::joints::{DEFAULT_SDK_INDEX_OF_POLICY, JointMap};

/// A configuration that could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("{path}: cannot read: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {message}")]
    Parse { path: PathBuf, message: String },
    #[error("{path}: invalid configuration:\n{problems}")]
    Invalid { path: PathBuf, problems: String },
}

#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    pub robot: RobotConfig,
    #[serde(rename = "loop")]
    pub control_loop: LoopConfig,
    pub joints: JointsConfig,
    pub policy: PolicyConfig,
    pub modes: ModesConfig,
    pub safety: SafetyConfig,
    pub command: CommandConfig,
    pub ipc: IpcConfig,
    pub link: LinkConfig,
    pub plant: PlantConfig,
    pub record: RecordConfig,
    /// The directory relative paths in this file are resolved against (not a key).
    #[serde(skip)]
    pub base_dir: PathBuf,
}

/// Where the robot is and where we listen.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct RobotConfig {
    /// The robot's motion controller, `HOST:PORT`.
    pub address: SocketAddr,
    /// Our local socket, `HOST:PORT` (port 0 = any free port).
    pub bind: SocketAddr,
}

#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct LoopConfig {
    pub rate_hz: f64,
    /// The policy runs every `policy_decimation`-th tick (500 Hz / 10 = 50 Hz, as trained).
    pub policy_decimation: u32,
    /// SCHED_FIFO priority 1..99; 0 leaves the default scheduler.
    pub sched_fifo_priority: i32,
    /// CPUs to pin the loop thread to; empty = no pinning.
    pub cpu_affinity: Vec<usize>,
    pub mlockall: bool,
    /// Holds `/dev/cpu_dma_latency` at this many µs while the service runs (0: the CPUs never
    /// enter an idle state deeper than polling); -1 leaves it alone. Deep idle states make
    /// every wake-up late and every policy step start on cold caches; polling costs power.
    pub cpu_dma_latency_us: i32,
    /// Refuse to start when a real-time request above is refused (otherwise warn loudly).
    pub realtime_required: bool,
}

#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct PerJoint {
    pub hip: f32,
    pub thigh: f32,
    pub calf: f32,
}

#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct JointsConfig {
    /// `policy[i] = sdk[sdk_index_of_policy[i]]`.
    pub sdk_index_of_policy: [usize; 12],
    /// The policy's default pose, rad, the same for every leg.
    pub default_pose_rad: PerJoint,
    /// Position limits (Unitree's SDK and training ranges), rad, for the left legs; right hips
    /// are mirrored.
    pub hip_limits_rad: [f32; 2],
    pub thigh_limits_rad: [f32; 2],
    pub calf_limits_rad: [f32; 2],
    /// The mechanical range (Unitree's robot description), rad, left legs; right hips mirrored.
    /// The calf's SDK upper limit (-0.611) lies beyond its stop (-0.646).
    pub mech_hip_limits_rad: [f32; 2],
    pub mech_thigh_limits_rad: [f32; 2],
    pub mech_calf_limits_rad: [f32; 2],
    /// Joint targets stay twice this inside a mechanical stop; a joint trips once it is this
    /// close to one (see `safety.joint_limit_margin_rad` for the SDK side).
    pub stop_margin_rad: f32,
    pub torque_limit_nm: PerJoint,
    pub velocity_limit_radps: PerJoint,
}

#[derive(Debug, Clone, Copy, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum PdMode {
    /// The laptop computes torques every tick and sends them as feed-forward torque.
    Host,
    /// The laptop sends targets and gains; the motor drivers close the loop.
    Motor,
}

#[derive(Debug, Clone, Copy, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum HistoryStart {
    /// The history starts as zeros, like the training buffer.
    Zeros,
    /// The history starts filled with the first observation.
    First,
}

#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct ObsScales {
    pub command: [f32; 3],
    pub ang_vel: f32,
    pub dof_pos: f32,
    pub dof_vel: f32,
}

#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct PolicyConfig {
    /// The ONNX model, relative to this file.
    pub model: PathBuf,
    /// Steps in the network input (used when the model carries no metadata).
    pub history_len: usize,
    pub action_scale: f32,
    pub kp: f32,
    pub kd: f32,
    pub pd: PdMode,
    pub history_start: HistoryStart,
    pub obs_scales: ObsScales,
    pub clip_obs: f32,
    pub clip_actions: f32,
    /// The network's velocity output divided by this is m/s.
    pub est_vel_scale: f32,
    /// The policy sees D = 1 while docking. False holds D at 0 in the observation: the robot
    /// still docks (speed limits, lease, status) but does not level, as a policy without the
    /// docking signal (HIMLoco) would walk: the baseline of the docking campaign.
    pub docking_signal: bool,
}

#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct ModesConfig {
    /// StandUp: time to interpolate from the measured pose to the default pose.
    pub stand_duration_s: f32,
    pub stand_kp: f32,
    pub stand_kd: f32,
    /// StandUp and SitDown add the joint torques that carry the robot's weight on its four feet
    /// (from the IMU's attitude and the measured pose), blended in over the stand-up and out
    /// over the sit-down, so the stand holds the default pose instead of sagging off it: level
    /// on a slope. False on a test stand, where the feet carry nothing.
    pub stand_feedforward: bool,
    /// The weight the feed-forward carries: the robot with whatever it holds.
    pub stand_mass_kg: f32,
    /// Its centre of mass in the trunk frame (x forward, y left, z up).
    pub stand_com_m: [f32; 3],
    /// SitDown: time to interpolate to the sitting pose, then damping.
    pub sit_duration_s: f32,
    pub sit_pose_rad: PerJoint,
    /// Damping: velocity gain with zero position gain.
    pub damping_kd: f32,
}

#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct SafetyConfig {
    /// No valid state frame for this long -> Damping.
    pub silence_timeout_ms: f32,
    /// |roll| or |pitch| beyond these -> Damping (fall).
    pub max_roll_rad: f32,
    pub max_pitch_rad: f32,
    /// In the moving modes a joint trips when it is beyond its SDK limit by more than this,
    /// or within `joints.stop_margin_rad` of its mechanical stop, whichever comes first.
    pub joint_limit_margin_rad: f32,
    /// Unitree's PowerProtect: a counter rises each tick sum|tau·dq| exceeds this.
    pub power_limit_w: f32,
    pub power_trip_count: u32,
    /// Remote buttons (names as in the wire spec) that together trigger the e-stop.
    pub estop_buttons: Vec<String>,
    /// Run everything, send only damping frames.
    pub dry_run: bool,
    /// On shutdown, damping frames go out this long (so the legs come to rest), then the
    /// process exits.
    pub shutdown_damping_s: f32,
    /// A gap between two ticks of the loop longer than this trips `stall` in the moving modes
    /// (unset: the silence timeout).
    pub stall_timeout_ms: Option<f32>,
    /// A joint beyond `joints.velocity_limit_radps` trips `joint-velocity` once the overspeed
    /// has lasted this long (0: on the first state). An impact back-drives a leg past its
    /// motor's speed for a few milliseconds; a runaway or a failed encoder lasts longer.
    pub joint_velocity_persist_ms: f32,
}

impl SafetyConfig {
    /// The loop's own stall limit: `stall_timeout_ms`, or the silence timeout when unset.
    pub fn stall_timeout_ms(&self) -> f32 {
        self.stall_timeout_ms.unwrap_or(self.silence_timeout_ms)
    }
}

#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct CommandConfig {
    pub max_vx_mps: f32,
    pub max_vy_mps: f32,
    pub max_wz_radps: f32,
    pub docking_max_vx_mps: f32,
    pub docking_max_vy_mps: f32,
    pub docking_max_wz_radps: f32,
    /// A velocity command falls back to zero after this long unless renewed: the longest one
    /// request holds (`himha walk --for S` renews it while it runs).
    pub timeout_s: f32,
    /// Use the handheld remote's sticks (they win over the CLI while deflected).
    pub remote_enabled: bool,
    pub remote_deadband: f32,
}

#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct IpcConfig {
    /// Separates several services on one machine (`--instance` overrides it).
    pub instance: String,
}

/// The zenoh link to the UAV.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct LinkConfig {
    pub enabled: bool,
    /// "peer" or "client".
    pub mode: String,
    pub listen: Vec<String>,
    pub connect: Vec<String>,
    pub multicast_scouting: bool,
    pub request_key: String,
    pub imu_key: String,
    pub velocity_key: String,
    pub status_key: String,
    /// A docking request holds for this long unless refreshed.
    pub lease_s: f32,
    pub publish_rate_hz: f32,
    /// Publish state also outside docking.
    pub publish_always: bool,
    /// The Safety Period: calm metric window and weights.
    pub calm_window_s: f32,
    pub calm_w_omega: f32,
    pub calm_w_roll: f32,
    pub calm_w_pitch: f32,
    pub calm_bound: f32,
    /// A zenoh json5 file merged over the settings above (TLS, access control).
    pub zenoh_config: Option<PathBuf>,
    /// Frame id written in ROS message headers.
    pub frame_id: String,
    /// Status rate outside docking (0 = status only while docking or `publish_always`).
    pub status_idle_rate_hz: f32,
    /// Status encoding: "json" (plain JSON text) or "ros_string" (the same JSON inside a
    /// CDR `std_msgs/msg/String`, for ROS 2 UAVs behind zenoh-bridge-ros2dds).
    pub status_format: String,
    /// "plain" (the keys above as zenoh keys) or "rmw_zenoh" (ROS 2's Zenoh middleware: the
    /// keys are ROS topic names, with rmw_zenoh's data keys, attachment and liveliness tokens;
    /// the status is a `std_msgs/msg/String`).
    pub key_style: String,
    /// ROS_DOMAIN_ID of the ROS 2 graph (rmw_zenoh style).
    pub ros_domain_id: u32,
    /// The node the link appears as, and its namespace (the topics' too).
    pub ros_node_name: String,
    pub ros_namespace: String,
}

/// Which physics runs behind the plant's UDP server.
#[derive(Debug, Clone, Copy, Deserialize, Serialize, PartialEq, Eq, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum PlantPhysics {
    /// An Aliengo hanging on a test stand (fixed trunk, per-joint dynamics).
    Stub,
    /// The whole Aliengo in MuJoCo on a scene.
    Mujoco,
}

/// A plant: the robot's side of the protocol. The keys above `[plant.mujoco]` are the stub's,
/// except `physics`, `command_latency_ms`, `truth_rate_hz`, `gyro_noise_std_radps`, `seed` and
/// `faults`, which both plants use.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct PlantConfig {
    pub physics: PlantPhysics,
    /// A command reaches the motors this long after it arrives (the reply is not delayed).
    pub command_latency_ms: f64,
    /// Rate of the ground truth the plant publishes (MuJoCo plant).
    pub truth_rate_hz: f64,
    /// Stub physics rate; the plant integrates several substeps per command. The MuJoCo plant
    /// steps at the model's own timestep (1 ms in the shipped model).
    pub physics_rate_hz: f64,
    /// Stand orientation, degrees.
    pub tilt_roll_deg: f32,
    pub tilt_pitch_deg: f32,
    pub gyro_noise_std_radps: f32,
    /// Reflected rotor inertia, kg·m² per joint.
    pub rotor_inertia_kgm2: PerJoint,
    pub viscous_friction_nms: f32,
    pub coulomb_friction_nm: f32,
    /// Pose at start, rad.
    pub initial_pose_rad: PerJoint,
    pub seed: u64,
    pub faults: FaultConfig,
    pub mujoco: MujocoConfig,
}

/// The MuJoCo plant.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct MujocoConfig {
    /// The MJCF model, relative to this file (the one the trainer uses too).
    pub model: PathBuf,
    /// `flat`, `slope:<deg>`, `stairs:<step cm>`, `track:stairs` or `track:slopes`.
    pub scene: String,
    /// Sliding friction coefficient of the ground and terrain.
    pub ground_friction: f64,
    /// Simulated time the dropped robot settles for before the plant answers.
    pub settle_s: f64,
}

/// The flight recorder (`himha record`; started by `himha run` when enabled).
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct RecordConfig {
    /// Start the recorder with `himha run`.
    pub enabled: bool,
    /// Where recordings go, relative to this file.
    pub dir: PathBuf,
    /// Start a new file beyond this size.
    pub max_file_size_mb: f64,
    /// Start a new file after this long.
    pub max_file_duration_s: f64,
    /// A chunk is written when it holds this much (before compression) ...
    pub chunk_size_kb: u32,
    /// ... or when it is this old: the most a killed recorder loses.
    pub chunk_interval_s: f64,
    /// "lz4" or "none".
    pub compression: String,
    /// States the recorder's IPC queue holds (512 = 1 s at 500 Hz) before the oldest are dropped.
    pub queue_samples: usize,
    /// Niceness of the recorder thread (0..19), so it yields to the loop.
    pub nice: i32,
}

/// Faults the stub plant can inject, each off by default.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq, Default)]
#[serde(deny_unknown_fields, default)]
pub struct FaultConfig {
    /// Probability that a reply is dropped.
    pub loss_probability: f64,
    /// Every `burst_every` replies, drop `burst_length` in a row (0 = off).
    pub burst_every: u32,
    pub burst_length: u32,
    pub extra_delay_ms: f64,
    pub corrupt_crc_probability: f64,
    pub truncate_probability: f64,
    pub nan_probability: f64,
    pub old_firmware_probability: f64,
    /// Go silent for `silent_for_ms` starting `silent_after_ms` after the first command.
    pub silent_after_ms: Option<f64>,
    pub silent_for_ms: f64,
}

impl Default for Config {
    fn default() -> Self {
        Config {
            robot: RobotConfig::default(),
            control_loop: LoopConfig::default(),
            joints: JointsConfig::default(),
            policy: PolicyConfig::default(),
            modes: ModesConfig::default(),
            safety: SafetyConfig::default(),
            command: CommandConfig::default(),
            ipc: IpcConfig::default(),
            link: LinkConfig::default(),
            plant: PlantConfig::default(),
            record: RecordConfig::default(),
            base_dir: PathBuf::from("."),
        }
    }
}

impl Default for RobotConfig {
    fn default() -> Self {
        RobotConfig {
            address: "192.168.123.10:8007".parse().unwrap(),
            bind: "0.0.0.0:8080".parse().unwrap(),
        }
    }
}

impl Default for LoopConfig {
    fn default() -> Self {
        LoopConfig {
            rate_hz: 500.0,
            policy_decimation: 10,
            sched_fifo_priority: 0,
            cpu_affinity: Vec::new(),
            mlockall: false,
            cpu_dma_latency_us: -1,
            realtime_required: false,
        }
    }
}

impl Default for PerJoint {
    fn default() -> Self {
        PerJoint {
            hip: 0.0,
            thigh: 0.0,
            calf: 0.0,
        }
    }
}

impl PerJoint {
    pub const fn new(hip: f32, thigh: f32, calf: f32) -> PerJoint {
        PerJoint { hip, thigh, calf }
    }

    /// The value for SDK joint index `i`.
    pub fn for_sdk_index(&self, i: usize) -> f32 {
        match i % 3 {
            0 => self.hip,
            1 => self.thigh,
            _ => self.calf,
        }
    }

    /// All twelve joints in SDK order.
    pub fn sdk_array(&self) -> [f32; 12] {
        std::array::from_fn(|i| self.for_sdk_index(i))
    }
}

impl Default for JointsConfig {
    fn default() -> Self {
        JointsConfig {
            sdk_index_of_policy: DEFAULT_SDK_INDEX_OF_POLICY,
            default_pose_rad: PerJoint::new(0.0, 0.8, -1.5),
            hip_limits_rad: [-0.873, 1.047],
            thigh_limits_rad: [-0.524, 3.927],
            calf_limits_rad: [-2.775, -0.611],
            mech_hip_limits_rad: [-1.2217, 1.2217],
            mech_thigh_limits_rad: [-2.094, 4.189],
            mech_calf_limits_rad: [-2.775, -0.646],
            stop_margin_rad: 0.05,
            torque_limit_nm: PerJoint::new(35.278, 35.278, 44.4),
            velocity_limit_radps: PerJoint::new(20.0, 20.0, 15.89),
        }
    }
}

impl JointsConfig {
    pub fn map(&self) -> JointMap {
        JointMap::new(self.sdk_index_of_policy).expect("validated at load")
    }

    /// Position limits `[lo, hi]` (SDK) of SDK joint `i`, with the right hips mirrored.
    pub fn limits_rad(&self, i: usize) -> [f32; 2] {
        Self::mirrored(
            i,
            [
                self.hip_limits_rad,
                self.thigh_limits_rad,
                self.calf_limits_rad,
            ],
        )
    }

    /// The mechanical range `[lo, hi]` of SDK joint `i`, with the right hips mirrored.
    pub fn mech_limits_rad(&self, i: usize) -> [f32; 2] {
        Self::mirrored(
            i,
            [
                self.mech_hip_limits_rad,
                self.mech_thigh_limits_rad,
                self.mech_calf_limits_rad,
            ],
        )
    }

    /// Where joint targets of SDK joint `i` may lie: its SDK range, kept
    /// `2 · stop_margin_rad` inside the mechanical stops.
    pub fn target_limits_rad(&self, i: usize) -> [f32; 2] {
        let [lo, hi] = self.limits_rad(i);
        let [mlo, mhi] = self.mech_limits_rad(i);
        let m = 2.0 * self.stop_margin_rad;
        [lo.max(mlo + m), hi.min(mhi - m)]
    }

    fn mirrored(i: usize, [hip, thigh, calf]: [[f32; 2]; 3]) -> [f32; 2] {
        match i % 3 {
            0 if crate::robot::joints::is_right_leg_sdk(i) => [-hip[1], -hip[0]],
            0 => hip,
            1 => thigh,
            _ => calf,
        }
    }
}

impl Default for ObsScales {
    fn default() -> Self {
        ObsScales {
            command: [2.0, 2.0, 0.25],
            ang_vel: 0.25,
            dof_pos: 1.0,
            dof_vel: 0.05,
        }
    }
}

impl Default for PolicyConfig {
    fn default() -> Self {
        PolicyConfig {
            model: PathBuf::from("../policies/himha_test.onnx"),
            history_len: 6,
            action_scale: 0.5,
            kp: 40.0,
            kd: 2.0,
            pd: PdMode::Host,
            history_start: HistoryStart::Zeros,
            obs_scales: ObsScales::default(),
            clip_obs: 100.0,
            clip_actions: 100.0,
            est_vel_scale: 2.0,
            docking_signal: true,
        }
    }
}

impl Default for ModesConfig {
    fn default() -> Self {
        ModesConfig {
            stand_duration_s: 2.0,
            stand_kp: 80.0,
            stand_kd: 3.0,
            stand_feedforward: true,
            stand_mass_kg: 24.9,
            stand_com_m: [0.0, 0.0, -0.015],
            sit_duration_s: 2.0,
            sit_pose_rad: PerJoint::new(0.0, 1.2, -2.6),
            damping_kd: 3.0,
        }
    }
}

impl Default for SafetyConfig {
    fn default() -> Self {
        SafetyConfig {
            silence_timeout_ms: 20.0,
            max_roll_rad: 0.8,
            max_pitch_rad: 0.8,
            joint_limit_margin_rad: 0.05,
            power_limit_w: 1000.0,
            power_trip_count: 5,
            estop_buttons: vec!["L2".into(), "B".into()],
            dry_run: false,
            shutdown_damping_s: 1.0,
            stall_timeout_ms: None,
            joint_velocity_persist_ms: 10.0,
        }
    }
}

impl Default for CommandConfig {
    fn default() -> Self {
        CommandConfig {
            max_vx_mps: 1.0,
            max_vy_mps: 0.5,
            max_wz_radps: 1.0,
            docking_max_vx_mps: 0.3,
            docking_max_vy_mps: 0.1,
            docking_max_wz_radps: 0.2,
            timeout_s: 0.5,
            remote_enabled: true,
            remote_deadband: 0.05,
        }
    }
}

impl Default for IpcConfig {
    fn default() -> Self {
        IpcConfig {
            instance: "himha".into(),
        }
    }
}

/// A valid ROS name token: letters, digits and `_`, not starting with a digit (rcl's rule).
pub fn is_ros_name_token(s: &str) -> bool {
    !s.is_empty()
        && !s.starts_with(|c: char| c.is_ascii_digit())
        && s.chars().all(|c| c.is_ascii_alphanumeric() || c == '_')
}

impl LinkConfig {
    /// rmw_zenoh's session defaults where the file sets no endpoints: like every ROS 2 node,
    /// join the router on this machine (`rmw_zenohd`, tcp/localhost:7447) and listen on a free
    /// local port for the peers the router tells of.
    fn apply_style_defaults(&mut self, text: &str) {
        if self.key_style != "rmw_zenoh" {
            return;
        }
        let table: Option<toml::Table> = toml::from_str(text).ok();
        let link = table.as_ref().and_then(|t| t.get("link"));
        let has = |key: &str| link.is_some_and(|l| l.get(key).is_some());
        if !has("listen") {
            self.listen = vec!["tcp/localhost:0".into()];
        }
        if !has("connect") {
            self.connect = vec!["tcp/localhost:7447".into()];
        }
    }

    /// What rcl would refuse in the node name, the namespace and the keys as topic names.
    fn ros_name_problems(&self) -> Vec<String> {
        let is_name_token = is_ros_name_token;
        let mut p = Vec::new();
        if !is_name_token(&self.ros_node_name) {
            p.push(format!(
                "link.ros_node_name = {:?} must be letters, digits and '_', not starting with a digit",
                self.ros_node_name
            ));
        }
        let ns = &self.ros_namespace;
        let ns_ok = ns == "/" || (ns.starts_with('/') && ns[1..].split('/').all(is_name_token));
        if !ns_ok {
            p.push(format!(
                "link.ros_namespace = {ns:?} must be \"/\" or \"/a/b\" (ROS name tokens, no trailing '/')"
            ));
        }
        if self.ros_domain_id > 232 {
            p.push(format!(
                "link.ros_domain_id = {} is beyond ROS 2's 0..=232",
                self.ros_domain_id
            ));
        }
        for (key, v) in [
            ("link.request_key", &self.request_key),
            ("link.imu_key", &self.imu_key),
            ("link.velocity_key", &self.velocity_key),
            ("link.status_key", &self.status_key),
        ] {
            if !v.split('/').all(is_name_token) {
                p.push(format!(
                    "{key} = {v:?} is not a relative ROS topic name (name tokens separated by '/') as key_style = \"rmw_zenoh\" needs"
                ));
            }
        }
        p
    }
}

impl Default for LinkConfig {
    fn default() -> Self {
        LinkConfig {
            enabled: false,
            mode: "peer".into(),
            listen: vec!["tcp/0.0.0.0:7447".into()],
            connect: Vec::new(),
            multicast_scouting: false,
            request_key: "quadruped/docking/request".into(),
            imu_key: "quadruped/imu".into(),
            velocity_key: "quadruped/velocity".into(),
            status_key: "quadruped/docking/status".into(),
            lease_s: 1.0,
            publish_rate_hz: 50.0,
            publish_always: false,
            calm_window_s: 1.0,
            calm_w_omega: 1.0,
            calm_w_roll: 1.0,
            calm_w_pitch: 1.0,
            calm_bound: 0.15,
            zenoh_config: None,
            frame_id: "quadruped_imu".into(),
            status_idle_rate_hz: 2.0,
            status_format: "json".into(),
            key_style: "plain".into(),
            ros_domain_id: 0,
            ros_node_name: "himha".into(),
            ros_namespace: "/".into(),
        }
    }
}

impl Default for PlantConfig {
    fn default() -> Self {
        PlantConfig {
            physics: PlantPhysics::Stub,
            command_latency_ms: 0.0,
            truth_rate_hz: 200.0,
            physics_rate_hz: 2000.0,
            tilt_roll_deg: 0.0,
            tilt_pitch_deg: 0.0,
            gyro_noise_std_radps: 0.002,
            rotor_inertia_kgm2: PerJoint::new(0.01, 0.01, 0.01),
            viscous_friction_nms: 0.2,
            coulomb_friction_nm: 0.3,
            initial_pose_rad: PerJoint::new(0.0, 0.0, -0.7),
            seed: 1,
            faults: FaultConfig::default(),
            mujoco: MujocoConfig::default(),
        }
    }
}

impl Default for MujocoConfig {
    fn default() -> Self {
        MujocoConfig {
            model: PathBuf::from("../assets/aliengo/aliengo.xml"),
            scene: "flat".into(),
            ground_friction: 1.0,
            settle_s: 1.5,
        }
    }
}

impl Default for RecordConfig {
    fn default() -> Self {
        RecordConfig {
            enabled: false,
            dir: PathBuf::from("../recordings"),
            max_file_size_mb: 512.0,
            max_file_duration_s: 600.0,
            chunk_size_kb: 1024,
            chunk_interval_s: 0.5,
            compression: "lz4".into(),
            queue_samples: 512,
            nice: 10,
        }
    }
}

/// The names of the remote's buttons, in bit order.
pub const BUTTON_NAMES: [&str; 16] = [
    "R1", "L1", "start", "select", "R2", "L2", "F1", "F2", "A", "B", "X", "Y", "up", "right",
    "down", "left",
];

/// The bit mask of a list of button names.
pub fn button_mask(names: &[String]) -> Result<u16, String> {
    let mut mask = 0u16;
    for n in names {
        let bit = BUTTON_NAMES
            .iter()
            .position(|b| b.eq_ignore_ascii_case(n))
            .ok_or_else(|| format!("unknown button {n:?} (known: {})", BUTTON_NAMES.join(", ")))?;
        mask |= 1 << bit;
    }
    Ok(mask)
}

impl Config {
    /// Reads, parses and validates a TOML file.
    pub fn load(path: &Path) -> Result<Config, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.to_owned(),
            source,
        })?;
        let mut cfg = Config::parse(&text, path)?;
        cfg.base_dir = path
            .parent()
            .map(Path::to_owned)
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or_else(|| PathBuf::from("."));
        Ok(cfg)
    }

    /// Parses and validates TOML text; `path` only names the source in messages.
    pub fn parse(text: &str, path: &Path) -> Result<Config, ConfigError> {
        let mut cfg: Config = toml::from_str(text).map_err(|e| ConfigError::Parse {
            path: path.to_owned(),
            message: e.to_string(),
        })?;
        cfg.link.apply_style_defaults(text);
        cfg.validate().map_err(|problems| ConfigError::Invalid {
            path: path.to_owned(),
            problems,
        })?;
        Ok(cfg)
    }

    /// A path from the file resolved against the file's directory.
    pub fn resolve(&self, p: &Path) -> PathBuf {
        if p.is_absolute() {
            p.to_owned()
        } else {
            self.base_dir.join(p)
        }
    }

    /// The policy period (s).
    pub fn policy_dt_s(&self) -> f64 {
        self.control_loop.policy_decimation as f64 / self.control_loop.rate_hz
    }

    /// All problems at once, one line each, naming the key.
    pub fn validate(&self) -> Result<(), String> {
        let mut p = Problems::default();
        let l = &self.control_loop;
        p.range("loop.rate_hz", l.rate_hz, 50.0, 2000.0);
        p.range(
            "loop.policy_decimation",
            l.policy_decimation as f64,
            1.0,
            100.0,
        );
        p.range(
            "loop.sched_fifo_priority",
            l.sched_fifo_priority as f64,
            0.0,
            99.0,
        );
        p.range(
            "loop.cpu_dma_latency_us",
            l.cpu_dma_latency_us as f64,
            -1.0,
            10_000.0,
        );

        let j = &self.joints;
        if JointMap::new(j.sdk_index_of_policy).is_err() {
            p.push(format!(
                "joints.sdk_index_of_policy = {:?} is not a permutation of 0..11",
                j.sdk_index_of_policy
            ));
        }
        for (key, lim) in [
            ("joints.hip_limits_rad", j.hip_limits_rad),
            ("joints.thigh_limits_rad", j.thigh_limits_rad),
            ("joints.calf_limits_rad", j.calf_limits_rad),
            ("joints.mech_hip_limits_rad", j.mech_hip_limits_rad),
            ("joints.mech_thigh_limits_rad", j.mech_thigh_limits_rad),
            ("joints.mech_calf_limits_rad", j.mech_calf_limits_rad),
        ] {
            if !(lim[0].is_finite() && lim[1].is_finite() && lim[0] < lim[1]) {
                p.push(format!(
                    "{key} = {lim:?} must be [lower, upper] with lower < upper"
                ));
            } else if lim[0] < -std::f32::consts::PI * 2.0 || lim[1] > std::f32::consts::PI * 2.0 {
                p.push(format!("{key} = {lim:?} is beyond ±2π rad"));
            }
        }
        p.range("joints.stop_margin_rad", j.stop_margin_rad as f64, 0.0, 0.2);
        // Every pose the service drives to must lie where targets may lie, on every leg
        // (the right hips mirrored).
        for (key, pose) in [
            ("joints.default_pose_rad", &j.default_pose_rad),
            ("modes.sit_pose_rad", &self.modes.sit_pose_rad),
        ] {
            for (k, leg_joint) in ["hip", "thigh", "calf"].into_iter().enumerate() {
                let v = pose.for_sdk_index(k);
                let outside: Vec<String> = (0..12)
                    .filter(|i| i % 3 == k)
                    .filter_map(|i| {
                        let [lo, hi] = j.target_limits_rad(i);
                        (!(v >= lo && v <= hi)).then(|| {
                            format!(
                                "{} [{lo:.3}, {hi:.3}]",
                                crate::robot::joints::SDK_JOINT_NAMES[i]
                            )
                        })
                    })
                    .collect();
                if !outside.is_empty() {
                    p.push(format!(
                        "{key}.{leg_joint} = {v} is outside the target limits of {} \
                         (SDK range, {} rad inside the mechanical stops)",
                        outside.join(", "),
                        2.0 * j.stop_margin_rad
                    ));
                }
            }
        }
        // The wire caps feed-forward torque below 128 N·m; the Aliengo's motors far below that.
        for (k, v) in [
            ("hip", j.torque_limit_nm.hip),
            ("thigh", j.torque_limit_nm.thigh),
            ("calf", j.torque_limit_nm.calf),
        ] {
            p.range(&format!("joints.torque_limit_nm.{k}"), v as f64, 0.0, 60.0);
        }
        for (k, v) in [
            ("hip", j.velocity_limit_radps.hip),
            ("thigh", j.velocity_limit_radps.thigh),
            ("calf", j.velocity_limit_radps.calf),
        ] {
            p.range(
                &format!("joints.velocity_limit_radps.{k}"),
                v as f64,
                0.1,
                40.0,
            );
        }

        let pc = &self.policy;
        p.range("policy.history_len", pc.history_len as f64, 1.0, 64.0);
        p.range("policy.action_scale", pc.action_scale as f64, 0.01, 2.0);
        p.range("policy.kp", pc.kp as f64, 0.0, 200.0);
        p.range("policy.kd", pc.kd as f64, 0.0, 20.0);
        p.range("policy.clip_obs", pc.clip_obs as f64, 1.0, 1e4);
        p.range("policy.clip_actions", pc.clip_actions as f64, 0.1, 1e4);
        p.range("policy.est_vel_scale", pc.est_vel_scale as f64, 1e-3, 1e3);
        for (k, v) in pc.obs_scales.command.iter().enumerate() {
            p.range(
                &format!("policy.obs_scales.command[{k}]"),
                *v as f64,
                0.0,
                100.0,
            );
        }
        p.range(
            "policy.obs_scales.ang_vel",
            pc.obs_scales.ang_vel as f64,
            0.0,
            100.0,
        );
        p.range(
            "policy.obs_scales.dof_pos",
            pc.obs_scales.dof_pos as f64,
            0.0,
            100.0,
        );
        p.range(
            "policy.obs_scales.dof_vel",
            pc.obs_scales.dof_vel as f64,
            0.0,
            100.0,
        );
        if pc.model.as_os_str().is_empty() {
            p.push("policy.model is empty".into());
        }

        let m = &self.modes;
        p.range(
            "modes.stand_duration_s",
            m.stand_duration_s as f64,
            0.2,
            30.0,
        );
        p.range("modes.stand_kp", m.stand_kp as f64, 1.0, 200.0);
        p.range("modes.stand_kd", m.stand_kd as f64, 0.0, 20.0);
        p.range("modes.stand_mass_kg", m.stand_mass_kg as f64, 5.0, 100.0);
        for (k, c) in m.stand_com_m.iter().enumerate() {
            p.range(&format!("modes.stand_com_m[{k}]"), *c as f64, -0.2, 0.2);
        }
        p.range("modes.sit_duration_s", m.sit_duration_s as f64, 0.2, 30.0);
        p.range("modes.damping_kd", m.damping_kd as f64, 0.1, 20.0);

        let s = &self.safety;
        p.range(
            "safety.silence_timeout_ms",
            s.silence_timeout_ms as f64,
            2.0,
            1000.0,
        );
        p.range("safety.max_roll_rad", s.max_roll_rad as f64, 0.05, 3.1);
        p.range("safety.max_pitch_rad", s.max_pitch_rad as f64, 0.05, 3.1);
        p.range(
            "safety.joint_limit_margin_rad",
            s.joint_limit_margin_rad as f64,
            0.0,
            0.5,
        );
        p.range("safety.power_limit_w", s.power_limit_w as f64, 10.0, 5000.0);
        p.range(
            "safety.power_trip_count",
            s.power_trip_count as f64,
            1.0,
            10000.0,
        );
        p.range(
            "safety.joint_velocity_persist_ms",
            s.joint_velocity_persist_ms as f64,
            0.0,
            100.0,
        );
        p.range(
            "safety.shutdown_damping_s",
            s.shutdown_damping_s as f64,
            0.2,
            10.0,
        );
        if let Some(ms) = s.stall_timeout_ms {
            // Below two periods every tick's jitter would trip it.
            let period_ms = 1000.0 / self.control_loop.rate_hz;
            p.range(
                "safety.stall_timeout_ms",
                ms as f64,
                2.0 * period_ms,
                1000.0,
            );
        }
        match button_mask(&s.estop_buttons) {
            Ok(0) => p.push("safety.estop_buttons is empty: the remote e-stop must exist".into()),
            Ok(_) => {}
            Err(e) => p.push(format!("safety.estop_buttons: {e}")),
        }

        let c = &self.command;
        p.range("command.max_vx_mps", c.max_vx_mps as f64, 0.0, 3.0);
        p.range("command.max_vy_mps", c.max_vy_mps as f64, 0.0, 3.0);
        p.range("command.max_wz_radps", c.max_wz_radps as f64, 0.0, 4.0);
        p.range(
            "command.docking_max_vx_mps",
            c.docking_max_vx_mps as f64,
            0.0,
            c.max_vx_mps as f64,
        );
        p.range(
            "command.docking_max_vy_mps",
            c.docking_max_vy_mps as f64,
            0.0,
            c.max_vy_mps as f64,
        );
        p.range(
            "command.docking_max_wz_radps",
            c.docking_max_wz_radps as f64,
            0.0,
            c.max_wz_radps as f64,
        );
        // `himha walk` renews its command every 0.1 s.
        p.range("command.timeout_s", c.timeout_s as f64, 0.25, 60.0);
        p.range(
            "command.remote_deadband",
            c.remote_deadband as f64,
            0.0,
            0.5,
        );

        if self.ipc.instance.is_empty()
            || !self
                .ipc
                .instance
                .chars()
                .all(|ch| ch.is_ascii_alphanumeric() || ch == '_' || ch == '-')
        {
            p.push(format!(
                "ipc.instance = {:?} must be non-empty ASCII letters, digits, '_' or '-'",
                self.ipc.instance
            ));
        }

        let k = &self.link;
        if k.mode != "peer" && k.mode != "client" {
            p.push(format!(
                "link.mode = {:?} must be \"peer\" or \"client\"",
                k.mode
            ));
        }
        p.range("link.lease_s", k.lease_s as f64, 0.05, 60.0);
        p.range("link.publish_rate_hz", k.publish_rate_hz as f64, 1.0, 500.0);
        p.range("link.calm_window_s", k.calm_window_s as f64, 0.05, 60.0);
        p.range("link.calm_bound", k.calm_bound as f64, 0.0, 100.0);
        p.range(
            "link.status_idle_rate_hz",
            k.status_idle_rate_hz as f64,
            0.0,
            k.publish_rate_hz as f64,
        );
        if k.status_format != "json" && k.status_format != "ros_string" {
            p.push(format!(
                "link.status_format = {:?} must be \"json\" or \"ros_string\"",
                k.status_format
            ));
        }
        if k.key_style != "plain" && k.key_style != "rmw_zenoh" {
            p.push(format!(
                "link.key_style = {:?} must be \"plain\" or \"rmw_zenoh\"",
                k.key_style
            ));
        }
        if k.key_style == "rmw_zenoh" {
            for problem in k.ros_name_problems() {
                p.push(problem);
            }
        }
        if k.mode == "client" && k.connect.is_empty() {
            p.push("link.mode = \"client\" needs link.connect (the router's endpoint)".into());
        }
        for (key, list) in [("link.listen", &k.listen), ("link.connect", &k.connect)] {
            for e in list {
                if !e.contains('/') {
                    p.push(format!(
                        "{key}: {e:?} is not a zenoh endpoint like tcp/127.0.0.1:7447"
                    ));
                }
            }
        }
        if k.frame_id.is_empty() {
            p.push("link.frame_id is empty".into());
        }
        for (key, v) in [
            ("link.calm_w_omega", k.calm_w_omega),
            ("link.calm_w_roll", k.calm_w_roll),
            ("link.calm_w_pitch", k.calm_w_pitch),
        ] {
            p.range(key, v as f64, 0.0, 100.0);
        }
        for (key, v) in [
            ("link.request_key", &k.request_key),
            ("link.imu_key", &k.imu_key),
            ("link.velocity_key", &k.velocity_key),
            ("link.status_key", &k.status_key),
        ] {
            if v.is_empty() || v.contains(['*', '$', '?', '#']) || v.starts_with('/') {
                p.push(format!("{key} = {v:?} is not a plain zenoh key"));
            }
        }

        let pl = &self.plant;
        p.range("plant.physics_rate_hz", pl.physics_rate_hz, 500.0, 20000.0);
        p.range(
            "plant.command_latency_ms",
            pl.command_latency_ms,
            0.0,
            100.0,
        );
        p.range("plant.truth_rate_hz", pl.truth_rate_hz, 1.0, 1000.0);
        let mj = &pl.mujoco;
        if let Err(e) = mj.scene.parse::<crate::scene::Scene>() {
            p.push(format!("plant.mujoco.scene: {e}"));
        }
        p.range(
            "plant.mujoco.ground_friction",
            mj.ground_friction,
            0.05,
            3.0,
        );
        p.range("plant.mujoco.settle_s", mj.settle_s, 0.0, 10.0);
        p.range("plant.tilt_roll_deg", pl.tilt_roll_deg as f64, -60.0, 60.0);
        p.range(
            "plant.tilt_pitch_deg",
            pl.tilt_pitch_deg as f64,
            -60.0,
            60.0,
        );
        p.range(
            "plant.gyro_noise_std_radps",
            pl.gyro_noise_std_radps as f64,
            0.0,
            1.0,
        );
        p.range(
            "plant.viscous_friction_nms",
            pl.viscous_friction_nms as f64,
            0.0,
            10.0,
        );
        p.range(
            "plant.coulomb_friction_nm",
            pl.coulomb_friction_nm as f64,
            0.0,
            10.0,
        );
        for (kk, v) in [
            ("hip", pl.rotor_inertia_kgm2.hip),
            ("thigh", pl.rotor_inertia_kgm2.thigh),
            ("calf", pl.rotor_inertia_kgm2.calf),
        ] {
            p.range(
                &format!("plant.rotor_inertia_kgm2.{kk}"),
                v as f64,
                1e-4,
                1.0,
            );
        }
        let f = &pl.faults;
        for (key, v) in [
            ("plant.faults.loss_probability", f.loss_probability),
            (
                "plant.faults.corrupt_crc_probability",
                f.corrupt_crc_probability,
            ),
            ("plant.faults.truncate_probability", f.truncate_probability),
            ("plant.faults.nan_probability", f.nan_probability),
            (
                "plant.faults.old_firmware_probability",
                f.old_firmware_probability,
            ),
        ] {
            p.range(key, v, 0.0, 1.0);
        }
        p.range("plant.faults.extra_delay_ms", f.extra_delay_ms, 0.0, 1000.0);
        p.range("plant.faults.silent_for_ms", f.silent_for_ms, 0.0, 3.6e6);
        if let Some(a) = f.silent_after_ms {
            p.range("plant.faults.silent_after_ms", a, 0.0, 3.6e6);
        }

        let r = &self.record;
        if r.dir.as_os_str().is_empty() {
            p.push("record.dir is empty".into());
        }
        p.range("record.max_file_size_mb", r.max_file_size_mb, 1.0, 1e6);
        p.range(
            "record.max_file_duration_s",
            r.max_file_duration_s,
            1.0,
            86400.0,
        );
        p.range(
            "record.chunk_size_kb",
            r.chunk_size_kb as f64,
            16.0,
            65536.0,
        );
        if r.chunk_size_kb as f64 / 1024.0 > r.max_file_size_mb {
            p.push(format!(
                "record.chunk_size_kb = {} is larger than record.max_file_size_mb = {}",
                r.chunk_size_kb, r.max_file_size_mb
            ));
        }
        p.range("record.chunk_interval_s", r.chunk_interval_s, 0.05, 60.0);
        if r.compression != "lz4" && r.compression != "none" {
            p.push(format!(
                "record.compression = {:?} must be \"lz4\" or \"none\"",
                r.compression
            ));
        }
        // The state service keeps at most 512 samples per subscriber.
        p.range("record.queue_samples", r.queue_samples as f64, 16.0, 512.0);
        p.range("record.nice", r.nice as f64, 0.0, 19.0);
        p.finish()
    }
}

#[derive(Default)]
struct Problems(String);

impl Problems {
    fn push(&mut self, line: String) {
        let _ = writeln!(self.0, "  - {line}");
    }

    fn range(&mut self, key: &str, v: f64, lo: f64, hi: f64) {
        if !(v >= lo && v <= hi) {
            self.push(format!("{key} = {v} is out of range [{lo}, {hi}]"));
        }
    }

    fn finish(self) -> Result<(), String> {
        if self.0.is_empty() {
            Ok(())
        } else {
            Err(self.0.trim_end().to_owned())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<Config, String> {
        Config::parse(text, Path::new("test.toml")).map_err(|e| e.to_string())
    }

    #[test]
    fn defaults_are_valid() {
        Config::default().validate().unwrap();
        assert_eq!(parse("").unwrap(), Config::default());
    }

    #[test]
    fn unknown_key_is_named_with_the_file() {
        let e = parse("[safety]\nsilence_timeout_msec = 20\n").unwrap_err();
        assert!(e.contains("test.toml"), "{e}");
        assert!(e.contains("silence_timeout_msec"), "{e}");
    }

    #[test]
    fn wrong_type_is_named() {
        let e = parse("[loop]\nrate_hz = \"fast\"\n").unwrap_err();
        assert!(e.contains("rate_hz"), "{e}");
    }

    #[test]
    fn out_of_range_values_are_all_reported() {
        let e = parse("[safety]\nsilence_timeout_ms = 0\n[policy]\nkp = -1\n").unwrap_err();
        assert!(e.contains("safety.silence_timeout_ms = 0"), "{e}");
        assert!(e.contains("policy.kp = -1"), "{e}");
    }

    #[test]
    fn the_stall_timeout_defaults_to_the_silence_timeout_and_is_range_checked() {
        let c = parse("[safety]\nsilence_timeout_ms = 300\n").unwrap();
        assert_eq!(c.safety.stall_timeout_ms(), 300.0);
        let c = parse("[safety]\nstall_timeout_ms = 40\n").unwrap();
        assert_eq!(c.safety.stall_timeout_ms(), 40.0);
        // Below two periods (4 ms at 500 Hz) every tick's jitter would trip it.
        let e = parse("[safety]\nstall_timeout_ms = 3\n").unwrap_err();
        assert!(e.contains("safety.stall_timeout_ms = 3"), "{e}");
    }

    #[test]
    fn a_bad_scene_is_named_with_its_key() {
        let e = parse("[plant.mujoco]\nscene = \"hills\"\n").unwrap_err();
        assert!(
            e.contains("plant.mujoco.scene") && e.contains("hills"),
            "{e}"
        );
        assert!(
            e.contains("track:stairs"),
            "the known scenes are listed: {e}"
        );
        let e = parse("[plant]\nphysics = \"bullet\"\n").unwrap_err();
        assert!(e.contains("physics"), "{e}");
    }

    #[test]
    fn joint_map_must_be_a_permutation() {
        let e = parse("[joints]\nsdk_index_of_policy = [0,0,1,2,3,4,5,6,7,8,9,10]\n").unwrap_err();
        assert!(e.contains("joints.sdk_index_of_policy"), "{e}");
    }

    #[test]
    fn right_hips_are_mirrored() {
        let j = JointsConfig::default();
        assert_eq!(j.limits_rad(0), [-1.047, 0.873]); // FR hip
        assert_eq!(j.limits_rad(3), [-0.873, 1.047]); // FL hip
        assert_eq!(j.limits_rad(11), [-2.775, -0.611]); // RL calf
    }

    #[test]
    fn every_pose_must_lie_within_the_target_limits() {
        // 0.05 rad from the calf's stop: within the SDK range, too close to the stop.
        let e = parse("[modes]\nsit_pose_rad = { hip = 0.0, thigh = 1.2, calf = -2.72 }\n")
            .unwrap_err();
        assert!(e.contains("modes.sit_pose_rad.calf = -2.72"), "{e}");
        assert!(e.contains("FR_calf"), "{e}");
        // A hip that fits the left legs but not the mirrored right ones.
        let e = parse("[modes]\nsit_pose_rad = { hip = 0.95, thigh = 1.2, calf = -2.6 }\n")
            .unwrap_err();
        assert!(
            e.contains("modes.sit_pose_rad.hip = 0.95") && e.contains("FR_hip"),
            "{e}"
        );
        assert!(!e.contains("FL_hip"), "{e}");
        let e = parse("[joints]\ndefault_pose_rad = { hip = 0.0, thigh = 0.8, calf = -0.7 }\n")
            .unwrap_err();
        assert!(e.contains("joints.default_pose_rad.calf = -0.7"), "{e}");
        let e = parse("[command]\ntimeout_s = 0.1\n").unwrap_err();
        assert!(e.contains("command.timeout_s"), "{e}");
    }

    #[test]
    fn rmw_zenoh_style_joins_the_local_router_unless_told_otherwise() {
        let c = Config::parse("[link]\nkey_style = \"rmw_zenoh\"\n", Path::new("t.toml")).unwrap();
        assert_eq!(c.link.connect, ["tcp/localhost:7447"]);
        assert_eq!(c.link.listen, ["tcp/localhost:0"]);
        let c = Config::parse(
            "[link]\nkey_style = \"rmw_zenoh\"\nconnect = [\"tcp/10.0.0.2:7447\"]\nlisten = []\n",
            Path::new("t.toml"),
        )
        .unwrap();
        assert_eq!(c.link.connect, ["tcp/10.0.0.2:7447"]);
        assert!(c.link.listen.is_empty());
        // The plain style keeps its own defaults.
        let c = Config::parse("[link]\n", Path::new("t.toml")).unwrap();
        assert_eq!(c.link, LinkConfig::default());
        let e = parse(
            "[link]\nkey_style = \"rmw_zenoh\"\nros_node_name = \"1x\"\nros_namespace = \"/a/\"\nimu_key = \"imu-raw\"\nros_domain_id = 300\n",
        )
        .unwrap_err();
        for k in ["ros_node_name", "ros_namespace", "imu_key", "ros_domain_id"] {
            assert!(e.contains(&format!("link.{k}")), "{k}: {e}");
        }
        assert!(
            parse("[link]\nkey_style = \"ros\"\n")
                .unwrap_err()
                .contains("key_style")
        );
        // Plain keys need not be ROS names.
        parse("[link]\nimu_key = \"imu-raw\"\n").unwrap();
    }

    #[test]
    fn shipped_configs_load() {
        for f in ["config/aliengo.toml", "config/sim.toml", "config/stub.toml"] {
            let path = Path::new(env!("CARGO_MANIFEST_DIR")).join(f);
            let cfg = Config::load(&path).unwrap_or_else(|e| panic!("{e}"));
            assert!(cfg.resolve(&cfg.policy.model).exists(), "{f}: model path");
        }
    }
}
