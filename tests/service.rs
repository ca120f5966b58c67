//! `himha run` against the stub plant over UDP on 127.0.0.1, driven through the CLI the way a
//! person would: nothing moves before `stand`, stand-up reaches the default pose, docking shows
//! in status and in D, and every supervisor trip ends in damping frames within its time.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::MutexGuard;
use std::time::{Duration, Instant};

use himha::config::{FaultConfig, PlantConfig};
use himha::plant::{PlantHandle, PlantStatus};
use himha::robot::wire::{Remote, buttons};
use serde_json::Value;

mod common;
use common::{
    BIN, CLI_TIMEOUT, ONE_AT_A_TIME, Proc, Running, bound, is_damping, output_within, root,
    unique_instance,
};

const DEFAULT_POSE: [f64; 3] = [0.0, 0.8, -1.5];

/// The service under test and the stub plant it drives; the service ends first.
struct Service {
    run: Running,
    plant: PlantHandle,
    _turn: MutexGuard<'static, ()>,
}

impl std::ops::Deref for Service {
    type Target = Running;
    fn deref(&self) -> &Running {
        &self.run
    }
}

impl std::ops::DerefMut for Service {
    fn deref_mut(&mut self) -> &mut Running {
        &mut self.run
    }
}

/// Options of one test's service.
struct Setup {
    model: PathBuf,
    silence_timeout_ms: f32,
    extra_args: Vec<&'static str>,
    /// Lines added to the `[policy]` section.
    extra_policy: &'static str,
    /// Lines added to the `[safety]` section.
    extra_safety: &'static str,
    /// Lines added to the `[modes]` section.
    extra_modes: &'static str,
    /// Further sections.
    extra_toml: &'static str,
}

impl Default for Setup {
    fn default() -> Self {
        Setup {
            model: root().join("policies/himha_test.onnx"),
            // Generous outside the silence test: a shared VM can stall a process for tens of ms.
            silence_timeout_ms: 400.0,
            extra_args: Vec::new(),
            extra_policy: "",
            extra_safety: "",
            extra_modes: "",
            extra_toml: "",
        }
    }
}

fn start(setup: Setup) -> Service {
    let turn = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let plant =
        PlantHandle::spawn(&PlantConfig::default(), "127.0.0.1:0".parse().unwrap()).unwrap();
    let config = format!(
        // The stub hangs on a test stand: no weight for the stand's feed-forward to carry.
        "[policy]\nmodel = {:?}\n{}\n[safety]\nsilence_timeout_ms = {}\n{}\n\
         [link]\nenabled = false\n[modes]\nstand_feedforward = false\n{}{}",
        setup.model,
        setup.extra_policy,
        setup.silence_timeout_ms,
        setup.extra_safety,
        setup.extra_modes,
        setup.extra_toml
    );
    let run = Running::spawn(
        &config,
        plant.addr(),
        unique_instance("svc"),
        &setup.extra_args,
    );
    let s = Service {
        run,
        plant,
        _turn: turn,
    };
    s.wait(
        "the service to talk to the robot",
        Duration::from_secs(20),
        |s| s.status().is_some_and(|v| v["robot_ok"] == true),
    );
    s
}

impl Service {
    fn wait(&self, what: &str, timeout: Duration, mut cond: impl FnMut(&Service) -> bool) {
        self.run
            .wait_until(what, timeout, || cond(self), String::new);
    }

    fn walk(&self) {
        self.stand();
        self.walk_in_background(&["--vx", "0.2", "--for", "60"]);
    }

    /// Time until the plant's last command is a damping frame.
    fn time_to_damping(&self, timeout: Duration) -> Duration {
        let start = Instant::now();
        loop {
            if self.plant.status().last_cmd.is_some_and(|c| is_damping(&c)) {
                return start.elapsed();
            }
            assert!(
                start.elapsed() < timeout,
                "no damping frames within {timeout:?}; status {:?}",
                self.status()
            );
            std::thread::sleep(Duration::from_micros(500));
        }
    }
}

fn at_default_pose(p: &PlantStatus) -> bool {
    (0..12).all(|i| (p.q_rad[i] - DEFAULT_POSE[i % 3]).abs() < 0.05)
}

