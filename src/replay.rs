//! Offline replay: the robot loop's policy pipeline over recorded state frames, one JSON line
//! per policy step. Frames come from a file of concatenated 771-byte LowState frames or from a
//! classic pcap capture of the robot's UDP traffic.

use std::io::Write;
use std::path::Path;

use serde::Serialize;

use crate::config::Config;
use crate::control::pd::{JointLimits, pd_torques};
use crate::control::policy_step::{PolicyEngine, PolicyRunner};
use crate::policy::contract::PolicyContract;
use crate::policy::observation::ObsInput;
use crate::robot::joints::Sdk;
use crate::robot::wire::{DecodeError, LOWSTATE_LEN, LowState};

/// A replay input or output that could not be used.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    #[error("{path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    #[error("{path}: {message}")]
    Format { path: String, message: String },
    #[error("frame {index}: {source}")]
    Frame { index: usize, source: DecodeError },
    #[error("frame {index}: the policy failed: {message}")]
    Policy { index: usize, message: String },
}

/// One line of output.
#[derive(Debug, Serialize)]
pub struct ReplayStep {
    pub tick: usize,
    pub obs: Vec<f32>,
    pub actions: [f32; 12],
    pub est_vel_mps: [f32; 3],
    pub q_target: [f32; 12],
    pub tau: [f32; 12],
}

/// Splits a file of concatenated state frames.
pub fn frames_from_raw(path: &Path) -> Result<Vec<Vec<u8>>, ReplayError> {
    let data = std::fs::read(path).map_err(|source| ReplayError::Io {
        path: path.display().to_string(),
        source,
    })?;
    if data.is_empty() || data.len() % LOWSTATE_LEN != 0 {
        return Err(ReplayError::Format {
            path: path.display().to_string(),
            message: format!(
                "{} bytes is not a whole number of {LOWSTATE_LEN}-byte state frames",
                data.len()
            ),
        });
    }
    Ok(data.chunks(LOWSTATE_LEN).map(<[u8]>::to_vec).collect())
}

/// The UDP payloads of 771 bytes in a classic (libpcap) capture, in capture order.
pub fn frames_from_pcap(path: &Path) -> Result<Vec<Vec<u8>>, ReplayError> {
    let name = path.display().to_string();
    let fail = |message: String| ReplayError::Format {
        path: name.clone(),
        message,
    };
    let data = std::fs::read(path).map_err(|source| ReplayError::Io {
        path: name.clone(),
        source,
    })?;
    if data.len() < 24 {
        return Err(fail("too short for a pcap file".into()));
    }
    let magic = u32::from_le_bytes(data[0..4].try_into().unwrap());
    let big_endian = match magic {
        0xA1B2_C3D4 | 0xA1B2_3C4D => false,
        0xD4C3_B2A1 | 0x4D3C_B2A1 => true,
        0x0A0D_0D0A => {
            return Err(fail(
                "pcapng is not supported; convert it with `editcap -F pcap in.pcapng out.pcap`"
                    .into(),
            ));
        }
        m => return Err(fail(format!("not a pcap file (magic 0x{m:08X})"))),
    };
    let rd32 = |b: &[u8]| {
        let a: [u8; 4] = b[..4].try_into().unwrap();
        if big_endian {
            u32::from_be_bytes(a)
        } else {
            u32::from_le_bytes(a)
        }
    };
    let link_type = rd32(&data[20..24]);
    let mut frames = Vec::new();
    let mut at = 24;
    while at + 16 <= data.len() {
        let incl = rd32(&data[at + 8..]) as usize;
        let start = at + 16;
        let end = start
            .checked_add(incl)
            .filter(|e| *e <= data.len())
            .ok_or_else(|| fail(format!("packet at byte {at} runs past the end of the file")))?;
        if let Some(p) = udp_payload(&data[start..end], link_type)
            && p.len() == LOWSTATE_LEN
        {
            frames.push(p.to_vec());
        }
        at = end;
    }
    if frames.is_empty() {
        return Err(fail(format!(
            "no UDP payloads of {LOWSTATE_LEN} bytes (link type {link_type})"
        )));
    }
    Ok(frames)
}

/// The UDP payload of an IPv4 packet behind the given pcap link header.
fn udp_payload(pkt: &[u8], link_type: u32) -> Option<&[u8]> {
    let ip = match link_type {
        1 => {
            // Ethernet, with at most one VLAN tag.
            let mut off = 12;
            let mut ethertype = u16::from_be_bytes([*pkt.get(off)?, *pkt.get(off + 1)?]);
            if ethertype == 0x8100 {
                off += 4;
                ethertype = u16::from_be_bytes([*pkt.get(off)?, *pkt.get(off + 1)?]);
            }
            (ethertype == 0x0800).then_some(pkt.get(off + 2..)?)?
        }
        113 => pkt.get(16..)?,    // Linux cooked capture (tcpdump -i any)
        276 => pkt.get(20..)?,    // Linux cooked capture v2
        0 | 108 => pkt.get(4..)?, // BSD loopback
        101 | 228 => pkt,         // raw IPv4
        _ => return None,
    };
    if ip.first()? >> 4 != 4 || *ip.get(9)? != 17 {
        return None;
    }
    let ihl = ((ip[0] & 0x0F) as usize) * 4;
    let total = u16::from_be_bytes([*ip.get(2)?, *ip.get(3)?]) as usize;
    let udp = ip.get(ihl..total.min(ip.len()))?;
    let udp_len = u16::from_be_bytes([*udp.get(4)?, *udp.get(5)?]) as usize;
    udp.get(8..udp_len.min(udp.len()))
}

/// Replays `frames` through the policy pipeline, writing one JSON line per policy step.
pub fn replay<E: PolicyEngine>(
    cfg: &Config,
    engine: E,
    contract: PolicyContract,
    frames: &[Vec<u8>],
    command: [f32; 3],
    docking: bool,
    out: &mut impl Write,
) -> Result<usize, ReplayError> {
    let decimation = cfg.control_loop.policy_decimation as usize;
    let limits = JointLimits::from_config(&cfg.joints);
    let (kp, kd) = (contract.kp, contract.kd);
    let mut runner = PolicyRunner::new(engine, contract, cfg);
    let mut steps = 0;
    for (index, frame) in frames.iter().enumerate().step_by(decimation) {
        let st = LowState::decode(frame).map_err(|source| ReplayError::Frame { index, source })?;
        let q = Sdk(std::array::from_fn(|i| st.motors[i].q_rad));
        let dq = Sdk(std::array::from_fn(|i| st.motors[i].dq_radps));
        let input = ObsInput {
            quaternion_wxyz: st.imu.quaternion_wxyz,
            gyroscope_radps: st.imu.gyroscope_radps,
            q_rad: q,
            dq_radps: dq,
        };
        let r = *runner
            .step(&input, command, docking)
            .map_err(|e| ReplayError::Policy {
                index,
                message: e.to_string(),
            })?;
        let tau = pd_torques(&r.q_target, &q, &dq, kp, kd, &limits);
        let line = ReplayStep {
            tick: index,
            obs: runner.obs_history().to_vec(),
            actions: r.actions.0,
            est_vel_mps: r.est_vel_mps,
            q_target: r.q_target.0,
            tau: tau.0,
        };
        serde_json::to_writer(&mut *out, &line).map_err(|e| ReplayError::Io {
            path: "output".into(),
            source: e.into(),
        })?;
        out.write_all(b"\n").map_err(|source| ReplayError::Io {
            path: "output".into(),
            source,
        })?;
        steps += 1;
    }
    Ok(steps)
}
