//! `himha wire decode` and `himha replay` (raw frames and pcap), run as a user would.

use std::path::Path;
use std::process::Command;
use std::time::Duration;

use himha::config::{Config, PlantConfig};
use himha::control::pd::{JointLimits, pd_torques};
use himha::control::policy_step::PolicyRunner;
use himha::plant::StandPlant;
use himha::policy::OnnxPolicy;
use himha::policy::observation::ObsInput;
use himha::robot::joints::Sdk;
use himha::robot::wire::{LOWSTATE_LEN, LowCmd, LowState, MotorCmd};
use serde_json::Value;

mod common;
use common::{BIN, CLI_TIMEOUT, Proc, output_within, root};

fn himha(args: &[&str]) -> (i32, String, String) {
    let out = output_within(Command::new(BIN).args(args), CLI_TIMEOUT);
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into(),
        String::from_utf8_lossy(&out.stderr).into(),
    )
}

fn p(path: &Path) -> &str {
    path.to_str().unwrap()
}

#[test]
fn wire_decode_prints_a_state_frame_with_the_vector_field_names() {
    let (code, out, err) = himha(&[
        "wire",
        "decode",
        p(&root().join("tests/vectors/lowstate_example_771.bin")),
    ]);
    assert_eq!(code, 0, "{err}");
    let v: Value = serde_json::from_str(&out).unwrap();
    let meta: Value = serde_json::from_slice(
        &std::fs::read(root().join("tests/vectors/lowstate_example_771.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(v["crc_ok"], true);
    assert_eq!(v["tick"], meta["tick"]);
    assert_eq!(v["foot_force"], meta["foot_force"]);
    for (key, mkey) in [
        ("imu.quaternion_wxyz", "quaternion_wxyz"),
        ("imu.gyroscope", "gyroscope"),
    ] {
        let got: Vec<f64> = v[key]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect();
        let want: Vec<f64> = meta["imu"][mkey]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect();
        for (g, w) in got.iter().zip(&want) {
            assert!((g - w).abs() < 1e-6, "{key}: {got:?} vs {want:?}");
        }
    }
    assert!((v["motors"][11]["q"].as_f64().unwrap() - 0.25).abs() < 1e-6);
    assert!((v["motors"][0]["tau_est"].as_f64().unwrap() + 1.0).abs() < 1e-6);
}

#[test]
fn wire_decode_prints_commands_and_flags_a_bad_crc() {
    let dir = tempfile::tempdir().unwrap();
    let mut frame = std::fs::read(root().join("tests/vectors/lowcmd_example_610.bin")).unwrap();
    let (code, out, _) = himha(&[
        "wire",
        "decode",
        p(&root().join("tests/vectors/lowcmd_example_610.bin")),
    ]);
    assert_eq!(code, 0);
    let v: Value = serde_json::from_str(&out).unwrap();
    assert_eq!(
        (v["frame"].as_str(), v["crc_ok"].as_bool()),
        (Some("LowCmd"), Some(true))
    );
    assert_eq!(v["motors"][3]["kp"], 40.0);
    assert_eq!(v["motors"][3]["tau"], 0.75);
    frame[20] ^= 0xFF;
    let bad = dir.path().join("bad.bin");
    std::fs::write(&bad, &frame).unwrap();
    let (code, out, _) = himha(&["wire", "decode", p(&bad)]);
    assert_eq!(code, 0);
    assert_eq!(
        serde_json::from_str::<Value>(&out).unwrap()["crc_ok"],
        false
    );
    let old = dir.path().join("old.bin");
    std::fs::write(&old, vec![0u8; 684]).unwrap();
    let (code, _, err) = himha(&["wire", "decode", p(&old)]);
    assert_eq!(code, 1);
    assert!(err.contains("3.1"), "{err}");
}

/// 120 state frames of a plant standing up, with a tilted stand.
fn recorded_frames() -> Vec<[u8; LOWSTATE_LEN]> {
    let mut plant = StandPlant::new(&PlantConfig {
        tilt_pitch_deg: 10.0,
        ..PlantConfig::default()
    });
    let mut cmd = LowCmd::default();
    for i in 0..12 {
        cmd.motors[i] = MotorCmd {
            q_rad: [0.0, 0.8, -1.5][i % 3],
            dq_radps: 0.0,
            kp: 60.0,
            kd: 2.0,
            ..MotorCmd::SDK_DEFAULT
        };
    }
    plant.apply(&cmd);
    (0..120)
        .map(|t| {
            for _ in 0..4 {
                plant.step(0.0005);
            }
            let mut f = [0u8; LOWSTATE_LEN];
            plant.state(t * 2).encode(&mut f);
            f
        })
        .collect()
}

fn write_pcap(path: &Path, frames: &[[u8; LOWSTATE_LEN]]) {
    let mut out = Vec::new();
    out.extend(0xA1B2_C3D4u32.to_le_bytes());
    out.extend(2u16.to_le_bytes());
    out.extend(4u16.to_le_bytes());
    out.extend([0u8; 8]);
    out.extend(65535u32.to_le_bytes());
    out.extend(1u32.to_le_bytes()); // Ethernet
    let mut packet = |payload: &[u8], t: u32| {
        let mut eth = vec![0u8; 12];
        eth.extend([0x08, 0x00]);
        let total = 20 + 8 + payload.len();
        let mut ip = vec![
            0x45,
            0,
            (total >> 8) as u8,
            total as u8,
            0,
            0,
            0,
            0,
            64,
            17,
            0,
            0,
        ];
        ip.extend([192, 168, 123, 10, 192, 168, 123, 162]);
        let udp_len = 8 + payload.len();
        let udp = [
            0x1F,
            0x47,
            0x1F,
            0x90,
            (udp_len >> 8) as u8,
            udp_len as u8,
            0,
            0,
        ];
        let mut pkt = eth;
        pkt.extend(ip);
        pkt.extend(udp);
        pkt.extend(payload);
        out.extend(t.to_le_bytes());
        out.extend(0u32.to_le_bytes());
        out.extend((pkt.len() as u32).to_le_bytes());
        out.extend((pkt.len() as u32).to_le_bytes());
        out.extend(pkt);
    };
    for (k, f) in frames.iter().enumerate() {
        // The laptop's commands are in a capture too; replay must skip them.
        packet(&[0u8; 610], k as u32);
        packet(f, k as u32);
    }
    std::fs::write(path, out).unwrap();
}

fn lines(path: &Path) -> Vec<Value> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

#[test]
fn replay_runs_the_loop_pipeline_over_frames_and_pcap_alike() {
    let dir = tempfile::tempdir().unwrap();
    let frames = recorded_frames();
    let raw = dir.path().join("frames.bin");
    std::fs::write(&raw, frames.concat()).unwrap();
    let pcap = dir.path().join("capture.pcap");
    write_pcap(&pcap, &frames);
    let cfg_path = root().join("config/stub.toml");
    let out_raw = dir.path().join("raw.jsonl");
    let out_pcap = dir.path().join("pcap.jsonl");
    let common = [
        "--config",
        p(&cfg_path),
        "--command",
        "0.3,0,0.1",
        "--docking",
        "1",
    ];
    let (code, _, err) = himha(
        &[
            &["replay", "--frames", p(&raw), "--out", p(&out_raw)][..],
            &common,
        ]
        .concat(),
    );
    assert_eq!(code, 0, "{err}");
    let (code, _, err) = himha(
        &[
            &["replay", "--pcap", p(&pcap), "--out", p(&out_pcap)][..],
            &common,
        ]
        .concat(),
    );
    assert_eq!(code, 0, "{err}");
    let a = lines(&out_raw);
    assert_eq!(
        a,
        lines(&out_pcap),
        "pcap and raw frames give the same replay"
    );
    assert_eq!(a.len(), 12, "policy on frames 0, 10, ..., 110");

    // The same pipeline in-process, step by step.
    let cfg = Config::load(&cfg_path).unwrap();
    let (engine, contract) = OnnxPolicy::load(&cfg.resolve(&cfg.policy.model), &cfg).unwrap();
    let (kp, kd) = (contract.kp, contract.kd);
    let mut runner = PolicyRunner::new(engine, contract, &cfg);
    let limits = JointLimits::from_config(&cfg.joints);
    for (k, line) in a.iter().enumerate() {
        assert_eq!(line["tick"], k * 10);
        let st = LowState::decode(&frames[k * 10]).unwrap();
        let q = Sdk(std::array::from_fn(|i| st.motors[i].q_rad));
        let dq = Sdk(std::array::from_fn(|i| st.motors[i].dq_radps));
        let input = ObsInput {
            quaternion_wxyz: st.imu.quaternion_wxyz,
            gyroscope_radps: st.imu.gyroscope_radps,
            q_rad: q,
            dq_radps: dq,
        };
        let r = *runner.step(&input, [0.3, 0.0, 0.1], true).unwrap();
        let obs: Vec<f64> = line["obs"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        assert_eq!(obs.len(), 276);
        assert_eq!(obs[45], 1.0, "D in the current step");
        assert!((obs[0] - 0.6).abs() < 1e-6, "vx x 2.0");
        if k == 0 {
            assert!(
                obs[46..].iter().all(|v| *v == 0.0),
                "history starts at zero"
            );
        }
        for (g, w) in obs.iter().zip(runner.obs_history()) {
            assert!((g - *w as f64).abs() < 1e-6);
        }
        let tau = pd_torques(&r.q_target, &q, &dq, kp, kd, &limits);
        for i in 0..12 {
            assert!((line["q_target"][i].as_f64().unwrap() - r.q_target.0[i] as f64).abs() < 1e-6);
            assert!((line["tau"][i].as_f64().unwrap() - tau.0[i] as f64).abs() < 1e-5);
            assert!((line["actions"][i].as_f64().unwrap() - r.actions.0[i] as f64).abs() < 1e-6);
        }
        for j in 0..3 {
            assert!(
                (line["est_vel_mps"][j].as_f64().unwrap() - r.est_vel_mps[j] as f64).abs() < 1e-6
            );
        }
    }
}

#[test]
fn replay_refuses_a_file_that_is_not_whole_frames() {
    let dir = tempfile::tempdir().unwrap();
    let f = dir.path().join("short.bin");
    std::fs::write(&f, vec![0u8; 1000]).unwrap();
    let out = dir.path().join("o.jsonl");
    let (code, _, err) = himha(&[
        "replay",
        "--config",
        p(&root().join("config/stub.toml")),
        "--frames",
        p(&f),
        "--out",
        p(&out),
    ]);
    assert_eq!(code, 1);
    assert!(
        err.contains("not a whole number of 771-byte state frames"),
        "{err}"
    );
}

#[test]
fn a_missing_onnx_runtime_says_what_to_do() {
    let dir = tempfile::tempdir().unwrap();
    let f = dir.path().join("frames.bin");
    std::fs::write(&f, recorded_frames().concat()).unwrap();
    let out = output_within(
        Command::new(BIN)
            .args([
                "replay",
                "--config",
                p(&root().join("config/stub.toml")),
                "--frames",
                p(&f),
            ])
            .args(["--out", p(&dir.path().join("o.jsonl"))])
            .env("ORT_DYLIB_PATH", "/nonexistent/libonnxruntime.so"),
        CLI_TIMEOUT,
    );
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("ONNX Runtime is not available"), "{err}");
    assert!(
        err.contains("ORT_DYLIB_PATH") && err.contains("pip download onnxruntime==1.32.0"),
        "{err}"
    );
}

#[test]
fn himha_plant_answers_commands_as_the_robot_would() {
    // Port 0: the plant takes a free port and says which.
    let child = Proc::spawn(
        Command::new(BIN)
            .args([
                "plant",
                "--config",
                p(&root().join("config/stub.toml")),
                "--bind",
                "127.0.0.1:0",
            ])
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped()),
        "himha plant",
    );
    let line = child.line_matching(CLI_TIMEOUT, |l| l.contains(" listening on "));
    let addr = line.rsplit(' ').next().unwrap().to_owned();
    let mut link =
        himha::robot::udp::RobotLink::open("127.0.0.1:0".parse().unwrap(), addr.parse().unwrap())
            .unwrap();
    let mut frame = [0u8; himha::robot::wire::LOWCMD_LEN];
    LowCmd::default().encode(&mut frame).unwrap();
    let start = std::time::Instant::now();
    while link.stats().accepted < 20 && start.elapsed() < std::time::Duration::from_secs(10) {
        let _ = link.send_unsupervised(&frame);
        std::thread::sleep(std::time::Duration::from_millis(2));
        link.poll();
    }
    assert!(link.stats().accepted >= 20, "{:?}", link.stats());
    // The sim stand is pitched 15 degrees: the IMU says so.
    let rpy = link.latest().unwrap().imu.rpy_rad;
    assert!((rpy[1] - 15f32.to_radians()).abs() < 1e-4, "{rpy:?}");
    child.signal(libc::SIGTERM);
    let out = child.finish(Duration::from_secs(10));
    assert!(out.status.success());
    assert!(String::from_utf8_lossy(&out.stdout).contains("commands"));
}
