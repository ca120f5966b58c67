//! `himha`: the service and its command line. This file is the table of contents: the
//! arguments of every subcommand and where it is implemented (`src/cli/`, one module per
//! command group). Each subcommand is a thin shell over the library.

mod cli;

use std::net::SocketAddr;
use std::path::PathBuf;

use anyhow::Result;
use clap::{Parser, Subcommand, ValueEnum};

use himha::config::PlantPhysics;
use himha::ipc::types::kind;

use cli::request::{request, walk};
use cli::sim::Script;
use cli::{InstanceArg, Overrides};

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
    /// The service plus a plant (stub or MuJoCo) on loopback, with a scripted session and a summary.
    Sim {
        #[arg(long, value_name = "FILE", default_value = "config/sim.toml")]
        config: PathBuf,
        #[command(flatten)]
        over: Overrides,
        /// Default 14 s, 45 s with --uav.
        #[arg(long, value_name = "S")]
        duration: Option<f64>,
        /// `demo` stands, walks, docks and sits; `none` waits for CLI commands. With --uav
        /// the robot stands and walks, and the UAV docks.
        #[arg(long, value_enum, default_value_t = Script::Demo)]
        script: Script,
        #[command(flatten)]
        plant: cli::sim::PlantArgs,
        /// A docking run: the UAV (cli/uav.rs).
        #[command(flatten)]
        uav: cli::uav::SimUavArgs,
        /// Write the run's summary as JSON to this file.
        #[arg(long, value_name = "FILE")]
        summary_json: Option<PathBuf>,
    },
    /// A plant alone: the robot's side of the protocol on robot.address.
    Plant {
        #[arg(long, value_name = "FILE")]
        config: PathBuf,
        /// Listen here instead of robot.address.
        #[arg(long, value_name = "HOST:PORT")]
        bind: Option<SocketAddr>,
        /// The physics (overrides plant.physics).
        #[arg(long, value_enum)]
        physics: Option<PlantPhysics>,
        /// The MuJoCo scene (overrides plant.mujoco.scene).
        #[arg(long, value_name = "NAME")]
        scene: Option<String>,
        /// The IPC instance the ground truth is published under (overrides ipc.instance).
        #[arg(long)]
        instance: Option<String>,
    },
    /// The MJCF of a MuJoCo scene (the model file with the scene's terrain), for tools.
    Scene {
        /// flat, slope:<deg>, stairs:<step cm>, track:stairs, track:slopes.
        name: String,
        /// Take plant.mujoco.model from this file (default: assets/aliengo/aliengo.xml).
        #[arg(long, value_name = "FILE")]
        config: Option<PathBuf>,
        /// Write here instead of stdout.
        #[arg(long, value_name = "FILE")]
        out: Option<PathBuf>,
        /// Add the quadrotor (PX4 Iris) standing on the ground here: X,Y or X,Y,YAW_DEG.
        #[arg(long, value_name = "X,Y[,YAW]", allow_hyphen_values = true)]
        uav: Option<String>,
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
    /// The UAV side: a bench tool (request docking, print what arrives, check the Safety
    /// Period), or `himha uav fly`, the reference client that flies the simulated UAV.
    Uav(UavCmd),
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

#[derive(clap::Args)]
#[command(args_conflicts_with_subcommands = true)]
struct UavCmd {
    #[command(subcommand)]
    fly: Option<UavSub>,
    #[command(flatten)]
    bench: himha::link::cli::UavArgs,
}

#[derive(Subcommand)]
enum UavSub {
    /// Fly the simulated UAV onto the robot's plate (src/cli/uav.rs).
    Fly(cli::uav::FlyArgs),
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
        } => cli::service::run(&config, &over, duration),
        Cmd::Sim {
            config,
            over,
            duration,
            script,
            plant,
            uav,
            summary_json,
        } => cli::sim::sim(
            &config,
            &over,
            duration.unwrap_or(if uav.uav.is_some() { 45.0 } else { 14.0 }),
            script,
            &plant,
            &uav,
            summary_json.as_deref(),
        ),
        Cmd::Plant {
            config,
            bind,
            physics,
            scene,
            instance,
        } => cli::plant::plant(
            &config,
            bind,
            &cli::sim::PlantArgs {
                plant: physics,
                scene,
            },
            instance,
        ),
        Cmd::Scene {
            name,
            config,
            out,
            uav,
        } => cli::plant::scene_xml(&name, config.as_deref(), out.as_deref(), uav.as_deref()),
        Cmd::Wire {
            cmd: WireCmd::Decode { file },
        } => cli::wire::decode(&file),
        Cmd::Replay {
            config,
            frames,
            pcap,
            mcap,
            out,
            command,
            docking,
        } => cli::replay::replay(
            &config,
            cli::replay::Sources { frames, pcap, mcap },
            &out,
            &command,
            docking,
        ),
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
        Cmd::Status { json, watch, inst } => cli::status::status(&inst.instance, json, watch),
        Cmd::Link(a) => himha::link::cli::link(a),
        Cmd::Uav(UavCmd {
            fly: Some(UavSub::Fly(a)),
            ..
        }) => cli::uav::fly(a),
        Cmd::Uav(UavCmd { fly: None, bench }) => himha::link::cli::uav(bench),
        Cmd::Record(a) => himha::record::cli::record(a),
        Cmd::Plot(a) => himha::record::cli::plot(a),
    }
}
