//! The mode state machine and everything between a decoded state and an approved command:
//! plain data in, plain data out. The loop owns the clock and the I/O; this owns the decisions.
//!
//! ```text
//!  Passive --stand--> StandUp --walk--> Locomotion <--dock on/off--> Docking
//!     ^                  |  ^               |                          |
//!     |                  |  +----stand------+--------------------------+ (hold default pose)
//!     |                  +---------sit--------> SitDown --done--> Damping --stand--> StandUp
//!  any mode --damp or trip--> Damping (latched until clear)
//! ```

use std::fmt;

use crate::clock::monotonic_ns;
use crate::config::{Config, PdMode};
use crate::control::pd::{JointLimits, pd_torques, torque_limited_targets};
use crate::control::policy_step::{InferError, PolicyEngine, PolicyRunner};
use crate::control::stance::Stance;
pub use crate::control::supervisor::BadFrame;
pub use crate::control::supervisor::ClearRefusal;
pub use crate::control::supervisor::Watch;
use crate::control::supervisor::{SafeCmd, Scope, Supervisor, Trip, TripCause};
use crate::ipc::types::{LocoState, MAX_OBS};
use crate::policy::contract::PolicyContract;
use crate::policy::observation::ObsInput;
use crate::robot::joints::Sdk;
use crate::robot::wire::{LowCmd, LowState, MODE_SERVO, MotorCmd, NUM_JOINTS, Remote};

/// The service's modes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum Mode {
    /// Start-up: zero torque, nothing moves.
    Passive = 0,
    /// Ramp from the measured pose to the default pose with stiff motor-side gains, then hold.
    StandUp = 1,
    /// The policy walks, D = 0.
    Locomotion = 2,
    /// The policy levels the trunk for a landing, D = 1, docking speed limits.
    Docking = 3,
    /// Ramp to the sitting pose, then Damping.
    SitDown = 4,
    /// Legs fold softly: Kp = 0, Kd > 0.
    Damping = 5,
}

impl Mode {
    pub fn name(self) -> &'static str {
        match self {
            Mode::Passive => "Passive",
            Mode::StandUp => "StandUp",
            Mode::Locomotion => "Locomotion",
            Mode::Docking => "Docking",
            Mode::SitDown => "SitDown",
            Mode::Damping => "Damping",
        }
    }

    pub fn from_u8(v: u8) -> Option<Mode> {
        Some(match v {
            0 => Mode::Passive,
            1 => Mode::StandUp,
            2 => Mode::Locomotion,
            3 => Mode::Docking,
            4 => Mode::SitDown,
            5 => Mode::Damping,
            _ => return None,
        })
    }

    /// Modes that drive the joints (the supervisor's checks apply).
    pub fn moves(self) -> bool {
        self.scope() != Scope::Idle
    }

    /// Which supervisor checks apply.
    pub fn scope(self) -> Scope {
        match self {
            Mode::Passive | Mode::Damping => Scope::Idle,
            Mode::StandUp | Mode::SitDown => Scope::Ramp,
            Mode::Locomotion | Mode::Docking => Scope::Policy,
        }
    }
}

impl fmt::Display for Mode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// What can be asked of the service.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Request {
    Status,
    Stand,
    /// Velocity command, valid for `hold_s`, at most `command.timeout_s`.
    Walk {
        vx_mps: f32,
        vy_mps: f32,
        wz_radps: f32,
        hold_s: f32,
    },
    /// Keeps the velocity command in force for `hold_s` more (at most `command.timeout_s`),
    /// if it is still the same command. Never starts walking.
    Renew {
        vx_mps: f32,
        vy_mps: f32,
        wz_radps: f32,
        hold_s: f32,
    },
    /// Docking on, with a lease that must be refreshed before it runs out.
    DockOn {
        lease_s: f32,
    },
    DockOff,
    Sit,
    /// The software e-stop.
    Damp,
    Clear,
}

impl Request {
    pub fn name(&self) -> &'static str {
        match self {
            Request::Status => "status",
            Request::Stand => "stand",
            Request::Walk { .. } => "walk",
            Request::Renew { .. } => "walk (renewal)",
            Request::DockOn { .. } => "dock on",
            Request::DockOff => "dock off",
            Request::Sit => "sit",
            Request::Damp => "damp",
            Request::Clear => "clear",
        }
    }
}

