//! The robot's side of the UDP protocol around any [`Plant`]: answers each valid command with a
//! state frame, like the Aliengo, hands the command to the motors after the configured latency,
//! and injects the configured faults into the replies. Runs on its own thread, keeping the
//! physics in step with the wall clock; tests steer it (tilt, held joints, remote buttons,
//! faults) through [`PlantHandle`]. A plant with a ground truth publishes it on
//! `himha/<instance>/truth` from this thread (iceoryx2 never waits for a reader) and keeps its
//! statistics for the run summary.

use std::collections::VecDeque;
use std::io;
use std::net::{SocketAddr, UdpSocket};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crate::config::{FaultConfig, PlantConfig};
use crate::ipc::service::{self as ipcsvc, TruthPublisher};
use crate::ipc::types::PlantTruth;
use crate::plant::model::{Rng, StandPlant, StandPlantAt};
use crate::plant::uav::{Touch, UavTruth};
use crate::plant::uav_judge::UavJudge;
use crate::plant::uav_sensors::{SensorOut, SensorParams, UavSensors};
use crate::plant::{GroundTruth, Plant, TruthStats};
use crate::robot::wire::{
    LOWSTATE_LEN, LowCmd, LowState, MODE_SERVO, NUM_JOINTS, OLD_FIRMWARE_STATE_LEN, Remote,
};

/// Longest stretch of physics the plant catches up in one go (five control ticks). A longer
/// stall of the plant's own thread means the machine held every process back: the world
/// pauses instead, because replaying it would run that much physics on one stale command (a
/// host-PD torque held with no feedback). A stall of the service alone is simulated as it
/// happens: the plant keeps time while the service is late.
const MAX_CATCH_UP_S: f64 = 0.01;

/// What the plant has seen and done, for tests and the `sim` summary.
#[derive(Debug, Clone, Default)]
pub struct PlantStatus {
    pub q_rad: [f64; NUM_JOINTS],
    pub dq_radps: [f64; NUM_JOINTS],
    pub tau_nm: [f64; NUM_JOINTS],
    pub last_cmd: Option<LowCmd>,
    pub commands: u64,
    /// Commands that asked any joint for torque or position stiffness (damping alone is not).
    pub driving_commands: u64,
    pub rejected_commands: u64,
    pub replies: u64,
    pub dropped: u64,
    pub corrupted: u64,
    pub truncated: u64,
    pub nan_frames: u64,
    pub old_firmware_frames: u64,
    pub silenced: u64,
    /// Commands still on their way to the motors (command latency).
    pub commands_in_flight: usize,
    pub time_s: f64,
    /// The newest ground truth, where the plant has one.
    pub truth: Option<GroundTruth>,
    /// Physics steps taken, and the wall time they took (ns).
    pub physics_steps: u64,
    pub physics_ns: u64,
    /// Stalls of the plant's thread longer than it catches up, and the wall time the world
    /// was paused for them (s).
    pub pauses: u64,
    pub paused_s: f64,
}

/// How a plant thread runs besides its physics.
#[derive(Debug, Clone, Default)]
pub struct PlantOptions {
    /// Publish the ground truth on `himha/<instance>/truth`.
    pub truth_instance: Option<String>,
}

/// What a test may change while the plant runs.
#[derive(Debug, Clone, Default)]
struct Control {
    tilt_deg: Option<(f64, f64)>,
    hold: Vec<(usize, Option<f64>)>,
    faults: Option<FaultConfig>,
    remote: Remote,
}

/// The simulated UAV's side of a plant that has one.
#[derive(Debug, Clone)]
pub struct UavOptions {
    /// The iceoryx2 instance of its sensors and rotors (`ipc::service::uav_instance`).
    pub instance: String,
    pub sensors: SensorParams,
    pub seed: u64,
}

#[derive(Default)]
struct Shared {
    stop: AtomicBool,
    uav: Mutex<UavJudge>,
    control: Mutex<Control>,
    status: Mutex<PlantStatus>,
    stats: Mutex<TruthStats>,
}

/// A running plant.
pub struct PlantHandle {
    addr: SocketAddr,
    describe: String,
    shared: Arc<Shared>,
    thread: Option<JoinHandle<()>>,
}

impl PlantHandle {
    /// Binds `bind` and starts the stub plant (the robot on its stand).
    pub fn spawn(cfg: &PlantConfig, bind: SocketAddr) -> io::Result<PlantHandle> {
        let stand = StandPlantAt {
            plant: StandPlant::new(cfg),
            dt_s: 1.0 / cfg.physics_rate_hz,
        };
        PlantHandle::spawn_plant(stand, cfg, bind, PlantOptions::default())
    }

