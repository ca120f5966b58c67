//! `himha link` and `himha uav`.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use anyhow::{Context, Result};
use clap::{Args, ValueEnum};

use crate::config::{Config, LinkConfig};
use crate::control::signals;
use crate::link::calm::{CalmParams, decimal};
use crate::link::uav::{self, DockPlan, UavOptions};

/// `himha link`: the link as a process of its own.
#[derive(Debug, Args)]
pub struct LinkArgs {
    /// The service's configuration (the [link] and [ipc] sections are used).
    #[arg(long, value_name = "FILE")]
    pub config: PathBuf,
    /// The IPC instance of the service (overrides ipc.instance).
    #[arg(long)]
    pub instance: Option<String>,
    /// Zenoh endpoint to listen on (replaces link.listen).
    #[arg(long, value_name = "ENDPOINT")]
    pub zenoh_listen: Vec<String>,
    /// Zenoh endpoint to connect to (replaces link.connect).
    #[arg(long, value_name = "ENDPOINT")]
    pub zenoh_connect: Vec<String>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum DockArg {
    On,
    Off,
    Cycle,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ZenohMode {
    Peer,
    Client,
}

/// `himha uav`: a UAV-side bench tool.
#[derive(Debug, Args)]
pub struct UavArgs {
    /// Zenoh endpoint of the robot (or a router), e.g. tcp/192.168.1.10:7447. Repeatable.
    #[arg(long, value_name = "ENDPOINT", default_value = "tcp/127.0.0.1:7447")]
    pub connect: Vec<String>,
    /// Also listen here (none by default).
    #[arg(long, value_name = "ENDPOINT")]
    pub listen: Vec<String>,
    #[arg(long, value_enum, default_value_t = ZenohMode::Peer)]
    pub mode: ZenohMode,
    /// This UAV's zenoh json5 (its TLS certificate and key for mutual TLS).
    #[arg(long, value_name = "FILE")]
    pub zenoh_config: Option<PathBuf>,
    /// Take keys and Safety-Period defaults from this himha configuration's [link].
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Ask for docking: on (refresh the lease), off, or cycle on/off.
    #[arg(long, value_enum)]
    pub dock: Option<DockArg>,
    /// Requests per second (the lease must be refreshed well within link.lease_s).
    #[arg(long, value_name = "HZ", default_value_t = 5.0)]
    pub refresh_hz: f64,
    #[arg(long, value_name = "S", default_value_t = 4.0)]
    pub cycle_on_s: f64,
    #[arg(long, value_name = "S", default_value_t = 2.0)]
    pub cycle_off_s: f64,
    #[arg(long, value_name = "S", default_value_t = 10.0)]
    pub duration: f64,
    /// One JSON object per line: every message, every verdict change, the summary.
    #[arg(long)]
    pub json: bool,
    /// Safety Period window T_s (default link.calm_window_s).
    #[arg(long, value_name = "S")]
    pub calm_window_s: Option<f64>,
    /// Calm bound ε_t (default link.calm_bound).
    #[arg(long, value_name = "X")]
    pub calm_bound: Option<f64>,
    #[arg(long, value_name = "W")]
    pub calm_w_omega: Option<f64>,
    #[arg(long, value_name = "W")]
    pub calm_w_roll: Option<f64>,
    #[arg(long, value_name = "W")]
    pub calm_w_pitch: Option<f64>,
    /// Data older than this counts as lost (not ready).
    #[arg(long, value_name = "MS", default_value_t = 200.0)]
    pub max_age_ms: f64,
}

fn load(path: &Path) -> Result<Config> {
    Config::load(path).with_context(|| format!("{}", path.display()))
}

pub fn link(args: LinkArgs) -> Result<i32> {
    let mut cfg = load(&args.config)?;
    if let Some(i) = args.instance {
        cfg.ipc.instance = i;
    }
    if !args.zenoh_listen.is_empty() {
        cfg.link.listen = args.zenoh_listen;
    }
    if !args.zenoh_connect.is_empty() {
        cfg.link.connect = args.zenoh_connect;
    }
    cfg.validate().map_err(|p| {
        anyhow::anyhow!(
            "{}: invalid after command-line overrides:\n{p}",
            args.config.display()
        )
    })?;
    // Relative to the configuration file, like every other path in it.
    cfg.link.zenoh_config = cfg.link.zenoh_config.as_deref().map(|p| cfg.resolve(p));
    signals::install();
    let stop = Arc::new(AtomicBool::new(false));
    let handle =
        crate::link::spawn(&cfg.link, &cfg.ipc.instance, Arc::clone(&stop)).context("UAV link")?;
    while !signals::received() && !handle.is_finished() {
        std::thread::sleep(Duration::from_millis(50));
    }
    stop.store(true, Ordering::Relaxed);
    let report = handle
        .join()
        .map_err(|_| anyhow::anyhow!("the link thread panicked"))?;
    // A closed stdout (a killed pipe) is no reason to fail at the very end.
    let _ = writeln!(std::io::stdout(), "{report}");
    Ok(0)
}

fn options(a: &UavArgs, link: &LinkConfig) -> UavOptions {
    let max_age = Duration::from_secs_f64(a.max_age_ms.max(1.0) * 1e-3);
    UavOptions {
        mode: match a.mode {
            ZenohMode::Peer => "peer".into(),
            ZenohMode::Client => "client".into(),
        },
        listen: a.listen.clone(),
        connect: a.connect.clone(),
        zenoh_config: a.zenoh_config.clone(),
        request_key: link.request_key.clone(),
        imu_key: link.imu_key.clone(),
        velocity_key: link.velocity_key.clone(),
        status_key: link.status_key.clone(),
        dock: a.dock.map(|d| match d {
            DockArg::On => DockPlan::On,
            DockArg::Off => DockPlan::Off,
            DockArg::Cycle => DockPlan::Cycle {
                on_s: a.cycle_on_s.max(0.1),
                off_s: a.cycle_off_s.max(0.1),
            },
        }),
        refresh_hz: a.refresh_hz,
        duration: Duration::from_secs_f64(a.duration.max(0.0)),
        calm: CalmParams {
            window_s: a.calm_window_s.unwrap_or(decimal(link.calm_window_s)),
            w_omega: a.calm_w_omega.unwrap_or(decimal(link.calm_w_omega)),
            w_roll: a.calm_w_roll.unwrap_or(decimal(link.calm_w_roll)),
            w_pitch: a.calm_w_pitch.unwrap_or(decimal(link.calm_w_pitch)),
            bound: a.calm_bound.unwrap_or(decimal(link.calm_bound)),
            max_gap_s: max_age.as_secs_f64(),
        },
        max_age,
        json: a.json,
    }
}

/// Exit 0 when messages arrived, 2 when nothing did.
pub fn uav(args: UavArgs) -> Result<i32> {
    let link = match &args.config {
        Some(p) => load(p)?.link,
        None => LinkConfig::default(),
    };
    if link.key_style == "rmw_zenoh" {
        anyhow::bail!(
            "himha uav speaks the plain key style only; a ROS 2 UAV with rmw_zenoh uses ros2 topic echo / pub (docs/uav-link.md)"
        );
    }
    if !(args.refresh_hz > 0.0 && args.refresh_hz.is_finite()) {
        anyhow::bail!("--refresh-hz must be positive");
    }
    let o = options(&args, &link);
    signals::install();
    let mut stdout = std::io::stdout().lock();
    let summary = uav::run(&o, &signals::received, &mut stdout).context("himha uav")?;
    println!("{}", summary.render(&o, o.json));
    Ok(if summary.imu.count + summary.status.count > 0 {
        0
    } else {
        2
    })
}
