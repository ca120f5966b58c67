//! The fixed-size messages on the local IPC. `#[repr(C)]`, no pointers: they go through shared
//! memory as they are. Bump the `type_name` version whenever a layout changes.

use iceoryx2::prelude::*;

/// The longest observation history carried (6 steps x 46).
pub const MAX_OBS: usize = 276;
/// Bytes of text in a reply.
pub const REPLY_TEXT_LEN: usize = 192;

/// The service's state after one tick. Published every tick.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("himha::LocoState_v3")]
pub struct LocoState {
    /// Loop tick (2 ms at 500 Hz) since the service started.
    pub tick: u64,
    /// Monotonic time since the service started, ns.
    pub time_ns: u64,
    /// Arrival time of the state frame this tick used (the kernel's receive time stamp), ns
    /// since the Unix epoch (0 = none).
    pub state_utc_ns: u64,
    /// The robot's own time stamp of that frame.
    pub robot_tick: u32,
    /// [`crate::control::Mode`] as u8.
    pub mode: u8,
    /// D as fed to the policy (0 or 1).
    pub docking: u8,
    /// 1 while a docking lease is valid.
    pub lease_valid: u8,
    /// 1 while docking with an expired lease: level posture, zero velocity.
    pub lease_expired: u8,
    /// 1 if a stand-up or sit-down ramp has finished.
    pub ramp_done: u8,
    /// Latched trip cause ([`crate::control::TripCause`] as u8, 0 = none).
    pub trip_cause: u8,
    pub trip_joint: u8,
    pub dry_run: u8,
    /// 1 if a valid state arrived within the silence timeout.
    pub robot_ok: u8,
    /// 1 if a policy step ran this tick.
    pub policy_ran: u8,
    /// 1 if the remote's sticks drive the velocity command.
    pub remote_active: u8,
    /// 1 while the operator holds the robot: a UAV's docking requests are refused until the
    /// operator's next `walk` or `dock on`.
    pub uav_held: u8,
    pub trip_value: f32,
    pub trips: u32,
    pub state_age_s: f32,
    /// The velocity command in force (vx m/s, vy m/s, yaw rate rad/s).
    pub command: [f32; 3],
    /// The policy's body-frame velocity estimate, m/s.
    pub est_vel_mps: [f32; 3],
    pub quaternion_wxyz: [f32; 4],
    pub gyroscope_radps: [f32; 3],
    pub accelerometer_mps2: [f32; 3],
    pub rpy_rad: [f32; 3],
    /// Joint state and commands, SDK order.
    pub q_rad: [f32; 12],
    pub dq_radps: [f32; 12],
    pub tau_est_nm: [f32; 12],
    pub q_target_rad: [f32; 12],
    /// Feed-forward torque sent (host PD), N·m.
    pub tau_cmd_nm: [f32; 12],
    pub foot_force: [i16; 4],
    /// The last applied action, policy order.
    pub actions: [f32; 12],
    pub policy_steps: u64,
    /// The network input of the last policy step (first `obs_len` values used).
    pub obs: [f32; MAX_OBS],
    pub obs_len: u32,
    pub power_w: f32,
    /// Time this tick's compute took, ns (receive to send).
    pub compute_ns: u32,
    /// Time since the previous tick started, ns.
    pub period_ns: u32,
    pub late_ticks: u64,
    pub overruns: u64,
    /// Snapshots the loop could not hand to the IPC thread.
    pub snapshots_dropped: u64,
    /// Robot link counters.
    pub datagrams: u64,
    pub accepted: u64,
    pub wrong_length: u64,
    pub wrong_level: u64,
    pub bad_crc: u64,
    pub old_firmware: u64,
    pub non_finite: u64,
    /// State frames whose IMU quaternion is not of unit length.
    pub bad_quaternion: u64,
    pub sent: u64,
    pub send_errors: u64,
    /// State frames with a joint velocity no joint can have.
    pub bad_velocity: u64,
    /// Drains of the socket that stopped at their cap with datagrams waiting.
    pub floods: u64,
    /// Refused frames (length, level, CRC, firmware) since the newest valid state.
    pub bad_frame_run: u32,
    pub _pad2: u32,
    /// UAV requests refused because the operator holds the robot.
    pub uav_refused: u64,
    /// Requests dropped because they took too long to reach the loop.
    pub requests_stale: u64,
    /// Requests the IPC thread could not hand to the loop at once (they wait, never refused).
    pub requests_delayed: u64,
    /// Policy steps on a state older than a policy period.
    pub stale_obs: u64,
}

