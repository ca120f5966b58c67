//! The MuJoCo plant: the cost of one physics step (motor law + `mj_step`), its real-time factor
//! on one core, and the plant thread's CPU share in a `himha sim`-like session (service + plant
//! in one process, standing, walking and docking with the test network).
//! `HIMHA_BENCH_SECONDS` sets the session's length (default 30 s).

mod common;

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use himha::config::{Config, PlantConfig};
use himha::plant::{MujocoPlant, Plant, PlantHandle, PlantOptions, Scene};
use himha::robot::wire::{LowCmd, MotorCmd};

fn model() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/aliengo/aliengo.xml")
}

fn standing(scene: Scene) -> MujocoPlant {
    let mut p = MujocoPlant::new(&PlantConfig::default(), &model(), scene).unwrap();
    let mut cmd = LowCmd::default();
    for i in 0..12 {
        cmd.motors[i] = MotorCmd {
            q_rad: [0.0, 0.8, -1.5][i % 3],
            dq_radps: 0.0,
            kp: 80.0,
            kd: 3.0,
            ..MotorCmd::SDK_DEFAULT
        };
    }
    p.apply(&cmd);
    for _ in 0..3000 {
        p.step();
    }
    p
}

/// CPU time (s) of this process's thread named `name`, from /proc.
fn thread_cpu_s(name: &str) -> Option<f64> {
    let tick = 100.0; // USER_HZ on Linux
    for e in std::fs::read_dir("/proc/self/task").ok()?.flatten() {
        let comm = std::fs::read_to_string(e.path().join("comm")).unwrap_or_default();
        if comm.trim() == name {
            let stat = std::fs::read_to_string(e.path().join("stat")).ok()?;
            // Fields after the parenthesised name: utime and stime are the 12th and 13th.
            let rest = stat.rsplit_once(')')?.1;
            let f: Vec<&str> = rest.split_whitespace().collect();
            let ut: f64 = f.get(11)?.parse().ok()?;
            let st: f64 = f.get(12)?.parse().ok()?;
            return Some((ut + st) / tick);
        }
    }
    None
}

fn main() {
    println!("MuJoCo plant on {}", common::machine());
    for (name, scene) in [
        ("step, standing on flat", Scene::Flat),
        ("step, standing on track:stairs", Scene::TrackStairs),
    ] {
        let mut p = standing(scene);
        common::bench(name, common::size(20_000, 2000), || p.step());
        let n = 20_000;
        let t = Instant::now();
        for _ in 0..n {
            p.step();
        }
        let wall = t.elapsed().as_secs_f64();
        println!(
            "{:<40} {:.1}x real time on one core ({} steps of {} ms in {:.2} s)",
            "  real-time factor",
            n as f64 * p.dt_s() / wall,
            n,
            p.dt_s() * 1e3,
            wall
        );
    }
    let mut p = standing(Scene::Flat);
    common::bench(
        "state frame (IMU, joints, feet)",
        common::size(100_000, 10_000),
        || {
            std::hint::black_box(p.state(0));
        },
    );

    let seconds: f64 = std::env::var("HIMHA_BENCH_SECONDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(30.0);
    let mut cfg =
        Config::load(&PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("config/stub.toml")).unwrap();
    cfg.link.enabled = false;
    cfg.ipc.instance = format!("bench-physics-{}", std::process::id());
    cfg.robot.bind = "127.0.0.1:0".parse().unwrap();
    let mj = MujocoPlant::new(&cfg.plant, &model(), Scene::Flat).unwrap();
    let plant = PlantHandle::spawn_plant(
        mj,
        &cfg.plant,
        "127.0.0.1:0".parse().unwrap(),
        PlantOptions {
            truth_instance: Some(cfg.ipc.instance.clone()),
        },
    )
    .unwrap();
    cfg.robot.address = plant.addr();
    std::thread::sleep(Duration::from_millis(200));
    let (plant0, wall0) = (thread_cpu_s("himha-plant"), Instant::now());
    let summary = common::driven_session(&cfg, seconds);
    let wall = wall0.elapsed().as_secs_f64();
    let plant_cpu = thread_cpu_s("himha-plant").zip(plant0).map(|(b, a)| b - a);
    let ps = plant.status();
    println!("session of {seconds} s (service + MuJoCo plant, stand, walk, dock):");
    match plant_cpu {
        Some(c) => println!(
            "  plant thread CPU {:.2} s of {:.1} s wall = {:.1} % of one core",
            c,
            wall,
            100.0 * c / wall
        ),
        None => println!("  plant thread CPU: not readable from /proc"),
    }
    println!(
        "  physics: {} steps, {:.1} us per step on average (wall, inside the plant thread), sim time {:.1} s",
        ps.physics_steps,
        ps.physics_ns as f64 / ps.physics_steps.max(1) as f64 / 1e3,
        ps.time_s
    );
    println!("  loop tick compute {}", summary.compute);
    println!(
        "  loop: {} ticks, {} late, {} overruns; final mode {}",
        summary.counters.ticks,
        summary.counters.late_ticks,
        summary.counters.overruns,
        himha::control::Mode::from_u8(summary.last.mode).map_or("?", |m| m.name())
    );
}
