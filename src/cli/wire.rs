//! `himha wire decode`: one raw frame as JSON.

use std::path::Path;

use anyhow::{Context, Result, bail};
use serde_json::json;

use himha::robot::wire::{
    LOWCMD_LEN, LOWSTATE_LEN, LowCmd, LowState, OLD_FIRMWARE_STATE_LEN, crc32_frame,
};

pub fn decode(file: &Path) -> Result<i32> {
    let data = std::fs::read(file).with_context(|| format!("{}", file.display()))?;
    println!("{}", serde_json::to_string_pretty(&decode_json(&data)?)?);
    Ok(0)
}

pub fn decode_json(data: &[u8]) -> Result<serde_json::Value> {
    let stored_crc = |at: usize| u32::from_le_bytes(data[at..at + 4].try_into().unwrap());
    match data.len() {
        LOWSTATE_LEN => {
            let crc_ok = crc32_frame(data) == stored_crc(767);
            let mut fixed = data.to_vec();
            let st = match LowState::decode(data) {
                Ok(s) => s,
                Err(_) => {
                    // Show the fields even when the CRC or level is wrong; crc_ok says so.
                    fixed[0] = 0xFF;
                    let crc = crc32_frame(&fixed);
                    fixed[767..].copy_from_slice(&crc.to_le_bytes());
                    LowState::decode(&fixed)?
                }
            };
            let motors: Vec<_> = st
                .motors
                .iter()
                .map(|m| {
                    json!({
                        "mode": m.mode, "q": m.q_rad, "dq": m.dq_radps, "tau_est": m.tau_est_nm,
                        "ddq": m.ddq_raw, "temperature": m.temperature_c,
                    })
                })
                .collect();
            let remote = himha::robot::wire::Remote::decode(&st.wireless_remote);
            Ok(json!({
                "frame": "LowState", "len": data.len(), "level_flag": data[0],
                "crc": format!("0x{:08X}", stored_crc(767)), "crc_ok": crc_ok,
                "imu.quaternion_wxyz": st.imu.quaternion_wxyz,
                "imu.gyroscope": st.imu.gyroscope_radps,
                "imu.accelerometer": st.imu.accelerometer_mps2,
                "imu.rpy": st.imu.rpy_rad,
                "imu.temperature": st.imu.temperature_c,
                "motors": motors,
                "foot_force": st.foot_force,
                "foot_force_est": st.foot_force_est,
                "tick": st.tick,
                "wireless_remote": {"buttons": remote.buttons, "lx": remote.lx, "rx": remote.rx, "ry": remote.ry, "ly": remote.ly},
            }))
        }
        LOWCMD_LEN => {
            let crc_ok = crc32_frame(data) == stored_crc(606);
            let mut fixed = data.to_vec();
            let cmd = match LowCmd::decode(data) {
                Ok(c) => c,
                Err(_) => {
                    fixed[0] = 0xFF;
                    let crc = crc32_frame(&fixed);
                    fixed[606..].copy_from_slice(&crc.to_le_bytes());
                    LowCmd::decode(&fixed)?
                }
            };
            let motors: Vec<_> = cmd.motors.iter().map(|m| json!({
                "mode": m.mode, "q": m.q_rad, "dq": m.dq_radps, "tau": m.tau_nm, "kp": m.kp, "kd": m.kd,
            })).collect();
            Ok(json!({
                "frame": "LowCmd", "len": data.len(), "level_flag": data[0],
                "crc": format!("0x{:08X}", stored_crc(606)), "crc_ok": crc_ok,
                "motors": motors, "led": cmd.led,
            }))
        }
        OLD_FIRMWARE_STATE_LEN => bail!("{}", himha::robot::wire::DecodeError::OldFirmware),
        n => bail!(
            "{n} bytes is neither a LowCmd ({LOWCMD_LEN}) nor a LowState ({LOWSTATE_LEN}) frame"
        ),
    }
}