/// Who sent a request.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Source {
    /// The operator: the CLI (or any local program speaking for a person).
    Operator,
    /// The UAV, through the link.
    Uav,
}

/// A request as the loop receives it: what, from whom, and when.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Envelope {
    pub request: Request,
    pub source: Source,
    /// Monotonic time the client sent it, ns.
    pub sent_ns: u64,
    /// Monotonic time it first reached himha, ns: for the UAV link, when the UAV's request
    /// reached the link; else the time it was sent.
    pub origin_ns: u64,
}

impl Envelope {
    /// The operator's request, sent at monotonic `now_ns`.
    pub fn operator(request: Request, now_ns: u64) -> Envelope {
        Envelope {
            request,
            source: Source::Operator,
            sent_ns: now_ns,
            origin_ns: now_ns,
        }
    }
}

/// A request older than this when the loop takes it is dropped (`damp` excepted): the CLI
/// gives up after 1 s, and what it gave up on must not happen later.
pub const REQUEST_MAX_AGE_NS: u64 = 500_000_000;

/// Why a request was refused.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Refusal {
    /// Not an allowed edge from this mode.
    NotFrom(Mode),
    /// Stand-up has not reached the default pose yet.
    StandNotDone,
    /// No state from the robot yet.
    NoState,
    /// A trip is latched: clear it first.
    Latched(TripCause),
    /// `clear` while the cause persists.
    CauseRemains(ClearRefusal),
    /// The service is stopping.
    ShuttingDown,
    /// A renewal of a velocity command that is no longer in force.
    NoCommand,
    /// A UAV's docking request while the operator holds the robot (after `stand`, `sit`,
    /// `damp`, `dock off`, a trip or `clear`), or one the link received before the operator's
    /// last command.
    HeldByOperator,
    /// Only the operator asks for this.
    OperatorOnly,
    /// The request took longer than [`REQUEST_MAX_AGE_NS`] to reach the loop.
    Stale { age_ms: u32 },
}

impl fmt::Display for Refusal {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Refusal::NotFrom(m) => write!(f, "not allowed in mode {m}"),
            Refusal::StandNotDone => write!(f, "stand-up has not reached the default pose yet"),
            Refusal::NoState => write!(f, "no state from the robot yet"),
            Refusal::Latched(c) => write!(
                f,
                "safety trip '{}' is latched: check the robot, then `himha clear`",
                c.name()
            ),
            Refusal::CauseRemains(r) => write!(f, "cannot clear: {r}"),
            Refusal::ShuttingDown => write!(f, "the service is stopping"),
            Refusal::NoCommand => write!(
                f,
                "that velocity command has ended (stand, sit, damp, a trip, a newer walk or \
                 its timeout); `himha walk` again"
            ),
            Refusal::HeldByOperator => write!(
                f,
                "held by the operator: a UAV's docking request waits for the operator's next \
                 `walk` or `dock on`"
            ),
            Refusal::OperatorOnly => write!(f, "only the operator may ask for that"),
            Refusal::Stale { age_ms } => write!(
                f,
                "the request took {age_ms} ms to arrive (more than {} ms): dropped",
                REQUEST_MAX_AGE_NS / 1_000_000
            ),
        }
    }
}

/// The answer to a request: the mode after it, and a refusal if there was one.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reply {
    pub request: Request,
    pub mode: Mode,
    pub refused: Option<Refusal>,
}

impl fmt::Display for Reply {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match &self.refused {
            None => write!(f, "{}: mode {}", self.request.name(), self.mode),
            Some(r) => write!(
                f,
                "{} refused: {r} (mode {})",
                self.request.name(),
                self.mode
            ),
        }
    }
}

/// What the loop knows about the robot this tick.
#[derive(Debug, Clone, Copy)]
pub struct TickInput<'a> {
    /// The newest valid state (possibly old), if any ever arrived.
    pub state: Option<&'a LowState>,
    /// Seconds since that state's datagram reached the machine (its kernel receive stamp).
    pub state_age_s: f32,
    /// The tick's monotonic time, ns: the velocity hold and the docking lease run on it.
    pub now_ns: u64,
    /// Silence (seconds the robot has left our commands unanswered: from the first command
    /// sent after the newest state; the robot answers each command, so a stall of our own
    /// loop is not taken for robot silence), the gap since the previous tick, the run of
    /// refused frames, and whether the state is new.
    pub watch: Watch,
    /// The newest state frame refused for its content, if any.
    pub bad_frame: Option<BadFrame>,
}

