//! The Aliengo low-level wire frames ("3.2" protocol): LowCmd (610 bytes, laptop -> robot) and
//! LowState (771 bytes, robot -> laptop), with Unitree's word-wise CRC.
//!
//! These are NOT Unitree's `comm.h` structs (730 / 891 bytes): the SDK packs them into shorter
//! frames. Everything is little-endian, floats are copied bit for bit, fixed-point fields are
//! clamped here because C would silently wrap them.

use crc::{CRC_32_MPEG_2, Crc, Table};

/// Motor slots in every frame; only the first [`NUM_JOINTS`] drive joints.
pub const NUM_MOTOR_SLOTS: usize = 20;
/// Actuated joints of the Aliengo.
pub const NUM_JOINTS: usize = 12;
pub const LOWCMD_LEN: usize = 610;
pub const LOWSTATE_LEN: usize = 771;
/// State frame length of the old "3.1" firmware (unpacked structs, port 8008).
pub const OLD_FIRMWARE_STATE_LEN: usize = 684;
/// Command frame length of the old "3.1" firmware.
pub const OLD_FIRMWARE_CMD_LEN: usize = 540;

/// `levelFlag` for low-level control.
pub const LEVEL_LOW: u8 = 0xFF;
/// Motor mode: servo (normal operation).
pub const MODE_SERVO: u8 = 0x0A;
/// Motor mode: damping / stop.
pub const MODE_DAMPING: u8 = 0x00;
/// Position sentinel meaning "no position target".
pub const POS_STOP_F: f32 = 2.146e9;
/// Velocity sentinel meaning "no velocity target".
pub const VEL_STOP_F: f32 = 16000.0;

const MOTOR_CMD_LEN: usize = 27;
const MOTOR_STATE_LEN: usize = 32;
const CMD_MOTORS_AT: usize = 10;
const CMD_LED_AT: usize = 550;
const CMD_REMOTE_AT: usize = 562;
const CMD_RESERVE_AT: usize = 602;
const CMD_CRC_AT: usize = 606;
const ST_IMU_AT: usize = 10;
const ST_MOTORS_AT: usize = 63;
const ST_FOOT_FORCE_AT: usize = 703;
const ST_FOOT_FORCE_EST_AT: usize = 711;
const ST_TICK_AT: usize = 719;
const ST_REMOTE_AT: usize = 723;
const ST_RESERVE_AT: usize = 763;
const ST_CRC_AT: usize = 767;

// Fixed-point scales and the largest magnitudes an i16 can carry with them.
const TAU_SCALE: f32 = 256.0;
const KP_SCALE: f32 = 32.0;
const KD_SCALE: f32 = 16.0;
/// Largest feed-forward torque the frame can carry (N·m).
pub const TAU_WIRE_MAX_NM: f32 = i16::MAX as f32 / TAU_SCALE;
/// Largest position gain the frame can carry.
pub const KP_WIRE_MAX: f32 = i16::MAX as f32 / KP_SCALE;
/// Largest velocity gain the frame can carry.
pub const KD_WIRE_MAX: f32 = i16::MAX as f32 / KD_SCALE;

const CRC32: Crc<u32, Table<16>> = Crc::<u32, Table<16>>::new(&CRC_32_MPEG_2);

/// Unitree's `crc32_core` over the frame's leading 32-bit words: `(len >> 2) - 1` words read
/// little-endian, MSB-first CRC-32 without reflection or final xor. That is CRC-32/MPEG-2 fed
/// with each 4-byte group in reversed order.
pub fn crc32_frame(frame: &[u8]) -> u32 {
    let words = (frame.len() >> 2).saturating_sub(1);
    let mut digest = CRC32.digest();
    // Byte-swap a block of words at a time so the table CRC runs over long slices.
    let mut block = [0u8; 256];
    for chunk in frame[..words * 4].chunks(block.len()) {
        for (dst, w) in block.chunks_exact_mut(4).zip(chunk.chunks_exact(4)) {
            dst.copy_from_slice(&[w[3], w[2], w[1], w[0]]);
        }
        digest.update(&block[..chunk.len()]);
    }
    digest.finalize()
}

/// Unitree's `crc32_core` over a list of words (the form the spec's test table uses).
pub fn crc32_words(words: &[u32]) -> u32 {
    let mut digest = CRC32.digest();
    for w in words {
        digest.update(&w.to_be_bytes());
    }
    digest.finalize()
}

