//! `himha uav fly` (the UAV reference client) and the UAV part of `himha sim --uav`: the
//! plant with the quadrotor, the client as a child process, the walking script, and the
//! `uav` section of the summary.

use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use clap::{Args, ValueEnum};
use serde_json::{Value, json};

use himha::config::{Config, LinkConfig};
use himha::control::signals;
use himha::ipc::service as ipcsvc;
use himha::ipc::types::{CommandMsg, kind};
use himha::plant::uav::UavStart;
use himha::plant::uav_judge::{UavJudge, Verdict};
use himha::plant::uav_sensors::SensorParams;
use himha::plant::{PlantHandle, PlantOptions, Scene};
use himha::uav::fly::FlyOptions;
use himha::uav::law::LawKind;
use himha::uav::pilot::PilotParams;

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Controller {
    Pid,
    Smc,
    Nftsmc,
    NftsmcBf,
}

impl Controller {
    pub fn law(self) -> LawKind {
        match self {
            Controller::Pid => LawKind::Pid,
            Controller::Smc => LawKind::Smc,
            Controller::Nftsmc => LawKind::Nftsmc,
            Controller::NftsmcBf => LawKind::NftsmcBf,
        }
    }
}

/// `himha uav fly`.
#[derive(Debug, Args, Clone)]
pub struct FlyArgs {
    /// Zenoh endpoint of the robot's link. Repeatable.
    #[arg(long, value_name = "ENDPOINT", default_value = "tcp/127.0.0.1:7447")]
    pub connect: Vec<String>,
    /// This UAV's zenoh json5 (TLS certificate and key for mutual TLS).
    #[arg(long, value_name = "FILE")]
    pub zenoh_config: Option<PathBuf>,
    /// Take the link's keys from this himha configuration's [link].
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// The simulation's IPC instance: the UAV's sensors and rotors are on `<instance>-uav`.
    #[arg(long, default_value = "himha")]
    pub instance: String,
    #[arg(long, value_enum, default_value_t = Controller::NftsmcBf)]
    pub controller: Controller,
    /// Predict the plate without himha's velocity (from marker fixes alone).
    #[arg(long)]
    pub no_velocity_feed: bool,
    /// Control rate, Hz.
    #[arg(long, value_name = "HZ", default_value_t = 250.0)]
    pub rate_hz: f64,
    /// Docking requests per second while docking is wanted.
    #[arg(long, value_name = "HZ", default_value_t = 5.0)]
    pub refresh_hz: f64,
    /// Longest flight, s.
    #[arg(long, value_name = "S", default_value_t = 60.0)]
    pub duration: f64,
    /// Take off once the robot's status says it walks.
    #[arg(long)]
    pub wait_for_walking: bool,
    /// The Safety Period's window T_s, s.
    #[arg(long, value_name = "S")]
    pub sp_window_s: Option<f64>,
    /// ε_p: RMS tracking error bound, m.
    #[arg(long, value_name = "M")]
    pub eps_p: Option<f64>,
    /// ε_t: the platform term's bound.
    #[arg(long, value_name = "X")]
    pub eps_t: Option<f64>,
    /// Write the flight's report (JSON) here.
    #[arg(long, value_name = "FILE")]
    pub report: Option<PathBuf>,
}

fn fly_options(a: &FlyArgs, link: &LinkConfig) -> FlyOptions {
    let mut params = PilotParams::defaults(a.controller.law());
    params.velocity_feed = !a.no_velocity_feed;
    if let Some(w) = a.sp_window_s {
        params.safety.window_s = w;
    }
    if let Some(e) = a.eps_p {
        params.safety.eps_p_m = e;
    }
    if let Some(e) = a.eps_t {
        params.safety.eps_t = e;
    }
    FlyOptions {
        connect: a.connect.clone(),
        zenoh_config: a.zenoh_config.clone(),
        imu_key: link.imu_key.clone(),
        velocity_key: link.velocity_key.clone(),
        status_key: link.status_key.clone(),
        request_key: link.request_key.clone(),
        uav_instance: ipcsvc::uav_instance(&a.instance),
        params,
        rate_hz: a.rate_hz,
        refresh_hz: a.refresh_hz,
        duration: Duration::from_secs_f64(a.duration.max(0.0)),
        wait_for_walking: a.wait_for_walking,
        wait_limit: Duration::from_secs(60),
        after_landed: Duration::from_millis(500),
    }
}

