//! `himha sim`: the service and a plant on loopback in one process, with an optional scripted
//! session driven over the same IPC the CLI uses.

use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use clap::{Args, ValueEnum};

use himha::config::{Config, PlantPhysics};
use himha::control::Mode;
use himha::control::service::run_service;
use himha::control::signals;
use himha::control::timing::FloorSleeper;
use himha::ipc::service::{self as ipcsvc, IpcError};
use himha::ipc::types::{CommandMsg, kind};
use himha::plant::{EstimateError, EstimatePairing, PlantOptions, Scene};

use crate::cli::service::{
    print_floor, print_summary, start_link, start_recorder, stop_link, stop_recorder,
};
use crate::cli::{Overrides, load_config, options};

/// Which plant, on which scene (over the `[plant]` section).
#[derive(Args, Clone, Default)]
pub struct PlantArgs {
    /// The plant's physics (overrides plant.physics).
    #[arg(long, value_enum)]
    pub plant: Option<PlantPhysics>,
    /// The MuJoCo scene: flat, slope:<deg>, stairs:<step cm>, track:stairs, track:slopes
    /// (overrides plant.mujoco.scene).
    #[arg(long, value_name = "NAME")]
    pub scene: Option<String>,
}

impl PlantArgs {
    /// Applies the options; a bad scene name is refused with the list of scenes.
    pub fn apply(&self, cfg: &mut Config) -> Result<()> {
        if let Some(p) = self.plant {
            cfg.plant.physics = p;
        }
        if let Some(s) = &self.scene {
            s.parse::<Scene>().with_context(|| format!("--scene {s}"))?;
            cfg.plant.mujoco.scene = s.clone();
        }
        Ok(())
    }
}

#[derive(Clone, Copy, PartialEq, ValueEnum)]
pub enum Script {
    Demo,
    None,
}