/// Why a received datagram was not accepted as a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    #[error("wrong frame length {len} bytes (expected {expected})")]
    WrongLength { len: usize, expected: usize },
    #[error(
        "684-byte state frame: this Aliengo runs the old \"3.1\" firmware (unpacked structs, \
         540-byte commands on port 8008), which himha does not speak; update the robot to the \
         3.2 low-level protocol"
    )]
    OldFirmware,
    #[error("levelFlag 0x{0:02X} is not low level (0xFF)")]
    WrongLevel(u8),
    #[error("CRC mismatch: frame says 0x{stored:08X}, computed 0x{computed:08X}")]
    BadCrc { stored: u32, computed: u32 },
}

/// Why a command could not be encoded. Nothing is written when this is returned.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum EncodeError {
    #[error("motor {motor}: {field} is not finite")]
    NonFinite { motor: usize, field: &'static str },
}

/// The frame header shared by LowCmd and LowState (bytes 0..10).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Header {
    pub level_flag: u8,
    pub comm_version: u16,
    pub robot_id: u16,
    pub sn: u32,
    pub bandwidth: u8,
}

impl Header {
    pub const LOW_LEVEL: Header = Header {
        level_flag: LEVEL_LOW,
        comm_version: 0,
        robot_id: 0,
        sn: 0,
        bandwidth: 0,
    };

    fn write(&self, b: &mut [u8]) {
        b[0] = self.level_flag;
        put_u16(b, 1, self.comm_version);
        put_u16(b, 3, self.robot_id);
        put_u32(b, 5, self.sn);
        b[9] = self.bandwidth;
    }

    fn read(b: &[u8]) -> Header {
        Header {
            level_flag: b[0],
            comm_version: get_u16(b, 1),
            robot_id: get_u16(b, 3),
            sn: get_u32(b, 5),
            bandwidth: b[9],
        }
    }
}

/// One motor's command. Gains and torque are in SI units here; the codec does the fixed point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MotorCmd {
    pub mode: u8,
    pub q_rad: f32,
    pub dq_radps: f32,
    pub tau_nm: f32,
    pub kp: f32,
    pub kd: f32,
    pub reserve: [u32; 3],
}

impl MotorCmd {
    /// Unitree's initialisation of every slot: servo mode, no targets, no gains, no torque.
    pub const SDK_DEFAULT: MotorCmd = MotorCmd {
        mode: MODE_SERVO,
        q_rad: POS_STOP_F,
        dq_radps: VEL_STOP_F,
        tau_nm: 0.0,
        kp: 0.0,
        kd: 0.0,
        reserve: [0; 3],
    };

    /// Pure damping: the motor resists its own velocity and nothing else.
    pub const fn damping(kd: f32) -> MotorCmd {
        MotorCmd {
            mode: MODE_SERVO,
            q_rad: 0.0,
            dq_radps: 0.0,
            tau_nm: 0.0,
            kp: 0.0,
            kd,
            reserve: [0; 3],
        }
    }

    /// Feed-forward torque only (host-side PD).
    pub const fn torque(tau_nm: f32) -> MotorCmd {
        MotorCmd {
            tau_nm,
            ..MotorCmd::SDK_DEFAULT
        }
    }
}

/// The command frame, laptop -> robot.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LowCmd {
    pub header: Header,
    pub motors: [MotorCmd; NUM_MOTOR_SLOTS],
    pub led: [u8; 12],
    pub wireless_remote: [u8; 40],
    pub reserve: u32,
}

impl Default for LowCmd {
    /// The SDK's initialised command: low level, every slot at its defaults.
    fn default() -> Self {
        LowCmd {
            header: Header::LOW_LEVEL,
            motors: [MotorCmd::SDK_DEFAULT; NUM_MOTOR_SLOTS],
            led: [0; 12],
            wireless_remote: [0; 40],
            reserve: 0,
        }
    }
}

