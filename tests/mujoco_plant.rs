//! `himha run` against the MuJoCo plant over real UDP on 127.0.0.1, driven through the CLI:
//! stand-up from lying, damping, sit-down, a fall with the random test network, the IMU on a
//! slope. The plant runs in this process, so the tests read its ground truth directly.

use std::process::Command;
use std::sync::MutexGuard;
use std::time::{Duration, Instant};

use himha::config::PlantConfig;
use himha::plant::{GroundTruth, MujocoPlant, PlantHandle, PlantOptions, Scene};
use serde_json::Value;

mod common;
use common::{
    BIN, ONE_AT_A_TIME, Proc, Running, bound, doing, is_damping, output_within, root,
    unique_instance,
};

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
    let walk = s.cli_running(&["walk", "--vx", "0.5", "--for", "10"]);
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
    assert_eq!(walk.finish(Duration::from_secs(10)).status.code(), Some(2));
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

/// The demo's walk: 0.3 m/s from 0.3 s after the stand-up until 7 s later (`cli::sim`'s
/// `demo_script` at `--duration 14`).
const DEMO_WALK_MPS: f64 = 0.3;
const DEMO_WALK_S: f64 = 7.0;

/// What one `himha sim` demo run with the shipped policy gave.
struct DemoRun {
    exit: Option<i32>,
    text: String,
    summary: Value,
    /// Mean |g_x|, |g_y| of the IMU's projected gravity: in Locomotion from 1 s after the walk
    /// began, and in Docking from 1 s after D = 1.
    walking_g: [f64; 2],
    docking_g: [f64; 2],
    _dir: tempfile::TempDir,
}

/// Mean |g_x|, |g_y| of the states `keep` selects.
#[derive(Default)]
struct MeanTilt {
    sum: [f64; 2],
    n: u64,
}

impl MeanTilt {
    fn add(&mut self, q: [f32; 4]) {
        let g = himha::policy::observation::projected_gravity(q);
        self.sum[0] += f64::from(g[0].abs());
        self.sum[1] += f64::from(g[1].abs());
        self.n += 1;
    }
    fn mean(&self) -> [f64; 2] {
        let n = self.n.max(1) as f64;
        [self.sum[0] / n, self.sum[1] / n]
    }
}

/// `himha sim` (the README's main job: the MuJoCo plant, the shipped policy, the demo) on
/// `scene`, on free ports, with its summary and, read from the service's own state over
/// iceoryx2, the trunk's tilt while walking and while docking. `extra` is added to the command
/// line. With `rec_dir` a `himha record` records the run there.
fn demo_run(scene: &str, extra: &[&str], rec_dir: Option<&std::path::Path>) -> DemoRun {
    use himha::control::Mode;
    use himha::ipc::service as ipcsvc;
    let dir = tempfile::tempdir().unwrap();
    let instance = unique_instance("demo");
    let summary = dir.path().join("summary.json");
    let recorder = rec_dir.map(|rec_dir| {
        Proc::piped(
            Command::new(BIN)
                .args(["record", "--instance", &instance, "--out"])
                .arg(rec_dir)
                .args(["--wait", "60", "--idle-exit", "2"])
                .env("HIMHA_LOG", "warn"),
            "himha record",
        )
    });
    let sim = Proc::piped(
        Command::new(BIN)
            .args(["sim", "--plant", "mujoco", "--scene", scene, "--no-link"])
            .args(["--robot", "127.0.0.1:0", "--bind", "127.0.0.1:0"])
            .args(["--instance", &instance, "--duration", "14"])
            .arg("--summary-json")
            .arg(&summary)
            .args(extra)
            .env("HIMHA_LOG", "warn")
            .current_dir(root()),
        format!("himha sim --scene {scene}"),
    );
    // The service's state, as any local program reads it, until the sim exits.
    doing(&common::test_name(), "the demo run");
    let node = ipcsvc::node(&instance, "demo_watch").unwrap();
    let mut sub = None;
    let (mut walking, mut docking) = (MeanTilt::default(), MeanTilt::default());
    let (mut walk_since, mut dock_since) = (None::<u64>, None::<u64>);
    let mut sim = Some(sim);
    let deadline = Instant::now() + Duration::from_secs(120);
    let exit = loop {
        if sub.is_none() {
            sub = ipcsvc::state_subscriber(&node, &instance, 512).ok();
        }
        while let Some(st) = sub.as_ref().and_then(|s| s.receive().ok().flatten()) {
            let st = *st.payload();
            let t = st.time_ns;
            match Mode::from_u8(st.mode) {
                Some(Mode::Locomotion) => {
                    dock_since = None;
                    if t - *walk_since.get_or_insert(t) > 1_000_000_000 {
                        walking.add(st.quaternion_wxyz);
                    }
                }
                Some(Mode::Docking) => {
                    if t - *dock_since.get_or_insert(t) > 1_000_000_000 {
                        docking.add(st.quaternion_wxyz);
                    }
                }
                _ => (walk_since, dock_since) = (None, None),
            }
        }
        if let Some(status) = sim.as_mut().unwrap().try_wait() {
            break status.code();
        }
        assert!(
            Instant::now() < deadline,
            "himha sim ran past 120 s: {:?}",
            sim.take().unwrap().kill_and_collect()
        );
        std::thread::sleep(Duration::from_millis(5));
    };
    let out = sim.take().unwrap().finish(Duration::from_secs(5));
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    if let Some(rec) = recorder {
        let rec = rec.finish(Duration::from_secs(30));
        assert!(
            rec.status.success(),
            "{}",
            String::from_utf8_lossy(&rec.stderr)
        );
    }
    let summary = std::fs::read(&summary)
        .map(|b| serde_json::from_slice(&b).unwrap())
        .unwrap_or(Value::Null);
    println!(
        "demo on {scene}: exit {exit:?}; walking |g| {:?} over {} states, docking |g| {:?} over {}",
        walking.mean(),
        walking.n,
        docking.mean(),
        docking.n
    );
    DemoRun {
        exit,
        text,
        summary,
        walking_g: walking.mean(),
        docking_g: docking.mean(),
        _dir: dir,
    }
}