/// A smooth ramp of joint targets, and of the share of the weight the feed-forward carries
/// (0: none, 1: all), over a number of ticks.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
struct Ramp {
    from: Sdk<f32>,
    to: Sdk<f32>,
    load_from: f32,
    load_to: f32,
    ticks: u64,
}

impl Ramp {
    /// Smoothstep progress: zero velocity at both ends.
    fn progress(&self, tick: u64) -> f32 {
        let s = (tick as f32 / self.ticks.max(1) as f32).min(1.0);
        s * s * (3.0 - 2.0 * s)
    }

    fn at(&self, tick: u64) -> Sdk<f32> {
        let s = self.progress(tick);
        Sdk(std::array::from_fn(|i| {
            self.from.0[i] + (self.to.0[i] - self.from.0[i]) * s
        }))
    }

    fn load_at(&self, tick: u64) -> f32 {
        self.load_from + (self.load_to - self.load_from) * self.progress(tick)
    }
}

/// The whole decision-making of one tick.
pub struct Controller<E> {
    tick: u64,
    mode: Mode,
    mode_ticks: u64,
    decimation: u64,
    pd: PdMode,
    kp: f32,
    kd: f32,
    stand_kp: f32,
    stand_kd: f32,
    /// The stand's weight-carrying feed-forward (`modes.stand_feedforward`), if on.
    stance: Option<Stance>,
    stand_ticks: u64,
    sit_ticks: u64,
    default_pose: Sdk<f32>,
    sit_pose: Sdk<f32>,
    limits: JointLimits,
    ramp: Ramp,
    supervisor: Supervisor,
    policy: PolicyRunner<E>,
    policy_ran: bool,
    /// Wall time of this tick's policy step, ns (None: no step this tick).
    policy_step_ns: Option<u64>,
    /// Ticks since the policy history was last reset: the policy runs when it is a multiple of
    /// the decimation, so Locomotion <-> Docking keeps the 50 Hz cadence.
    policy_ticks: u64,
    /// CLI / link velocity command and the monotonic time it lapses, ns.
    velocity: [f32; 3],
    velocity_until_ns: u64,
    command: [f32; 3],
    remote_active: bool,
    max_vel: [f32; 3],
    docking_max_vel: [f32; 3],
    /// `command.timeout_s`: the longest a velocity request holds, ns.
    max_hold_ns: u64,
    max_lease_ns: u64,
    remote_enabled: bool,
    remote_deadband: f32,
    lease_until_ns: u64,
    /// The time of the tick (or request) being handled, monotonic ns.
    now_ns: u64,
    /// The operator holds the robot: since `stand`, `sit`, `damp`, `dock off`, a trip or
    /// `clear`, until the operator's next `walk` or `dock on`, a UAV's docking request is refused.
    uav_held: bool,
    /// When the operator last spoke (monotonic ns): a UAV request the link received before
    /// that never applies.
    operator_at_ns: u64,
    /// UAV requests refused because the operator holds the robot.
    uav_refused: u64,
    /// Requests dropped for their age.
    requests_stale: u64,
    /// Policy steps on a state older than a policy period (the history then holds a repeat).
    stale_obs: u64,
    /// One policy period, s.
    policy_period_s: f32,
    /// The lease as this tick saw it (the snapshot must agree with the command it shows).
    lease_ok: bool,
    /// What the mode asks for (ramp point or policy target) ...
    q_target: Sdk<f32>,
    /// ... and the target last sent: motor-side PD limits it to the torque limits.
    q_sent: Sdk<f32>,
    tau_cmd: Sdk<f32>,
    proposal: LowCmd,
    shutting_down: bool,
}