impl LowCmd {
    /// Encodes into `out`, CRC included. Refuses (writing nothing) if any motor field is NaN or
    /// infinite; clamps torque and gains into what the fixed-point fields can carry.
    pub fn encode(&self, out: &mut [u8; LOWCMD_LEN]) -> Result<(), EncodeError> {
        for (motor, m) in self.motors.iter().enumerate() {
            for (field, v) in [
                ("q", m.q_rad),
                ("dq", m.dq_radps),
                ("tau", m.tau_nm),
                ("kp", m.kp),
                ("kd", m.kd),
            ] {
                if !v.is_finite() {
                    return Err(EncodeError::NonFinite { motor, field });
                }
            }
        }
        self.header.write(out);
        for (i, m) in self.motors.iter().enumerate() {
            let b = &mut out[CMD_MOTORS_AT + MOTOR_CMD_LEN * i..][..MOTOR_CMD_LEN];
            b[0] = m.mode;
            put_f32(b, 1, m.q_rad);
            put_f32(b, 5, m.dq_radps);
            put_i16(b, 9, to_fixed(m.tau_nm, TAU_SCALE, -TAU_WIRE_MAX_NM));
            put_i16(b, 11, to_fixed(m.kp, KP_SCALE, 0.0));
            put_i16(b, 13, to_fixed(m.kd, KD_SCALE, 0.0));
            for (k, r) in m.reserve.iter().enumerate() {
                put_u32(b, 15 + 4 * k, *r);
            }
        }
        out[CMD_LED_AT..CMD_REMOTE_AT].copy_from_slice(&self.led);
        out[CMD_REMOTE_AT..CMD_RESERVE_AT].copy_from_slice(&self.wireless_remote);
        put_u32(out, CMD_RESERVE_AT, self.reserve);
        // The two bytes between the last CRC word and the CRC field are not covered; zero them.
        out[CMD_RESERVE_AT + 4..CMD_CRC_AT].fill(0);
        let crc = crc32_frame(out);
        put_u32(out, CMD_CRC_AT, crc);
        Ok(())
    }

    /// Decodes a command frame (the robot's side of the protocol, and `himha wire decode`).
    pub fn decode(frame: &[u8]) -> Result<LowCmd, DecodeError> {
        check_frame(frame, LOWCMD_LEN, CMD_CRC_AT)?;
        let mut cmd = LowCmd {
            header: Header::read(frame),
            ..LowCmd::default()
        };
        for (i, m) in cmd.motors.iter_mut().enumerate() {
            let b = &frame[CMD_MOTORS_AT + MOTOR_CMD_LEN * i..][..MOTOR_CMD_LEN];
            *m = MotorCmd {
                mode: b[0],
                q_rad: get_f32(b, 1),
                dq_radps: get_f32(b, 5),
                tau_nm: get_i16(b, 9) as f32 / TAU_SCALE,
                kp: get_i16(b, 11) as f32 / KP_SCALE,
                kd: get_i16(b, 13) as f32 / KD_SCALE,
                reserve: [get_u32(b, 15), get_u32(b, 19), get_u32(b, 23)],
            };
        }
        cmd.led.copy_from_slice(&frame[CMD_LED_AT..CMD_REMOTE_AT]);
        cmd.wireless_remote
            .copy_from_slice(&frame[CMD_REMOTE_AT..CMD_RESERVE_AT]);
        cmd.reserve = get_u32(frame, CMD_RESERVE_AT);
        Ok(cmd)
    }
}

/// The IMU block of a state frame.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Imu {
    /// Orientation, order (w, x, y, z).
    pub quaternion_wxyz: [f32; 4],
    /// Body angular velocity, rad/s.
    pub gyroscope_radps: [f32; 3],
    /// Specific force including gravity, m/s².
    pub accelerometer_mps2: [f32; 3],
    /// Roll, pitch, yaw, rad.
    pub rpy_rad: [f32; 3],
    pub temperature_c: i8,
}

/// One motor's state.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct MotorState {
    pub mode: u8,
    pub q_rad: f32,
    pub dq_radps: f32,
    pub ddq_raw: i16,
    pub tau_est_nm: f32,
    pub q_raw_rad: f32,
    pub dq_raw_radps: f32,
    pub ddq_raw2: i16,
    pub temperature_c: i8,
    pub reserve: [u32; 2],
}

/// The state frame, robot -> laptop.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LowState {
    pub header: Header,
    pub imu: Imu,
    pub motors: [MotorState; NUM_MOTOR_SLOTS],
    /// Raw foot contact counts, leg order FR, FL, RR, RL.
    pub foot_force: [i16; 4],
    pub foot_force_est: [i16; 4],
    /// The controller's time stamp (unit not documented by Unitree).
    pub tick: u32,
    pub wireless_remote: [u8; 40],
    pub reserve: u32,
}