/// Exit 0 when landed, 3 otherwise (the report says why).
pub fn fly(a: FlyArgs) -> Result<i32> {
    let link = match &a.config {
        Some(p) => {
            Config::load(p)
                .with_context(|| p.display().to_string())?
                .link
        }
        None => LinkConfig::default(),
    };
    if !(a.rate_hz > 0.0 && a.rate_hz.is_finite() && a.refresh_hz > 0.0) {
        anyhow::bail!("--rate-hz and --refresh-hz must be positive");
    }
    let o = fly_options(&a, &link);
    signals::install();
    let report = himha::uav::fly::fly(&o, &signals::received).context("himha uav fly")?;
    let text = serde_json::to_string_pretty(&report)?;
    match &a.report {
        Some(p) => std::fs::write(p, text + "\n").with_context(|| p.display().to_string())?,
        None => println!("{text}"),
    }
    println!(
        "uav fly: {} ({}), {} Imu, {} velocity, {} status messages, {} requests",
        report.outcome,
        report.controller,
        report.counts.imu_received,
        report.counts.velocity_received,
        report.counts.status_received,
        report.counts.requests_sent
    );
    Ok(if report.outcome == "landed" { 0 } else { 3 })
}

/// `himha sim --uav`: what the docking run adds to a sim.
#[derive(Debug, Args, Clone, Default)]
pub struct SimUavArgs {
    /// Fly a UAV onto the walking robot with this tracking controller.
    #[arg(long, value_enum)]
    pub uav: Option<Controller>,
    /// Seeds the UAV's start offset and its sensors' noise.
    #[arg(long, value_name = "N", default_value_t = 1)]
    pub seed: u64,
    /// The UAV's start instead of the seeded one: X,Y[,YAW_DEG] relative to the robot's start.
    #[arg(long, value_name = "X,Y[,YAW]", allow_hyphen_values = true)]
    pub uav_start: Option<String>,
    /// Walking speed of the docking run, m/s (docking itself is limited to
    /// command.docking_max_vx_mps).
    #[arg(long, value_name = "M/S", default_value_t = 0.3)]
    pub walk_vx: f32,
    /// The UAV predicts the plate without himha's velocity.
    #[arg(long)]
    pub no_velocity_feed: bool,
    /// The robot docks but its policy sees D = 0 (policy.docking_signal = false): no
    /// levelling, the HIM-like baseline of the paper's comparison.
    #[arg(long)]
    pub hold_d0: bool,
}

/// A small deterministic draw for the start (SplitMix64, as the plant's noise).
fn seeded_start(seed: u64, scene: &Scene) -> UavStart {
    let mut rng = himha::plant::model::Rng::new(seed.wrapping_mul(0x2545_F491_4F6C_DD1D));
    // 1.5 to 2.5 m from the robot, behind or beside it (the robot walks toward +x), yaw any;
    // on a terrain scene within its lane.
    let r = 1.5 + rng.uniform();
    let a = std::f64::consts::PI * (0.5 + rng.uniform());
    let yaw = std::f64::consts::TAU * rng.uniform() - std::f64::consts::PI;
    let (x, mut y) = (
        r * a.cos(),
        r * a.sin() * if rng.uniform() < 0.5 { -1.0 } else { 1.0 },
    );
    // Terrain is a lane of its own width: start on it, not beside it.
    if *scene != Scene::Flat {
        let half = himha::scene::LANE_WIDTH_M / 2.0 - 0.4;
        y = y.clamp(-half, half);
    }
    UavStart {
        x_m: x,
        y_m: y,
        ground_z_m: scene.ground_height_m(x),
        yaw_rad: yaw,
    }
}

/// The UAV's start for this run.
pub fn start(a: &SimUavArgs, scene: &Scene) -> Result<UavStart> {
    match &a.uav_start {
        Some(s) => UavStart::parse(s, scene).map_err(anyhow::Error::msg),
        None => Ok(seeded_start(a.seed, scene)),
    }
}

/// The plant of `cfg` with the quadrotor, its sensors on `<instance>-uav`.
pub fn spawn_plant(cfg: &Config, start: UavStart, seed: u64) -> Result<PlantHandle> {
    let pc = &cfg.plant;
    let scene: Scene = pc.mujoco.scene.parse()?;
    let mut pcfg = pc.clone();
    pcfg.seed = pc.seed.wrapping_add(seed);
    let plant = himha::plant::MujocoPlant::with_uav(
        &pcfg,
        &cfg.resolve(&pc.mujoco.model),
        scene,
        Some(start),
    )?;
    let opts = PlantOptions {
        truth_instance: Some(cfg.ipc.instance.clone()),
    };
    let uav = himha::plant::server::UavOptions {
        instance: ipcsvc::uav_instance(&cfg.ipc.instance),
        sensors: SensorParams::default(),
        seed,
    };
    PlantHandle::spawn_plant_with_uav(plant, &pcfg, cfg.robot.address, opts, Some(uav))
        .with_context(|| format!("plant on {}", cfg.robot.address))
}

