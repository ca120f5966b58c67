//! `himha record` and `himha plot`.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

use anyhow::{Context, bail};
use clap::Args;

use crate::config::Config;
use crate::control::signals;
use crate::record::mcap::Compression;
use crate::record::recorder::{RecordOptions, RecorderSettings};

/// `himha record`.
#[derive(Debug, Args)]
pub struct RecordArgs {
    /// Take `[record]`, the instance and the robot's limits from this file.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// The IPC instance of the running service (default: ipc.instance, "himha").
    #[arg(long)]
    pub instance: Option<String>,
    /// Directory for the files (default: record.dir of --config, else ./recordings).
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// Stop after this many seconds.
    #[arg(long, value_name = "S")]
    pub duration: Option<f64>,
    /// Wait this long for the service to appear.
    #[arg(long, value_name = "S", default_value_t = 10.0)]
    pub wait: f64,
    /// End once the service has been silent this long (0 = keep waiting for it to come back).
    #[arg(long, value_name = "S", default_value_t = 2.0)]
    pub idle_exit: f64,
    /// Start a new file beyond this size (overrides record.max_file_size_mb).
    #[arg(long, value_name = "MB")]
    pub max_file_mb: Option<f64>,
    /// Start a new file after this long (overrides record.max_file_duration_s).
    #[arg(long, value_name = "S")]
    pub max_file_s: Option<f64>,
    /// "lz4" or "none" (overrides record.compression).
    #[arg(long)]
    pub compression: Option<String>,
}

/// `himha plot`.
#[derive(Debug, Args)]
pub struct PlotArgs {
    /// An MCAP recording made by `himha record`.
    pub file: PathBuf,
    /// Directory for the PNG figures.
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
}

pub fn record(args: RecordArgs) -> anyhow::Result<i32> {
    let mut cfg = match &args.config {
        Some(p) => Config::load(p)?,
        None => {
            let mut c = Config::default();
            c.record.dir = PathBuf::from("recordings");
            c
        }
    };
    if let Some(i) = &args.instance {
        cfg.ipc.instance = i.clone();
    }
    if let Some(v) = args.max_file_mb {
        cfg.record.max_file_size_mb = v;
    }
    if let Some(v) = args.max_file_s {
        cfg.record.max_file_duration_s = v;
    }
    if let Some(v) = &args.compression {
        cfg.record.compression = v.clone();
    }
    cfg.validate()
        .map_err(|p| anyhow::anyhow!("invalid after command-line options:\n{p}"))?;
    let mut settings = RecorderSettings::from_config(&cfg);
    if let Some(out) = &args.out {
        settings.dir = out.clone();
    }
    debug_assert!(Compression::from_config(&cfg.record.compression).is_some());
    for (name, v) in [("--wait", args.wait), ("--idle-exit", args.idle_exit)] {
        if !(v.is_finite() && v >= 0.0) {
            bail!("{name} {v}: expected seconds ≥ 0");
        }
    }
    if let Some(d) = args.duration
        && !(d.is_finite() && d > 0.0)
    {
        bail!("--duration {d}: expected seconds > 0");
    }
    signals::install();
    let opts = RecordOptions {
        wait_for_service: Some(Duration::from_secs_f64(args.wait)),
        exit_when_idle: (args.idle_exit > 0.0).then(|| Duration::from_secs_f64(args.idle_exit)),
        duration: args.duration.map(Duration::from_secs_f64),
        stop: Arc::new(AtomicBool::new(false)),
        honour_signals: true,
    };
    let report = crate::record::record(&settings, &opts)
        .with_context(|| format!("recording instance {:?}", settings.instance))?;
    print!("{report}");
    Ok(0)
}

pub fn plot(args: PlotArgs) -> anyhow::Result<i32> {
    let figures = crate::record::plot::plot_recording(&args.file, &args.out)?;
    for f in figures {
        println!("{}", f.display());
    }
    // A simulated plant's recording carries the truth: the estimate's error is a number.
    if let Some(e) = crate::record::plot::Series::read(&args.file)?.velocity_error() {
        println!("{e}");
    }
    Ok(0)
}