#[test]
fn nothing_moves_before_stand_then_stand_up_reaches_the_default_pose() {
    let s = start(Setup::default());
    std::thread::sleep(Duration::from_millis(800));
    let p = s.plant.status();
    assert!(
        p.commands > 200,
        "the service sends every tick: {}",
        p.commands
    );
    assert_eq!(
        p.driving_commands, 0,
        "a frame with torque or stiffness before stand"
    );
    // The motors apply nothing: the legs only hang under gravity.
    assert!(
        p.tau_nm.iter().all(|t| *t == 0.0),
        "motor torques {:?}",
        p.tau_nm
    );
    let st = s.must_status();
    assert_eq!(st["mode"], "Passive");
    s.stand();
    let p = s.plant.status();
    assert!(at_default_pose(&p), "plant joints {:?}", p.q_rad);
    assert_eq!(s.must_status()["mode"], "StandUp");
}

#[test]
fn docking_on_and_off_shows_in_status_and_in_the_policy_input() {
    let s = start(Setup::default());
    let refused = s.cli(&["dock", "on"]);
    assert_eq!(refused.status.code(), Some(2));
    let text = String::from_utf8_lossy(&refused.stdout);
    assert!(
        text.contains("dock on refused: not allowed in mode Passive"),
        "{text}"
    );

    s.walk();
    assert!(
        s.ok(&["dock", "on", "--lease", "30"])
            .contains("dock on: mode Docking")
    );
    s.wait("D = 1 in the policy input", Duration::from_secs(3), |s| {
        let v = s.must_status();
        v["mode"] == "Docking" && v["docking"] == 1 && v["obs_docking_signal"] == 1.0
    });
    // Docking caps the walking speed (0.2 commanded, docking limit 0.3 here: kept).
    let v = s.must_status();
    assert!(
        (v["command"][0].as_f64().unwrap() - 0.2).abs() < 1e-6,
        "{v}"
    );
    assert_eq!(v["lease_valid"], true);

    assert!(s.ok(&["dock", "off"]).contains("dock off: mode Locomotion"));
    s.wait("D = 0 again", Duration::from_secs(3), |s| {
        let v = s.must_status();
        v["mode"] == "Locomotion" && v["docking"] == 0 && v["obs_docking_signal"] == 0.0
    });
    s.wait("the policy to keep stepping", Duration::from_secs(3), |s| {
        s.must_status()["policy_steps"].as_u64().unwrap() > 10
    });
}

#[test]
fn with_the_docking_signal_off_the_robot_docks_but_the_policy_sees_d_0() {
    let s = start(Setup {
        extra_policy: "docking_signal = false",
        ..Setup::default()
    });
    s.walk();
    s.ok(&["dock", "on", "--lease", "30"]);
    s.wait("Docking with D = 0", Duration::from_secs(3), |s| {
        let v = s.must_status();
        v["mode"] == "Docking" && v["docking"] == 1 && v["lease_valid"] == true
    });
    s.wait("policy steps while docking", Duration::from_secs(3), |s| {
        s.must_status()["policy_steps"].as_u64().unwrap() > 10
    });
    // Several reads: D stays 0 in the network's input every step, not only at the switch.
    for _ in 0..5 {
        let v = s.must_status();
        assert_eq!(v["mode"], "Docking", "{v}");
        assert_eq!(v["obs_docking_signal"], 0.0, "{v}");
        std::thread::sleep(Duration::from_millis(100));
    }
}

#[test]
fn an_expired_docking_lease_holds_the_posture_at_zero_velocity() {
    let s = start(Setup::default());
    s.walk();
    s.ok(&["dock", "on", "--lease", "0.3"]);
    s.wait("the lease to expire", Duration::from_secs(3), |s| {
        s.must_status()["lease_expired"] == true
    });
    let v = s.must_status();
    assert_eq!(v["mode"], "Docking", "expiry keeps the level posture");
    assert_eq!(v["command"], serde_json::json!([0.0, 0.0, 0.0]));
    // A refresh makes it valid again; "off" returns to walking.
    s.ok(&["dock", "on", "--lease", "5"]);
    assert_eq!(s.must_status()["lease_valid"], true);
    s.ok(&["dock", "off"]);
}