impl Default for LowState {
    fn default() -> Self {
        LowState {
            header: Header::LOW_LEVEL,
            imu: Imu {
                quaternion_wxyz: [1.0, 0.0, 0.0, 0.0],
                ..Imu::default()
            },
            motors: [MotorState::default(); NUM_MOTOR_SLOTS],
            foot_force: [0; 4],
            foot_force_est: [0; 4],
            tick: 0,
            wireless_remote: [0; 40],
            reserve: 0,
        }
    }
}

impl LowState {
    /// Encodes into `out`, CRC included (the robot's side; the stub plant uses it).
    pub fn encode(&self, out: &mut [u8; LOWSTATE_LEN]) {
        self.header.write(out);
        let imu = &mut out[ST_IMU_AT..ST_MOTORS_AT];
        put_f32s(imu, 0, &self.imu.quaternion_wxyz);
        put_f32s(imu, 16, &self.imu.gyroscope_radps);
        put_f32s(imu, 28, &self.imu.accelerometer_mps2);
        put_f32s(imu, 40, &self.imu.rpy_rad);
        imu[52] = self.imu.temperature_c as u8;
        for (i, m) in self.motors.iter().enumerate() {
            let b = &mut out[ST_MOTORS_AT + MOTOR_STATE_LEN * i..][..MOTOR_STATE_LEN];
            b[0] = m.mode;
            put_f32(b, 1, m.q_rad);
            put_f32(b, 5, m.dq_radps);
            put_i16(b, 9, m.ddq_raw);
            put_i16(b, 11, to_fixed(m.tau_est_nm, TAU_SCALE, -TAU_WIRE_MAX_NM));
            put_f32(b, 13, m.q_raw_rad);
            put_f32(b, 17, m.dq_raw_radps);
            put_i16(b, 21, m.ddq_raw2);
            b[23] = m.temperature_c as u8;
            put_u32(b, 24, m.reserve[0]);
            put_u32(b, 28, m.reserve[1]);
        }
        for k in 0..4 {
            put_i16(out, ST_FOOT_FORCE_AT + 2 * k, self.foot_force[k]);
            put_i16(out, ST_FOOT_FORCE_EST_AT + 2 * k, self.foot_force_est[k]);
        }
        put_u32(out, ST_TICK_AT, self.tick);
        out[ST_REMOTE_AT..ST_RESERVE_AT].copy_from_slice(&self.wireless_remote);
        put_u32(out, ST_RESERVE_AT, self.reserve);
        let crc = crc32_frame(out);
        put_u32(out, ST_CRC_AT, crc);
    }

    /// Decodes a state frame, checking length, level flag and CRC.
    pub fn decode(frame: &[u8]) -> Result<LowState, DecodeError> {
        if frame.len() == OLD_FIRMWARE_STATE_LEN {
            return Err(DecodeError::OldFirmware);
        }
        check_frame(frame, LOWSTATE_LEN, ST_CRC_AT)?;
        let imu = &frame[ST_IMU_AT..ST_MOTORS_AT];
        let mut st = LowState {
            header: Header::read(frame),
            imu: Imu {
                quaternion_wxyz: get_f32s(imu, 0),
                gyroscope_radps: get_f32s(imu, 16),
                accelerometer_mps2: get_f32s(imu, 28),
                rpy_rad: get_f32s(imu, 40),
                temperature_c: imu[52] as i8,
            },
            ..LowState::default()
        };
        for (i, m) in st.motors.iter_mut().enumerate() {
            let b = &frame[ST_MOTORS_AT + MOTOR_STATE_LEN * i..][..MOTOR_STATE_LEN];
            *m = MotorState {
                mode: b[0],
                q_rad: get_f32(b, 1),
                dq_radps: get_f32(b, 5),
                ddq_raw: get_i16(b, 9),
                tau_est_nm: get_i16(b, 11) as f32 / TAU_SCALE,
                q_raw_rad: get_f32(b, 13),
                dq_raw_radps: get_f32(b, 17),
                ddq_raw2: get_i16(b, 21),
                temperature_c: b[23] as i8,
                reserve: [get_u32(b, 24), get_u32(b, 28)],
            };
        }
        for k in 0..4 {
            st.foot_force[k] = get_i16(frame, ST_FOOT_FORCE_AT + 2 * k);
            st.foot_force_est[k] = get_i16(frame, ST_FOOT_FORCE_EST_AT + 2 * k);
        }
        st.tick = get_u32(frame, ST_TICK_AT);
        st.wireless_remote
            .copy_from_slice(&frame[ST_REMOTE_AT..ST_RESERVE_AT]);
        st.reserve = get_u32(frame, ST_RESERVE_AT);
        Ok(st)
    }

