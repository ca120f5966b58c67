//! The safety supervisor. It owns the only way to make a [`SafeCmd`], the one type the loop
//! can put on the wire, so no mode, policy or request can reach the motors around it.
//! Every trip is latched with its cause until a person clears it; while latched, and in
//! dry-run, only damping frames leave.

use std::fmt;

use crate::config::{Config, button_mask};
use crate::robot::joints::Sdk;
use crate::robot::udp::{Approved, Implausible};
use crate::robot::wire::{LowCmd, LowState, MotorCmd, NUM_JOINTS, Remote};

/// Which checks apply in a mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Scope {
    /// Passive and Damping: only the remote e-stop.
    Idle,
    /// StandUp and SitDown: every check; a joint that started outside its trip window may be
    /// there so long as it does not move further out (standing up from lying folded).
    Ramp,
    /// Locomotion and Docking: every check, the plain trip window.
    Policy,
}

/// The newest implausible state frame the link rejected.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BadFrame {
    pub what: Implausible,
    /// Seconds since it arrived (0 in the tick it arrived).
    pub age_s: f32,
    /// True in the tick it arrived.
    pub fresh: bool,
}

/// Why the supervisor stopped the robot.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum TripCause {
    /// No valid state frame for longer than the silence timeout.
    Silence = 1,
    /// Roll or pitch beyond the thresholds.
    Fall = 2,
    /// A measured joint position beyond its limit.
    JointLimit = 3,
    /// A policy output or torque that is NaN or infinite.
    NonFinite = 4,
    /// Unitree's PowerProtect: mechanical power above the limit for too long.
    Power = 5,
    /// The e-stop buttons on the handheld remote.
    RemoteEstop = 6,
    /// `himha damp` (the software e-stop).
    CliEstop = 7,
    /// A state frame the robot sent with implausible content: a non-finite value or an IMU
    /// quaternion whose norm is far from 1.
    BadState = 8,
    /// A measured joint velocity beyond `joints.velocity_limit_radps`.
    JointVelocity = 9,
    /// A run of refused frames (CRC, length, level, firmware) with no valid one between.
    BadFrame = 10,
    /// A proposed motor command beyond the configured torque, gain or target limits: a fault
    /// upstream of the supervisor.
    CommandLimit = 11,
    /// The loop itself stalled: a gap between two ticks beyond `safety.stall_timeout_ms`.
    Stall = 12,
}

impl TripCause {
    pub fn name(self) -> &'static str {
        match self {
            TripCause::Silence => "silence",
            TripCause::Fall => "fall",
            TripCause::JointLimit => "joint-limit",
            TripCause::NonFinite => "non-finite",
            TripCause::Power => "power",
            TripCause::RemoteEstop => "remote-estop",
            TripCause::CliEstop => "cli-estop",
            TripCause::BadState => "bad-state",
            TripCause::JointVelocity => "joint-velocity",
            TripCause::BadFrame => "bad-frame",
            TripCause::CommandLimit => "command-limit",
            TripCause::Stall => "stall",
        }
    }

    pub fn from_u8(v: u8) -> Option<TripCause> {
        Some(match v {
            1 => TripCause::Silence,
            2 => TripCause::Fall,
            3 => TripCause::JointLimit,
            4 => TripCause::NonFinite,
            5 => TripCause::Power,
            6 => TripCause::RemoteEstop,
            7 => TripCause::CliEstop,
            8 => TripCause::BadState,
            9 => TripCause::JointVelocity,
            10 => TripCause::BadFrame,
            11 => TripCause::CommandLimit,
            12 => TripCause::Stall,
            _ => return None,
        })
    }
}

/// Refused frames in a row (no valid state between) that trip `bad-frame` in a moving mode: a
/// single damaged datagram is noise, three in a row (6 ms at 500 Hz) a broken link.
pub const BAD_FRAME_RUN: u32 = 3;

/// What the loop saw this tick, beside the state itself.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Watch {
    /// Seconds the robot has left our commands unanswered.
    pub silence_s: f32,
    /// Seconds since the previous tick started (monotonic).
    pub tick_gap_s: f32,
    /// Refused frames (CRC, length, level, firmware) since the newest valid state.
    pub bad_frame_run: u32,
    /// A new valid state arrived for this tick (PowerProtect counts only those).
    pub fresh: bool,
}