    /// Binds `bind` and starts the server thread around `plant`.
    pub fn spawn_plant<P: Plant + 'static>(
        plant: P,
        cfg: &PlantConfig,
        bind: SocketAddr,
        opts: PlantOptions,
    ) -> io::Result<PlantHandle> {
        PlantHandle::spawn_plant_with_uav(plant, cfg, bind, opts, None)
    }

    /// [`PlantHandle::spawn_plant`] for a plant with a UAV: its sensors are published and its
    /// rotor commands taken on `uav.instance`, its ground truth published beside the robot's
    /// (`himha/<truth instance>/uav_truth`) and judged ([`PlantHandle::uav_judge`]).
    pub fn spawn_plant_with_uav<P: Plant + 'static>(
        plant: P,
        cfg: &PlantConfig,
        bind: SocketAddr,
        opts: PlantOptions,
        uav: Option<UavOptions>,
    ) -> io::Result<PlantHandle> {
        let socket = UdpSocket::bind(bind)?;
        socket.set_read_timeout(Some(Duration::from_micros(500)))?;
        let addr = socket.local_addr()?;
        let shared = Arc::new(Shared::default());
        let describe = plant.describe();
        let mut runner = Runner::new(plant, cfg, socket, Arc::clone(&shared));
        if let Some(u) = &uav {
            runner.uav = Some(UavSide {
                sensors: UavSensors::new(u.sensors, u.seed),
                out: Vec::with_capacity(8),
                seq: 0,
                truth_seq: 0,
            });
        }
        let thread = std::thread::Builder::new()
            .name("himha-plant".into())
            .spawn(move || {
                // iceoryx2 ports stay on the thread that made them.
                let truth = opts.truth_instance.as_deref().and_then(|i| {
                    TruthOut::new(i)
                        .map_err(|e| tracing::warn!("plant: no ground truth on IPC: {e}"))
                        .ok()
                });
                let uav_io = uav.as_ref().and_then(|u| {
                    UavIo::new(&u.instance, opts.truth_instance.as_deref())
                        .map_err(|e| tracing::warn!("plant: no UAV channels on IPC: {e}"))
                        .ok()
                });
                runner.run(truth.as_ref(), uav_io)
            })?;
        Ok(PlantHandle {
            addr,
            describe,
            shared,
            thread: Some(thread),
        })
    }

    /// What the plant is, for logs.
    pub fn describe(&self) -> &str {
        &self.describe
    }

    /// Statistics of the ground truth so far (empty for a plant without one).
    pub fn truth_stats(&self) -> TruthStats {
        self.shared.stats.lock().unwrap().clone()
    }

    /// The judgement of the UAV's landing so far (empty without a UAV).
    pub fn uav_judge(&self) -> UavJudge {
        self.shared.uav.lock().unwrap().clone()
    }

    /// Where the plant listens (the "robot address").
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    pub fn status(&self) -> PlantStatus {
        self.shared.status.lock().unwrap().clone()
    }

    pub fn set_tilt_deg(&self, roll_deg: f64, pitch_deg: f64) {
        self.shared.control.lock().unwrap().tilt_deg = Some((roll_deg, pitch_deg));
    }

    /// Holds SDK joint `i` at `q_rad` as if by hand (`None` lets go).
    pub fn hold_joint(&self, i: usize, q_rad: Option<f64>) {
        self.shared.control.lock().unwrap().hold.push((i, q_rad));
    }

    pub fn set_faults(&self, faults: FaultConfig) {
        self.shared.control.lock().unwrap().faults = Some(faults);
    }

    /// The handheld remote's state carried in every following state frame.
    pub fn set_remote(&self, remote: Remote) {
        self.shared.control.lock().unwrap().remote = remote;
    }

    /// Stops the thread and waits for it.
    pub fn stop(mut self) {
        self.stop_inner();
    }

    fn stop_inner(&mut self) {
        self.shared.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for PlantHandle {
    fn drop(&mut self) {
        self.stop_inner();
    }
}

/// The ground truth's iceoryx2 side.
struct TruthOut {
    _node: iceoryx2::prelude::Node<iceoryx2::prelude::ipc::Service>,
    publisher: TruthPublisher,
}

impl TruthOut {
    fn new(instance: &str) -> Result<TruthOut, ipcsvc::IpcError> {
        let node = ipcsvc::node(instance, &format!("himha_plant_{}", std::process::id()))?;
        let publisher = ipcsvc::truth_publisher(&node, instance)?;
        Ok(TruthOut {
            _node: node,
            publisher,
        })
    }
}

/// The UAV's channels: sensors out and rotor commands in on the UAV's own instance, its
/// ground truth out on the robot's.
struct UavIo {
    node: iceoryx2::prelude::Node<iceoryx2::prelude::ipc::Service>,
    instance: String,
    odometry: iceoryx2::port::publisher::Publisher<
        iceoryx2::prelude::ipc::Service,
        crate::ipc::types::UavOdometry,
        (),
    >,
    detection: iceoryx2::port::publisher::Publisher<
        iceoryx2::prelude::ipc::Service,
        crate::ipc::types::UavDetection,
        (),
    >,
    /// Opened once the UAV client has created the service.
    motors: Option<
        iceoryx2::port::subscriber::Subscriber<
            iceoryx2::prelude::ipc::Service,
            crate::ipc::types::UavMotors,
            (),
        >,
    >,
    next_open: Instant,
    truth: Option<(
        iceoryx2::prelude::Node<iceoryx2::prelude::ipc::Service>,
        iceoryx2::port::publisher::Publisher<
            iceoryx2::prelude::ipc::Service,
            crate::ipc::types::UavTruthMsg,
            (),
        >,
    )>,
}

impl UavIo {
    fn new(instance: &str, truth_instance: Option<&str>) -> Result<UavIo, ipcsvc::IpcError> {
        let name = format!("himha_uav_plant_{}", std::process::id());
        let node = ipcsvc::node(instance, &name)?;
        let odometry = ipcsvc::uav_publisher(&node, instance, "odometry")?;
        let detection = ipcsvc::uav_publisher(&node, instance, "detection")?;
        let truth = match truth_instance {
            Some(ti) => {
                let n = ipcsvc::node(ti, &name)?;
                let p = ipcsvc::uav_publisher(&n, ti, "uav_truth")?;
                Some((n, p))
            }
            None => None,
        };
        Ok(UavIo {
            node,
            instance: instance.to_owned(),
            odometry,
            detection,
            motors: None,
            next_open: Instant::now(),
            truth,
        })
    }

    /// The newest rotor command, if one came.
    fn take_motors(&mut self) -> Option<[f64; 4]> {
        if self.motors.is_none() && Instant::now() >= self.next_open {
            self.next_open = Instant::now() + Duration::from_millis(100);
            self.motors = ipcsvc::uav_subscriber(&self.node, &self.instance, "motors", 4)
                .ok()
                .flatten();
        }
        let sub = self.motors.as_ref()?;
        let mut newest = None;
        while let Ok(Some(s)) = sub.receive() {
            newest = Some(s.payload().command.map(f64::from));
        }
        newest
    }
}

/// The UAV's sensors and their scratch space.
struct UavSide {
    sensors: UavSensors,
    out: Vec<SensorOut>,
    seq: u64,
    truth_seq: u64,
}

fn utc_now_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

fn touch_code(t: Touch) -> u8 {
    match t {
        Touch::Nothing => 0,
        Touch::Plate => 1,
        Touch::Ground => 2,
        Touch::Robot => 3,
    }
}

struct Runner<P: Plant> {
    uav: Option<UavSide>,
    plant: P,
    socket: UdpSocket,
    shared: Arc<Shared>,
    faults: FaultConfig,
    remote: Remote,
    dt_s: f64,
    rng: Rng,
    start: Instant,
    sim_until: Instant,
    first_cmd_at: Option<Instant>,
    peer: Option<SocketAddr>,
    replies_since_burst: u32,
    burst_left: u32,
    pending: VecDeque<(Instant, Vec<u8>, SocketAddr)>,
    /// Commands on their way to the motors, with the (wall-clock) time they arrive there.
    in_flight: VecDeque<(Instant, LowCmd)>,
    command_latency: Duration,
    truth_period_s: f64,
    next_truth_s: f64,
    truth_seq: u64,
    status: PlantStatus,
}

impl<P: Plant> Runner<P> {
    fn new(plant: P, cfg: &PlantConfig, socket: UdpSocket, shared: Arc<Shared>) -> Runner<P> {
        let now = Instant::now();
        Runner {
            uav: None,
            dt_s: plant.dt_s(),
            plant,
            socket,
            shared,
            faults: cfg.faults.clone(),
            remote: Remote::default(),
            rng: Rng::new(cfg.seed.wrapping_add(17)),
            start: now,
            sim_until: now,
            first_cmd_at: None,
            peer: None,
            replies_since_burst: 0,
            burst_left: 0,
            pending: VecDeque::new(),
            in_flight: VecDeque::new(),
            command_latency: Duration::from_secs_f64(cfg.command_latency_ms / 1000.0),
            truth_period_s: 1.0 / cfg.truth_rate_hz,
            next_truth_s: 0.0,
            truth_seq: 0,
            status: PlantStatus::default(),
        }
    }

    fn run(&mut self, truth: Option<&TruthOut>, mut uav_io: Option<UavIo>) {
        let mut buf = [0u8; 2048];
        let mut last_publish = Instant::now();
        while !self.shared.stop.load(Ordering::Relaxed) {
            let received = self.socket.recv_from(&mut buf);
            let now = Instant::now();
            self.take_control();
            if let Some(cmd) = uav_io.as_mut().and_then(UavIo::take_motors) {
                self.plant.set_uav_command(cmd);
            }
            self.advance_to(now, truth, uav_io.as_ref());
            if let Ok((n, from)) = received {
                self.on_datagram(&buf[..n], from, now);
            }
            self.flush_due(now);
            if now.duration_since(last_publish) > Duration::from_millis(2) {
                self.publish();
                last_publish = now;
            }
        }
        self.publish();
    }

    fn take_control(&mut self) {
        let mut c = self.shared.control.lock().unwrap();
        if let Some((r, p)) = c.tilt_deg.take()
            && let Err(e) = self.plant.set_tilt_deg(r, p)
        {
            tracing::warn!("plant: {e}");
        }
        for (i, q) in c.hold.drain(..) {
            if let Err(e) = self.plant.hold_joint(i, q) {
                tracing::warn!("plant: {e}");
            }
        }
        if let Some(f) = c.faults.take() {
            self.faults = f;
        }
        self.remote = c.remote;
    }

    fn advance_to(&mut self, now: Instant, truth: Option<&TruthOut>, uav_io: Option<&UavIo>) {
        let behind = now.duration_since(self.sim_until).as_secs_f64();
        if behind > MAX_CATCH_UP_S {
            self.sim_until = now - Duration::from_secs_f64(MAX_CATCH_UP_S);
            self.status.pauses += 1;
            self.status.paused_s += behind - MAX_CATCH_UP_S;
        }
        let dt = Duration::from_secs_f64(self.dt_s);
        let started = Instant::now();
        let mut steps = 0;
        while self.sim_until + dt <= now {
            // Commands reach the motors at their own time, between physics steps.
            while let Some((due, _)) = self.in_flight.front() {
                if *due > self.sim_until {
                    break;
                }
                let (_, cmd) = self.in_flight.pop_front().unwrap();
                self.plant.apply(&cmd);
            }
            self.plant.step();
            steps += 1;
            self.sim_until += dt;
            self.step_uav(uav_io);
            if self.plant.time_s() >= self.next_truth_s {
                self.next_truth_s = self.plant.time_s() + self.truth_period_s;
                self.sample_truth(truth);
            }
        }
        if steps > 0 {
            self.status.physics_steps += steps;
            self.status.physics_ns += started.elapsed().as_nanos() as u64;
        }
    }

    /// The UAV's sensors after a physics step; its truth at the truth rate.
    fn step_uav(&mut self, uav_io: Option<&UavIo>) {
        let Some(side) = self.uav.as_mut() else {
            return;
        };
        let Some(t) = self.plant.uav_truth() else {
            return;
        };
        side.out.clear();
        side.sensors.step(&t, &mut side.out);
        let utc = utc_now_ns();
        // Simulated time runs with the wall clock: a sample of sim time s was taken
        // (now − s) before the wall clock's now.
        let utc_at = |s: f64| utc.saturating_sub(((t.time_s - s).max(0.0) * 1e9) as u64);
        if let Some(io) = uav_io {
            for o in &side.out {
                side.seq += 1;
                match o {
                    SensorOut::Odometry(m) => {
                        let _ = io.odometry.send_copy(crate::ipc::types::UavOdometry {
                            seq: side.seq,
                            utc_ns: utc_at(m.time_s),
                            pos_m: m.pos_m,
                            quat_wxyz: m.quat_wxyz,
                            vel_world_mps: m.vel_world_mps,
                            ang_vel_body_radps: m.ang_vel_body_radps,
                        });
                    }
                    SensorOut::Detection(d) => {
                        let _ = io.detection.send_copy(crate::ipc::types::UavDetection {
                            seq: side.seq,
                            capture_utc_ns: utc_at(d.capture_s),
                            kind: d.kind,
                            _pad: 0,
                            rel_pos_body_m: d.rel_pos_body_m,
                            rel_yaw_rad: d.rel_yaw_rad,
                        });
                    }
                }
            }
        }
        // Judged every step: a touchdown lasts a few milliseconds.
        // The same instants as the robot's truth (sampled right after this).
        let truth_due = self.plant.time_s() >= self.next_truth_s;
        {
            let mut judge = self.shared.uav.lock().unwrap();
            let before = judge.touchdown.is_some();
            judge.add(&t);
            if !before && judge.touchdown.is_some() {
                judge.touchdown_utc_ns = Some(utc);
            }
        }
        if truth_due && let Some((_, publisher)) = uav_io.and_then(|io| io.truth.as_ref()) {
            side.truth_seq += 1;
            let _ = publisher.send_copy(uav_truth_msg(&t, side.truth_seq, utc));
        }
    }

    fn sample_truth(&mut self, out: Option<&TruthOut>) {
        let Some(t) = self.plant.truth() else {
            return;
        };
        let falls = {
            let mut stats = self.shared.stats.lock().unwrap();
            stats.add(&t);
            stats.falls()
        };
        self.status.truth = Some(t);
        self.truth_seq += 1;
        if let Some(out) = out {
            let utc_ns = std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0, |d| d.as_nanos() as u64);
            let f32s = |v: [f64; 3]| v.map(|x| x as f32);
            let msg = PlantTruth {
                seq: self.truth_seq,
                utc_ns,
                sim_time_ns: (t.time_s * 1e9) as u64,
                pos_m: t.pos_m,
                quat_wxyz: t.quat_wxyz.map(|x| x as f32),
                vel_world_mps: f32s(t.vel_world_mps),
                vel_body_mps: f32s(t.vel_body_mps),
                ang_vel_body_radps: f32s(t.ang_vel_body_radps),
                rpy_rad: f32s(t.rpy_rad),
                tilt_rad: t.tilt_rad as f32,
                height_m: t.height_m as f32,
                q_rad: t.q_rad.map(|x| x as f32),
                foot_force_n: t.foot_force_n.map(|x| x as f32),
                foot_contact: t.contacts().map(u8::from),
                falls,
            };
            // A full subscriber queue loses its oldest sample; the plant never waits.
            let _ = out.publisher.send_copy(msg);
        }
    }

    fn on_datagram(&mut self, data: &[u8], from: SocketAddr, now: Instant) {
        let cmd = match LowCmd::decode(data) {
            Ok(cmd) => cmd,
            Err(_) => {
                self.status.rejected_commands += 1;
                return;
            }
        };
        if self.command_latency.is_zero() {
            self.plant.apply(&cmd);
        } else {
            self.in_flight.push_back((now + self.command_latency, cmd));
        }
        self.status.commands += 1;
        if cmd.motors[..NUM_JOINTS]
            .iter()
            .any(|m| m.mode == MODE_SERVO && (m.kp != 0.0 || m.tau_nm != 0.0))
        {
            self.status.driving_commands += 1;
        }
        self.status.last_cmd = Some(cmd);
        self.peer = Some(from);
        let first = *self.first_cmd_at.get_or_insert(now);
        if self.silent(now.duration_since(first)) {
            self.status.silenced += 1;
            return;
        }
        if self.lose() {
            self.status.dropped += 1;
            return;
        }
        let tick = now.duration_since(self.start).as_millis() as u32;
        let mut state: LowState = self.plant.state(tick);
        state.wireless_remote = self.remote.encode();
        let mut frame = vec![0u8; LOWSTATE_LEN];
        let f = &self.faults;
        let nan = self.rng.uniform() < f.nan_probability;
        let corrupt = self.rng.uniform() < f.corrupt_crc_probability;
        let truncate = self.rng.uniform() < f.truncate_probability;
        let old = self.rng.uniform() < f.old_firmware_probability;
        if nan {
            state.motors[4].q_rad = f32::NAN;
            self.status.nan_frames += 1;
        }
        state.encode((&mut frame[..]).try_into().unwrap());
        if corrupt {
            frame[LOWSTATE_LEN - 1] ^= 0x5A;
            self.status.corrupted += 1;
        }
        if old {
            frame.resize(OLD_FIRMWARE_STATE_LEN, 0);
            self.status.old_firmware_frames += 1;
        } else if truncate {
            frame.truncate(LOWSTATE_LEN - 1 - (self.rng.next_u64() % 300) as usize);
            self.status.truncated += 1;
        }
        let due = now + Duration::from_secs_f64(self.faults.extra_delay_ms / 1000.0);
        self.pending.push_back((due, frame, from));
    }

    fn silent(&self, since_first: Duration) -> bool {
        match self.faults.silent_after_ms {
            Some(after) => {
                let t_ms = since_first.as_secs_f64() * 1000.0;
                t_ms >= after && t_ms < after + self.faults.silent_for_ms
            }
            None => false,
        }
    }

    fn lose(&mut self) -> bool {
        if self.burst_left > 0 {
            self.burst_left -= 1;
            return true;
        }
        if self.faults.burst_every > 0 {
            self.replies_since_burst += 1;
            if self.replies_since_burst >= self.faults.burst_every {
                self.replies_since_burst = 0;
                self.burst_left = self.faults.burst_length.saturating_sub(1);
                return self.faults.burst_length > 0;
            }
        }
        self.rng.uniform() < self.faults.loss_probability
    }

    fn flush_due(&mut self, now: Instant) {
        while let Some((due, _, _)) = self.pending.front() {
            if *due > now {
                break;
            }
            let (_, frame, to) = self.pending.pop_front().unwrap();
            if self.socket.send_to(&frame, to).is_ok() {
                self.status.replies += 1;
            }
        }
    }

    fn publish(&mut self) {
        (self.status.q_rad, self.status.dq_radps, self.status.tau_nm) = self.plant.joints();
        self.status.time_s = self.plant.time_s();
        self.status.commands_in_flight = self.in_flight.len();
        *self.shared.status.lock().unwrap() = self.status.clone();
    }
}