impl Default for LocoState {
    fn default() -> Self {
        // All-zero is a valid LocoState (Passive, nothing known).
        LocoState {
            tick: 0,
            time_ns: 0,
            state_utc_ns: 0,
            robot_tick: 0,
            mode: 0,
            docking: 0,
            lease_valid: 0,
            lease_expired: 0,
            ramp_done: 0,
            trip_cause: 0,
            trip_joint: 0,
            dry_run: 0,
            robot_ok: 0,
            policy_ran: 0,
            remote_active: 0,
            uav_held: 0,
            trip_value: 0.0,
            trips: 0,
            state_age_s: 0.0,
            command: [0.0; 3],
            est_vel_mps: [0.0; 3],
            quaternion_wxyz: [1.0, 0.0, 0.0, 0.0],
            gyroscope_radps: [0.0; 3],
            accelerometer_mps2: [0.0; 3],
            rpy_rad: [0.0; 3],
            q_rad: [0.0; 12],
            dq_radps: [0.0; 12],
            tau_est_nm: [0.0; 12],
            q_target_rad: [0.0; 12],
            tau_cmd_nm: [0.0; 12],
            foot_force: [0; 4],
            actions: [0.0; 12],
            policy_steps: 0,
            obs: [0.0; MAX_OBS],
            obs_len: 0,
            power_w: 0.0,
            compute_ns: 0,
            period_ns: 0,
            late_ticks: 0,
            overruns: 0,
            snapshots_dropped: 0,
            datagrams: 0,
            accepted: 0,
            wrong_length: 0,
            wrong_level: 0,
            bad_crc: 0,
            old_firmware: 0,
            non_finite: 0,
            bad_quaternion: 0,
            sent: 0,
            send_errors: 0,
            bad_velocity: 0,
            floods: 0,
            bad_frame_run: 0,
            _pad2: 0,
            uav_refused: 0,
            requests_stale: 0,
            requests_delayed: 0,
            stale_obs: 0,
        }
    }
}

/// A robot state as it arrived, handed over by the loop thread as soon as it has read it
/// (between ticks, before the tick that will use it): what the UAV link streams. Published on
/// `himha/<instance>/arrival`.
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("himha::StateArrival_v1")]
pub struct StateArrival {
    /// Arrivals handed over since the service started (from 0).
    pub seq: u64,
    /// Kernel receive time of the datagram (`SO_TIMESTAMPNS`), ns since the Unix epoch.
    pub arrival_utc_ns: u64,
    /// The first loop tick that uses it (`LocoState.tick`).
    pub first_tick: u64,
    /// The robot's own time stamp of the frame.
    pub robot_tick: u32,
    /// Mode and D of the last tick.
    pub mode: u8,
    pub docking: u8,
    pub _pad: [u8; 2],
    pub quaternion_wxyz: [f32; 4],
    pub gyroscope_radps: [f32; 3],
    pub accelerometer_mps2: [f32; 3],
    /// The policy's newest body-frame velocity estimate (last tick's), m/s.
    pub est_vel_mps: [f32; 3],
}

/// The request's user header on the command service, written by
/// `ipc::service::CommandClient`: when the request was sent, and when what it carries first
/// reached himha (the UAV link: the UAV's own request).
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("himha::RequestStamp_v1")]
pub struct RequestStamp {
    /// CLOCK_MONOTONIC at the send, ns (0: unstamped).
    pub sent_ns: u64,
    /// CLOCK_MONOTONIC when the request first reached himha, ns.
    pub origin_ns: u64,
}

/// Who asks, in [`CommandMsg::source`].
pub const SOURCE_CLI: u32 = 0;
pub const SOURCE_UAV_LINK: u32 = 1;

/// Request kinds on the command service.
pub mod kind {
    pub const STATUS: u32 = 0;
    pub const STAND: u32 = 1;
    pub const WALK: u32 = 2;
    pub const DOCK_ON: u32 = 3;
    pub const DOCK_OFF: u32 = 4;
    pub const SIT: u32 = 5;
    pub const DAMP: u32 = 6;
    pub const CLEAR: u32 = 7;
    /// Same args as WALK: keeps that command in force; never starts walking.
    pub const WALK_RENEW: u32 = 8;
}

/// A request to the service (the CLI, the UAV link, any local program).
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("himha::CommandMsg_v1")]
pub struct CommandMsg {
    pub kind: u32,
    /// Who asks: 0 = CLI, 1 = UAV link.
    pub source: u32,
    /// WALK, WALK_RENEW: vx, vy, wz, hold seconds. DOCK_ON: lease seconds in `args[0]`.
    pub args: [f32; 4],
}

/// The service's answer.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("himha::ReplyMsg_v1")]
pub struct ReplyMsg {
    pub accepted: u8,
    /// The mode after the request.
    pub mode: u8,
    pub text_len: u16,
    pub text: [u8; REPLY_TEXT_LEN],
}

impl Default for ReplyMsg {
    fn default() -> Self {
        ReplyMsg {
            accepted: 0,
            mode: 0,
            text_len: 0,
            text: [0; REPLY_TEXT_LEN],
        }
    }
}

