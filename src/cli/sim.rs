//! `himha sim`: the service and a plant on loopback in one process, with an optional scripted
//! session driven over the same IPC the CLI uses.

use std::path::Path;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use clap::ValueEnum;

use himha::control::service::run_service;
use himha::control::signals;
use himha::ipc::service as ipcsvc;
use himha::ipc::types::{CommandMsg, kind};
use himha::plant::PlantHandle;

use crate::cli::service::{print_summary, start_link, start_recorder, stop_link, stop_recorder};
use crate::cli::{Overrides, load_config, options};

#[derive(Clone, Copy, PartialEq, ValueEnum)]
pub enum Script {
    Demo,
    None,
}

/// The plant on loopback, the service, and (with `--script demo`) a short session driven over
/// the same IPC the CLI uses.
pub fn sim(config: &Path, over: &Overrides, duration: f64, script: Script) -> Result<i32> {
    let mut cfg = load_config(config, over)?;
    signals::install();
    let plant = PlantHandle::spawn(&cfg.plant, cfg.robot.address)
        .with_context(|| format!("stub plant: cannot bind {}", cfg.robot.address))?;
    cfg.robot.address = plant.addr();
    println!(
        "himha sim: stub plant on {} (stand tilted roll {}°, pitch {}°), policy {}",
        plant.addr(),
        cfg.plant.tilt_roll_deg,
        cfg.plant.tilt_pitch_deg,
        cfg.resolve(&cfg.policy.model).display()
    );
    let opts = options(&cfg, Some(duration));
    let driver = (script == Script::Demo).then(|| {
        let instance = cfg.ipc.instance.clone();
        let stand_s = cfg.modes.stand_duration_s as f64;
        std::thread::spawn(move || demo_script(&instance, stand_s, duration))
    });
    let link = start_link(&cfg)?;
    let recorder = start_recorder(&cfg)?;
    let summary = run_service(&cfg, opts);
    stop_link(link);
    stop_recorder(recorder);
    let summary = summary?;
    if let Some(d) = driver {
        match d.join() {
            Ok(Ok(())) => {}
            Ok(Err(e)) => println!("demo script: {e:#}"),
            Err(_) => println!("demo script panicked"),
        }
    }
    print_summary(&summary);
    let ps = plant.status();
    println!(
        "plant: {} commands, {} replies; joints now (rad) {:?}",
        ps.commands,
        ps.replies,
        ps.q_rad.map(|q| (q * 1000.0).round() / 1000.0)
    );
    plant.stop();
    Ok(0)
}

pub fn demo_script(instance: &str, stand_s: f64, duration: f64) -> Result<()> {
    let start = Instant::now();
    let node = loop {
        // The service creates its IPC right after loading the policy.
        match ipcsvc::node(instance, &format!("himha_demo_{}", std::process::id())) {
            Ok(n) => break n,
            Err(e) if start.elapsed() > Duration::from_secs(10) => return Err(e.into()),
            Err(_) => std::thread::sleep(Duration::from_millis(50)),
        }
    };
    let client = loop {
        match ipcsvc::command_client(&node, instance) {
            Ok(c) => break c,
            Err(e) if start.elapsed() > Duration::from_secs(10) => return Err(e.into()),
            Err(_) => std::thread::sleep(Duration::from_millis(50)),
        }
    };
    let t0 = Instant::now();
    let at = |s: f64| {
        let t = t0 + Duration::from_secs_f64(s);
        if let Some(d) = t.checked_duration_since(Instant::now()) {
            std::thread::sleep(d);
        }
    };
    let say = |k: u32, args: [f32; 4]| -> Result<()> {
        let r = ipcsvc::call(
            &client,
            instance,
            CommandMsg {
                kind: k,
                source: 0,
                args,
            },
            Duration::from_secs(1),
        )?;
        println!("[{:6.2} s] {}", t0.elapsed().as_secs_f64(), r.text());
        Ok(())
    };
    let scale = (duration / 14.0).min(1.0);
    at(0.5 * scale);
    say(kind::STAND, [0.0; 4])?;
    let walk_at = 0.5 * scale + stand_s + 0.3;
    at(walk_at);
    say(kind::WALK, [0.3, 0.0, 0.0, 2.0])?;
    let dock_at = walk_at + 2.5 * scale;
    at(dock_at);
    // The UAV's lease, refreshed like a UAV would.
    let dock_for = 4.0 * scale;
    let mut t = dock_at;
    say(kind::DOCK_ON, [1.0, 0.0, 0.0, 0.0])?;
    while t + 0.3 < dock_at + dock_for {
        t += 0.3;
        at(t);
        let _ = ipcsvc::call(
            &client,
            instance,
            CommandMsg {
                kind: kind::DOCK_ON,
                source: 0,
                args: [1.0, 0.0, 0.0, 0.0],
            },
            Duration::from_secs(1),
        )?;
    }
    at(dock_at + dock_for);
    say(kind::DOCK_OFF, [0.0; 4])?;
    at(dock_at + dock_for + 1.0 * scale);
    say(kind::SIT, [0.0; 4])?;
    Ok(())
}