fn uav_truth_msg(t: &UavTruth, seq: u64, utc_ns: u64) -> crate::ipc::types::UavTruthMsg {
    let f32s3 = |v: [f64; 3]| v.map(|x| x as f32);
    let f32s4 = |v: [f64; 4]| v.map(|x| x as f32);
    crate::ipc::types::UavTruthMsg {
        seq,
        utc_ns,
        sim_time_ns: (t.time_s * 1e9) as u64,
        pos_m: t.pos_m,
        quat_wxyz: f32s4(t.quat_wxyz),
        vel_world_mps: f32s3(t.vel_world_mps),
        ang_vel_body_radps: f32s3(t.ang_vel_body_radps),
        rotor_speed_radps: f32s4(t.rotor_speed_radps),
        command: f32s4(t.command),
        feet: t.feet.map(touch_code),
        frame: touch_code(t.frame),
        _pad: [0; 3],
        plate_pos_m: t.plate_pos_m,
        plate_quat_wxyz: f32s4(t.plate_quat_wxyz),
        plate_vel_mps: f32s3(t.plate_vel_mps),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn runner() -> Runner<StandPlantAt> {
        let cfg = PlantConfig::default();
        let plant = StandPlantAt {
            plant: StandPlant::new(&cfg),
            dt_s: 1.0 / cfg.physics_rate_hz,
        };
        let socket = UdpSocket::bind("127.0.0.1:0").unwrap();
        Runner::new(plant, &cfg, socket, Arc::new(Shared::default()))
    }

    #[test]
    fn a_stall_of_the_plant_pauses_the_world_instead_of_replaying_it() {
        let mut r = runner();
        let t0 = r.sim_until;
        // 100 ms behind: only the last 10 ms are simulated, the rest is a pause.
        r.advance_to(t0 + Duration::from_millis(100), None, None);
        let sim_s = r.plant.time_s();
        assert!((0.009..=0.0101).contains(&sim_s), "simulated {sim_s} s");
        assert_eq!(r.status.pauses, 1);
        assert!(
            (r.status.paused_s - 0.09).abs() < 1e-6,
            "{}",
            r.status.paused_s
        );
        // Running late by less than the cap is caught up in full, without a pause.
        r.advance_to(t0 + Duration::from_millis(105), None, None);
        let caught_up_s = r.plant.time_s() - sim_s;
        assert!(
            (0.004..=0.0051).contains(&caught_up_s),
            "caught up {caught_up_s} s"
        );
        assert_eq!(r.status.pauses, 1);
    }
}