impl ReplyMsg {
    pub fn new(accepted: bool, mode: u8, text: &str) -> ReplyMsg {
        let mut r = ReplyMsg {
            accepted: accepted as u8,
            mode,
            ..ReplyMsg::default()
        };
        // Cut at a character boundary so the text stays valid UTF-8.
        let mut n = text.len().min(REPLY_TEXT_LEN);
        while !text.is_char_boundary(n) {
            n -= 1;
        }
        r.text[..n].copy_from_slice(&text.as_bytes()[..n]);
        r.text_len = n as u16;
        r
    }

    pub fn text(&self) -> &str {
        let n = (self.text_len as usize).min(REPLY_TEXT_LEN);
        std::str::from_utf8(&self.text[..n]).unwrap_or("<reply text is not UTF-8>")
    }
}

/// The plant's ground truth (MuJoCo plant), on `himha/<instance>/truth` at
/// `plant.truth_rate_hz`. Positions and velocities are the trunk origin's.
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("himha::PlantTruth_v1")]
pub struct PlantTruth {
    pub seq: u64,
    /// Wall-clock time the sample was taken, ns since the Unix epoch (the recorder's clock).
    pub utc_ns: u64,
    /// Simulated time, ns.
    pub sim_time_ns: u64,
    pub pos_m: [f64; 3],
    pub quat_wxyz: [f32; 4],
    pub vel_world_mps: [f32; 3],
    /// The trunk's velocity in its own frame: what the policy's estimate is compared with.
    pub vel_body_mps: [f32; 3],
    pub ang_vel_body_radps: [f32; 3],
    pub rpy_rad: [f32; 3],
    pub tilt_rad: f32,
    /// Trunk origin above the terrain under it, m.
    pub height_m: f32,
    pub q_rad: [f32; 12],
    /// Normal force on each foot (FR, FL, RR, RL), N.
    pub foot_force_n: [f32; 4],
    /// 1 where the foot touches the ground.
    pub foot_contact: [u8; 4],
    /// Falls so far (the trunk's up axis more than 1 rad from vertical).
    pub falls: u32,
}

/// The simulated UAV's state estimate (pose and velocity as a VIO would give them, with
/// noise and drift), from the plant on `himha/<instance>-uav/odometry`.
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("himha::UavOdometry_v1")]
pub struct UavOdometry {
    pub seq: u64,
    /// When the estimate holds, ns since the Unix epoch.
    pub utc_ns: u64,
    /// Position in the estimator's world frame (z up; it drifts from the true one), m.
    pub pos_m: [f64; 3],
    pub quat_wxyz: [f64; 4],
    pub vel_world_mps: [f64; 3],
    /// Body rates (the flight controller's gyroscope), rad/s.
    pub ang_vel_body_radps: [f64; 3],
}

/// What a detection saw.
pub mod detection {
    /// The landing plate's AprilTag, from the downward camera.
    pub const MARKER: u32 = 1;
    /// The robot, coarse (the far-range detector of the acquisition phase).
    pub const ROBOT: u32 = 2;
}

/// One detection by the simulated UAV's camera, on `himha/<instance>-uav/detection`,
/// published when it is ready (after the processing latency); frames without a detection
/// (out of view, dropped) publish nothing.
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("himha::UavDetection_v1")]
pub struct UavDetection {
    pub seq: u64,
    /// When the image was taken, ns since the Unix epoch.
    pub capture_utc_ns: u64,
    /// [`detection::MARKER`] or [`detection::ROBOT`].
    pub kind: u32,
    pub _pad: u32,
    /// The target's centre relative to the UAV, in the UAV's body frame (x forward, y left,
    /// z up), m.
    pub rel_pos_body_m: [f64; 3],
    /// The target's yaw minus the UAV's, rad (markers only).
    pub rel_yaw_rad: f64,
}

/// The four rotor commands of the simulated UAV (speed fractions 0..1, PX4 motor order), to
/// the plant on `himha/<instance>-uav/motors`.
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("himha::UavMotors_v1")]
pub struct UavMotors {
    pub seq: u64,
    pub utc_ns: u64,
    pub command: [f32; 4],
}

/// The plant's ground truth of the UAV and the plate, on `himha/<instance>/uav_truth` (the
/// robot side's instance: the UAV client never sees it).
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("himha::UavTruthMsg_v1")]
pub struct UavTruthMsg {
    pub seq: u64,
    pub utc_ns: u64,
    pub sim_time_ns: u64,
    pub pos_m: [f64; 3],
    pub quat_wxyz: [f32; 4],
    pub vel_world_mps: [f32; 3],
    pub ang_vel_body_radps: [f32; 3],
    pub rotor_speed_radps: [f32; 4],
    pub command: [f32; 4],
    /// Per foot (FR, RL, FL, RR) and the frame: 0 nothing, 1 plate, 2 ground, 3 robot.
    pub feet: [u8; 4],
    pub frame: u8,
    pub _pad: [u8; 3],
    pub plate_pos_m: [f64; 3],
    pub plate_quat_wxyz: [f32; 4],
    pub plate_vel_mps: [f32; 3],
}