/// A latched trip: cause, when, and the value that caused it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Trip {
    pub cause: TripCause,
    pub tick: u64,
    /// The joint (SDK index) for joint-limit trips, else 255.
    pub joint: u8,
    /// The offending value (seconds of silence, radians, watts...).
    pub value: f32,
}

/// A command frame the supervisor has approved. Only this module can make one.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SafeCmd(LowCmd);

impl SafeCmd {
    pub fn frame(&self) -> &LowCmd {
        &self.0
    }

    /// True if every joint gets the damping command (Kp = 0, Kd > 0, no torque, no target).
    pub fn is_damping(&self) -> bool {
        self.0.motors[..NUM_JOINTS]
            .iter()
            .all(|m| m.kp == 0.0 && m.kd > 0.0 && m.tau_nm == 0.0 && m.dq_radps == 0.0)
    }
}

impl crate::robot::udp::sealed::Sealed for SafeCmd {}

impl Approved for SafeCmd {
    fn frame(&self) -> &LowCmd {
        &self.0
    }
}

/// Why a trip could not be cleared.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ClearRefusal {
    NoState,
    Silent { age_s: f32 },
    EstopHeld,
    BadState { what: Implausible },
    Tilted { roll_rad: f32, pitch_rad: f32 },
    JointOutside { joint: u8, q_rad: f32 },
}

impl fmt::Display for ClearRefusal {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ClearRefusal::NoState => write!(f, "no state from the robot"),
            ClearRefusal::Silent { age_s } => {
                write!(
                    f,
                    "the robot is still silent (last state {:.0} ms ago)",
                    age_s * 1e3
                )
            }
            ClearRefusal::EstopHeld => write!(f, "the remote's e-stop buttons are still held"),
            ClearRefusal::BadState { what } => {
                write!(f, "the robot is still sending implausible states ({what})")
            }
            ClearRefusal::Tilted {
                roll_rad,
                pitch_rad,
            } => write!(
                f,
                "the trunk is still tilted (roll {roll_rad:.2} rad, pitch {pitch_rad:.2} rad)"
            ),
            ClearRefusal::JointOutside { joint, q_rad } => write!(
                f,
                "joint {} is beyond its mechanical stop ({q_rad:.3} rad)",
                crate::robot::joints::SDK_JOINT_NAMES[*joint as usize]
            ),
        }
    }
}

/// What the supervisor watches in one state.
#[derive(Debug, Clone)]
pub struct Supervisor {
    silence_timeout_s: f32,
    max_roll_rad: f32,
    max_pitch_rad: f32,
    limit_margin_rad: f32,
    /// The trip window in the moving modes: the SDK range widened by `limit_margin_rad`,
    /// within `joints.stop_margin_rad` of the mechanical stops.
    trip_min_rad: Sdk<f32>,
    trip_max_rad: Sdk<f32>,
    /// The mechanical range: beyond it (by `limit_margin_rad`) a joint trips in StandUp and
    /// SitDown, and is never cleared.
    mech_min_rad: Sdk<f32>,
    mech_max_rad: Sdk<f32>,
    power_limit_w: f32,
    power_trip_count: u32,
    velocity_limit_radps: Sdk<f32>,
    /// `safety.joint_velocity_persist_ms`, s.
    overspeed_persist_s: f32,
    /// How long some joint has been beyond its speed limit (None: none is).
    overspeed_s: Option<f32>,
    stall_timeout_s: f32,
    /// What a motor command may ask for: `approve()` holds every proposal to these.
    limits: CommandLimits,
    estop_mask: u16,
    damping: LowCmd,
    dry_run: bool,
    power_counter: u32,
    last_power_w: f32,
    latched: Option<Trip>,
    trips: u32,
}

/// The configured bounds of a motor command.
#[derive(Debug, Clone, Copy, PartialEq)]
struct CommandLimits {
    tau_max_nm: Sdk<f32>,
    /// Targets with stiffness (Kp > 0) lie within the target limits.
    q_min_rad: Sdk<f32>,
    q_max_rad: Sdk<f32>,
    dq_max_radps: Sdk<f32>,
    /// The largest gains the configuration uses (stand-up, policy, damping).
    kp_max: f32,
    kd_max: f32,
}

/// Rounding slack of the limits (f32 arithmetic upstream).
const LIMIT_SLACK: f32 = 1e-4;