    /// True if the IMU and every joint's q, dq and torque estimate are finite numbers.
    pub fn is_finite(&self) -> bool {
        let imu = &self.imu;
        imu.quaternion_wxyz
            .iter()
            .chain(&imu.gyroscope_radps)
            .chain(&imu.accelerometer_mps2)
            .chain(&imu.rpy_rad)
            .all(|v| v.is_finite())
            && self.motors[..NUM_JOINTS]
                .iter()
                .all(|m| m.q_rad.is_finite() && m.dq_radps.is_finite())
    }
}

/// The handheld remote's 40 bytes, as carried in the state frame.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Remote {
    pub buttons: u16,
    pub lx: f32,
    pub rx: f32,
    pub ry: f32,
    pub ly: f32,
}

/// Button bits of [`Remote::buttons`], least significant first.
pub mod buttons {
    pub const R1: u16 = 1 << 0;
    pub const L1: u16 = 1 << 1;
    pub const START: u16 = 1 << 2;
    pub const SELECT: u16 = 1 << 3;
    pub const R2: u16 = 1 << 4;
    pub const L2: u16 = 1 << 5;
    pub const F1: u16 = 1 << 6;
    pub const F2: u16 = 1 << 7;
    pub const A: u16 = 1 << 8;
    pub const B: u16 = 1 << 9;
    pub const X: u16 = 1 << 10;
    pub const Y: u16 = 1 << 11;
    pub const UP: u16 = 1 << 12;
    pub const RIGHT: u16 = 1 << 13;
    pub const DOWN: u16 = 1 << 14;
    pub const LEFT: u16 = 1 << 15;
}

impl Remote {
    pub fn decode(raw: &[u8; 40]) -> Remote {
        Remote {
            buttons: get_u16(raw, 2),
            lx: get_f32(raw, 4),
            rx: get_f32(raw, 8),
            ry: get_f32(raw, 12),
            ly: get_f32(raw, 20),
        }
    }

    pub fn encode(&self) -> [u8; 40] {
        let mut raw = [0u8; 40];
        put_u16(&mut raw, 2, self.buttons);
        put_f32(&mut raw, 4, self.lx);
        put_f32(&mut raw, 8, self.rx);
        put_f32(&mut raw, 12, self.ry);
        put_f32(&mut raw, 20, self.ly);
        raw
    }

    /// True if every button of `mask` is held.
    pub fn held(&self, mask: u16) -> bool {
        self.buttons & mask == mask
    }
}

fn check_frame(frame: &[u8], expected: usize, crc_at: usize) -> Result<(), DecodeError> {
    if frame.len() != expected {
        return Err(DecodeError::WrongLength {
            len: frame.len(),
            expected,
        });
    }
    if frame[0] != LEVEL_LOW {
        return Err(DecodeError::WrongLevel(frame[0]));
    }
    let stored = get_u32(frame, crc_at);
    let computed = crc32_frame(frame);
    if stored != computed {
        return Err(DecodeError::BadCrc { stored, computed });
    }
    Ok(())
}

/// Truncates toward zero like the SDK, but saturates instead of wrapping.
fn to_fixed(v: f32, scale: f32, min: f32) -> i16 {
    let max = i16::MAX as f32 / scale;
    (v.clamp(min, max) * scale) as i16
}