impl<E: PolicyEngine> Controller<E> {
    pub fn new(cfg: &Config, engine: E, contract: PolicyContract) -> Controller<E> {
        let rate_hz = cfg.control_loop.rate_hz as f32;
        let ticks = |s: f32| (s * rate_hz).round().max(1.0) as u64;
        let c = &cfg.command;
        let limits = JointLimits::from_config(&cfg.joints);
        // Validated at load; clamped again so no pose of ours can lie outside the limits.
        let default_pose = limits.clamp_q(&Sdk(cfg.joints.default_pose_rad.sdk_array()));
        let sit_pose = limits.clamp_q(&Sdk(cfg.modes.sit_pose_rad.sdk_array()));
        Controller {
            tick: 0,
            mode: Mode::Passive,
            mode_ticks: 0,
            decimation: cfg.control_loop.policy_decimation as u64,
            pd: cfg.policy.pd,
            kp: contract.kp,
            kd: contract.kd,
            stand_kp: cfg.modes.stand_kp,
            stand_kd: cfg.modes.stand_kd,
            stance: cfg.modes.stand_feedforward.then_some(Stance {
                mass_kg: cfg.modes.stand_mass_kg,
                com_m: cfg.modes.stand_com_m,
            }),
            stand_ticks: ticks(cfg.modes.stand_duration_s),
            sit_ticks: ticks(cfg.modes.sit_duration_s),
            default_pose,
            sit_pose,
            limits,
            ramp: Ramp::default(),
            supervisor: Supervisor::new(cfg),
            policy: PolicyRunner::new(engine, contract, cfg),
            policy_ran: false,
            policy_step_ns: None,
            policy_ticks: 0,
            velocity: [0.0; 3],
            velocity_until_ns: 0,
            command: [0.0; 3],
            remote_active: false,
            max_vel: [c.max_vx_mps, c.max_vy_mps, c.max_wz_radps],
            docking_max_vel: [
                c.docking_max_vx_mps,
                c.docking_max_vy_mps,
                c.docking_max_wz_radps,
            ],
            max_hold_ns: (c.timeout_s as f64 * 1e9) as u64,
            max_lease_ns: 60_000_000_000,
            remote_enabled: c.remote_enabled,
            remote_deadband: c.remote_deadband,
            lease_until_ns: 0,
            now_ns: 0,
            uav_held: true,
            operator_at_ns: 0,
            uav_refused: 0,
            requests_stale: 0,
            stale_obs: 0,
            policy_period_s: cfg.control_loop.policy_decimation as f32 / rate_hz,
            lease_ok: false,
            q_target: default_pose,
            q_sent: default_pose,
            tau_cmd: Sdk::default(),
            proposal: LowCmd::default(),
            shutting_down: false,
        }
    }

    /// The service is stopping: Damping from now on (not a trip), and no request moves the
    /// robot again.
    pub fn shutdown(&mut self) {
        self.shutting_down = true;
        if self.mode != Mode::Damping {
            self.enter(Mode::Damping);
        }
    }

    pub fn mode(&self) -> Mode {
        self.mode
    }

    pub fn tick_count(&self) -> u64 {
        self.tick
    }

    pub fn supervisor(&self) -> &Supervisor {
        &self.supervisor
    }

    pub fn policy(&self) -> &PolicyRunner<E> {
        &self.policy
    }

    /// Wall time of this tick's policy step (observation, network, targets), ns; None if no
    /// step ran this tick.
    pub fn policy_step_ns(&self) -> Option<u64> {
        self.policy_step_ns
    }

    fn ramp_done(&self) -> bool {
        self.mode_ticks >= self.ramp.ticks
    }

    fn lease_valid(&self) -> bool {
        self.now_ns < self.lease_until_ns
    }

    /// True while the operator holds the robot against the UAV's docking requests.
    pub fn uav_held(&self) -> bool {
        self.uav_held
    }

    fn enter(&mut self, mode: Mode) {
        self.mode = mode;
        self.mode_ticks = 0;
        // A stopped robot stays stopped: only a new walk (or the sticks) moves it again.
        if !matches!(mode, Mode::Locomotion | Mode::Docking) {
            self.end_velocity_command();
        }
    }

    fn end_velocity_command(&mut self) {
        self.velocity = [0.0; 3];
        self.velocity_until_ns = self.now_ns;
    }

    /// Starts a StandUp or SitDown ramp to `to` from `from`, the feed-forward's share of the
    /// weight going from `load_from` to `load_to`.
    fn start_ramp(&mut self, mode: Mode, from: Sdk<f32>, to: Sdk<f32>, load: [f32; 2], ticks: u64) {
        let [load_from, load_to] = load;
        self.ramp = Ramp {
            from,
            to,
            load_from,
            load_to,
            ticks,
        };
        self.enter(mode);
    }