impl CommandLimits {
    /// The first value of `m` (motor `i`) outside the limits, if any.
    fn violation(&self, i: usize, m: &MotorCmd) -> Option<f32> {
        if i >= NUM_JOINTS {
            // The unused slots carry nothing.
            return [m.tau_nm, m.kp, m.kd].into_iter().find(|v| *v != 0.0);
        }
        let within = |v: f32, lo: f32, hi: f32| v >= lo - LIMIT_SLACK && v <= hi + LIMIT_SLACK;
        let tau = self.tau_max_nm.0[i];
        if !within(m.tau_nm, -tau, tau) {
            return Some(m.tau_nm);
        }
        if !within(m.kp, 0.0, self.kp_max) {
            return Some(m.kp);
        }
        if !within(m.kd, 0.0, self.kd_max) {
            return Some(m.kd);
        }
        if m.kp > 0.0 && !within(m.q_rad, self.q_min_rad.0[i], self.q_max_rad.0[i]) {
            return Some(m.q_rad);
        }
        let dq = self.dq_max_radps.0[i];
        if m.kd > 0.0 && !within(m.dq_radps, -dq, dq) {
            return Some(m.dq_radps);
        }
        None
    }
}

/// The first joint outside `[lo - widen, hi + widen]`, and its position.
fn outside(st: &LowState, lo: &Sdk<f32>, hi: &Sdk<f32>, widen: f32) -> Option<(usize, f32)> {
    (0..NUM_JOINTS).find_map(|i| {
        let q = st.motors[i].q_rad;
        (q < lo.0[i] - widen || q > hi.0[i] + widen).then_some((i, q))
    })
}

/// Roll and pitch (rad) of a (w, x, y, z) quaternion.
pub fn roll_pitch(q: [f32; 4]) -> (f32, f32) {
    let [w, x, y, z] = q;
    let roll = (2.0 * (w * x + y * z)).atan2(1.0 - 2.0 * (x * x + y * y));
    let pitch = (2.0 * (w * y - z * x)).clamp(-1.0, 1.0).asin();
    (roll, pitch)
}

impl Supervisor {
    pub fn new(cfg: &Config) -> Supervisor {
        let s = &cfg.safety;
        let j = &cfg.joints;
        let tol = s.joint_limit_margin_rad;
        let trip_min: [f32; NUM_JOINTS] = std::array::from_fn(|i| {
            (j.limits_rad(i)[0] - tol).max(j.mech_limits_rad(i)[0] + j.stop_margin_rad)
        });
        let trip_max: [f32; NUM_JOINTS] = std::array::from_fn(|i| {
            (j.limits_rad(i)[1] + tol).min(j.mech_limits_rad(i)[1] - j.stop_margin_rad)
        });
        let limits = CommandLimits {
            tau_max_nm: Sdk(j.torque_limit_nm.sdk_array()),
            q_min_rad: Sdk(std::array::from_fn(|i| j.target_limits_rad(i)[0])),
            q_max_rad: Sdk(std::array::from_fn(|i| j.target_limits_rad(i)[1])),
            dq_max_radps: Sdk(j.velocity_limit_radps.sdk_array()),
            kp_max: cfg.modes.stand_kp.max(cfg.policy.kp),
            kd_max: cfg
                .modes
                .stand_kd
                .max(cfg.policy.kd)
                .max(cfg.modes.damping_kd),
        };
        let mut damping = LowCmd::default();
        for m in damping.motors[..NUM_JOINTS].iter_mut() {
            *m = MotorCmd::damping(cfg.modes.damping_kd);
        }
        Supervisor {
            silence_timeout_s: s.silence_timeout_ms / 1000.0,
            max_roll_rad: s.max_roll_rad,
            max_pitch_rad: s.max_pitch_rad,
            limit_margin_rad: s.joint_limit_margin_rad,
            trip_min_rad: Sdk(trip_min),
            trip_max_rad: Sdk(trip_max),
            mech_min_rad: Sdk(std::array::from_fn(|i| j.mech_limits_rad(i)[0])),
            mech_max_rad: Sdk(std::array::from_fn(|i| j.mech_limits_rad(i)[1])),
            power_limit_w: s.power_limit_w,
            power_trip_count: s.power_trip_count,
            velocity_limit_radps: Sdk(j.velocity_limit_radps.sdk_array()),
            overspeed_persist_s: s.joint_velocity_persist_ms / 1000.0,
            overspeed_s: None,
            stall_timeout_s: s.stall_timeout_ms() / 1000.0,
            limits,
            estop_mask: button_mask(&s.estop_buttons).expect("validated at load"),
            damping,
            dry_run: s.dry_run,
            power_counter: 0,
            last_power_w: 0.0,
            latched: None,
            trips: 0,
        }
    }

