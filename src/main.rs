//! `himha`: the service and its command line. Each subcommand is a thin shell over the library.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand, ValueEnum};
use serde_json::json;

use himha::config::Config;
use himha::control::service::{RunSummary, ServiceOptions, run_service};
use himha::control::{Mode, TripCause, signals};
use himha::ipc::service::{self as ipcsvc, IpcError};
use himha::ipc::types::{CommandMsg, LocoState, kind};
use himha::plant::PlantHandle;
use himha::policy::OnnxPolicy;
use himha::robot::joints::SDK_JOINT_NAMES;
use himha::robot::wire::{
    LOWCMD_LEN, LOWSTATE_LEN, LowCmd, LowState, OLD_FIRMWARE_STATE_LEN, crc32_frame,
};

#[derive(Parser)]
#[command(
    name = "himha",
    version,
    about = "Aliengo landing platform: HIM-HA policy loop, safety, IPC, UAV link"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Args, Clone)]
struct Overrides {
    /// The robot's address, HOST:PORT (overrides robot.address).
    #[arg(long, value_name = "HOST:PORT")]
    robot: Option<SocketAddr>,
    /// Our local socket, HOST:PORT (overrides robot.bind).
    #[arg(long, value_name = "HOST:PORT")]
    bind: Option<SocketAddr>,
    /// The IPC instance name (overrides ipc.instance).
    #[arg(long)]
    instance: Option<String>,
    /// Run everything but send only damping frames.
    #[arg(long)]
    dry_run: bool,
    /// Zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7447 (replaces link.listen).
    #[arg(long, value_name = "ENDPOINT")]
    zenoh_listen: Vec<String>,
    /// Zenoh endpoint to connect to (replaces link.connect).
    #[arg(long, value_name = "ENDPOINT")]
    zenoh_connect: Vec<String>,
    /// Do not start the UAV link.
    #[arg(long)]
    no_link: bool,
}

#[derive(Args, Clone)]
struct InstanceArg {
    /// The IPC instance of the running service.
    #[arg(long, default_value = "himha")]
    instance: String,
}

#[derive(Subcommand)]
enum Cmd {
    /// Run the service against the robot (or a plant) until Ctrl-C.
    Run {
        #[arg(long, value_name = "FILE")]
        config: PathBuf,
        #[command(flatten)]
        over: Overrides,
        /// Stop after this many seconds.
        #[arg(long, value_name = "S")]
        duration: Option<f64>,
    },
    /// The service plus the stub leg plant on loopback, with a scripted session and a summary.
    Sim {
        #[arg(long, value_name = "FILE", default_value = "config/sim.toml")]
        config: PathBuf,
        #[command(flatten)]
        over: Overrides,
        #[arg(long, value_name = "S", default_value_t = 14.0)]
        duration: f64,
        /// `demo` stands, walks, docks and sits; `none` waits for CLI commands.
        #[arg(long, value_enum, default_value_t = Script::Demo)]
        script: Script,
    },
    /// The stub leg plant alone: the robot's side of the protocol on robot.address.
    Plant {
        #[arg(long, value_name = "FILE")]
        config: PathBuf,
        /// Listen here instead of robot.address.
        #[arg(long, value_name = "HOST:PORT")]
        bind: Option<SocketAddr>,
    },
    /// Wire frame tools.
    Wire {
        #[command(subcommand)]
        cmd: WireCmd,
    },
    /// Run the policy pipeline offline over recorded state frames.
    Replay {
        #[arg(long, value_name = "FILE")]
        config: PathBuf,
        /// Concatenated 771-byte LowState frames.
        #[arg(
            long,
            value_name = "FILE",
            conflicts_with_all = ["pcap", "mcap"],
            required_unless_present_any = ["pcap", "mcap"]
        )]
        frames: Option<PathBuf>,
        /// A pcap capture of the robot's UDP traffic.
        #[arg(long, value_name = "FILE", conflicts_with = "mcap")]
        pcap: Option<PathBuf>,
        /// An MCAP recording made by `himha record`.
        #[arg(long, value_name = "FILE")]
        mcap: Option<PathBuf>,
        #[arg(long, value_name = "FILE")]
        out: PathBuf,
        /// Velocity command VX,VY,WZ.
        #[arg(long, value_name = "VX,VY,WZ", default_value = "0,0,0")]
        command: String,
        #[arg(long, value_name = "0|1", default_value_t = 0)]
        docking: u8,
    },
    /// Stand up to the default pose.
    Stand(InstanceArg),
    /// Walk with a velocity command (from a stand, or while walking or docking).
    Walk {
        #[arg(long, default_value_t = 0.0, allow_hyphen_values = true)]
        vx: f32,
        #[arg(long, default_value_t = 0.0, allow_hyphen_values = true)]
        vy: f32,
        #[arg(long, default_value_t = 0.0, allow_hyphen_values = true)]
        wz: f32,
        /// Walk this long, then back to zero. The command runs in the foreground, renewed
        /// every 0.1 s: Ctrl-C stops the robot within `command.timeout_s`.
        #[arg(long = "for", value_name = "S", default_value_t = 1.0)]
        hold_s: f32,
        #[command(flatten)]
        inst: InstanceArg,
    },
    /// Docking mode on (level torso, D = 1) or off.
    Dock {
        #[arg(value_enum)]
        state: OnOff,
        /// Lease in seconds (default: link.lease_s of the service).
        #[arg(long)]
        lease: Option<f32>,
        #[command(flatten)]
        inst: InstanceArg,
    },
    /// Sit down, then damp.
    Sit(InstanceArg),
    /// Software e-stop: damping, latched until `clear`.
    Damp(InstanceArg),
    /// Clear a latched safety trip (the robot stays in Damping).
    Clear(InstanceArg),
    /// The UAV link alone (zenoh <-> the service's IPC).
    Link(himha::link::cli::LinkArgs),
    /// A UAV-side bench tool: request docking, print what arrives, check the Safety Period.
    Uav(himha::link::cli::UavArgs),
    /// Record the service's state to MCAP.
    Record(himha::record::cli::RecordArgs),
    /// PNG figures from an MCAP recording.
    Plot(himha::record::cli::PlotArgs),
    /// Show the service's state.
    Status {
        #[arg(long)]
        json: bool,
        #[arg(long)]
        watch: bool,
        #[command(flatten)]
        inst: InstanceArg,
    },
}