/// A free TCP port on 127.0.0.1 for the link's zenoh listener.
pub fn free_loopback_endpoint() -> Result<String> {
    let l = TcpListener::bind("127.0.0.1:0").context("a free loopback port")?;
    Ok(format!("tcp/127.0.0.1:{}", l.local_addr()?.port()))
}

/// The client as a child process, killed if still running when dropped.
pub struct FlyChild {
    child: Child,
    pub report: PathBuf,
}

impl FlyChild {
    pub fn spawn(
        cfg_path: &Path,
        cfg: &Config,
        a: &SimUavArgs,
        duration_s: f64,
    ) -> Result<FlyChild> {
        let controller = a.uav.unwrap_or(Controller::NftsmcBf);
        let report = std::env::temp_dir().join(format!(
            "himha-uav-{}-{}.json",
            cfg.ipc.instance,
            std::process::id()
        ));
        let _ = std::fs::remove_file(&report);
        let exe = std::env::current_exe().context("the himha executable")?;
        let mut cmd = Command::new(exe);
        cmd.arg("uav").arg("fly");
        for e in &cfg.link.listen {
            cmd.arg("--connect").arg(e);
        }
        cmd.arg("--config")
            .arg(cfg_path)
            .arg("--instance")
            .arg(&cfg.ipc.instance)
            .arg("--controller")
            .arg(
                controller
                    .to_possible_value()
                    .map_or("nftsmc-bf".into(), |v| v.get_name().to_owned()),
            )
            .arg("--wait-for-walking")
            .arg("--duration")
            .arg(format!("{duration_s}"))
            .arg("--report")
            .arg(&report);
        if a.no_velocity_feed {
            cmd.arg("--no-velocity-feed");
        }
        let child = cmd.spawn().context("starting himha uav fly")?;
        Ok(FlyChild { child, report })
    }