    pub fn latched(&self) -> Option<Trip> {
        self.latched
    }

    pub fn trips(&self) -> u32 {
        self.trips
    }

    pub fn power_w(&self) -> f32 {
        self.last_power_w
    }

    pub fn silence_timeout_s(&self) -> f32 {
        self.silence_timeout_s
    }

    pub fn dry_run(&self) -> bool {
        self.dry_run
    }

    /// Latches a trip unless one is latched already (the first cause is the one that matters).
    pub fn trip(&mut self, trip: Trip) {
        if self.latched.is_none() {
            self.latched = Some(trip);
            self.trips += 1;
        }
    }

    /// The trip window `[lo, hi]` of SDK joint `i` in Locomotion and Docking.
    pub fn trip_limits_rad(&self, i: usize) -> [f32; 2] {
        [self.trip_min_rad.0[i], self.trip_max_rad.0[i]]
    }

    /// Checks one tick. Silence, bad frames, the loop's own stalls, fall, limits, joint
    /// velocity and power only matter in the modes that drive the joints. The remote e-stop
    /// works in every mode.
    pub fn check(
        &mut self,
        tick: u64,
        scope: Scope,
        state: Option<&LowState>,
        watch: &Watch,
        bad: Option<&BadFrame>,
    ) {
        let silence_s = watch.silence_s;
        let trip = |cause, joint: usize, value: f32| Trip {
            cause,
            tick,
            joint: joint as u8,
            value,
        };
        if scope != Scope::Idle
            && let Some(b) = bad.filter(|b| b.fresh)
        {
            self.trip(trip(TripCause::BadState, 255, b.what.value()));
        }
        if scope != Scope::Idle {
            // The last command stayed on the motors for the whole gap: damp now.
            if watch.tick_gap_s > self.stall_timeout_s {
                self.trip(trip(TripCause::Stall, 255, watch.tick_gap_s));
            }
            if watch.bad_frame_run >= BAD_FRAME_RUN {
                self.trip(trip(TripCause::BadFrame, 255, watch.bad_frame_run as f32));
            }
        }
        let Some(st) = state else {
            return;
        };
        let remote = Remote::decode(&st.wireless_remote);
        if remote.held(self.estop_mask) {
            self.trip(trip(TripCause::RemoteEstop, 255, remote.buttons as f32));
        }
        // PowerProtect counts states, not ticks: a state repeated through a silence is not news.
        let power = if watch.fresh {
            st.motors[..NUM_JOINTS]
                .iter()
                .map(|m| (m.tau_est_nm * m.dq_radps).abs())
                .sum()
        } else {
            self.last_power_w
        };
        self.last_power_w = power;
        if scope == Scope::Idle {
            self.power_counter = 0;
            self.overspeed_s = None;
            return;
        }
        if silence_s > self.silence_timeout_s {
            self.trip(trip(TripCause::Silence, 255, silence_s));
            return;
        }
        let (roll, pitch) = roll_pitch(st.imu.quaternion_wxyz);
        if roll.abs() > self.max_roll_rad {
            self.trip(trip(TripCause::Fall, 255, roll));
        }
        if pitch.abs() > self.max_pitch_rad {
            self.trip(trip(TripCause::Fall, 255, pitch));
        }
        // StandUp and SitDown fold and unfold the legs against the ground under the trunk's
        // weight (a folded knee rests on its stop when lying, and sags toward it part-way up
        // or down), slowly and with targets inside the stops: there only the mechanical stops
        // themselves count. Locomotion and Docking trip before them.
        let outside = if scope == Scope::Ramp {
            outside(
                st,
                &self.mech_min_rad,
                &self.mech_max_rad,
                self.limit_margin_rad,
            )
        } else {
            outside(st, &self.trip_min_rad, &self.trip_max_rad, 0.0)
        };
        if let Some((i, q)) = outside {
            self.trip(trip(TripCause::JointLimit, i, q));
        }
        let fast =
            (0..NUM_JOINTS).find(|&i| st.motors[i].dq_radps.abs() > self.velocity_limit_radps.0[i]);
        // The overspeed's duration, from the first state beyond the limit (a state repeated
        // through a gap still says so: nothing has shown the joint slowed).
        self.overspeed_s = fast.map(|_| self.overspeed_s.map_or(0.0, |t| t + watch.tick_gap_s));
        if let (Some(i), Some(lasted)) = (fast, self.overspeed_s)
            && lasted + 1e-6 >= self.overspeed_persist_s
        {
            self.trip(trip(TripCause::JointVelocity, i, st.motors[i].dq_radps));
        }
        if watch.fresh {
            if power > self.power_limit_w {
                self.power_counter += 1;
            } else {
                self.power_counter = self.power_counter.saturating_sub(1);
            }
        }
        if self.power_counter > self.power_trip_count {
            self.trip(trip(TripCause::Power, 255, power));
        }
    }