fn put_u16(b: &mut [u8], at: usize, v: u16) {
    b[at..at + 2].copy_from_slice(&v.to_le_bytes());
}
fn put_i16(b: &mut [u8], at: usize, v: i16) {
    b[at..at + 2].copy_from_slice(&v.to_le_bytes());
}
fn put_u32(b: &mut [u8], at: usize, v: u32) {
    b[at..at + 4].copy_from_slice(&v.to_le_bytes());
}
fn put_f32(b: &mut [u8], at: usize, v: f32) {
    b[at..at + 4].copy_from_slice(&v.to_le_bytes());
}
fn put_f32s(b: &mut [u8], at: usize, v: &[f32]) {
    for (k, x) in v.iter().enumerate() {
        put_f32(b, at + 4 * k, *x);
    }
}
fn get_u16(b: &[u8], at: usize) -> u16 {
    u16::from_le_bytes([b[at], b[at + 1]])
}
fn get_i16(b: &[u8], at: usize) -> i16 {
    i16::from_le_bytes([b[at], b[at + 1]])
}
fn get_u32(b: &[u8], at: usize) -> u32 {
    u32::from_le_bytes([b[at], b[at + 1], b[at + 2], b[at + 3]])
}
fn get_f32(b: &[u8], at: usize) -> f32 {
    f32::from_bits(get_u32(b, at))
}
fn get_f32s<const N: usize>(b: &[u8], at: usize) -> [f32; N] {
    std::array::from_fn(|k| get_f32(b, at + 4 * k))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc_table_from_the_spec() {
        assert_eq!(crc32_words(&[]), 0xFFFF_FFFF);
        assert_eq!(crc32_words(&[0x0000_0000]), 0xC704_DD7B);
        assert_eq!(crc32_words(&[0x1234_5678]), 0xDF8A_8A2B);
        let ascii = b"12345678";
        let words = [
            u32::from_le_bytes(ascii[0..4].try_into().unwrap()),
            u32::from_le_bytes(ascii[4..8].try_into().unwrap()),
        ];
        assert_eq!(crc32_words(&words), 0xFEFC_54F9);
        assert_eq!(crc32_frame(&[0u8; LOWCMD_LEN]), 0xC003_8EC9);
        assert_eq!(crc32_frame(&[0u8; LOWSTATE_LEN]), 0xC54D_CDDD);
        // The catalogue check value of the underlying CRC.
        assert_eq!(CRC32.checksum(b"123456789"), 0x0376_E6E7);
    }

    #[test]
    fn fixed_point_saturates_instead_of_wrapping() {
        assert_eq!(to_fixed(1000.0, TAU_SCALE, -TAU_WIRE_MAX_NM), i16::MAX);
        assert_eq!(to_fixed(-1000.0, TAU_SCALE, -TAU_WIRE_MAX_NM), -i16::MAX);
        assert_eq!(to_fixed(-5.0, KP_SCALE, 0.0), 0);
        // Truncation toward zero, as the SDK does.
        assert_eq!(to_fixed(1.0 / 512.0 * 3.0, TAU_SCALE, -TAU_WIRE_MAX_NM), 1);
        assert_eq!(
            to_fixed(-1.0 / 512.0 * 3.0, TAU_SCALE, -TAU_WIRE_MAX_NM),
            -1
        );
    }

    #[test]
    fn nan_is_never_encoded() {
        let mut cmd = LowCmd::default();
        cmd.motors[4].tau_nm = f32::NAN;
        let mut out = [0xAAu8; LOWCMD_LEN];
        assert_eq!(
            cmd.encode(&mut out),
            Err(EncodeError::NonFinite {
                motor: 4,
                field: "tau"
            })
        );
        assert!(out.iter().all(|b| *b == 0xAA), "nothing written");
    }

    #[test]
    fn decode_rejects_length_level_crc_and_old_firmware() {
        let mut frame = [0u8; LOWSTATE_LEN];
        LowState::default().encode(&mut frame);
        assert!(LowState::decode(&frame).is_ok());
        assert_eq!(
            LowState::decode(&frame[..700]),
            Err(DecodeError::WrongLength {
                len: 700,
                expected: LOWSTATE_LEN
            })
        );
        assert_eq!(
            LowState::decode(&[0u8; OLD_FIRMWARE_STATE_LEN]),
            Err(DecodeError::OldFirmware)
        );
        let mut bad = frame;
        bad[100] ^= 1;
        assert!(matches!(
            LowState::decode(&bad),
            Err(DecodeError::BadCrc { .. })
        ));
        let mut level = frame;
        level[0] = 0x00;
        assert_eq!(LowState::decode(&level), Err(DecodeError::WrongLevel(0)));
    }
}
