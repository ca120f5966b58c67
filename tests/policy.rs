//! The policy runtime against the golden vectors of an independent numpy forward pass, the
//! observation builder against an independent numpy reference, and the models it must refuse.

use std::path::{Path, PathBuf};

use himha::config::{Config, HistoryStart};
use himha::control::policy_step::PolicyRunner;
use himha::policy::observation::{ObsInput, ObservationBuilder};
use himha::policy::{InferError, OnnxPolicy, PolicyEngine, PolicyLoadError, SessionSettings};
use himha::robot::joints::{JointMap, Policy, Sdk};
use serde_json::Value;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn fixture(name: &str) -> PathBuf {
    root().join("tests/fixtures").join(name)
}

fn json(path: &Path) -> Value {
    serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap()
}

fn floats(v: &Value) -> Vec<f32> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap() as f32)
        .collect()
}

fn cfg() -> Config {
    Config {
        base_dir: root().join("config"),
        ..Config::default()
    }
}

fn check_golden(model: &Path, golden: &Path) {
    check_golden_with(model, golden, &SessionSettings::default());
}

fn check_golden_with(model: &Path, golden: &Path, settings: &SessionSettings) {
    let (mut policy, contract) = OnnxPolicy::load_with(model, &cfg(), settings).unwrap();
    let g = json(golden);
    let cases = g["cases"].as_array().unwrap();
    assert!(cases.len() >= 8);
    for case in cases {
        let obs = floats(&case["obs_history"]);
        assert_eq!(obs.len(), contract.obs_dim * contract.history_len);
        let (mut a, mut v) = ([0f32; 12], [0f32; 3]);
        policy.infer(&obs, &mut a, &mut v).unwrap();
        for (got, want) in a.iter().chain(&v).zip(
            floats(&case["actions"])
                .iter()
                .chain(&floats(&case["est_vel"])),
        ) {
            assert!(
                (got - want).abs() <= 1e-5,
                "{} with {settings:?}: got {got}, want {want}",
                case["name"]
            );
        }
    }
}

#[test]
fn himha_test_policy_matches_numpy_golden_vectors() {
    check_golden(
        &root().join("policies/himha_test.onnx"),
        &fixture("himha_test_golden.json"),
    );
}

#[test]
fn every_session_setting_computes_the_golden_vectors() {
    let base = SessionSettings::default();
    for settings in [
        SessionSettings {
            io_binding: !base.io_binding,
            ..base
        },
        SessionSettings {
            optimization_level: 0,
            memory_pattern: false,
            cpu_arena: false,
            ..base
        },
    ] {
        check_golden_with(
            &root().join("policies/himha_test.onnx"),
            &fixture("himha_test_golden.json"),
            &settings,
        );
    }
}

#[test]
fn himloco_policy_without_docking_signal_matches_its_golden_vectors() {
    let (_, contract) = OnnxPolicy::load(&fixture("himloco_test.onnx"), &cfg()).unwrap();
    assert_eq!((contract.obs_dim, contract.with_docking), (45, false));
    check_golden(
        &fixture("himloco_test.onnx"),
        &fixture("himloco_test_golden.json"),
    );
}

#[test]
fn observation_history_matches_the_numpy_reference() {
    let f = json(&fixture("obs_sequence.json"));
    let default_policy = Policy::<f32>(
        floats(&f["default_joint_pos_rad_policy"])
            .try_into()
            .unwrap(),
    );
    let map_v: Vec<usize> = f["sdk_to_policy"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap() as usize)
        .collect();
    let map = JointMap::new(map_v.try_into().unwrap()).unwrap();
    assert_eq!(map, JointMap::default());
    let c = cfg();
    let sequences = f["sequences"].as_array().unwrap();
    assert_eq!(sequences.len(), 4, "46/45 x zeros/first");
    for seq in sequences {
        let n = seq["obs_dim"].as_u64().unwrap() as usize;
        let h = seq["history_len"].as_u64().unwrap() as usize;
        let start = match seq["history_start"].as_str().unwrap() {
            "zeros" => HistoryStart::Zeros,
            "first" => HistoryStart::First,
            s => panic!("{s}"),
        };
        let mut b = ObservationBuilder::new(
            n,
            h,
            c.policy.obs_scales.clone(),
            c.policy.clip_obs,
            map,
            default_policy,
            start,
        );
        for (k, step) in seq["steps"].as_array().unwrap().iter().enumerate() {
            let input = ObsInput {
                quaternion_wxyz: floats(&step["quat_wxyz"]).try_into().unwrap(),
                gyroscope_radps: floats(&step["gyro"]).try_into().unwrap(),
                q_rad: Sdk(floats(&step["q_sdk"]).try_into().unwrap()),
                dq_radps: Sdk(floats(&step["dq_sdk"]).try_into().unwrap()),
            };
            let cmd: [f32; 3] = floats(&step["command"]).try_into().unwrap();
            let got = b
                .push(&input, cmd, step["docking"].as_u64().unwrap() == 1)
                .to_vec();
            let want = floats(&step["expected_history"]);
            assert_eq!(got.len(), want.len());
            for (i, (g, w)) in got.iter().zip(&want).enumerate() {
                assert!(
                    (g - w).abs() <= 1e-5,
                    "N={n} {start:?} step {k} index {i} (term {} of step {}): got {g}, want {w}",
                    i % n,
                    i / n
                );
            }
            // The action the policy "produced" at this step is the next step's last action.
            let a: Vec<f32> = floats(&step["action_out_policy"])
                .iter()
                .map(|x| x.clamp(-100.0, 100.0))
                .collect();
            b.set_last_action(&Policy(a.try_into().unwrap()));
        }
    }
}