/// The plant on loopback, the service, and (with `--script demo`) a short session driven over
/// the same IPC the CLI uses.
pub fn sim(
    config: &Path,
    over: &Overrides,
    duration: f64,
    script: Script,
    plant_args: &PlantArgs,
    uav_args: &crate::cli::uav::SimUavArgs,
    summary_json: Option<&Path>,
) -> Result<i32> {
    let mut cfg = load_config(config, over)?;
    plant_args.apply(&mut cfg)?;
    signals::install();
    let sim_start_utc_ns = himha::link::utc_now_ns();
    let uav_start = match uav_args.uav {
        Some(_) => {
            anyhow::ensure!(
                cfg.plant.physics == PlantPhysics::Mujoco && cfg.link.enabled,
                "--uav needs the MuJoCo plant and the link"
            );
            if uav_args.hold_d0 {
                cfg.policy.docking_signal = false;
            }
            if over.zenoh_listen.is_empty() {
                cfg.link.listen = vec![crate::cli::uav::free_loopback_endpoint()?];
            }
            let scene: Scene = cfg.plant.mujoco.scene.parse()?;
            Some(crate::cli::uav::start(uav_args, &scene)?)
        }
        None => None,
    };
    let plant = match uav_start {
        Some(start) => crate::cli::uav::spawn_plant(&cfg, start, uav_args.seed)?,
        None => himha::plant::spawn_configured(
            &cfg,
            cfg.robot.address,
            PlantOptions {
                truth_instance: Some(cfg.ipc.instance.clone()),
            },
        )?,
    };
    cfg.robot.address = plant.addr();
    println!(
        "himha sim: {} on {}, policy {}",
        plant.describe(),
        plant.addr(),
        cfg.resolve(&cfg.policy.model).display()
    );
    let opts = options(&cfg, Some(duration));
    let driver = (script == Script::Demo).then(|| {
        let instance = cfg.ipc.instance.clone();
        let stand_s = cfg.modes.stand_duration_s as f64;
        let vx = uav_args.walk_vx;
        match uav_start {
            Some(_) => std::thread::spawn(move || {
                crate::cli::uav::walk_script(&instance, stand_s, vx, duration - 0.5)
            }),
            None => std::thread::spawn(move || demo_script(&instance, stand_s, duration)),
        }
    });
    let watch_stop = Arc::new(AtomicBool::new(false));
    let watcher = (cfg.plant.physics == PlantPhysics::Mujoco).then(|| {
        let instance = cfg.ipc.instance.clone();
        let stop = Arc::clone(&watch_stop);
        std::thread::spawn(move || watch_estimate(&instance, &stop))
    });
    let link = start_link(&cfg)?;
    let fly = match uav_start {
        Some(_) => Some(crate::cli::uav::FlyChild::spawn(
            config,
            &cfg,
            uav_args,
            duration + 5.0,
        )?),
        None => None,
    };
    let recorder = start_recorder(&cfg)?;
    // The machine's own wake-up lateness beside the loop, so the loop's reads against it.
    let floor = FloorSleeper::start((1e9 / cfg.control_loop.rate_hz) as u64)?;
    let summary = run_service(&cfg, opts);
    let floor = floor.finish();
    // The plant's judgement as the run ends, before a client still flying is stopped; the
    // client ends by itself once landed or given up, else it is killed.
    let uav_judge = plant.uav_judge();
    let client = fly.and_then(|f| f.finish(Duration::from_secs(2)));
    watch_stop.store(true, Ordering::Relaxed);
    stop_link(link);
    stop_recorder(recorder);
    let summary = summary?;
    // What makes the run a failure: a demo step refused or unanswered, a fall.
    let mut failures = Vec::new();
    if let Some(d) = driver {
        match d.join() {
            Ok(Ok(())) => {}
            Ok(Err(e)) => failures.push(format!("demo script: {e:#}")),
            Err(_) => failures.push("demo script panicked".to_owned()),
        }
    }
    let estimate = match watcher.map(|w| w.join()) {
        Some(Ok(Ok(e))) => e.summary(),
        Some(Ok(Err(e))) => {
            println!("velocity estimate vs truth: {e}");
            None
        }
        Some(Err(_)) => {
            println!("velocity estimate watcher panicked");
            None
        }
        None => None,
    };
    print_summary(&summary);
    print_floor(&floor, &summary);
    let ps = plant.status();
    println!(
        "plant: {} commands, {} replies; joints now (rad) {:?}",
        ps.commands,
        ps.replies,
        ps.q_rad.map(|q| (q * 1000.0).round() / 1000.0)
    );
    let scene = cfg.plant.mujoco.scene.parse::<Scene>().ok();
    let truth = (ps.truth.is_some()).then(|| plant.truth_stats().summary(scene.as_ref()));
    if let Some(t) = &truth {
        println!("{t}");
    }
    if let Some(e) = &estimate {
        println!(
            "velocity estimate vs truth ({} policy steps): RMS x {:.3}, y {:.3}, z {:.3} m/s, horizontal {:.3} m/s",
            e.pairs, e.rms_mps[0], e.rms_mps[1], e.rms_mps[2], e.rms_xy_mps
        );
    }
    let uav_section = uav_start.map(|start| {
        let s = crate::cli::uav::section(
            uav_args,
            &start,
            &uav_judge,
            client.as_ref(),
            sim_start_utc_ns,
        );
        println!("uav: {s}");
        s
    });
    if let Some(path) = summary_json {
        let mut v = crate::cli::summary::run_json(
            &summary,
            &cfg,
            plant.describe(),
            &ps,
            truth.as_ref(),
            estimate.as_ref(),
            Some(&floor),
        );
        if let (Some(s), Some(obj)) = (uav_section, v.as_object_mut()) {
            obj.insert("uav".into(), s);
        }
        std::fs::write(path, serde_json::to_string_pretty(&v)? + "\n")
            .with_context(|| format!("--summary-json {}", path.display()))?;
        println!("summary -> {}", path.display());
    }
    plant.stop();
    if let Some(t) = &truth
        && t.falls > 0
    {
        failures.push(format!("the robot fell {} time(s)", t.falls));
    }
    if failures.is_empty() {
        return Ok(0);
    }
    for f in &failures {
        println!("himha sim FAILED: {f}");
    }
    Ok(3)
}