    /// The share of the weight the feed-forward carries now (a walking robot stands on its
    /// feet: all of it).
    fn load_now(&self) -> f32 {
        match self.mode {
            Mode::StandUp | Mode::SitDown => self.ramp.load_at(self.mode_ticks),
            Mode::Locomotion | Mode::Docking => 1.0,
            Mode::Passive | Mode::Damping => 0.0,
        }
    }

    /// Nanoseconds in `s` seconds (NaN and negative: none), at most `cap_ns`.
    fn ns_of(s: f32, cap_ns: u64) -> u64 {
        let s = if s.is_finite() { s.max(0.0) } else { 0.0 };
        // To the microsecond: 0.1 as f32 is not 100 ms and a bit in f64.
        (((s as f64) * 1e6).round() as u64 * 1000).min(cap_ns)
    }

    /// Handles one request of the operator's, sent now.
    pub fn request(&mut self, req: Request, input: &TickInput) -> Reply {
        self.request_from(&Envelope::operator(req, input.now_ns), input)
    }

    /// Handles one request; the answer says what happened or why not.
    pub fn request_from(&mut self, env: &Envelope, input: &TickInput) -> Reply {
        self.now_ns = self.now_ns.max(input.now_ns);
        let req = env.request;
        let refused = self.admit(env).and_then(|()| self.handle(req, input)).err();
        if env.source == Source::Operator {
            let holds = match req {
                // The operator's last word wins: a stop holds the robot whatever its outcome.
                Request::Stand | Request::Sit | Request::Damp | Request::Clear => Some(true),
                // So does the operator's end to docking: the UAV's next renewal must not undo it.
                Request::DockOff if refused.is_none() => Some(true),
                Request::Walk { .. } | Request::DockOn { .. } if refused.is_none() => Some(false),
                _ => None,
            };
            if let Some(held) = holds {
                self.uav_held = held;
                self.operator_at_ns = self.now_ns;
            }
        }
        Reply {
            request: req,
            mode: self.mode,
            refused,
        }
    }

    /// Age and authority: whether a request may be handled at all.
    fn admit(&mut self, env: &Envelope) -> Result<(), Refusal> {
        let age_ns = self.now_ns.saturating_sub(env.sent_ns);
        // Damping is always safe, however late it comes.
        if env.request != Request::Damp && age_ns > REQUEST_MAX_AGE_NS {
            self.requests_stale += 1;
            return Err(Refusal::Stale {
                age_ms: (age_ns / 1_000_000).min(u32::MAX as u64) as u32,
            });
        }
        if env.source == Source::Uav {
            match env.request {
                Request::DockOn { .. } | Request::DockOff => {
                    let before_operator = env.origin_ns < self.operator_at_ns;
                    let held = self.uav_held && matches!(env.request, Request::DockOn { .. });
                    if before_operator || held {
                        self.uav_refused += 1;
                        return Err(Refusal::HeldByOperator);
                    }
                }
                Request::Status | Request::Damp => {}
                _ => return Err(Refusal::OperatorOnly),
            }
        }
        Ok(())
    }

