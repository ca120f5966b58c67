//! The wire codec against the reference frames produced by Unitree's own library, and
//! round trips over arbitrary in-range values.

use himha::robot::wire::*;
use proptest::prelude::*;
use serde_json::Value;

fn vector(name: &str) -> Vec<u8> {
    let path = format!("{}/tests/vectors/{name}", env!("CARGO_MANIFEST_DIR"));
    std::fs::read(&path).unwrap_or_else(|e| panic!("{path}: {e}"))
}

fn json(name: &str) -> Value {
    serde_json::from_slice(&vector(name)).unwrap()
}

fn hex(v: &Value) -> u32 {
    u32::from_str_radix(v.as_str().unwrap().trim_start_matches("0x"), 16).unwrap()
}

fn f32s(v: &Value) -> Vec<f32> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap() as f32)
        .collect()
}

#[test]
fn default_command_is_byte_exact() {
    let mut out = [0u8; LOWCMD_LEN];
    LowCmd::default().encode(&mut out).unwrap();
    assert_eq!(out.to_vec(), vector("lowcmd_default_610.bin"));
    assert_eq!(
        u32::from_le_bytes(out[606..].try_into().unwrap()),
        0x1359_692F
    );
}

#[test]
fn example_command_is_byte_exact() {
    let meta = json("lowcmd_example_610.json");
    let mut cmd = LowCmd::default();
    for i in 0..12 {
        cmd.motors[i] = MotorCmd {
            mode: MODE_SERVO,
            q_rad: (0.1 * i as f64) as f32,
            dq_radps: 0.0,
            tau_nm: 1.5 - 0.25 * i as f32,
            kp: 40.0,
            kd: 2.0,
            reserve: [0; 3],
        };
    }
    let mut out = [0u8; LOWCMD_LEN];
    cmd.encode(&mut out).unwrap();
    let reference = vector("lowcmd_example_610.bin");
    assert_eq!(out.to_vec(), reference);
    assert_eq!(
        u32::from_le_bytes(out[606..].try_into().unwrap()),
        hex(&meta["crc"])
    );
    // And back.
    let decoded = LowCmd::decode(&reference).unwrap();
    assert_eq!(decoded, cmd);
}

#[test]
fn example_state_decodes_to_its_json() {
    let meta = json("lowstate_example_771.json");
    let frame = vector("lowstate_example_771.bin");
    assert_eq!(frame.len(), meta["len"].as_u64().unwrap() as usize);
    let st = LowState::decode(&frame).unwrap();
    assert_eq!(
        u32::from_le_bytes(frame[767..].try_into().unwrap()),
        hex(&meta["crc"])
    );
    let imu = &meta["imu"];
    assert_eq!(
        st.imu.quaternion_wxyz.to_vec(),
        f32s(&imu["quaternion_wxyz"])
    );
    assert_eq!(st.imu.gyroscope_radps.to_vec(), f32s(&imu["gyroscope"]));
    assert_eq!(
        st.imu.accelerometer_mps2.to_vec(),
        f32s(&imu["accelerometer"])
    );
    assert_eq!(st.imu.rpy_rad.to_vec(), f32s(&imu["rpy"]));
    let q = f32s(&meta["motor_q_sdk_order"]);
    let dq = f32s(&meta["motor_dq_sdk_order"]);
    let tau = f32s(&meta["motor_tau_est_sdk_order"]);
    for i in 0..12 {
        assert_eq!(st.motors[i].q_rad, q[i], "q[{i}]");
        assert_eq!(st.motors[i].dq_radps, dq[i], "dq[{i}]");
        assert_eq!(st.motors[i].tau_est_nm, tau[i], "tau_est[{i}]");
    }
    assert_eq!(st.tick as u64, meta["tick"].as_u64().unwrap());
    let ff: Vec<i16> = meta["foot_force"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_i64().unwrap() as i16)
        .collect();
    assert_eq!(st.foot_force.to_vec(), ff);
    // Re-encoding gives the same bytes.
    let mut out = [0u8; LOWSTATE_LEN];
    st.encode(&mut out);
    assert_eq!(out.to_vec(), frame);
}

#[test]
fn every_reference_frame_has_a_valid_crc() {
    for (name, len) in [
        ("lowcmd_default_610.bin", LOWCMD_LEN),
        ("lowcmd_example_610.bin", LOWCMD_LEN),
        ("lowstate_example_771.bin", LOWSTATE_LEN),
    ] {
        let f = vector(name);
        assert_eq!(f.len(), len);
        let stored = u32::from_le_bytes(f[len - 4..].try_into().unwrap());
        assert_eq!(crc32_frame(&f), stored, "{name}");
    }
}