#[test]
fn velocity_commands_are_limited_and_time_out_to_zero() {
    let s = start(Setup::default());
    s.stand();
    s.walk_in_background(&["--vx", "5", "--vy", "-0.2", "--wz", "0.4", "--for", "0.6"]);
    let v = s.must_status();
    assert_eq!(v["command"][0], 1.0, "clamped to command.max_vx_mps: {v}");
    assert!((v["command"][1].as_f64().unwrap() + 0.2).abs() < 1e-6);
    s.wait("the command to lapse", Duration::from_secs(3), |s| {
        s.must_status()["command"] == serde_json::json!([0.0, 0.0, 0.0])
    });
    assert_eq!(s.must_status()["mode"], "Locomotion");
}

fn trip_test(
    setup: Setup,
    inject: impl FnOnce(&Service),
    cause: &str,
    within: std::ops::RangeInclusive<Duration>,
) -> Service {
    let s = start(setup);
    s.walk();
    std::thread::sleep(Duration::from_millis(300));
    // Walking before the fault: if not, what stopped it (a load-induced trip, say) is the news.
    if is_damping(&s.plant.status().last_cmd.unwrap()) {
        panic!(
            "{cause}: damping before the fault was injected; status {}",
            s.status().map_or("none".into(), |v| v.to_string())
        );
    }
    let t0 = Instant::now();
    inject(&s);
    let t = t0.elapsed() + s.time_to_damping(Duration::from_secs(3));
    assert!(
        within.contains(&t),
        "{cause}: damping after {t:?}, allowed {within:?}"
    );
    s.wait("the trip to show", Duration::from_secs(2), |s| {
        let v = s.must_status();
        v["trip"] == cause && v["mode"] == "Damping"
    });
    // Latched: the robot does not stand while the trip stands.
    let out = s.cli(&["stand"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stdout).contains("latched"));
    s
}

#[test]
fn robot_silence_trips_to_damping_not_before_the_timeout_and_soon_after() {
    // 600 ms: long enough that the machine's stalls (tens of ms) fit in the slack on both
    // sides, and a timeout of half or twice the configured one falls outside.
    let s = trip_test(
        Setup {
            silence_timeout_ms: 600.0,
            ..Setup::default()
        },
        |s| {
            s.plant.set_faults(FaultConfig {
                silent_after_ms: Some(0.0),
                silent_for_ms: 1e9,
                ..FaultConfig::default()
            })
        },
        "silence",
        // Early: only if the plant had already stalled before it was silenced. Late: the
        // timeout + a tick + scheduling slack for a shared machine, well short of 2 x 600 ms.
        Duration::from_millis(500)..=Duration::from_millis(1050),
    );
    let v = s.must_status();
    assert!(
        v["trip_value"].as_f64().unwrap() >= 0.6,
        "silence measured at the trip: {v}"
    );
    let out = s.cli(&["clear"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stdout).contains("still silent"));
    s.plant.set_faults(FaultConfig::default());
    s.wait("the robot to answer", Duration::from_secs(2), |s| {
        s.must_status()["robot_ok"] == true
    });
    s.ok(&["clear"]);
    s.stand();
}

#[test]
fn a_fall_trips_to_damping() {
    let s = trip_test(
        Setup::default(),
        |s| s.plant.set_tilt_deg(0.0, 60.0),
        "fall",
        Duration::ZERO..=Duration::from_millis(250),
    );
    let out = s.cli(&["clear"]);
    assert!(String::from_utf8_lossy(&out.stdout).contains("still tilted"));
    s.plant.set_tilt_deg(0.0, 0.0);
    std::thread::sleep(Duration::from_millis(50));
    s.ok(&["clear"]);
    assert_eq!(
        s.must_status()["mode"],
        "Damping",
        "clearing does not move the robot"
    );
}

#[test]
fn a_joint_outside_its_limits_trips_to_damping() {
    let s = trip_test(
        Setup::default(),
        |s| s.plant.hold_joint(2, Some(-0.3)),
        "joint-limit",
        Duration::ZERO..=Duration::from_millis(250),
    );
    assert_eq!(s.must_status()["trip_joint"], "FR_calf");
}