#[derive(Subcommand)]
enum WireCmd {
    /// Print one raw frame (610 or 771 bytes, by length) as JSON.
    Decode { file: PathBuf },
}

#[derive(Clone, Copy, ValueEnum)]
enum OnOff {
    On,
    Off,
}

#[derive(Clone, Copy, PartialEq, ValueEnum)]
enum Script {
    Demo,
    None,
}

fn main() {
    let filter = tracing_subscriber::EnvFilter::try_from_env("HIMHA_LOG")
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    let code = match real_main() {
        Ok(code) => code,
        Err(e) => {
            eprintln!("himha: {e:#}");
            1
        }
    };
    std::process::exit(code);
}

fn real_main() -> Result<i32> {
    let cli = Cli::parse();
    match cli.cmd {
        Cmd::Run {
            config,
            over,
            duration,
        } => {
            let cfg = load_config(&config, &over)?;
            signals::install();
            let link = start_link(&cfg)?;
            let recorder = start_recorder(&cfg)?;
            let summary = run_service(&cfg, options(&cfg, duration));
            stop_link(link);
            stop_recorder(recorder);
            print_summary(&summary?);
            Ok(0)
        }
        Cmd::Sim {
            config,
            over,
            duration,
            script,
        } => sim(&config, &over, duration, script),
        Cmd::Plant { config, bind } => {
            let cfg = load_config(&config, &Overrides::none())?;
            signals::install();
            let addr = bind.unwrap_or(cfg.robot.address);
            let plant = PlantHandle::spawn(&cfg.plant, addr)
                .with_context(|| format!("stub plant: cannot bind {addr}"))?;
            tracing::info!("stub plant listening on {}", plant.addr());
            while !signals::received() {
                std::thread::sleep(Duration::from_millis(50));
            }
            let s = plant.status();
            println!(
                "plant: {} commands, {} replies, {} rejected commands",
                s.commands, s.replies, s.rejected_commands
            );
            Ok(0)
        }
        Cmd::Wire {
            cmd: WireCmd::Decode { file },
        } => {
            let data = std::fs::read(&file).with_context(|| format!("{}", file.display()))?;
            println!("{}", serde_json::to_string_pretty(&decode_json(&data)?)?);
            Ok(0)
        }
        Cmd::Replay {
            config,
            frames,
            pcap,
            mcap,
            out,
            command,
            docking,
        } => {
            let cfg = load_config(&config, &Overrides::none())?;
            let command = parse_command(&command)?;
            let frames = match (frames, pcap, mcap) {
                (Some(f), _, _) => himha::replay::frames_from_raw(&f)?,
                (None, Some(p), _) => himha::replay::frames_from_pcap(&p)?,
                (None, None, Some(m)) => himha::record::frames_from_mcap(&m)?,
                (None, None, None) => bail!("give --frames, --pcap or --mcap"),
            };
            let (engine, contract) = OnnxPolicy::load(&cfg.resolve(&cfg.policy.model), &cfg)?;
            let file = std::fs::File::create(&out).with_context(|| format!("{}", out.display()))?;
            let mut w = std::io::BufWriter::new(file);
            let n = himha::replay::replay(
                &cfg,
                engine,
                contract,
                &frames,
                command,
                docking != 0,
                &mut w,
            )?;
            std::io::Write::flush(&mut w)?;
            println!(
                "replayed {} frames: {n} policy steps -> {}",
                frames.len(),
                out.display()
            );
            Ok(0)
        }
        Cmd::Stand(i) => request(&i.instance, kind::STAND, [0.0; 4]),
        Cmd::Walk {
            vx,
            vy,
            wz,
            hold_s,
            inst,
        } => walk(&inst.instance, [vx, vy, wz], hold_s),
        Cmd::Dock { state, lease, inst } => match state {
            OnOff::On => request(
                &inst.instance,
                kind::DOCK_ON,
                [lease.unwrap_or(0.0), 0.0, 0.0, 0.0],
            ),
            OnOff::Off => request(&inst.instance, kind::DOCK_OFF, [0.0; 4]),
        },
        Cmd::Sit(i) => request(&i.instance, kind::SIT, [0.0; 4]),
        Cmd::Damp(i) => request(&i.instance, kind::DAMP, [0.0; 4]),
        Cmd::Clear(i) => request(&i.instance, kind::CLEAR, [0.0; 4]),
        Cmd::Status { json, watch, inst } => status(&inst.instance, json, watch),
        Cmd::Link(a) => himha::link::cli::link(a),
        Cmd::Uav(a) => himha::link::cli::uav(a),
        Cmd::Record(a) => himha::record::cli::record(a),
        Cmd::Plot(a) => himha::record::cli::plot(a),
    }
}

