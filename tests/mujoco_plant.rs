//! `himha run` against the MuJoCo plant over real UDP on 127.0.0.1, driven through the CLI:
//! stand-up from lying, damping, sit-down, a fall with the random test network, the IMU on a
//! slope. The plant runs in this process, so the tests read its ground truth directly.

use std::process::{Command, Stdio};
use std::sync::MutexGuard;
use std::time::{Duration, Instant};

use himha::config::PlantConfig;
use himha::plant::{GroundTruth, MujocoPlant, PlantHandle, PlantOptions, Scene};
use serde_json::Value;

mod common;
use common::{BIN, ONE_AT_A_TIME, Running, is_damping, root, unique_instance};

/// The service under test and the MuJoCo plant it drives; the service ends first.
struct Sim {
    run: Running,
    plant: PlantHandle,
    _turn: MutexGuard<'static, ()>,
}

impl std::ops::Deref for Sim {
    type Target = Running;
    fn deref(&self) -> &Running {
        &self.run
    }
}

fn start(scene: &str) -> Sim {
    let turn = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let instance = unique_instance("mj");
    let cfg = PlantConfig::default();
    let model = root().join("assets/aliengo/aliengo.xml");
    let mj = MujocoPlant::new(&cfg, &model, scene.parse::<Scene>().unwrap()).unwrap();
    let plant = PlantHandle::spawn_plant(
        mj,
        &cfg,
        "127.0.0.1:0".parse().unwrap(),
        PlantOptions {
            truth_instance: Some(instance.clone()),
        },
    )
    .unwrap();
    let config = format!(
        "[policy]\nmodel = {:?}\n[safety]\nsilence_timeout_ms = 400\n[link]\nenabled = false\n",
        root().join("policies/himha_test.onnx")
    );
    let s = Sim {
        run: Running::spawn(&config, plant.addr(), instance, &[]),
        plant,
        _turn: turn,
    };
    s.wait(
        "the service to talk to the plant",
        Duration::from_secs(20),
        |s| s.status().is_some_and(|v| v["robot_ok"] == true),
    );
    s
}

impl Sim {
    fn truth(&self) -> GroundTruth {
        self.plant
            .status()
            .truth
            .expect("the MuJoCo plant has a ground truth")
    }

    fn wait(&self, what: &str, timeout: Duration, mut cond: impl FnMut(&Sim) -> bool) {
        self.run.wait_until(
            what,
            timeout,
            || cond(self),
            || format!("; truth {:?}", self.plant.status().truth),
        );
    }

    /// Ground-truth samples every few ms for `d`.
    fn watch(&self, d: Duration) -> Vec<GroundTruth> {
        let start = Instant::now();
        let mut out = Vec::new();
        while start.elapsed() < d {
            out.push(self.truth());
            std::thread::sleep(Duration::from_millis(5));
        }
        out
    }
}

fn max_by(v: &[GroundTruth], f: impl Fn(&GroundTruth) -> f64) -> f64 {
    v.iter().map(f).fold(f64::MIN, f64::max)
}

#[test]
fn stand_up_from_lying_damping_sinks_without_a_jump_and_sit_lays_it_down() {
    let s = start("flat");
    let lying = s.truth();
    assert!((0.04..0.08).contains(&lying.height_m), "lying {lying:?}");
    assert_eq!(s.must_status()["mode"], "Passive");

    // Stand-up (Kp 80 / Kd 3): the trunk rises to a stiff stand, level, without a trip.
    s.stand();
    let standing = s.watch(Duration::from_millis(1000));
    let h = standing.last().unwrap().height_m;
    println!("standing: base height {h:.3} m");
    // The feed-forward carries the weight: the default pose's own height (0.39 m), not a sag.
    assert!((0.37..0.41).contains(&h), "standing height {h}");
    let spread =
        max_by(&standing, |t| t.height_m) - standing.iter().map(|t| t.height_m).fold(1.0, f64::min);
    assert!(spread < 0.02, "still moving: {spread} m");
    assert!(standing.iter().all(|t| t.tilt_rad < 5f64.to_radians()));
    let v = s.must_status();
    assert_eq!(v["mode"], "StandUp");
    assert_eq!(v["trips"], 0, "{v}");

    // Damping: the legs give way; the trunk sinks and never rises.
    s.ok(&["damp"]);
    let sinking = s.watch(Duration::from_millis(2000));
    let top = max_by(&sinking, |t| t.pos_m[2]);
    let end = sinking.last().unwrap().height_m;
    println!("damping: from {h:.3} m, highest {top:.3} m, down to {end:.3} m");
    assert!(top < h + 0.01, "jumped to {top} from {h}");
    assert!(end < 0.2, "still up at {end}");
    assert!(
        max_by(&sinking, |t| -t.vel_world_mps[2]) < 1.5,
        "a drop, not a sink"
    );

    // Sit: stand again, then the sit-down ramp lays it down and damps, without a trip.
    s.ok(&["clear"]);
    s.stand();
    let before = s.must_status()["trips"].as_u64().unwrap();
    assert!(s.ok(&["sit"]).contains("sit: mode SitDown"));
    s.wait(
        "the sit-down to end in Damping",
        Duration::from_secs(6),
        |s| s.must_status()["mode"] == "Damping",
    );
    let sat = s.watch(Duration::from_millis(1000));
    let end = sat.last().unwrap();
    println!("sitting: base height {:.3} m", end.height_m);
    assert!(end.height_m < 0.15, "{end:?}");
    assert!(end.tilt_rad < 0.2);
    let v = s.must_status();
    assert_eq!(v["trips"].as_u64().unwrap(), before, "{v}");
    assert!(v["trip"].is_null(), "{v}");
}