#[test]
fn a_policy_nan_trips_to_damping_and_never_reaches_the_wire() {
    let s = trip_test(
        Setup {
            model: root().join("tests/fixtures/nan_when_docking.onnx"),
            ..Setup::default()
        },
        |s| {
            s.ok(&["dock", "on", "--lease", "10"]);
        },
        "non-finite",
        Duration::ZERO..=Duration::from_millis(250),
    );
    let p = s.plant.status();
    assert_eq!(p.rejected_commands, 0, "every frame decoded");
    let c = p.last_cmd.unwrap();
    assert!(
        c.motors
            .iter()
            .all(|m| m.q_rad.is_finite() && m.tau_nm.is_finite())
    );
}

#[test]
fn the_remote_estop_trips_to_damping() {
    trip_test(
        Setup::default(),
        |s| {
            s.plant.set_remote(Remote {
                buttons: buttons::L2 | buttons::B,
                ..Remote::default()
            })
        },
        "remote-estop",
        Duration::ZERO..=Duration::from_millis(250),
    );
}

#[test]
fn the_cli_estop_trips_to_damping() {
    trip_test(
        Setup::default(),
        |s| {
            assert!(s.ok(&["damp"]).contains("damp: mode Damping"));
        },
        "cli-estop",
        Duration::ZERO..=Duration::from_millis(500),
    );
}

#[test]
fn dry_run_sends_only_damping_frames() {
    let s = start(Setup {
        extra_args: vec!["--dry-run"],
        ..Setup::default()
    });
    s.stand();
    // Nothing moved, so the legs still hang near the calves' stops and walking may trip
    // joint-limit: either way, nothing but damping leaves.
    s.cli(&["walk", "--vx", "0.3", "--for", "0.3"]);
    std::thread::sleep(Duration::from_millis(300));
    let p = s.plant.status();
    assert_eq!(p.driving_commands, 0);
    assert!(is_damping(&p.last_cmd.unwrap()));
    assert_eq!(s.must_status()["dry_run"], true);
}

#[test]
fn sigterm_ends_in_damping_and_a_clean_exit() {
    let mut s = start(Setup::default());
    s.stand();
    let child = s.terminate();
    let out = child.finish(Duration::from_secs(10));
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(String::from_utf8_lossy(&out.stdout).contains("himha run summary"));
    assert!(is_damping(&s.plant.status().last_cmd.unwrap()));
}

#[test]
fn cli_without_a_service_says_so_and_fails() {
    let out = output_within(
        Command::new(BIN).args([
            "status",
            "--instance",
            &format!("nobody-{}", std::process::id()),
        ]),
        CLI_TIMEOUT,
    );
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("no himha service is running"));
}

#[test]
fn a_bad_config_is_refused_with_file_and_key() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("bad.toml");
    std::fs::write(&p, "[safety]\nsilence_timeout_ms = 0\nmax_tilt = 3\n").unwrap();
    let out = output_within(
        Command::new(BIN).args(["run", "--config"]).arg(&p),
        CLI_TIMEOUT,
    );
    assert_eq!(out.status.code(), Some(1));
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(e.contains("bad.toml") && e.contains("max_tilt"), "{e}");
    let _ = Path::new(&p);
}

#[test]
fn the_remote_sticks_drive_the_velocity_command_while_deflected() {
    let s = start(Setup::default());
    s.walk();
    s.plant.set_remote(Remote {
        ly: 0.5,
        rx: -0.5,
        ..Remote::default()
    });
    s.wait("the sticks to take over", Duration::from_secs(2), |s| {
        let v = s.must_status();
        (v["command"][0].as_f64().unwrap() - 0.5).abs() < 1e-6
            && (v["command"][2].as_f64().unwrap() - 0.5).abs() < 1e-6
    });
    s.ok(&["dock", "on", "--lease", "10"]);
    s.wait(
        "docking limits on the sticks",
        Duration::from_secs(2),
        |s| {
            let v = s.must_status();
            // Half deflection of the docking limits (0.3 m/s, 0.2 rad/s).
            (v["command"][0].as_f64().unwrap() - 0.15).abs() < 1e-6
                && (v["command"][2].as_f64().unwrap() - 0.1).abs() < 1e-6
        },
    );
    s.plant.set_remote(Remote::default());
    s.wait("the CLI command back", Duration::from_secs(2), |s| {
        (s.must_status()["command"][0].as_f64().unwrap() - 0.2).abs() < 1e-6
    });
}