impl Overrides {
    fn none() -> Overrides {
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
fn find_config(path: &Path) -> PathBuf {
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

fn load_config(path: &Path, over: &Overrides) -> Result<Config> {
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

fn options(cfg: &Config, duration_s: Option<f64>) -> ServiceOptions {
    ServiceOptions {
        instance: cfg.ipc.instance.clone(),
        duration: duration_s.map(Duration::from_secs_f64),
        stop: Arc::new(AtomicBool::new(false)),
    }
}

type LinkThread = (
    Arc<AtomicBool>,
    std::thread::JoinHandle<himha::link::LinkReport>,
);

/// Starts the UAV link beside the service when the configuration enables it.
fn start_link(cfg: &Config) -> Result<Option<LinkThread>> {
    if !cfg.link.enabled {
        return Ok(None);
    }
    let stop = Arc::new(AtomicBool::new(false));
    let handle = himha::link::spawn(&cfg.link, &cfg.ipc.instance, Arc::clone(&stop))
        .context("UAV link (disable it with --no-link or link.enabled = false)")?;
    Ok(Some((stop, handle)))
}

fn stop_link(link: Option<LinkThread>) {
    if let Some((stop, handle)) = link {
        stop.store(true, std::sync::atomic::Ordering::Relaxed);
        match handle.join() {
            Ok(report) => println!("{report}"),
            Err(_) => println!("UAV link thread panicked"),
        }
    }
}

type RecorderThread = (
    Arc<AtomicBool>,
    std::thread::JoinHandle<Result<himha::record::RecordReport, himha::record::RecordError>>,
);

/// Starts the flight recorder beside the service when `record.enabled`.
fn start_recorder(cfg: &Config) -> Result<Option<RecorderThread>> {
    if !cfg.record.enabled {
        return Ok(None);
    }
    let stop = Arc::new(AtomicBool::new(false));
    let handle = himha::record::spawn(cfg, Arc::clone(&stop)).context("flight recorder")?;
    Ok(Some((stop, handle)))
}

fn stop_recorder(recorder: Option<RecorderThread>) {
    if let Some((stop, handle)) = recorder {
        // The recorder writes what is still queued and closes its file.
        stop.store(true, std::sync::atomic::Ordering::Relaxed);
        match handle.join() {
            Ok(Ok(report)) => print!("{report}"),
            Ok(Err(e)) => println!("recorder: {e}"),
            Err(_) => println!("recorder thread panicked"),
        }
    }
}

fn parse_command(s: &str) -> Result<[f32; 3]> {
    let v: Vec<f32> = s
        .split(',')
        .map(|x| x.trim().parse::<f32>())
        .collect::<Result<_, _>>()
        .with_context(|| format!("--command {s:?}: expected VX,VY,WZ"))?;
    match v[..] {
        [a, b, c] if v.iter().all(|x| x.is_finite()) => Ok([a, b, c]),
        _ => bail!("--command {s:?}: expected three numbers VX,VY,WZ"),
    }
}

/// Sends one request; prints what happened or why not. Exit 0 accepted, 2 refused, 1 no service.
fn request(instance: &str, k: u32, args: [f32; 4]) -> Result<i32> {
    let reply = ipcsvc::request_once(
        instance,
        CommandMsg {
            kind: k,
            source: 0,
            args,
        },
    )?;
    println!("{}", reply.text());
    Ok(if reply.accepted != 0 { 0 } else { 2 })
}

/// Walks in the foreground for `hold_s`, renewing the command; Ctrl-C stops the robot.
fn walk(instance: &str, velocity: [f32; 3], hold_s: f32) -> Result<i32> {
    anyhow::ensure!(
        hold_s.is_finite() && hold_s >= 0.0,
        "--for must be seconds >= 0"
    );
    let end = ipcsvc::walk_for(instance, velocity, hold_s, |r| println!("{}", r.text()))?;
    Ok(match end {
        ipcsvc::WalkEnd::Done => 0,
        ipcsvc::WalkEnd::Refused => 2,
        ipcsvc::WalkEnd::Ended(r) => {
            println!("{}", r.text());
            2
        }
    })
}

fn mode_name(m: u8) -> &'static str {
    Mode::from_u8(m).map_or("?", |m| m.name())
}

fn state_json(s: &LocoState) -> serde_json::Value {
    let trip = TripCause::from_u8(s.trip_cause).map(|c| c.name());
    json!({
        "tick": s.tick,
        "time_s": s.time_ns as f64 * 1e-9,
        "mode": mode_name(s.mode),
        "docking": s.docking,
        "lease_valid": s.lease_valid != 0,
        "lease_expired": s.lease_expired != 0,
        "ramp_done": s.ramp_done != 0,
        "robot_ok": s.robot_ok != 0,
        "state_age_ms": s.state_age_s * 1e3,
        "dry_run": s.dry_run != 0,
        "trip": trip,
        "trip_joint": (s.trip_joint < 12).then(|| SDK_JOINT_NAMES[s.trip_joint as usize]),
        "trip_value": s.trip_value,
        "trips": s.trips,
        "command": s.command,
        "est_vel_mps": s.est_vel_mps,
        "quaternion_wxyz": s.quaternion_wxyz,
        "gyroscope_radps": s.gyroscope_radps,
        "rpy_rad": s.rpy_rad,
        "q_rad": s.q_rad,
        "dq_radps": s.dq_radps,
        "tau_est_nm": s.tau_est_nm,
        "q_target_rad": s.q_target_rad,
        "tau_cmd_nm": s.tau_cmd_nm,
        "policy_steps": s.policy_steps,
        "obs_docking_signal": if s.obs_len >= 46 { Some(s.obs[45]) } else { None },
        "power_w": s.power_w,
        "loop": {"late_ticks": s.late_ticks, "overruns": s.overruns, "compute_us": s.compute_ns as f64 / 1e3,
                 "period_us": s.period_ns as f64 / 1e3, "snapshots_dropped": s.snapshots_dropped},
        "link": {"datagrams": s.datagrams, "accepted": s.accepted, "wrong_length": s.wrong_length,
                 "wrong_level": s.wrong_level, "bad_crc": s.bad_crc, "old_firmware": s.old_firmware,
                 "non_finite": s.non_finite, "bad_quaternion": s.bad_quaternion, "sent": s.sent, "send_errors": s.send_errors},
    })
}

fn status_line(s: &LocoState) -> String {
    let trip = TripCause::from_u8(s.trip_cause)
        .map(|c| format!("  TRIP {} (latched)", c.name()))
        .unwrap_or_default();
    let lease = if s.docking != 0 {
        if s.lease_valid != 0 {
            " lease ok"
        } else {
            " lease EXPIRED (holding, zero velocity)"
        }
    } else {
        ""
    };
    format!(
        "mode {:<10} D={}{lease} robot {} cmd [{:+.2} {:+.2} {:+.2}] est_vel [{:+.2} {:+.2} {:+.2}] m/s  rpy [{:+.3} {:+.3}] rad  steps {}  late {}{trip}",
        mode_name(s.mode),
        s.docking,
        if s.robot_ok != 0 { "ok" } else { "SILENT" },
        s.command[0],
        s.command[1],
        s.command[2],
        s.est_vel_mps[0],
        s.est_vel_mps[1],
        s.est_vel_mps[2],
        s.rpy_rad[0],
        s.rpy_rad[1],
        s.policy_steps,
        s.late_ticks,
    )
}

fn status(instance: &str, as_json: bool, watch: bool) -> Result<i32> {
    if !watch {
        let s = ipcsvc::latest_state(instance, Duration::from_millis(500))?;
        if as_json {
            println!("{}", serde_json::to_string_pretty(&state_json(&s))?);
        } else {
            println!("{}", status_line(&s));
        }
        return Ok(0);
    }
    signals::install();
    let node = ipcsvc::node(instance, &format!("himha_watch_{}", std::process::id()))?;
    let sub = ipcsvc::state_subscriber(&node, instance, 8)?;
    let mut last_print = Instant::now() - Duration::from_secs(1);
    let mut last_seen = Instant::now();
    while !signals::received() {
        let mut latest = None;
        while let Some(s) = sub.receive().map_err(|e| anyhow::anyhow!("{e}"))? {
            latest = Some(*s.payload());
        }
        if let Some(s) = latest {
            last_seen = Instant::now();
            if last_print.elapsed() >= Duration::from_millis(200) {
                last_print = Instant::now();
                if as_json {
                    println!("{}", serde_json::to_string(&state_json(&s))?);
                } else {
                    println!("{}", status_line(&s));
                }
            }
        } else if last_seen.elapsed() > Duration::from_secs(2) {
            return Err(IpcError::NoService(instance.to_owned()).into());
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    Ok(0)
}

fn decode_json(data: &[u8]) -> Result<serde_json::Value> {
    let stored_crc = |at: usize| u32::from_le_bytes(data[at..at + 4].try_into().unwrap());
    match data.len() {
        LOWSTATE_LEN => {
            let crc_ok = crc32_frame(data) == stored_crc(767);
            let mut fixed = data.to_vec();
            let st = match LowState::decode(data) {
                Ok(s) => s,
                Err(_) => {
                    // Show the fields even when the CRC or level is wrong; crc_ok says so.
                    fixed[0] = 0xFF;
                    let crc = crc32_frame(&fixed);
                    fixed[767..].copy_from_slice(&crc.to_le_bytes());
                    LowState::decode(&fixed)?
                }
            };
            let motors: Vec<_> = st
                .motors
                .iter()
                .map(|m| {
                    json!({
                        "mode": m.mode, "q": m.q_rad, "dq": m.dq_radps, "tau_est": m.tau_est_nm,
                        "ddq": m.ddq_raw, "temperature": m.temperature_c,
                    })
                })
                .collect();
            let remote = himha::robot::wire::Remote::decode(&st.wireless_remote);
            Ok(json!({
                "frame": "LowState", "len": data.len(), "level_flag": data[0],
                "crc": format!("0x{:08X}", stored_crc(767)), "crc_ok": crc_ok,
                "imu.quaternion_wxyz": st.imu.quaternion_wxyz,
                "imu.gyroscope": st.imu.gyroscope_radps,
                "imu.accelerometer": st.imu.accelerometer_mps2,
                "imu.rpy": st.imu.rpy_rad,
                "imu.temperature": st.imu.temperature_c,
                "motors": motors,
                "foot_force": st.foot_force,
                "foot_force_est": st.foot_force_est,
                "tick": st.tick,
                "wireless_remote": {"buttons": remote.buttons, "lx": remote.lx, "rx": remote.rx, "ry": remote.ry, "ly": remote.ly},
            }))
        }
        LOWCMD_LEN => {
            let crc_ok = crc32_frame(data) == stored_crc(606);
            let mut fixed = data.to_vec();
            let cmd = match LowCmd::decode(data) {
                Ok(c) => c,
                Err(_) => {
                    fixed[0] = 0xFF;
                    let crc = crc32_frame(&fixed);
                    fixed[606..].copy_from_slice(&crc.to_le_bytes());
                    LowCmd::decode(&fixed)?
                }
            };
            let motors: Vec<_> = cmd.motors.iter().map(|m| json!({
                "mode": m.mode, "q": m.q_rad, "dq": m.dq_radps, "tau": m.tau_nm, "kp": m.kp, "kd": m.kd,
            })).collect();
            Ok(json!({
                "frame": "LowCmd", "len": data.len(), "level_flag": data[0],
                "crc": format!("0x{:08X}", stored_crc(606)), "crc_ok": crc_ok,
                "motors": motors, "led": cmd.led,
            }))
        }
        OLD_FIRMWARE_STATE_LEN => bail!("{}", himha::robot::wire::DecodeError::OldFirmware),
        n => bail!(
            "{n} bytes is neither a LowCmd ({LOWCMD_LEN}) nor a LowState ({LOWSTATE_LEN}) frame"
        ),
    }
}

fn print_summary(s: &RunSummary) {
    let c = &s.counters;
    let l = &s.last;
    println!("\n== himha run summary ==");
    println!(
        "policy: {} inputs = {} steps x {} ({}), metadata {}",
        s.contract.obs_dim * s.contract.history_len,
        s.contract.history_len,
        s.contract.obs_dim,
        if s.contract.with_docking {
            "HIM-HA, with D"
        } else {
            "HIMLoco, no D"
        },
        if s.contract.from_metadata {
            "checked"
        } else {
            "absent (config used)"
        }
    );
    println!(
        "loop: {} ticks at {:.0} Hz, {} late, {} overruns, {} snapshots dropped",
        c.ticks,
        1e6 / s.nominal_period_us,
        c.late_ticks,
        c.overruns,
        c.snapshots_dropped
    );
    let p = |name: &str, x: &himha::control::stats::Percentiles| println!("  {name:<18} {x}");
    p("tick compute", &s.compute);
    p("period", &s.period);
    p("|period - nominal|", &s.jitter);
    println!(
        "robot link: {} datagrams, {} accepted, rejected: {} length, {} level, {} crc, {} non-finite, {} bad quaternion, {} old firmware; {} sent",
        l.datagrams,
        l.accepted,
        l.wrong_length,
        l.wrong_level,
        l.bad_crc,
        l.non_finite,
        l.bad_quaternion,
        l.old_firmware,
        l.sent
    );
    println!(
        "policy steps: {}, last est_vel [{:+.3} {:+.3} {:+.3}] m/s, requests served: {}",
        l.policy_steps, l.est_vel_mps[0], l.est_vel_mps[1], l.est_vel_mps[2], s.requests
    );
    for n in &s.realtime_notes {
        println!("REAL-TIME SETTING REFUSED: {n}");
    }
    println!("events:");
    for e in &s.events {
        println!("  {e}");
    }
    println!(
        "final mode: {}{}",
        mode_name(l.mode),
        TripCause::from_u8(l.trip_cause)
            .map(|c| format!(" (trip {} latched)", c.name()))
            .unwrap_or_default()
    );
}

/// The plant on loopback, the service, and (with `--script demo`) a short session driven over
/// the same IPC the CLI uses.
fn sim(config: &Path, over: &Overrides, duration: f64, script: Script) -> Result<i32> {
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

fn demo_script(instance: &str, stand_s: f64, duration: f64) -> Result<()> {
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