    fn handle(&mut self, req: Request, input: &TickInput) -> Result<(), Refusal> {
        let latched = self.supervisor.latched().map(|t| t.cause);
        match req {
            Request::Status => Ok(()),
            Request::Damp => {
                self.supervisor.trip(Trip {
                    cause: TripCause::CliEstop,
                    tick: self.tick,
                    joint: 255,
                    value: 0.0,
                });
                self.enter(Mode::Damping);
                Ok(())
            }
            Request::Clear => {
                self.end_velocity_command();
                self.supervisor
                    .clear(input.state, input.watch.silence_s, input.bad_frame.as_ref())
                    .map_err(Refusal::CauseRemains)
            }
            _ if self.shutting_down => Err(Refusal::ShuttingDown),
            _ if latched.is_some() => Err(Refusal::Latched(latched.unwrap())),
            Request::Stand => {
                let Some(st) = input.state else {
                    return Err(Refusal::NoState);
                };
                let q = measured_q(st);
                match self.mode {
                    Mode::Passive | Mode::Damping => {
                        let (to, ticks) = (self.default_pose, self.stand_ticks);
                        self.start_ramp(Mode::StandUp, q, to, [0.0, 1.0], ticks);
                        Ok(())
                    }
                    // From walking: back to a still stand at the default pose, from the
                    // target last sent so the holding torque carries on.
                    Mode::Locomotion | Mode::Docking => {
                        let (to, ticks) = (self.default_pose, self.stand_ticks / 4);
                        self.start_ramp(Mode::StandUp, self.q_sent, to, [1.0, 1.0], ticks);
                        Ok(())
                    }
                    Mode::StandUp => Ok(()),
                    m => Err(Refusal::NotFrom(m)),
                }
            }
            Request::Walk {
                vx_mps,
                vy_mps,
                wz_radps,
                hold_s,
            } => {
                match self.mode {
                    Mode::StandUp if !self.ramp_done() => return Err(Refusal::StandNotDone),
                    Mode::StandUp => {
                        self.restart_policy();
                        self.enter(Mode::Locomotion);
                    }
                    Mode::Locomotion | Mode::Docking => {}
                    m => return Err(Refusal::NotFrom(m)),
                }
                self.velocity = finite_or_zero([vx_mps, vy_mps, wz_radps]);
                self.velocity_until_ns = self.now_ns + Self::ns_of(hold_s, self.max_hold_ns);
                Ok(())
            }
            Request::Renew {
                vx_mps,
                vy_mps,
                wz_radps,
                hold_s,
            } => {
                let same = finite_or_zero([vx_mps, vy_mps, wz_radps]) == self.velocity;
                let in_force = matches!(self.mode, Mode::Locomotion | Mode::Docking)
                    && self.now_ns < self.velocity_until_ns;
                if !(same && in_force) {
                    return Err(Refusal::NoCommand);
                }
                self.velocity_until_ns = self.now_ns + Self::ns_of(hold_s, self.max_hold_ns);
                Ok(())
            }
            Request::DockOn { lease_s } => {
                match self.mode {
                    Mode::StandUp if !self.ramp_done() => return Err(Refusal::StandNotDone),
                    Mode::StandUp => {
                        self.restart_policy();
                        self.enter(Mode::Docking);
                    }
                    Mode::Locomotion => self.enter(Mode::Docking),
                    Mode::Docking => {}
                    m => return Err(Refusal::NotFrom(m)),
                }
                self.lease_until_ns = self.now_ns + Self::ns_of(lease_s, self.max_lease_ns);
                Ok(())
            }
            Request::DockOff => match self.mode {
                Mode::Docking => {
                    self.lease_until_ns = self.now_ns;
                    self.enter(Mode::Locomotion);
                    Ok(())
                }
                // Idempotent: a UAV repeats "off" until it sees it.
                Mode::Locomotion | Mode::StandUp | Mode::Passive => Ok(()),
                m => Err(Refusal::NotFrom(m)),
            },
            Request::Sit => {
                if input.state.is_none() {
                    return Err(Refusal::NoState);
                }
                match self.mode {
                    // From the target last sent, not the measured pose: the holding torque
                    // must not drop in one step.
                    Mode::StandUp | Mode::Locomotion | Mode::Docking => {
                        let (to, ticks) = (self.sit_pose, self.sit_ticks);
                        let load = [self.load_now(), 0.0];
                        self.start_ramp(Mode::SitDown, self.q_sent, to, load, ticks);
                        Ok(())
                    }
                    Mode::SitDown => Ok(()),
                    m => Err(Refusal::NotFrom(m)),
                }
            }
        }
    }

    /// One tick: supervise, step the mode, approve the frame.
    pub fn tick(&mut self, input: &TickInput) -> SafeCmd {
        self.policy_ran = false;
        self.policy_step_ns = None;
        self.now_ns = self.now_ns.max(input.now_ns);
        self.lease_ok = self.lease_valid();
        self.supervisor.check(
            self.tick,
            self.mode.scope(),
            input.state,
            &input.watch,
            input.bad_frame.as_ref(),
        );
        if self.supervisor.latched().is_some() && self.mode != Mode::Damping {
            self.enter(Mode::Damping);
        }
        self.proposal = LowCmd::default();
        if let Some(st) = input.state {
            self.step_mode(st, input.state_age_s);
        }
        let safe = self.supervisor.approve(self.tick, &self.proposal);
        if self.supervisor.latched().is_some() && self.mode != Mode::Damping {
            self.enter(Mode::Damping);
        }
        if self.supervisor.latched().is_some() {
            // A trip holds the robot against the UAV as the operator's stop does.
            self.uav_held = true;
        }
        self.tick += 1;
        self.mode_ticks += 1;
        safe
    }

