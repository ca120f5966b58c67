//! One docking run end to end: `himha sim --uav nftsmc-bf --seed 3` on flat ground — the service, the
//! MuJoCo plant with the robot and the quadrotor, the link on loopback, the UAV client as its
//! own process — and its outcome, judged by the plant from the ground truth.

use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::Value;

const BIN: &str = env!("CARGO_BIN_EXE_himha");

/// The sim as a child; killed (and its client with it, by the sim's own drop) if the test
/// ends early.
struct Sim(Child);

impl Drop for Sim {
    fn drop(&mut self) {
        // SAFETY: kill(2) on our own child; SIGTERM lets it stop its client and release its
        // shared memory.
        unsafe { libc::kill(self.0.id() as i32, libc::SIGTERM) };
        let t = Instant::now();
        while self.0.try_wait().ok().flatten().is_none() && t.elapsed() < Duration::from_secs(5) {
            std::thread::sleep(Duration::from_millis(20));
        }
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

#[test]
fn nftsmc_bf_lands_on_the_walking_robot_on_flat_ground() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let dir = std::env::temp_dir().join(format!("himha-uav-dock-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let summary = dir.join("summary.json");
    let log = dir.join("sim.log");
    let instance = format!("uavdock{}", std::process::id());
    let mut sim = Sim(Command::new(BIN)
        .args([
            "sim",
            "--uav",
            "nftsmc-bf",
            "--seed",
            "3",
            "--duration",
            "30",
        ])
        .args(["--instance", &instance, "--summary-json"])
        .arg(&summary)
        .current_dir(&root)
        .env("HIMHA_LOG", "info")
        .stdout(std::fs::File::create(&log).unwrap())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap());
    // 30 s of simulation plus start-up and shut-down, on a loaded machine.
    let limit = Duration::from_secs(90);
    let t = Instant::now();
    let status = loop {
        if let Some(s) = sim.0.try_wait().unwrap() {
            break s;
        }
        assert!(
            t.elapsed() < limit,
            "himha sim --uav still running after {limit:?}; its output so far:\n{}",
            std::fs::read_to_string(&log).unwrap_or_default()
        );
        std::thread::sleep(Duration::from_millis(100));
    };
    let out = std::fs::read_to_string(&log).unwrap_or_default();
    assert!(status.success(), "{status}: {out}");
    let v: Value = serde_json::from_str(&std::fs::read_to_string(&summary).unwrap()).unwrap();
    let u = &v["uav"];
    assert_eq!(u["outcome"], "landed", "{u:#}\n{out}");
    assert_eq!(u["landed"], true);
    // On the plate, slowly, near its centre.
    let off = u["touchdown_offset_m"].as_array().unwrap();
    assert!(off.iter().all(|x| x.as_f64().unwrap().abs() < 0.1), "{u:#}");
    // Slowly: the relative speed at first contact within the judge's bound. Its vertical part
    // may be either sign: on a trotting robot the plate bobs, and a UAV settling at a few cm/s
    // is met by a plate that is rising or dropping away.
    let speed = u["touchdown_rel_vel_mps"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap().powi(2))
        .sum::<f64>()
        .sqrt();
    let bound = u["touchdown_speed_bound_mps"].as_f64().unwrap();
    assert!(speed <= bound && bound <= 0.5, "{speed} m/s: {u:#}");
    // The UAV flew on what the link carried, and asked for docking over it.
    for k in ["imu_received", "velocity_received", "requests_sent"] {
        assert!(u["link"][k].as_u64().unwrap() > 10, "{k}: {u:#}");
    }
    let phases = &u["phase_start_s"];
    assert!(
        phases["tracking"].as_f64() < phases["landing"].as_f64(),
        "{u:#}"
    );
    // The robot docked while the UAV came down, and never tripped or fell.
    let modes: Vec<&str> = v["modes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| m["mode"].as_str().unwrap())
        .collect();
    assert!(modes.contains(&"Docking"), "{modes:?}");
    assert_eq!(
        v["trips"].as_array().map(Vec::len),
        Some(0),
        "{:#}",
        v["trips"]
    );
    assert_eq!(v["ground_truth"]["falls"], 0);
    let _ = std::fs::remove_dir_all(&dir);
}