fn fixed(scale: f32, lo: f32, hi: f32) -> impl Strategy<Value = f32> {
    ((lo * scale) as i32..(hi * scale) as i32).prop_map(move |k| k as f32 / scale)
}

prop_compose! {
    fn motor_cmd()(mode in prop_oneof![Just(MODE_SERVO), Just(MODE_DAMPING)],
                   q in -10.0f32..10.0, dq in -40.0f32..40.0,
                   tau in fixed(256.0, -127.0, 127.0), kp in fixed(32.0, 0.0, 1000.0),
                   kd in fixed(16.0, 0.0, 2000.0), reserve in any::<[u32; 3]>()) -> MotorCmd {
        MotorCmd { mode, q_rad: q, dq_radps: dq, tau_nm: tau, kp, kd, reserve }
    }
}

prop_compose! {
    fn motor_state()(mode in any::<u8>(), q in -10.0f32..10.0, dq in -40.0f32..40.0,
                     ddq in any::<i16>(), tau in fixed(256.0, -127.0, 127.0),
                     q_raw in -10.0f32..10.0, dq_raw in -40.0f32..40.0, ddq2 in any::<i16>(),
                     temp in any::<i8>(), reserve in any::<[u32; 2]>()) -> MotorState {
        MotorState { mode, q_rad: q, dq_radps: dq, ddq_raw: ddq, tau_est_nm: tau,
                     q_raw_rad: q_raw, dq_raw_radps: dq_raw, ddq_raw2: ddq2,
                     temperature_c: temp, reserve }
    }
}

proptest! {
    #[test]
    fn command_round_trips(motors in prop::array::uniform20(motor_cmd()),
                           led in any::<[u8; 12]>(), remote in prop::collection::vec(any::<u8>(), 40),
                           sn in any::<u32>(), reserve in any::<u32>()) {
        let cmd = LowCmd {
            header: Header { sn, ..Header::LOW_LEVEL },
            motors, led, wireless_remote: remote.try_into().unwrap(), reserve,
        };
        let mut out = [0u8; LOWCMD_LEN];
        cmd.encode(&mut out).unwrap();
        prop_assert_eq!(LowCmd::decode(&out).unwrap(), cmd);
    }

    #[test]
    fn state_round_trips(motors in prop::array::uniform20(motor_state()),
                         quat in any::<[f32; 4]>(), gyro in any::<[f32; 3]>(),
                         foot in any::<[i16; 4]>(), tick in any::<u32>()) {
        let mut st = LowState { motors, foot_force: foot, tick, ..LowState::default() };
        st.imu.quaternion_wxyz = quat;
        st.imu.gyroscope_radps = gyro;
        let mut out = [0u8; LOWSTATE_LEN];
        st.encode(&mut out);
        let back = LowState::decode(&out).unwrap();
        // Compare bit patterns so NaN payloads count as equal.
        let mut again = [0u8; LOWSTATE_LEN];
        back.encode(&mut again);
        prop_assert_eq!(out.to_vec(), again.to_vec());
        prop_assert_eq!(back.tick, tick);
    }

    #[test]
    fn out_of_range_gains_and_torques_saturate(tau in -1e6f32..1e6, kp in -1e6f32..1e6, kd in -1e6f32..1e6) {
        let mut cmd = LowCmd::default();
        cmd.motors[0] = MotorCmd { tau_nm: tau, kp, kd, ..MotorCmd::SDK_DEFAULT };
        let mut out = [0u8; LOWCMD_LEN];
        cmd.encode(&mut out).unwrap();
        let m = LowCmd::decode(&out).unwrap().motors[0];
        prop_assert!(m.tau_nm.signum() == tau.signum() || m.tau_nm == 0.0);
        prop_assert!(m.tau_nm.abs() <= TAU_WIRE_MAX_NM && m.tau_nm.abs() <= tau.abs());
        prop_assert!(m.kp >= 0.0 && m.kp <= KP_WIRE_MAX);
        prop_assert!(m.kd >= 0.0 && m.kd <= KD_WIRE_MAX);
    }

    #[test]
    fn garbage_never_panics(data in prop::collection::vec(any::<u8>(), 0..1000)) {
        let _ = LowState::decode(&data);
        let _ = LowCmd::decode(&data);
    }
}