/// A node named `name` and a command client of the service on `instance`, waiting up to 10 s
/// from `start` for the service to create its IPC (right after it loads the policy).
pub(crate) fn client_when_up(
    instance: &str,
    name: &str,
    start: Instant,
) -> Result<(ipcsvc::IpcNode, ipcsvc::CommandClient)> {
    let node = loop {
        match ipcsvc::node(instance, &format!("{name}_{}", std::process::id())) {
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
    Ok((node, client))
}

fn demo_script(instance: &str, stand_s: f64, duration: f64) -> Result<()> {
    let start = Instant::now();
    let (_node, client) = client_when_up(instance, "himha_demo", start)?;
    // The script starts once the robot answers: a stand before its first state is refused.
    loop {
        match ipcsvc::latest_state(instance, Duration::from_millis(500)) {
            Ok(s) if s.robot_ok != 0 => break,
            _ if start.elapsed() > Duration::from_secs(20) => {
                anyhow::bail!("no state from the robot within 20 s of the service's start")
            }
            _ => std::thread::sleep(Duration::from_millis(20)),
        }
    }
    let t0 = Instant::now();
    let at = |s: f64| {
        let t = t0 + Duration::from_secs_f64(s);
        if let Some(d) = t.checked_duration_since(Instant::now()) {
            std::thread::sleep(d);
        }
    };
    // Every step must be accepted: a refusal (a trip, a mode that does not allow it) ends the
    // demo with the service's reason, and `himha sim` fails.
    let send = |msg: CommandMsg, show: bool| -> Result<()> {
        let r = ipcsvc::call(&client, instance, msg, Duration::from_secs(1))?;
        if show || r.accepted == 0 {
            println!("[{:6.2} s] {}", t0.elapsed().as_secs_f64(), r.text());
        }
        anyhow::ensure!(
            r.accepted != 0,
            "refused at {:.2} s: {}",
            t0.elapsed().as_secs_f64(),
            r.text()
        );
        Ok(())
    };
    let say = |k: u32, args: [f32; 4]| {
        send(
            CommandMsg {
                kind: k,
                source: 0,
                args,
            },
            true,
        )
    };
    // The script's scaled steps take 8.7 s at scale 1, its stand-up `stand_s` + 0.3 s more,
    // and the sit must begin half a second before the service ends: the scale fits the script
    // into what is left of the run once the robot answers.
    let left_s = duration - start.elapsed().as_secs_f64();
    let scale = ((left_s - stand_s - 0.8) / 8.7).min(1.0);
    anyhow::ensure!(
        scale >= 0.2,
        "--duration {duration} is too short for the demo (it needs about {:.1} s once the robot answers)",
        0.2 * 8.7 + stand_s + 0.8
    );
    // A ramp counts the loop's ticks, so a loaded machine that skips periods makes it longer
    // than planned: the script waits for it (a walk or a sit is refused until it is done).
    let ramp_done = |limit_s: f64| -> Result<()> {
        let until = Instant::now() + Duration::from_secs_f64(limit_s);
        loop {
            let s = ipcsvc::latest_state(instance, Duration::from_millis(500))?;
            // (A state from just before the request may still show the mode before it.)
            let mode = Mode::from_u8(s.mode);
            if matches!(mode, Some(Mode::Damping) | Some(Mode::SitDown)) {
                anyhow::bail!(
                    "the stand-up was cut short: mode {mode:?}, trip {:?}",
                    himha::control::TripCause::from_u8(s.trip_cause)
                );
            }
            if s.ramp_done != 0 && mode == Some(Mode::StandUp) {
                return Ok(());
            }
            anyhow::ensure!(
                Instant::now() < until,
                "the stand-up ramp had not finished {limit_s:.1} s after it began (mode {:?})",
                Mode::from_u8(s.mode)
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    };
    at(0.5 * scale);
    say(kind::STAND, [0.0; 4])?;
    ramp_done(stand_s + 10.0)?;
    let walk_at = (0.5 * scale + stand_s).max(t0.elapsed().as_secs_f64()) + 0.3;
    let dock_at = walk_at + 2.5 * scale;
    let dock_off_at = dock_at + 4.0 * scale;
    let walk_until = dock_off_at + 0.5 * scale;
    at(walk_at);
    // Walking renews its command like `himha walk` does (it lapses after `command.timeout_s`);
    // the docking request arrives while walking and its lease is refreshed like a UAV would.
    let velocity = [0.3, 0.0, 0.0];
    let walk = |kind: u32, left_s: f64| CommandMsg {
        kind,
        source: 0,
        args: [velocity[0], velocity[1], velocity[2], left_s as f32],
    };
    send(walk(kind::WALK, walk_until - walk_at), true)?;
    let dock_on = CommandMsg {
        kind: kind::DOCK_ON,
        source: 0,
        args: [1.0, 0.0, 0.0, 0.0],
    };
    let (mut next_lease_at, mut undocked) = (dock_at, false);
    let mut t = walk_at;
    // The last renewal holds the command to `walk_until` itself.
    while t + 0.2 < walk_until {
        t += 0.1;
        at(t);
        send(walk(kind::WALK_RENEW, walk_until - t), false)?;
        if t >= next_lease_at && t < dock_off_at {
            if next_lease_at == dock_at {
                say(dock_on.kind, dock_on.args)?;
            } else {
                send(dock_on, false)?;
            }
            next_lease_at = t + 0.3;
        }
        if t >= dock_off_at && !undocked {
            say(kind::DOCK_OFF, [0.0; 4])?;
            undocked = true;
        }
    }
    // Back to a still stand before lying down: sitting straight out of a gait can tip a
    // walking robot over.
    at(walk_until + 0.2 * scale);
    say(kind::STAND, [0.0; 4])?;
    ramp_done(10.0)?;
    at(walk_until + 1.2 * scale);
    say(kind::SIT, [0.0; 4])?;
    Ok(())
}

/// Follows a running service's state and its plant's truth until `stop`, pairing the
/// velocity estimate of every policy step in Locomotion or Docking with the truth.
pub fn watch_estimate(
    instance: &str,
    stop: &std::sync::atomic::AtomicBool,
) -> Result<EstimateError, IpcError> {
    let node = ipcsvc::node(instance, &format!("himha_estimate_{}", std::process::id()))?;
    let mut state = None;
    let mut truth = None;
    let mut pairing = EstimatePairing::default();
    let mut estimates: std::collections::VecDeque<(u64, [f64; 3])> = Default::default();
    while !stop.load(Ordering::Relaxed) {
        if state.is_none() {
            state = ipcsvc::state_subscriber(&node, instance, 512).ok();
        }
        if truth.is_none() {
            truth = ipcsvc::truth_subscriber(&node, instance, 512)?;
        }
        if let Some(sub) = &truth {
            while let Ok(Some(t)) = sub.receive() {
                let t = *t.payload();
                pairing.add_truth(t.utc_ns, t.vel_body_mps.map(f64::from));
            }
        }
        if let Some(sub) = &state {
            while let Ok(Some(s)) = sub.receive() {
                let s = *s.payload();
                let walking = matches!(
                    Mode::from_u8(s.mode),
                    Some(Mode::Locomotion) | Some(Mode::Docking)
                );
                if walking && s.policy_ran != 0 && s.state_utc_ns != 0 {
                    estimates.push_back((s.state_utc_ns, s.est_vel_mps.map(f64::from)));
                }
            }
        }
        // An estimate waits until the truth around it has arrived.
        let newest_truth = pairing.newest_truth_ns();
        while let Some(&(t, e)) = estimates.front() {
            if t + himha::plant::truth::MAX_PAIR_GAP_NS > newest_truth
                && !stop.load(Ordering::Relaxed)
            {
                break;
            }
            estimates.pop_front();
            pairing.add_estimate(t, e);
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    Ok(pairing.error)
}