    /// Asks the client to end (SIGTERM: it stops and writes its report), waits up to
    /// `limit`, then kills it; its report, if it wrote one.
    pub fn finish(mut self, limit: Duration) -> Option<ClientView> {
        if let Ok(None) = self.child.try_wait() {
            // SAFETY: a signal to our own child, whose pid is alive (not yet reaped).
            unsafe {
                libc::kill(self.child.id() as libc::pid_t, libc::SIGTERM);
            }
        }
        let t = Instant::now();
        while t.elapsed() < limit {
            if let Ok(Some(_)) = self.child.try_wait() {
                break;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
        let text = std::fs::read_to_string(&self.report).ok()?;
        let _ = std::fs::remove_file(&self.report);
        client_view(&text)
    }
}

impl Drop for FlyChild {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The parts of a client report the summary needs (it is written by this same binary).
pub struct ClientView {
    pub outcome: String,
    pub takeoff_utc_ns: Option<u64>,
    pub transitions: Vec<(f64, String, Option<String>)>,
    pub counts: Value,
    pub safety_at_landing: Value,
}

pub fn client_view(path_text: &str) -> Option<ClientView> {
    let v: Value = serde_json::from_str(path_text).ok()?;
    let transitions = v["transitions"]
        .as_array()?
        .iter()
        .map(|t| {
            (
                t["t_s"].as_f64().unwrap_or(f64::NAN),
                t["to"].as_str().unwrap_or("?").to_owned(),
                t["abort"].as_str().map(str::to_owned),
            )
        })
        .collect();
    Some(ClientView {
        outcome: v["outcome"].as_str()?.to_owned(),
        takeoff_utc_ns: v["takeoff_utc_ns"].as_u64(),
        transitions,
        counts: v["counts"].clone(),
        safety_at_landing: v["safety_at_landing"].clone(),
    })
}

/// The docking run's script: stand, then walk at `vx` (renewed like `himha walk`) until
/// `walk_until_s`; the UAV asks for docking itself, over the link.
pub fn walk_script(instance: &str, stand_s: f64, vx: f32, walk_until_s: f64) -> Result<()> {
    let start = Instant::now();
    let (_node, client) = crate::cli::sim::client_when_up(instance, "himha_uav_script", start)?;
    let t0 = Instant::now();
    let at = |s: f64| {
        if let Some(d) = (t0 + Duration::from_secs_f64(s)).checked_duration_since(Instant::now()) {
            std::thread::sleep(d);
        }
    };
    let call = |k: u32, args: [f32; 4]| {
        ipcsvc::call(
            &client,
            instance,
            CommandMsg {
                kind: k,
                source: 0,
                args,
            },
            Duration::from_secs(1),
        )
    };
    at(0.5);
    let r = call(kind::STAND, [0.0; 4])?;
    println!("[{:6.2} s] {}", t0.elapsed().as_secs_f64(), r.text());
    let mut walk_at = 0.5 + stand_s + 0.3;
    at(walk_at);
    let left = |t: f64| (walk_until_s - t).max(0.0) as f32;
    // A loaded machine can hold the stand-up back past its nominal time: ask again.
    loop {
        let r = call(kind::WALK, [vx, 0.0, 0.0, left(walk_at)])?;
        println!("[{:6.2} s] {}", t0.elapsed().as_secs_f64(), r.text());
        if r.accepted != 0 {
            break;
        }
        anyhow::ensure!(
            walk_at < 0.5 + stand_s + 10.0,
            "walk refused for 10 s: {}",
            r.text()
        );
        walk_at += 0.5;
        at(walk_at);
    }
    let mut t = walk_at;
    while t + 0.2 < walk_until_s && !signals::received() {
        t += 0.1;
        at(t);
        // A refused renewal (a trip, say) is not the script's to fix; the summary tells.
        let _ = call(kind::WALK_RENEW, [vx, 0.0, 0.0, left(t)]);
    }
    Ok(())
}

/// The summary's `uav` section: the plant's judgement and the client's view.
pub fn section(
    a: &SimUavArgs,
    start: &UavStart,
    judge: &UavJudge,
    client: Option<&ClientView>,
    sim_start_utc_ns: u64,
) -> Value {
    let verdict = judge.verdict();
    let outcome = match (verdict, client.map(|c| c.outcome.as_str())) {
        (Verdict::Landed, _) => "landed",
        (Verdict::Crashed, _) => "crashed",
        (Verdict::Missed, _) => "missed",
        (Verdict::Pending, Some("aborted")) => "aborted",
        (Verdict::Pending, _) => "timeout",
    };
    let takeoff = client.and_then(|c| c.takeoff_utc_ns);
    let since_takeoff = |utc: u64| takeoff.map(|t0| (utc as f64 - t0 as f64) * 1e-9);
    let mut phase_start = serde_json::Map::new();
    let mut aborts = Vec::new();
    if let Some(c) = client {
        for (t, to, abort) in &c.transitions {
            phase_start.entry(to.clone()).or_insert(json!(t));
            if let Some(why) = abort {
                aborts.push(json!({"t_s": t, "reason": why, "to": to}));
            }
        }
    }
    let td = judge.touchdown;
    json!({
        "controller": a.uav.map(|c| c.law().name()),
        "seed": a.seed,
        "velocity_feed": !a.no_velocity_feed,
        "docking_signal": !a.hold_d0,
        "start": {"x_m": start.x_m, "y_m": start.y_m, "yaw_deg": start.yaw_rad.to_degrees()},
        "landed": verdict == Verdict::Landed,
        "outcome": outcome,
        "why": judge.crashed.clone().or(judge.missed.clone()),
        "client_outcome": client.map(|c| c.outcome.clone()),
        "takeoff_s": takeoff.map(|t| (t as f64 - sim_start_utc_ns as f64) * 1e-9),
        // The client's clock of the take-off (UTC ns), to place the phases on a recording.
        "takeoff_utc_ns": takeoff,
        "phase_start_s": phase_start,
        "aborts": aborts,
        "touchdown_s": judge.touchdown_utc_ns.and_then(since_takeoff),
        "touchdown_on": td.map(|t| t.what),
        "touchdown_offset_m": td.map(|t| t.offset_m),
        "touchdown_rel_vel_mps": td.map(|t| t.rel_vel_mps),
        "plate_tilt_deg": td.map(|t| t.plate_tilt_deg),
        "all_feet_on_plate": judge.all_feet_on_plate_s.is_some(),
        "stayed_idle_on_plate_s": himha::plant::uav_judge::STAY_S,
        "touchdown_speed_bound_mps": himha::plant::uav_judge::TOUCHDOWN_SPEED_MAX_MPS,
        "safety_at_landing": client.map(|c| c.safety_at_landing.clone()),
        "link": client.map(|c| json!({
            "imu_received": c.counts["imu_received"],
            "velocity_received": c.counts["velocity_received"],
            "status_received": c.counts["status_received"],
            "requests_sent": c.counts["requests_sent"],
        })),
        "client_counts": client.map(|c| c.counts.clone()),
        "end": judge.last.map(|t| json!({
            "uav_pos_m": t.pos_m,
            "plate_pos_m": t.plate_pos_m,
            "feet": t.feet,
            "in_plate_frame_m": t.in_plate_frame(t.pos_m),
        })),
    })
}