#[test]
fn walking_the_random_network_downhill_falls_and_the_imu_trips_it() {
    // On flat ground the random network only crouches; down a 10° incline it rolls the
    // robot over within about a second.
    let s = start("slope:-10");
    s.stand();
    assert_eq!(s.must_status()["trips"], 0);
    let mut walk = s.cli_running(&["walk", "--vx", "0.5", "--for", "10"]);
    let walk_at = Instant::now();
    let mut first_over: Option<(Instant, GroundTruth)> = None;
    let mut damped_at = None;
    while walk_at.elapsed() < Duration::from_secs(10) {
        let p = s.plant.status();
        let t = p.truth.unwrap();
        let over = t.rpy_rad[0].abs() > 0.8 || t.rpy_rad[1].abs() > 0.8;
        if over && first_over.is_none() {
            first_over = Some((Instant::now(), t));
        }
        if p.last_cmd.is_some_and(|c| is_damping(&c)) {
            damped_at = Some(Instant::now());
            break;
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    let damped_at = damped_at.expect("no damping within 10 s of walking");
    s.wait("the trip to show", Duration::from_secs(2), |s| {
        s.must_status()["trip"] == "fall"
    });
    let after = s.watch(Duration::from_millis(1500));
    let tilt = max_by(&after, |t| t.tilt_rad);
    println!(
        "fall: damping {:.2} s after walk, true tilt crossed 0.8 rad {:?} before the damping frame, max tilt {:.2} rad",
        (damped_at - walk_at).as_secs_f64(),
        first_over.map(|(at, _)| damped_at.saturating_duration_since(at)),
        tilt
    );
    // A real fall: the trunk went over, beyond what the supervisor allows.
    assert!(tilt > 0.8 || first_over.is_some(), "max tilt {tilt}");
    if let Some((at, _)) = first_over {
        assert!(damped_at.saturating_duration_since(at) < Duration::from_millis(300));
    }
    let v = s.must_status();
    assert_eq!(v["mode"], "Damping");
    assert!(is_damping(&s.plant.status().last_cmd.unwrap()));
    // The walk's renewal is refused once the trip is latched: the CLI ends, exit 2.
    assert_eq!(walk.wait().unwrap().code(), Some(2));
}

#[test]
fn on_a_15_degree_slope_the_imu_reads_the_slope_and_the_trunk() {
    let s = start("slope:15");
    let slope = -15f64.to_radians();
    // Lying on it, motors off: the trunk rests on the incline.
    let v = s.must_status();
    let pitch = v["rpy_rad"][1].as_f64().unwrap();
    println!("lying on slope:15: IMU pitch {:.2}°", pitch.to_degrees());
    assert!(
        (pitch - slope).abs() < 1f64.to_radians(),
        "IMU pitch {pitch}"
    );
    // Standing: the stand's feed-forward carries the weight the rear legs take (about twice
    // the front legs'), so the default pose holds and the trunk stands parallel to the
    // incline. (Without it, at Kp 80, the rear legs sag and the trunk pitches ~17° more.)
    s.stand();
    std::thread::sleep(Duration::from_millis(1000));
    let v = s.must_status();
    let t = s.truth();
    let pitch = v["rpy_rad"][1].as_f64().unwrap();
    println!(
        "standing on slope:15: IMU pitch {:.2}°, true pitch {:.2}°, base height {:.3} m",
        pitch.to_degrees(),
        t.rpy_rad[1].to_degrees(),
        t.height_m
    );
    assert!((pitch - t.rpy_rad[1]).abs() < 0.5f64.to_radians());
    assert!(
        (pitch - slope).abs() < 1f64.to_radians(),
        "standing, the IMU pitch reads the slope: {:.2}°",
        pitch.to_degrees()
    );
    assert!(t.height_m > 0.3, "standing, not lying: {t:?}");
    assert_eq!(v["mode"], "StandUp");
    assert_eq!(v["trips"], 0, "{v}");
}

#[test]
fn a_recorded_mujoco_sim_plots_the_estimate_against_the_truth_and_summarises_the_run() {
    let _turn = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let dir = tempfile::tempdir().unwrap();
    let instance = format!("mjsim-{}", std::process::id());
    let summary = dir.path().join("summary.json");
    let rec_dir = dir.path().join("rec");
    let recorder = Command::new(BIN)
        .args(["record", "--instance", &instance, "--out"])
        .arg(&rec_dir)
        .args(["--wait", "30", "--idle-exit", "2"])
        .env("HIMHA_LOG", "warn")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let sim = Command::new(BIN)
        .args(["sim", "--plant", "mujoco", "--scene", "flat", "--no-link"])
        .args([
            "--instance",
            &instance,
            "--duration",
            "14",
            "--summary-json",
        ])
        .arg(&summary)
        .env("HIMHA_LOG", "warn")
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&sim.stdout);
    assert!(
        sim.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&sim.stderr)
    );
    assert!(text.contains("MuJoCo plant (scene flat)"), "{text}");
    assert!(text.contains("velocity estimate vs truth"), "{text}");
    let rec = recorder.wait_with_output().unwrap();
    assert!(
        rec.status.success(),
        "{}",
        String::from_utf8_lossy(&rec.stderr)
    );

    // The summary: loop and link figures, modes with their times, trips, the ground truth.
    let v: Value = serde_json::from_slice(&std::fs::read(&summary).unwrap()).unwrap();
    assert_eq!(v["plant"]["physics"], "mujoco");
    assert!(v["loop"]["ticks"].as_u64().unwrap() > 5000, "{}", v["loop"]);
    assert!(v["robot_link"]["accepted"].as_u64().unwrap() > 5000);
    let modes: Vec<&str> = v["modes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| m["mode"].as_str().unwrap())
        .collect();
    for m in [
        "Passive",
        "StandUp",
        "Locomotion",
        "Docking",
        "SitDown",
        "Damping",
    ] {
        assert!(modes.contains(&m), "{m} missing from {modes:?}");
    }
    assert!(
        v["modes"][1]["for_s"].as_f64().unwrap() > 1.0,
        "{}",
        v["modes"]
    );
    let gt = &v["ground_truth"];
    assert_eq!(gt["scene"], "flat");
    let h = &gt["base_height_m"];
    assert!(
        h["max"].as_f64().unwrap() > 0.3 && h["min"].as_f64().unwrap() < 0.08,
        "{h}"
    );
    assert!(gt["distance_travelled_m"].as_f64().unwrap() >= 0.0);
    assert!(gt["falls"].is_u64());
    let e = &v["velocity_estimate_error"];
    assert!(e["pairs"].as_u64().unwrap() > 50, "{e}");
    let rms = e["rms_xy_mps"].as_f64().unwrap();
    assert!(rms.is_finite() && rms > 0.0 && rms < 2.0, "{e}");
    println!("summary: velocity estimate RMS {e}");

    // The recording holds the truth; the plot draws it and prints the error.
    let files = himha::record::recordings_in(&rec_dir).unwrap();
    assert_eq!(files.len(), 1, "{files:?}");
    let mut truths = 0;
    himha::record::read_messages(&files[0], |m| {
        if m.channel.topic == himha::record::recorder::TOPIC_TRUTH {
            truths += 1;
        }
    })
    .unwrap();
    assert!(truths > 1000, "{truths} truth messages");
    let out = dir.path().join("fig");
    let plot = Command::new(BIN)
        .arg("plot")
        .arg(&files[0])
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&plot.stdout);
    assert!(
        plot.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&plot.stderr)
    );
    assert!(text.contains("velocity estimate vs truth"), "{text}");
    assert!(out.join("velocity.png").exists() && out.join("levelling.png").exists());
    println!("{text}");
}

#[test]
fn a_bad_scene_is_refused_by_name() {
    for args in [
        &[
            "sim",
            "--plant",
            "mujoco",
            "--scene",
            "hills",
            "--duration",
            "1",
        ][..],
        &[
            "plant",
            "--config",
            "config/stub.toml",
            "--physics",
            "mujoco",
            "--scene",
            "slope:75",
        ],
    ] {
        let out = Command::new(BIN)
            .args(args)
            .current_dir(root())
            .output()
            .unwrap();
        let e = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{args:?}: {e}");
        assert!(
            e.contains("unknown scene") && e.contains("expected flat"),
            "{e}"
        );
    }
}