#[test]
fn a_robot_stopped_by_stand_stays_still_when_docking_is_asked_for() {
    let s = start(Setup::default());
    s.stand();
    let walker = s.walk_in_background(&["--vx", "0.5", "--for", "60"]);
    s.wait("the walk command", Duration::from_secs(2), |s| {
        s.must_status()["command"][0] == 0.5
    });
    s.ok(&["stand"]);
    s.wait("the still stand", Duration::from_secs(5), |s| {
        s.must_status()["ramp_done"] == true
    });
    assert!(
        s.ok(&["dock", "on", "--lease", "30"])
            .contains("mode Docking")
    );
    for _ in 0..25 {
        let v = s.must_status();
        assert_eq!(v["mode"], "Docking");
        assert_eq!(v["command"], serde_json::json!([0.0, 0.0, 0.0]), "{v}");
        std::thread::sleep(Duration::from_millis(20));
    }
    // The walk's own process learned that its command ended, said so and failed.
    let (code, out) = s.walker_output(walker, Duration::from_secs(10));
    assert_eq!(code, Some(2), "{out}");
    assert!(out.contains("velocity command has ended"), "{out}");
    // The same after damp, clear, stand.
    s.ok(&["dock", "off"]);
    s.walk_in_background(&["--vx", "0.5", "--for", "60"]);
    s.ok(&["damp"]);
    s.ok(&["clear"]);
    s.stand();
    s.ok(&["dock", "on", "--lease", "30"]);
    std::thread::sleep(Duration::from_millis(200));
    assert_eq!(
        s.must_status()["command"],
        serde_json::json!([0.0, 0.0, 0.0])
    );
}

#[test]
fn a_walk_whose_sender_dies_stops_within_the_command_timeout() {
    let s = start(Setup {
        extra_toml: "[command]\ntimeout_s = 0.5\n",
        ..Setup::default()
    });
    s.stand();
    let walker = s.walk_in_background(&["--vx", "0.4", "--for", "60"]);
    // Renewed well past the timeout.
    std::thread::sleep(Duration::from_millis(1500));
    let v = s.must_status();
    assert!(
        (v["command"][0].as_f64().unwrap() - 0.4).abs() < 1e-6,
        "{v}"
    );
    // SAFETY: plain kill(2) on our own child: Ctrl-C, a crash, a lost terminal.
    unsafe { libc::kill(walker as i32, libc::SIGKILL) };
    let t0 = Instant::now();
    s.wait("the command to lapse", Duration::from_secs(3), |s| {
        s.must_status()["command"][0] == 0.0
    });
    // 0.5 s after the last renewal (sent at most 0.1 s before the kill) + slack.
    assert!(
        t0.elapsed() < Duration::from_millis(1200),
        "{:?}",
        t0.elapsed()
    );
    assert_eq!(s.must_status()["mode"], "Locomotion");
    // A walk that runs its course ends at zero, exit 0.
    let t0 = Instant::now();
    s.ok(&["walk", "--vx", "0.3", "--for", "0.8"]);
    assert!(t0.elapsed() >= Duration::from_millis(800));
    s.wait("the command to end", Duration::from_secs(2), |s| {
        s.must_status()["command"][0] == 0.0
    });
}

