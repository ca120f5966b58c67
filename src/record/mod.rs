//! The flight recorder (MCAP) and its plots.
//!
//! `himha record` subscribes to the service's state like any other local program and writes
//! every tick to MCAP: the IMU and the joints as ROS 2 messages in CDR (`sensor_msgs/msg/Imu`,
//! `sensor_msgs/msg/JointState`, `geometry_msgs/msg/TwistStamped`), the rest as JSON with a JSON
//! schema. Foxglove and the `mcap` tools read the files as they are. See `docs/recorder.md`.

pub mod cdr;
pub mod cli;
pub mod mcap;
pub mod plot;
pub mod recorder;

use std::collections::BTreeMap;
use std::path::Path;

use serde::Deserialize;

use crate::ipc::service::IpcError;
use crate::robot::wire::{LOWSTATE_LEN, LowState};

pub use mcap::{McapReadError, ReadReport, read_messages};
pub use recorder::{
    FileReport, RecordOptions, RecordReport, RecorderSettings, record, recordings_in, spawn,
};

/// A recording that could not be made or read.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    #[error("{path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    #[error(transparent)]
    Ipc(#[from] IpcError),
    #[error(transparent)]
    Read(#[from] McapReadError),
    #[error("{path}: {message}")]
    Format { path: String, message: String },
    #[error("{path}: cannot draw: {message}")]
    Plot { path: String, message: String },
}

/// The fields of `/himha/state` a state frame needs.
#[derive(Deserialize)]
struct FrameFields {
    robot_tick: u32,
    rpy_rad: [f32; 3],
    foot_force: [i16; 4],
}

#[derive(Default)]
struct TickParts {
    imu: Option<cdr::ImuMsg>,
    joints: Option<cdr::JointStateMsg>,
    state: Option<FrameFields>,
}

/// Rebuilds the 771-byte LowState frames of a recording, one per recorded tick in tick order,
/// from its IMU, joint and state messages (IMU, q, dq, tau_est, rpy, foot force, robot tick),
/// so [`crate::replay::replay`] runs on them. Ticks lost by the recorder are missing here too.
pub fn frames_from_mcap(path: &Path) -> Result<Vec<Vec<u8>>, RecordError> {
    let name = path.display().to_string();
    // Every message of one tick carries the same log time.
    let mut ticks: BTreeMap<u64, TickParts> = BTreeMap::new();
    let mut bad = None;
    read_messages(path, |m| match m.channel.topic.as_str() {
        recorder::TOPIC_IMU => match cdr::read_imu(m.data) {
            Some(v) => ticks.entry(m.log_time_ns).or_default().imu = Some(v),
            None => bad = Some("an IMU message does not decode"),
        },
        recorder::TOPIC_JOINT_STATES => match cdr::read_joint_state(m.data) {
            Some(v) if v.position.len() == 12 && v.velocity.len() == 12 => {
                ticks.entry(m.log_time_ns).or_default().joints = Some(v)
            }
            _ => bad = Some("a joint state message does not decode to 12 joints"),
        },
        recorder::TOPIC_STATE => match serde_json::from_slice::<FrameFields>(m.data) {
            Ok(v) => ticks.entry(m.log_time_ns).or_default().state = Some(v),
            Err(_) => bad = Some("a state message does not decode"),
        },
        _ => {}
    })?;
    if let Some(message) = bad {
        return Err(RecordError::Format {
            path: name,
            message: message.into(),
        });
    }
    let mut frames = Vec::with_capacity(ticks.len());
    for parts in ticks.into_values() {
        // A tick cut off by a killed writer may lack a part: it is not a frame.
        let (Some(imu), Some(j)) = (parts.imu, parts.joints) else {
            continue;
        };
        let mut st = LowState::default();
        st.imu.quaternion_wxyz = imu.q_wxyz.map(|v| v as f32);
        st.imu.gyroscope_radps = imu.gyro_radps.map(|v| v as f32);
        st.imu.accelerometer_mps2 = imu.accel_mps2.map(|v| v as f32);
        if let Some(s) = &parts.state {
            st.imu.rpy_rad = s.rpy_rad;
            st.foot_force = s.foot_force;
            st.tick = s.robot_tick;
        }
        for i in 0..12 {
            let m = &mut st.motors[i];
            m.mode = crate::robot::wire::MODE_SERVO;
            m.q_rad = j.position[i] as f32;
            m.dq_radps = j.velocity[i] as f32;
            m.tau_est_nm = j.effort.get(i).copied().unwrap_or(0.0) as f32;
        }
        let mut out = [0u8; LOWSTATE_LEN];
        st.encode(&mut out);
        frames.push(out.to_vec());
    }
    if frames.is_empty() {
        return Err(RecordError::Format {
            path: name,
            message: "no recorded ticks (no IMU and joint state messages)".into(),
        });
    }
    Ok(frames)
}