    fn step_mode(&mut self, st: &LowState, state_age_s: f32) {
        match self.mode {
            Mode::Passive => {}
            Mode::Damping => self.proposal = *self.supervisor.damping().frame(),
            Mode::StandUp | Mode::SitDown => {
                self.q_target = self.ramp.at(self.mode_ticks);
                let tau_ff = self.stance_feedforward(st);
                self.motor_pd(st, self.stand_kp, self.stand_kd, &tau_ff);
                if self.mode == Mode::SitDown && self.ramp_done() {
                    self.enter(Mode::Damping);
                }
            }
            Mode::Locomotion | Mode::Docking => {
                self.update_command(st);
                if self.policy_ticks.is_multiple_of(self.decimation) {
                    if state_age_s > self.policy_period_s {
                        // The history takes the same state twice: counted, shown in status.
                        self.stale_obs += 1;
                    }
                    self.run_policy(st);
                }
                self.policy_ticks += 1;
                match self.pd {
                    PdMode::Host => {
                        let tau = pd_torques(
                            &self.q_target,
                            &measured_q(st),
                            &measured_dq(st),
                            self.kp,
                            self.kd,
                            &self.limits,
                        );
                        self.tau_cmd = tau;
                        self.q_sent = self.q_target;
                        for i in 0..NUM_JOINTS {
                            self.proposal.motors[i] = MotorCmd::torque(tau.0[i]);
                        }
                    }
                    PdMode::Motor => self.motor_pd(st, self.kp, self.kd, &Sdk::default()),
                }
            }
        }
    }

    /// A fresh history (zeros, as in training) and the 50 Hz cadence from this tick.
    fn restart_policy(&mut self) {
        self.policy.reset();
        self.policy_ticks = 0;
    }

    /// The stand's feed-forward: the weight-carrying torques times the ramp's share of the
    /// weight; none when it is off or the attitude is unusable (the supervisor judges that).
    fn stance_feedforward(&self, st: &LowState) -> Sdk<f32> {
        let load = self.ramp.load_at(self.mode_ticks);
        match self.stance {
            Some(stance) if load > 0.0 => stance
                .torques(&measured_q(st), st.imu.quaternion_wxyz)
                .map_or(Sdk::default(), |tau| {
                    self.limits.clamp_tau(&Sdk(tau.0.map(|t| t * load)))
                }),
            _ => Sdk::default(),
        }
    }

    /// Targets, gains and feed-forward torques for the motor drivers; each target limited so
    /// the drive cannot be asked for more than the torque limit.
    fn motor_pd(&mut self, st: &LowState, kp: f32, kd: f32, tau_ff: &Sdk<f32>) {
        self.tau_cmd = *tau_ff;
        // Within the target limits even where the measured position is not (a folded leg on
        // its stop): the supervisor approves no target outside them.
        self.q_sent = self.limits.clamp_q(&torque_limited_targets(
            &self.q_target,
            &measured_q(st),
            &measured_dq(st),
            kp,
            kd,
            tau_ff,
            &self.limits,
        ));
        for i in 0..NUM_JOINTS {
            self.proposal.motors[i] = MotorCmd {
                mode: MODE_SERVO,
                q_rad: self.q_sent.0[i],
                dq_radps: 0.0,
                tau_nm: tau_ff.0[i],
                kp,
                kd,
                reserve: [0; 3],
            };
        }
    }

    fn run_policy(&mut self, st: &LowState) {
        let input = ObsInput {
            quaternion_wxyz: st.imu.quaternion_wxyz,
            gyroscope_radps: st.imu.gyroscope_radps,
            q_rad: measured_q(st),
            dq_radps: measured_dq(st),
        };
        let docking = self.mode == Mode::Docking;
        let t0 = monotonic_ns();
        let result = self.policy.step(&input, self.command, docking);
        self.policy_step_ns = Some(monotonic_ns().saturating_sub(t0));
        match result {
            Ok(out) => {
                self.q_target = out.q_target;
                self.policy_ran = true;
            }
            Err(e) => {
                self.supervisor.trip(Trip {
                    cause: TripCause::NonFinite,
                    tick: self.tick,
                    joint: 255,
                    value: match e {
                        InferError::Runtime => 0.0,
                        InferError::NonFinite => f32::NAN,
                    },
                });
                self.proposal = *self.supervisor.damping().frame();
            }
        }
    }