    /// Clears a latched trip, if its cause is gone. The robot stays in Damping.
    pub fn clear(
        &mut self,
        state: Option<&LowState>,
        silence_s: f32,
        bad: Option<&BadFrame>,
    ) -> Result<(), ClearRefusal> {
        if self.latched.is_none() {
            return Ok(());
        }
        let Some(st) = state else {
            return Err(ClearRefusal::NoState);
        };
        if silence_s > self.silence_timeout_s {
            return Err(ClearRefusal::Silent { age_s: silence_s });
        }
        if Remote::decode(&st.wireless_remote).held(self.estop_mask) {
            return Err(ClearRefusal::EstopHeld);
        }
        if let Some(b) = bad.filter(|b| b.age_s <= self.silence_timeout_s) {
            return Err(ClearRefusal::BadState { what: b.what });
        }
        let (roll, pitch) = roll_pitch(st.imu.quaternion_wxyz);
        if roll.abs() > self.max_roll_rad || pitch.abs() > self.max_pitch_rad {
            return Err(ClearRefusal::Tilted {
                roll_rad: roll,
                pitch_rad: pitch,
            });
        }
        // Lying folded is outside the trip window but fine to stand up from; beyond a
        // mechanical stop is a fault.
        let m = self.limit_margin_rad;
        if let Some((i, q)) = outside(st, &self.mech_min_rad, &self.mech_max_rad, m) {
            return Err(ClearRefusal::JointOutside {
                joint: i as u8,
                q_rad: q,
            });
        }
        self.latched = None;
        self.power_counter = 0;
        Ok(())
    }

    /// The damping frame: what leaves whenever anything is wrong.
    pub fn damping(&self) -> SafeCmd {
        SafeCmd(self.damping)
    }