#[test]
fn a_non_finite_state_frame_trips_at_once_as_bad_state() {
    let s = trip_test(
        Setup::default(),
        |s| {
            s.plant.set_faults(FaultConfig {
                nan_probability: 1.0,
                ..FaultConfig::default()
            })
        },
        "bad-state",
        // Not the silence timeout (400 ms): the first such frame.
        Duration::ZERO..=Duration::from_millis(250),
    );
    let v = s.must_status();
    assert!(v["link"]["non_finite"].as_u64().unwrap() > 0, "{v}");
    let out = s.cli(&["clear"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(
        String::from_utf8_lossy(&out.stdout).contains("implausible states"),
        "{}",
        String::from_utf8_lossy(&out.stdout)
    );
    s.plant.set_faults(FaultConfig::default());
    std::thread::sleep(Duration::from_millis(600));
    s.ok(&["clear"]);
}

#[test]
fn power_protect_trips_the_running_service_to_damping() {
    // A low limit a quick stand-up ramp exceeds: Σ|τ·dq| above 10 W for more than 5 ticks. (A
    // 2 s ramp on the stub plant peaks at about 5 W on a quiet machine; 0.5 s, well above 10 W.)
    let s = start(Setup {
        extra_safety: "power_limit_w = 10.0\npower_trip_count = 5\n",
        extra_modes: "stand_duration_s = 0.5\n",
        ..Setup::default()
    });
    s.ok(&["stand"]);
    s.time_to_damping(Duration::from_secs(3));
    s.wait("the trip to show", Duration::from_secs(2), |s| {
        let v = s.must_status();
        v["trip"] == "power" && v["mode"] == "Damping"
    });
    let v = s.must_status();
    assert!(v["trip_value"].as_f64().unwrap() > 10.0, "{v}");
    // Damping, not an exit: the service keeps answering and sending damping frames.
    let before = s.plant.status().commands;
    std::thread::sleep(Duration::from_millis(300));
    let p = s.plant.status();
    assert!(p.commands > before + 50, "{} -> {}", before, p.commands);
    assert!(is_damping(&p.last_cmd.unwrap()));
    let out = s.cli(&["stand"]);
    assert_eq!(out.status.code(), Some(2));
}

#[test]
fn motor_side_pd_walks_with_targets_and_gains_on_the_wire() {
    let s = start(Setup {
        extra_policy: "pd = \"motor\"\n",
        ..Setup::default()
    });
    s.walk();
    s.wait("policy steps", Duration::from_secs(3), |s| {
        s.must_status()["policy_steps"].as_u64().unwrap() > 20
    });
    let p = s.plant.status();
    let c = p.last_cmd.unwrap();
    for (i, m) in c.motors[..12].iter().enumerate() {
        assert_eq!(m.mode, himha::robot::wire::MODE_SERVO);
        assert_eq!((m.kp, m.kd, m.tau_nm), (40.0, 2.0, 0.0), "joint {i}: {m:?}");
        assert!(
            m.q_rad.is_finite() && m.q_rad.abs() < 4.0,
            "joint {i}: {m:?}"
        );
    }
    let v = s.must_status();
    assert_eq!(v["mode"], "Locomotion");
    assert_eq!(v["trip"], Value::Null, "{v}");
    // The motors follow: the plant's joints stay near what was asked.
    for i in 0..12 {
        let target = v["q_target_rad"][i].as_f64().unwrap();
        assert!(
            (p.q_rad[i] - target).abs() < 0.6,
            "joint {i}: {} vs {target}",
            p.q_rad[i]
        );
    }
    s.ok(&["damp"]);
    s.time_to_damping(Duration::from_millis(500));
}

#[test]
fn shutdown_keeps_damping_until_the_legs_rest_then_exits() {
    let mut s = start(Setup::default());
    s.stand();
    let child = s.terminate();
    let t0 = Instant::now();
    let mut child = child;
    let mut last_count = s.plant.status().commands;
    let mut last_at = t0;
    while child.try_wait().is_none() {
        assert!(t0.elapsed() < Duration::from_secs(5), "no exit");
        let p = s.plant.status();
        if p.commands != last_count {
            last_count = p.commands;
            last_at = Instant::now();
            if t0.elapsed() > Duration::from_millis(50) {
                assert!(
                    is_damping(&p.last_cmd.unwrap()),
                    "after SIGTERM: damping only"
                );
            }
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    let damped_for = last_at - t0;
    // safety.shutdown_damping_s = 1 s by default.
    assert!(
        damped_for >= Duration::from_millis(900),
        "damping for {damped_for:?}"
    );
    assert!(
        t0.elapsed() < Duration::from_secs(4),
        "exit after {:?}",
        t0.elapsed()
    );
    assert!(child.finish(Duration::from_secs(5)).status.success());
}

/// Checks one kind of tick's figures: every phase, wall and CPU time present, and the phases'
/// means adding up to the wall time's (the loop measures them back to back).
fn check_tick_kind(k: &Value, policy: bool) {
    let mean = |f: &str| {
        k[f]["mean_us"]
            .as_f64()
            .unwrap_or_else(|| panic!("{f}: {k}"))
    };
    let phases = [
        "receive_decode",
        "supervisor_mode",
        "policy_step",
        "encode_send",
        "snapshot",
    ];
    let sum: f64 = phases.iter().map(|p| mean(p)).sum();
    let wall = mean("wall");
    assert!(wall > 0.0, "{k}");
    assert!(
        (sum - wall).abs() <= 0.02 * wall + 0.05,
        "phases {sum} vs wall {wall}: {k}"
    );
    // Time off the CPU only adds to the wall time.
    assert!(mean("cpu") <= wall * 1.01 + 0.5, "{k}");
    assert_eq!(
        k["policy_step"]["max_us"].as_f64().unwrap() > 0.0,
        policy,
        "{k}"
    );
}

#[test]
fn status_shows_where_each_ticks_time_goes_once_and_watched() {
    let s = start(Setup::default());
    s.walk();
    s.wait(
        "a second of timing with policy steps",
        Duration::from_secs(5),
        |s| {
            s.must_status()["timing"]["policy_ticks"]["ticks"]
                .as_u64()
                .is_some_and(|n| n >= 20)
        },
    );
    let v = s.must_status();
    let t = &v["timing"];
    check_tick_kind(&t["policy_ticks"], true);
    check_tick_kind(&t["other_ticks"], false);
    let ticks =
        t["policy_ticks"]["ticks"].as_u64().unwrap() + t["other_ticks"]["ticks"].as_u64().unwrap();
    assert_eq!(t["lateness"]["count"].as_u64(), Some(ticks), "{t}");
    let line = String::from_utf8_lossy(&s.cli(&["status"]).stdout).to_string();
    assert!(
        line.contains("time per tick (p50/p99 us): policy ticks wall"),
        "{line}"
    );
    // Watched: the timing line as it is published, and the timing in every JSON state.
    let text = watch_lines(&s, &[], 2.5);
    let timing = text
        .iter()
        .filter(|l| l.starts_with("time per tick"))
        .count();
    let states = text.iter().filter(|l| l.starts_with("mode ")).count();
    assert!(
        timing >= 1 && states >= 5,
        "status --watch printed {timing} timing and {states} state lines: {text:?}"
    );
    let json = watch_lines(&s, &["--json"], 2.5);
    let with_timing = json
        .iter()
        .filter_map(|l| serde_json::from_str::<Value>(l).ok())
        .filter(|v| v["timing"]["policy_ticks"]["ticks"].as_u64() > Some(0))
        .count();
    assert!(
        with_timing >= 1,
        "no watched JSON state carried the timing: {json:?}"
    );
}

/// Lines a `himha status --watch` (with `extra` arguments) printed within `secs`.
fn watch_lines(s: &Service, extra: &[&str], secs: f64) -> Vec<String> {
    let child = Proc::piped(
        Command::new(BIN)
            .args(["status", "--watch", "--instance", &s.instance])
            .args(extra),
        "himha status --watch",
    );
    std::thread::sleep(Duration::from_secs_f64(secs));
    let out = child.kill_and_collect();
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(str::to_owned)
        .collect()
}

#[test]
fn the_sim_summary_says_where_the_time_went_beside_the_machines_floor() {
    let _turn = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let _bound = bound(Duration::from_secs(120));
    let dir = tempfile::tempdir().unwrap();
    let summary = dir.path().join("summary.json");
    let mut cmd = Command::new(BIN);
    cmd.args(["sim", "--config"])
        .arg(root().join("config/stub.toml"))
        .args([
            "--no-link",
            "--duration",
            "6",
            "--bind",
            "127.0.0.1:0",
            "--robot",
            "127.0.0.1:0",
        ])
        .args(["--instance", &format!("simsum-{}", std::process::id())])
        .arg("--summary-json")
        .arg(&summary)
        .env("HIMHA_LOG", "warn");
    let out = output_within(&mut cmd, Duration::from_secs(90));
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(text.contains("machine floor"), "{text}");
    let v: Value = serde_json::from_slice(&std::fs::read(&summary).unwrap()).unwrap();
    let l = &v["loop"];
    check_tick_kind(&l["timing"]["policy_ticks"], true);
    check_tick_kind(&l["timing"]["other_ticks"], false);
    assert!(
        l["timing"]["policy_ticks"]["ticks"].as_u64().unwrap() > 50,
        "{l}"
    );
    assert_eq!(l["timing"]["lateness"]["count"], l["ticks"], "{l}");
    // Six seconds at 500 Hz: too few ticks for a p99.9, so none is claimed.
    assert!(l["compute"]["p999_us"].is_null(), "{l}");
    assert!(
        l["measure_cost"]["thread_cpu_read_ns"].as_f64().unwrap() > 0.0,
        "{l}"
    );
    let floor = &l["floor"];
    assert!(
        floor["lateness"]["count"].as_u64().unwrap() > 2000,
        "{floor}"
    );
    assert!(floor["late"].is_u64(), "{floor}");
}

#[test]
fn the_cpu_idle_latency_limit_is_held_while_the_service_runs() {
    fn held_us() -> Option<i32> {
        let mut b = [0u8; 4];
        std::io::Read::read_exact(
            &mut std::fs::File::open("/dev/cpu_dma_latency").ok()?,
            &mut b,
        )
        .ok()?;
        Some(i32::from_ne_bytes(b))
    }
    // The limit is the machine's: another suite running this test at the same time would
    // hold it too.
    let _alone = common::machine_lock("cpu_dma_latency", Duration::from_secs(120));
    let writable = std::fs::OpenOptions::new()
        .write(true)
        .open("/dev/cpu_dma_latency")
        .is_ok();
    let before = held_us();
    let mut s = start(Setup {
        extra_toml: "[loop]\ncpu_dma_latency_us = 0\n",
        ..Setup::default()
    });
    if writable {
        assert_eq!(held_us(), Some(0), "held at 0 while the service runs");
    }
    let child = s.terminate();
    let out = child.finish(Duration::from_secs(10));
    let text = String::from_utf8_lossy(&out.stdout);
    if writable {
        assert_eq!(held_us(), before, "released when the service ends");
        assert!(!text.contains("cpu_dma_latency"), "{text}");
    } else {
        // Without the right to set it, the run says so (and starts: not required).
        assert!(text.contains("cpu_dma_latency 0 us"), "{text}");
    }
}

/// `himha sim` fails (exit 3, with the reason) when a demo step is refused: here the robot is
/// already tripped by a silent robot before the demo walks.
#[test]
fn himha_sim_fails_when_a_demo_step_is_refused() {
    let _turn = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let _bound = bound(Duration::from_secs(120));
    let dir = tempfile::tempdir().unwrap();
    // The plant stops answering 2 s in: the silence trip latches and the walk is refused.
    let cfg = dir.path().join("silent.toml");
    std::fs::write(
        &cfg,
        format!(
            "[policy]\nmodel = {:?}\n[link]\nenabled = false\n[modes]\nstand_feedforward = false\n\
             [plant]\nphysics = \"stub\"\n[plant.faults]\nsilent_after_ms = 1500.0\nsilent_for_ms = 60000.0\n",
            root().join("policies/himha_test.onnx")
        ),
    )
    .unwrap();
    let out = output_within(
        Command::new(BIN)
            .args(["sim", "--config"])
            .arg(&cfg)
            .args(["--robot", "127.0.0.1:0", "--bind", "127.0.0.1:0"])
            .args(["--instance", &unique_instance("simfail"), "--duration", "8"])
            .env("HIMHA_LOG", "warn"),
        Duration::from_secs(90),
    );
    let text = String::from_utf8_lossy(&out.stdout);
    assert_eq!(out.status.code(), Some(3), "{text}");
    assert!(
        text.contains("himha sim FAILED: demo script")
            && (text.contains("refused") || text.contains("cut short")),
        "{text}"
    );
}