    /// The velocity command in force: the remote's sticks while deflected, else the latest
    /// request until it lapses; limited by the mode; zero on an expired docking lease.
    fn update_command(&mut self, st: &LowState) {
        let limits = if self.mode == Mode::Docking {
            self.docking_max_vel
        } else {
            self.max_vel
        };
        let remote = Remote::decode(&st.wireless_remote);
        let sticks = finite_or_zero([remote.ly, -remote.lx, -remote.rx]);
        self.remote_active =
            self.remote_enabled && sticks.iter().any(|s| s.abs() > self.remote_deadband);
        let raw = if self.remote_active {
            std::array::from_fn(|k| sticks[k].clamp(-1.0, 1.0) * limits[k])
        } else if self.now_ns < self.velocity_until_ns {
            self.velocity
        } else {
            [0.0; 3]
        };
        self.command = std::array::from_fn(|k| raw[k].clamp(-limits[k], limits[k]));
        if self.mode == Mode::Docking && !self.lease_ok {
            self.command = [0.0; 3];
        }
    }

    /// Fills the IPC snapshot of this tick (the loop adds timing and link counters).
    pub fn snapshot(&self, input: &TickInput, out: &mut LocoState) {
        out.mode = self.mode as u8;
        out.docking = (self.mode == Mode::Docking) as u8;
        out.lease_valid = (self.mode == Mode::Docking && self.lease_ok) as u8;
        out.lease_expired = (self.mode == Mode::Docking && !self.lease_ok) as u8;
        out.ramp_done =
            (matches!(self.mode, Mode::StandUp | Mode::SitDown) && self.ramp_done()) as u8;
        let trip = self.supervisor.latched();
        out.trip_cause = trip.map_or(0, |t| t.cause as u8);
        out.trip_joint = trip.map_or(255, |t| t.joint);
        out.trip_value = trip.map_or(0.0, |t| t.value);
        out.trips = self.supervisor.trips();
        out.dry_run = self.supervisor.dry_run() as u8;
        out.state_age_s = input.state_age_s;
        out.uav_held = self.uav_held as u8;
        out.uav_refused = self.uav_refused;
        out.requests_stale = self.requests_stale;
        out.stale_obs = self.stale_obs;
        out.policy_ran = self.policy_ran as u8;
        out.remote_active = self.remote_active as u8;
        out.command = self.command;
        let last = self.policy.last();
        out.est_vel_mps = last.est_vel_mps;
        out.actions = last.actions.0;
        out.policy_steps = last.steps;
        out.q_target_rad = self.q_sent.0;
        out.tau_cmd_nm = self.tau_cmd.0;
        out.power_w = self.supervisor.power_w();
        let obs = self.policy.obs_history();
        let n = obs.len().min(MAX_OBS);
        out.obs[..n].copy_from_slice(&obs[..n]);
        out.obs_len = n as u32;
        if let Some(st) = input.state {
            out.robot_tick = st.tick;
            out.quaternion_wxyz = st.imu.quaternion_wxyz;
            out.gyroscope_radps = st.imu.gyroscope_radps;
            out.accelerometer_mps2 = st.imu.accelerometer_mps2;
            out.rpy_rad = st.imu.rpy_rad;
            for i in 0..NUM_JOINTS {
                out.q_rad[i] = st.motors[i].q_rad;
                out.dq_radps[i] = st.motors[i].dq_radps;
                out.tau_est_nm[i] = st.motors[i].tau_est_nm;
            }
            out.foot_force = st.foot_force;
        }
    }
}

fn measured_q(st: &LowState) -> Sdk<f32> {
    Sdk(std::array::from_fn(|i| st.motors[i].q_rad))
}

fn measured_dq(st: &LowState) -> Sdk<f32> {
    Sdk(std::array::from_fn(|i| st.motors[i].dq_radps))
}

fn finite_or_zero(v: [f32; 3]) -> [f32; 3] {
    v.map(|x| if x.is_finite() { x } else { 0.0 })
}