    /// Approves a proposed frame: non-finite values trip `non-finite`, a torque, gain or
    /// target beyond the configured limits trips `command-limit` (a fault upstream: nothing is
    /// clamped here), and both become damping; a latched trip or dry-run send damping instead
    /// of the proposal.
    pub fn approve(&mut self, tick: u64, proposal: &LowCmd) -> SafeCmd {
        let bad = proposal.motors.iter().position(|m| {
            !(m.q_rad.is_finite()
                && m.dq_radps.is_finite()
                && m.tau_nm.is_finite()
                && m.kp.is_finite()
                && m.kd.is_finite())
        });
        if let Some(motor) = bad {
            self.trip(Trip {
                cause: TripCause::NonFinite,
                tick,
                joint: motor as u8,
                value: f32::NAN,
            });
        }
        let beyond = proposal
            .motors
            .iter()
            .enumerate()
            .find_map(|(i, m)| self.limits.violation(i, m).map(|v| (i, v)));
        if let Some((motor, value)) = beyond {
            self.trip(Trip {
                cause: TripCause::CommandLimit,
                tick,
                joint: motor as u8,
                value,
            });
        }
        if self.latched.is_some() || self.dry_run {
            return self.damping();
        }
        SafeCmd(*proposal)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fresh() -> Watch {
        Watch {
            tick_gap_s: 0.002,
            fresh: true,
            ..Watch::default()
        }
    }

    fn state(f: impl FnOnce(&mut LowState)) -> LowState {
        let mut st = LowState::default();
        for (i, m) in st.motors[..NUM_JOINTS].iter_mut().enumerate() {
            m.q_rad = [0.0, 0.8, -1.5][i % 3];
        }
        f(&mut st);
        st
    }

    #[test]
    fn power_protect_trips_after_the_counter_passes_its_limit() {
        let mut s = Supervisor::new(&Config::default());
        let hot = state(|st| {
            for m in st.motors[..NUM_JOINTS].iter_mut() {
                m.tau_est_nm = 30.0;
                m.dq_radps = 5.0; // 12 x 150 W = 1800 W
            }
        });
        for tick in 0..5 {
            s.check(tick, Scope::Policy, Some(&hot), &fresh(), None);
            assert!(
                s.latched().is_none(),
                "tick {tick}: a short burst is allowed"
            );
        }
        s.check(5, Scope::Policy, Some(&hot), &fresh(), None);
        let t = s.latched().expect("tripped");
        assert_eq!(t.cause, TripCause::Power);
        assert!((t.value - 1800.0).abs() < 1.0);
        assert!(s.approve(6, &LowCmd::default()).is_damping());
    }

    #[test]
    fn power_bursts_that_cool_down_do_not_trip() {
        let mut s = Supervisor::new(&Config::default());
        // 70 N·m at 15 rad/s: 1050 W, within the joint's speed limit.
        let hot = state(|st| st.motors[0].tau_est_nm = 70.0);
        let hot = state(|st| {
            *st = hot;
            st.motors[0].dq_radps = 15.0;
        });
        let cool = state(|_| {});
        for tick in 0..1000 {
            let st = if tick % 2 == 0 { &hot } else { &cool };
            s.check(tick, Scope::Policy, Some(st), &fresh(), None);
        }
        assert!(s.latched().is_none());
    }

    #[test]
    fn approve_holds_every_command_to_the_configured_limits() {
        let cfg = Config::default();
        let stand = |i: usize| MotorCmd {
            mode: crate::robot::wire::MODE_SERVO,
            q_rad: [0.0, 0.8, -1.5][i % 3],
            dq_radps: 0.0,
            tau_nm: 0.0,
            kp: cfg.modes.stand_kp,
            kd: cfg.modes.stand_kd,
            reserve: [0; 3],
        };
        let mut good = LowCmd::default();
        for i in 0..NUM_JOINTS {
            good.motors[i] = stand(i);
        }
        good.motors[2].tau_nm = -44.4; // the calf's limit exactly
        let mut torque = good;
        for i in 0..NUM_JOINTS {
            torque.motors[i] = MotorCmd::torque(if i == 7 { 35.0 } else { -10.0 });
        }
        for ok in [
            good,
            torque,
            LowCmd::default(),
            *Supervisor::new(&cfg).damping().frame(),
        ] {
            let mut s = Supervisor::new(&cfg);
            assert!(s.approve(0, &ok) == SafeCmd(ok), "{:?}", ok.motors[0]);
            assert!(s.latched().is_none());
        }
        type Spoil = fn(&mut MotorCmd);
        let beyond: [(usize, Spoil); 7] = [
            (1, |m| m.tau_nm = 35.4),   // thigh limit 35.278
            (5, |m| m.kp = 200.0),      // above stand_kp and policy kp
            (8, |m| m.kd = 25.0),       // above every configured kd
            (11, |m| m.q_rad = -2.7),   // calf target limit -2.675
            (0, |m| m.q_rad = 1.2),     // hip target limit 0.873 (right hip mirrored)
            (4, |m| m.dq_radps = 30.0), // beyond the thigh's 20 rad/s
            (15, |m| m.tau_nm = 1.0),   // an unused slot
        ];
        for (motor, spoil) in beyond {
            let mut s = Supervisor::new(&cfg);
            let mut bad = good;
            spoil(&mut bad.motors[motor]);
            assert!(s.approve(3, &bad).is_damping(), "motor {motor}");
            let t = s.latched().expect("tripped");
            assert_eq!(
                (t.cause, t.joint as usize),
                (TripCause::CommandLimit, motor)
            );
            assert_eq!(t.cause.name(), "command-limit");
        }
    }

    #[test]
    fn power_protect_counts_fresh_states_not_ticks() {
        let mut s = Supervisor::new(&Config::default());
        let hot = state(|st| {
            for m in st.motors[..NUM_JOINTS].iter_mut() {
                m.tau_est_nm = 30.0;
                m.dq_radps = 5.0;
            }
        });
        s.check(0, Scope::Policy, Some(&hot), &fresh(), None);
        // The same state, repeated through 100 ticks of a (short) silence: one count.
        let stale = Watch {
            fresh: false,
            ..fresh()
        };
        for tick in 1..100 {
            s.check(tick, Scope::Policy, Some(&hot), &stale, None);
        }
        assert!(s.latched().is_none());
    }

    #[test]
    fn a_joint_too_fast_a_run_of_bad_frames_and_a_stall_trip_only_in_moving_modes() {
        let fast = state(|st| st.motors[5].dq_radps = -16.0); // the calf's limit: 15.89
        let cases: [(LowState, Watch, TripCause); 3] = [
            (fast, fresh(), TripCause::JointVelocity),
            (
                state(|_| {}),
                Watch {
                    bad_frame_run: BAD_FRAME_RUN,
                    ..fresh()
                },
                TripCause::BadFrame,
            ),
            (
                state(|_| {}),
                Watch {
                    tick_gap_s: 0.021, // the silence timeout, 20 ms, is the stall's default
                    ..fresh()
                },
                TripCause::Stall,
            ),
        ];
        let mut at_once = Config::default();
        at_once.safety.joint_velocity_persist_ms = 0.0;
        for (st, watch, cause) in cases {
            let mut s = Supervisor::new(&at_once);
            s.check(0, Scope::Idle, Some(&st), &watch, None);
            assert!(s.latched().is_none(), "{cause:?} in Passive");
            s.check(1, Scope::Ramp, Some(&st), &watch, None);
            assert_eq!(s.latched().map(|t| t.cause), Some(cause));
        }
        let mut s = Supervisor::new(&Config::default());
        let almost = Watch {
            tick_gap_s: 0.019,
            bad_frame_run: BAD_FRAME_RUN - 1,
            ..fresh()
        };
        s.check(0, Scope::Policy, Some(&state(|_| {})), &almost, None);
        assert!(s.latched().is_none());
    }

    #[test]
    fn a_joint_too_fast_trips_once_the_overspeed_has_lasted_its_time() {
        // Default 10 ms: at 500 Hz the sixth state in a row beyond the limit trips.
        let fast = state(|st| st.motors[2].dq_radps = 16.5);
        let slow = state(|st| st.motors[2].dq_radps = 12.0);
        let mut s = Supervisor::new(&Config::default());
        for tick in 0..5 {
            s.check(tick, Scope::Policy, Some(&fast), &fresh(), None);
        }
        assert!(s.latched().is_none(), "8 ms beyond the limit: an impact");
        // Back under the limit: the next overspeed starts from zero.
        s.check(5, Scope::Policy, Some(&slow), &fresh(), None);
        for tick in 6..11 {
            s.check(tick, Scope::Policy, Some(&fast), &fresh(), None);
        }
        assert!(s.latched().is_none());
        s.check(11, Scope::Policy, Some(&fast), &fresh(), None);
        let t = s.latched().expect("10 ms beyond the limit trips");
        assert_eq!(
            (t.cause, t.joint, t.value),
            (TripCause::JointVelocity, 2, 16.5)
        );
        // A gap counts as time: the second state after a 20 ms gap trips at once.
        let mut s = Supervisor::new(&Config::default());
        s.check(0, Scope::Policy, Some(&fast), &fresh(), None);
        let gap = Watch {
            tick_gap_s: 0.012,
            ..fresh()
        };
        s.check(1, Scope::Policy, Some(&fast), &gap, None);
        assert_eq!(s.latched().map(|t| t.cause), Some(TripCause::JointVelocity));
    }

    #[test]
    fn checks_other_than_the_estop_wait_for_a_moving_mode() {
        let mut s = Supervisor::new(&Config::default());
        let fallen = state(|st| {
            st.imu.quaternion_wxyz = [
                std::f32::consts::FRAC_1_SQRT_2,
                std::f32::consts::FRAC_1_SQRT_2,
                0.0,
                0.0,
            ]
        });
        s.check(
            0,
            Scope::Idle,
            Some(&fallen),
            &Watch {
                silence_s: 10.0,
                ..fresh()
            },
            None,
        );
        assert!(
            s.latched().is_none(),
            "Passive on a fallen robot: nothing to stop"
        );
        s.check(1, Scope::Policy, Some(&fallen), &fresh(), None);
        assert_eq!(s.latched().unwrap().cause, TripCause::Fall);
        assert!(matches!(
            s.clear(Some(&fallen), 0.0, None),
            Err(ClearRefusal::Tilted { .. })
        ));
        assert!(s.clear(Some(&state(|_| {})), 0.0, None).is_ok());
    }
}