fn load_err(model: &Path, cfg: &Config) -> String {
    match OnnxPolicy::load(model, cfg) {
        Ok(_) => panic!("{} was accepted", model.display()),
        Err(e) => e.to_string(),
    }
}

#[test]
fn a_model_with_the_wrong_input_size_is_refused() {
    let e = load_err(&fixture("bad_input_size.onnx"), &cfg());
    assert!(e.contains("275"), "{e}");
    assert!(e.contains("bad_input_size.onnx"), "{e}");
}

#[test]
fn a_model_without_the_velocity_output_is_refused() {
    let e = load_err(&fixture("missing_est_vel.onnx"), &cfg());
    assert!(e.contains("est_vel"), "{e}");
}

#[test]
fn a_model_whose_joint_order_contradicts_the_config_is_refused() {
    let e = load_err(&fixture("wrong_joint_order.onnx"), &cfg());
    assert!(e.contains("joint order"), "{e}");
    assert!(e.contains("FR_hip") && e.contains("FL_hip"), "{e}");
    assert!(
        e.contains("joints.sdk_index_of_policy"),
        "names the config key: {e}"
    );
}

#[test]
fn a_gain_that_contradicts_the_model_is_refused_naming_both_values() {
    let mut c = cfg();
    c.policy.kp = 30.0;
    let e = load_err(&root().join("policies/himha_test.onnx"), &c);
    assert!(e.contains("kp: model 40, policy.kp = 30"), "{e}");
}

#[test]
fn a_model_without_metadata_runs_on_the_config() {
    let (_, contract) = OnnxPolicy::load(&fixture("no_metadata.onnx"), &cfg()).unwrap();
    assert!(!contract.from_metadata);
    assert_eq!((contract.obs_dim, contract.history_len), (46, 6));
    // With a history length that does not divide the input, it is refused.
    let mut c = cfg();
    c.policy.history_len = 5;
    let e = load_err(&fixture("no_metadata.onnx"), &c);
    assert!(e.contains("history length 5"), "{e}");
}

#[test]
fn a_missing_model_file_is_a_clear_error() {
    match OnnxPolicy::load(&fixture("does_not_exist.onnx"), &cfg()) {
        Err(PolicyLoadError::Model { message, .. }) => assert!(message.contains("no such file")),
        Err(e) => panic!("{e}"),
        Ok(_) => panic!("accepted"),
    }
}

#[test]
fn a_network_that_outputs_nan_is_caught_before_its_targets_change() {
    let c = cfg();
    let (engine, contract) = OnnxPolicy::load(&fixture("nan_when_docking.onnx"), &c).unwrap();
    let mut runner = PolicyRunner::new(engine, contract, &c);
    let input = ObsInput {
        quaternion_wxyz: [1.0, 0.0, 0.0, 0.0],
        gyroscope_radps: [0.0; 3],
        q_rad: Sdk(c.joints.default_pose_rad.sdk_array()),
        dq_radps: Sdk([0.0; 12]),
    };
    let ok = *runner.step(&input, [0.0; 3], false).unwrap();
    assert!(ok.q_target.0.iter().all(|q| q.is_finite()));
    assert_eq!(
        runner.step(&input, [0.0; 3], true).unwrap_err(),
        InferError::NonFinite
    );
    assert_eq!(
        runner.last().q_target,
        ok.q_target,
        "targets keep the last good step"
    );
}

#[test]
fn the_pipeline_divides_the_velocity_estimate_into_metres_per_second() {
    let c = cfg();
    let (mut engine, contract) =
        OnnxPolicy::load(&root().join("policies/himha_test.onnx"), &c).unwrap();
    let input = ObsInput {
        quaternion_wxyz: [0.99, 0.0, 0.14, 0.0],
        gyroscope_radps: [0.1, -0.2, 0.05],
        q_rad: Sdk(c.joints.default_pose_rad.sdk_array()),
        dq_radps: Sdk([0.3; 12]),
    };
    let mut b = ObservationBuilder::new(
        46,
        6,
        c.policy.obs_scales.clone(),
        100.0,
        JointMap::default(),
        contract.default_pose,
        HistoryStart::Zeros,
    );
    let (mut a, mut v) = ([0f32; 12], [0f32; 3]);
    engine
        .infer(b.push(&input, [0.3, 0.0, 0.0], true), &mut a, &mut v)
        .unwrap();
    let (engine, contract) =
        OnnxPolicy::load(&root().join("policies/himha_test.onnx"), &c).unwrap();
    let mut runner = PolicyRunner::new(engine, contract, &c);
    let out = *runner.step(&input, [0.3, 0.0, 0.0], true).unwrap();
    for (mps, raw) in out.est_vel_mps.iter().zip(v) {
        assert!((mps - raw / 2.0).abs() < 1e-6);
    }
    // q_target = default + 0.5 * action, through the permutation (FL thigh = SDK 4 = policy 1).
    assert!(
        (out.q_target.0[4] - (0.8 + 0.5 * a[1].clamp(-100.0, 100.0)).clamp(-0.524, 3.927)).abs()
            < 1e-6
    );
}
