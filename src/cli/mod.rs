//! The command line's parts, one module per command group (the way cargo keeps one file per
//! subcommand); `main.rs` holds the argument table and dispatches here.

pub mod plant;
pub mod replay;
pub mod request;
pub mod service;
pub mod sim;
pub mod status;
pub mod summary;
pub mod uav;
pub mod wire;

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

use anyhow::Result;
use clap::Args;

use himha::config::Config;
use himha::control::service::ServiceOptions;

#[derive(Args, Clone)]
pub struct Overrides {
    /// The robot's address, HOST:PORT (overrides robot.address).
    #[arg(long, value_name = "HOST:PORT")]
    pub robot: Option<SocketAddr>,
    /// Our local socket, HOST:PORT (overrides robot.bind).
    #[arg(long, value_name = "HOST:PORT")]
    pub bind: Option<SocketAddr>,
    /// The IPC instance name (overrides ipc.instance).
    #[arg(long)]
    pub instance: Option<String>,
    /// Run everything but send only damping frames.
    #[arg(long)]
    pub dry_run: bool,
    /// Zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7447 (replaces link.listen).
    #[arg(long, value_name = "ENDPOINT")]
    pub zenoh_listen: Vec<String>,
    /// Zenoh endpoint to connect to (replaces link.connect).
    #[arg(long, value_name = "ENDPOINT")]
    pub zenoh_connect: Vec<String>,
    /// Do not start the UAV link.
    #[arg(long)]
    pub no_link: bool,
}

#[derive(Args, Clone)]
pub struct InstanceArg {
    /// The IPC instance of the running service.
    #[arg(long, default_value = "himha")]
    pub instance: String,
}

impl Overrides {
    pub fn none() -> Overrides {
        Overrides {
            robot: None,
            bind: None,
            instance: None,
            dry_run: false,
            zenoh_listen: Vec::new(),
            zenoh_connect: Vec::new(),
            no_link: false,
        }
    }
}

/// The file as given, or beside the sources when started elsewhere (`cargo run` from a subfolder).
pub fn find_config(path: &Path) -> PathBuf {
    if path.exists() || path.is_absolute() {
        return path.to_owned();
    }
    let beside = Path::new(env!("CARGO_MANIFEST_DIR")).join(path);
    if beside.exists() {
        beside
    } else {
        path.to_owned()
    }
}

pub fn load_config(path: &Path, over: &Overrides) -> Result<Config> {
    let mut cfg = Config::load(&find_config(path))?;
    if let Some(r) = over.robot {
        cfg.robot.address = r;
    }
    if let Some(b) = over.bind {
        cfg.robot.bind = b;
    }
    if let Some(i) = &over.instance {
        cfg.ipc.instance = i.clone();
    }
    if over.dry_run {
        cfg.safety.dry_run = true;
    }
    if !over.zenoh_listen.is_empty() {
        cfg.link.listen = over.zenoh_listen.clone();
    }
    if !over.zenoh_connect.is_empty() {
        cfg.link.connect = over.zenoh_connect.clone();
    }
    if over.no_link {
        cfg.link.enabled = false;
    }
    // Like every path in the file, the zenoh settings file is relative to the file.
    cfg.link.zenoh_config = cfg.link.zenoh_config.as_deref().map(|p| cfg.resolve(p));
    cfg.validate().map_err(|p| {
        anyhow::anyhow!(
            "{}: invalid after command-line overrides:\n{p}",
            path.display()
        )
    })?;
    Ok(cfg)
}

pub fn options(cfg: &Config, duration_s: Option<f64>) -> ServiceOptions {
    ServiceOptions {
        instance: cfg.ipc.instance.clone(),
        duration: duration_s.map(Duration::from_secs_f64),
        stop: Arc::new(AtomicBool::new(false)),
    }
}