/// The README's main job with the shipped policy: it walks what the demo asks, without a
/// fall or a trip, its velocity estimate follows the truth, and `himha sim` says so with exit
/// 0. The random test network in its place (which crouches and does not walk), or a deployment
/// that feeds the network a wrong history order or scales its actions wrongly, fails here.
#[test]
fn the_shipped_policy_walks_the_demo_and_its_estimate_follows_the_truth() {
    let _turn = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let _bound = bound(Duration::from_secs(200));
    let rec_dir = tempfile::tempdir().unwrap();
    let r = demo_run("flat", &[], Some(rec_dir.path()));
    let v = &r.summary;
    assert_eq!(r.exit, Some(0), "{}", r.text);
    assert!(r.text.contains("MuJoCo plant (scene flat)"), "{}", r.text);

    // Every mode of the demo, no trip.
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
    assert_eq!(v["trips"], serde_json::json!([]), "{}", r.text);
    assert!(v["loop"]["ticks"].as_u64().unwrap() > 5000, "{}", v["loop"]);
    assert!(v["robot_link"]["accepted"].as_u64().unwrap() > 5000);

    // It walked: the true displacement is near what the demo asks (0.3 m/s for 7 s), with no
    // fall; it stood up to its height and lay down again.
    let gt = &v["ground_truth"];
    assert_eq!(gt["scene"], "flat");
    assert_eq!(gt["falls"], 0, "{gt}");
    let asked = DEMO_WALK_MPS * DEMO_WALK_S;
    let moved = gt["displacement_m"].as_f64().unwrap();
    println!("displacement {moved:.2} m of the {asked:.2} m asked");
    assert!(
        (0.6 * asked..1.3 * asked).contains(&moved),
        "walked {moved:.2} m where the demo asks {asked:.2} m: {gt}"
    );
    let h = &gt["base_height_m"];
    assert!(
        h["max"].as_f64().unwrap() > 0.3 && h["min"].as_f64().unwrap() < 0.08,
        "{h}"
    );

    // The velocity estimate the UAV receives: within 0.06 m/s RMS (the shipped policy's is
    // about 0.025; the random network's, which does not walk, 0.11).
    let e = &v["velocity_estimate_error"];
    assert!(e["pairs"].as_u64().unwrap() > 200, "{e}");
    let rms = e["rms_xy_mps"].as_f64().unwrap();
    println!("velocity estimate RMS {rms:.3} m/s");
    assert!(rms < 0.06, "estimate RMS {rms:.3} m/s: {e}");
    // Walking on flat ground the trunk stays level either way.
    assert!(
        r.walking_g[0] < 0.1 && r.docking_g[0] < 0.1,
        "{:?}",
        r.walking_g
    );

    // The recording holds the truth; the plot draws it and prints the error.
    let files = himha::record::recordings_in(rec_dir.path()).unwrap();
    assert_eq!(files.len(), 1, "{files:?}");
    let mut truths = 0;
    himha::record::read_messages(&files[0], |m| {
        if m.channel.topic == himha::record::recorder::TOPIC_TRUTH {
            truths += 1;
        }
    })
    .unwrap();
    assert!(truths > 1000, "{truths} truth messages");
    let out = rec_dir.path().join("fig");
    let plot = output_within(
        Command::new(BIN)
            .arg("plot")
            .arg(&files[0])
            .arg("--out")
            .arg(&out),
        Duration::from_secs(60),
    );
    let text = String::from_utf8_lossy(&plot.stdout);
    assert!(
        plot.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&plot.stderr)
    );
    assert!(text.contains("velocity estimate vs truth"), "{text}");
    assert!(out.join("velocity.png").exists() && out.join("levelling.png").exists());
}

/// D reaches the network in its slot: on a 5° incline the shipped policy's trunk follows the
/// slope while walking with D = 0 and levels from 1 s after the docking request (mean |g_x|,
/// |g_y| < 0.05), in the same demo run. A deployment that puts D anywhere else levels nothing.
#[test]
fn the_shipped_policy_levels_its_trunk_when_docking_on_a_5_degree_incline() {
    let _turn = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let _bound = bound(Duration::from_secs(200));
    let r = demo_run("slope:5", &[], None);
    assert_eq!(r.exit, Some(0), "{}", r.text);
    assert_eq!(r.summary["ground_truth"]["falls"], 0, "{}", r.text);
    let [wx, _] = r.walking_g;
    let [dx, dy] = r.docking_g;
    assert!(
        dx < 0.05 && dy < 0.05,
        "docking: mean |g_x| {dx:.3}, |g_y| {dy:.3} (walking with D = 0: {wx:.3})"
    );
    // With D = 0 it follows the 5° incline (sin 5° = 0.087) by more than half.
    assert!(wx > 0.045, "walking with D = 0: mean |g_x| {wx:.3}");
    assert!(
        wx - dx > 0.02,
        "D changed the tilt only from {wx:.3} to {dx:.3}"
    );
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
