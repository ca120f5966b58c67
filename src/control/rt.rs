//! The real-time loop: absolute deadlines, newest state in, one approved frame out, a snapshot
//! handed to the IPC thread, with what each phase of the tick cost. Between ticks it waits on
//! the socket for the robot's answer and hands that state to the IPC thread as soon as it
//! arrives (the controller still reads it at the next deadline). Nothing here allocates, locks
//! or logs after start-up; the only system calls are the socket, the clocks, the sleep and the
//! IPC thread's eventfd.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use crate::clock::{monotonic_ns, realtime_ns, sleep_until, thread_cpu_ns};
use crate::control::controller::{BadFrame, Controller, Envelope, Reply, TickInput, Watch};
use crate::control::signals;
use crate::control::timing::{CONTROL, LATE_FRACTION, POLICY, RECEIVE, SEND, SNAPSHOT, TickTiming};
use crate::ipc::ring::{Consumer, Producer};
use crate::ipc::types::{LocoState, StateArrival};
use crate::ipc::wake::{self, Wake};
use crate::policy::PolicyEngine;
use crate::robot::udp::{Implausible, RobotLink};

/// The wait for the robot's answer ends this fraction of a period before the next deadline, so
/// the deadline itself is still met by `clock_nanosleep`.
const ANSWER_GUARD_FRACTION: u64 = 8;

/// Counters the loop keeps itself.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LoopCounters {
    pub ticks: u64,
    pub late_ticks: u64,
    /// Periods skipped because a tick ran past the next deadline.
    pub overruns: u64,
    pub snapshots_dropped: u64,
    pub replies_dropped: u64,
    /// Arrivals the loop could not hand to the IPC thread.
    pub arrivals_dropped: u64,
    pub max_compute_ns: u64,
    /// Tick timings the loop could not hand to the IPC thread.
    pub timings_dropped: u64,
}

/// Everything the loop thread owns.
pub struct RtLoop<E> {
    pub link: RobotLink,
    pub controller: Controller<E>,
    pub period_ns: u64,
    pub snapshots: Producer<LocoState>,
    /// Each new state as soon as the loop has read it.
    pub arrivals: Producer<StateArrival>,
    /// Signalled once per period, when the robot's answer arrived or the wait for it ended: the
    /// IPC thread then takes the snapshot, the arrival and any replies in one wake-up.
    pub wake: Arc<Wake>,
    pub requests: Consumer<(u64, Envelope)>,
    /// `damp` alone, taken before the other requests: never behind a full queue.
    pub urgent: Consumer<(u64, Envelope)>,
    pub replies: Producer<(u64, Reply)>,
    /// What each tick cost, for the IPC thread's statistics.
    pub timings: Producer<TickTiming>,
    pub stop: Arc<AtomicBool>,
    /// Ticks to run at most (None = until stopped).
    pub max_ticks: Option<u64>,
    /// How long damping goes out after a stop was asked for, before the loop ends
    /// (`safety.shutdown_damping_s`), ns.
    pub shutdown_damping_ns: u64,
}

/// The per-tick state of the loop (kept apart so `tick` can be driven by a test clock).
pub struct LoopState {
    pub counters: LoopCounters,
    pub start_ns: u64,
    pub prev_tick_ns: u64,
    pub last_state_ns: Option<u64>,
    /// The first command sent since the newest state arrived (None: all answered).
    pub unanswered_since_ns: Option<u64>,
    pub last_state_utc_ns: u64,
    pub snapshot: LocoState,
    /// Monotonic time a stop was asked for (ns), and the tick count then.
    pub stopping_since: Option<(u64, u64)>,
    /// Monotonic time and kind of the newest state frame refused for its content.
    pub last_bad_frame: Option<(u64, Implausible)>,
    /// How late the current tick woke after its deadline, ns (set by `run`).
    pub late_ns: u64,
    /// Implausible frames counted as of the previous tick (frames read between ticks are this
    /// tick's news, as if the tick had read them).
    pub implausible_seen: u64,
    /// Valid states already handed over as arrivals (the link's `accepted` count).
    pub forwarded_states: u64,
    pub arrivals_sent: u64,
}

impl LoopState {
    pub fn new(now_ns: u64) -> LoopState {
        LoopState {
            counters: LoopCounters::default(),
            start_ns: now_ns,
            prev_tick_ns: now_ns,
            last_state_ns: None,
            unanswered_since_ns: None,
            last_state_utc_ns: 0,
            snapshot: LocoState::default(),
            stopping_since: None,
            last_bad_frame: None,
            late_ns: 0,
            implausible_seen: 0,
            forwarded_states: 0,
            arrivals_sent: 0,
        }
    }
}

impl<E: PolicyEngine> RtLoop<E> {
    /// Runs until stopped (or `max_ticks`), then sends damping for a while and returns.
    pub fn run(mut self) -> (LoopCounters, RtLoop<E>) {
        let start = monotonic_ns();
        let mut st = LoopState::new(start);
        let mut deadline = start + self.period_ns;
        loop {
            sleep_until(deadline);
            let now = monotonic_ns();
            let late_by = now.saturating_sub(deadline);
            if late_by > self.period_ns / LATE_FRACTION {
                st.counters.late_ticks += 1;
            }
            // Missed periods are skipped, never queued.
            if late_by >= self.period_ns {
                let missed = late_by / self.period_ns;
                st.counters.overruns += missed;
                deadline += missed * self.period_ns;
            }
            let stop_asked = self.stop.load(Ordering::Relaxed)
                || signals::received()
                || self.max_ticks.is_some_and(|m| st.counters.ticks >= m);
            if stop_asked && st.stopping_since.is_none() {
                st.stopping_since = Some((now, st.counters.ticks));
                self.controller.shutdown();
            }
            // Time, not ticks: skipped periods do not stretch it. But a damping frame has gone
            // out, even when the loop stalled right after the stop was asked for.
            if st.stopping_since.is_some_and(|(t, tick)| {
                now >= t + self.shutdown_damping_ns && st.counters.ticks > tick
            }) {
                break;
            }
            st.late_ns = late_by;
            self.tick(&mut st, now);
            deadline += self.period_ns;
            self.await_state(&mut st, deadline - self.period_ns / ANSWER_GUARD_FRACTION);
            self.wake.signal();
        }
        (st.counters, self)
    }

    /// After a tick: waits for the robot's answer (the first datagram, until monotonic
    /// `until_ns` at most) and hands a new valid state to the IPC thread at once. The datagrams
    /// only enter the link's pending state, which the next tick's poll reports as if it had
    /// drained them itself: the controller computes the same from the same frames.
    pub fn await_state(&mut self, st: &mut LoopState, until_ns: u64) {
        loop {
            let now = monotonic_ns();
            if now >= until_ns {
                return;
            }
            // A failed wait (EINTR included) reads as "nothing came": the deadline still holds.
            let wait = Duration::from_nanos(until_ns - now);
            if !wake::wait_readable(&[self.link.fd()], wait).is_ok_and(|r| r[0]) {
                return;
            }
            if self.link.drain() > 0 {
                self.forward_arrival(st);
                return;
            }
        }
    }

    /// Hands the newest valid state to the IPC thread if it has not been handed over yet.
    fn forward_arrival(&mut self, st: &mut LoopState) {
        let accepted = self.link.stats().accepted;
        if accepted == st.forwarded_states {
            return;
        }
        st.forwarded_states = accepted;
        let Some(state) = self.link.latest() else {
            return;
        };
        let last = &st.snapshot;
        let arrival = StateArrival {
            seq: st.arrivals_sent,
            arrival_utc_ns: self.link.latest_arrival_utc_ns(),
            first_tick: st.counters.ticks,
            robot_tick: state.tick,
            mode: last.mode,
            docking: last.docking,
            _pad: [0; 2],
            quaternion_wxyz: state.imu.quaternion_wxyz,
            gyroscope_radps: state.imu.gyroscope_radps,
            accelerometer_mps2: state.imu.accelerometer_mps2,
            est_vel_mps: last.est_vel_mps,
        };
        st.arrivals_sent += 1;
        if self.arrivals.push(arrival).is_err() {
            st.counters.arrivals_dropped += 1;
        }
    }

    /// One tick at monotonic time `now_ns`.
    pub fn tick(&mut self, st: &mut LoopState, now_ns: u64) {
        let cpu_start_ns = thread_cpu_ns();
        let period_ns = now_ns.saturating_sub(st.prev_tick_ns);
        st.prev_tick_ns = now_ns;
        let fresh = self.link.poll();
        if fresh {
            st.last_state_ns = Some(now_ns);
            st.last_state_utc_ns = self.link.latest_arrival_utc_ns();
            st.unanswered_since_ns = None;
        }
        let implausible = self.link.stats().implausible();
        let bad_now = implausible > st.implausible_seen;
        st.implausible_seen = implausible;
        if bad_now && let Some(what) = self.link.last_implausible() {
            st.last_bad_frame = Some((now_ns, what));
        }
        let bad_frame = st.last_bad_frame.map(|(t, what)| BadFrame {
            what,
            age_s: (now_ns - t) as f32 * 1e-9,
            fresh: bad_now,
        });
        // The state's age from its datagram's kernel receive stamp (real-time clock), not from
        // the tick that read it: after a stall of our own it reads as old as it is.
        let state_age_s = if st.last_state_ns.is_some() {
            realtime_ns().saturating_sub(st.last_state_utc_ns) as f32 * 1e-9
        } else {
            0.0
        };
        let silence_s = st
            .unanswered_since_ns
            .map_or(0.0, |t| now_ns.saturating_sub(t) as f32 * 1e-9);
        let latest = self.link.latest().copied();
        let t_received = monotonic_ns();
        let input = TickInput {
            state: latest.as_ref(),
            state_age_s,
            now_ns,
            watch: Watch {
                silence_s,
                tick_gap_s: period_ns as f32 * 1e-9,
                bad_frame_run: self.link.bad_frame_run(),
                fresh,
            },
            bad_frame,
        };
        // `damp` first: it never waits behind other requests.
        while let Some((id, env)) = self.urgent.pop().or_else(|| self.requests.pop()) {
            let reply = self.controller.request_from(&env, &input);
            if self.replies.push((id, reply)).is_err() {
                st.counters.replies_dropped += 1;
            }
        }
        let safe = self.controller.tick(&input);
        let t_controlled = monotonic_ns();
        // A send error (robot not listening yet) is counted by the link; the loop goes on.
        let _ = self.link.send(&safe);
        let t_sent = monotonic_ns();
        if st.last_state_ns.is_some() && st.unanswered_since_ns.is_none() {
            st.unanswered_since_ns = Some(t_sent);
        }

        let s = &mut st.snapshot;
        self.controller.snapshot(&input, s);
        s.tick = st.counters.ticks;
        s.time_ns = now_ns - st.start_ns;
        s.state_utc_ns = st.last_state_utc_ns;
        s.robot_ok = (st.last_state_ns.is_some()
            && silence_s < self.controller.supervisor().silence_timeout_s())
            as u8;
        let c = &st.counters;
        s.late_ticks = c.late_ticks;
        s.overruns = c.overruns;
        s.snapshots_dropped = c.snapshots_dropped;
        let l = self.link.stats();
        s.datagrams = l.datagrams;
        s.accepted = l.accepted;
        s.wrong_length = l.wrong_length;
        s.wrong_level = l.wrong_level;
        s.bad_crc = l.bad_crc;
        s.old_firmware = l.old_firmware;
        s.non_finite = l.non_finite;
        s.bad_quaternion = l.bad_quaternion;
        s.sent = l.sent;
        s.send_errors = l.send_errors;
        s.bad_velocity = l.bad_velocity;
        s.floods = l.floods;
        s.bad_frame_run = self.link.bad_frame_run();
        s.period_ns = period_ns.min(u32::MAX as u64) as u32;
        let compute_ns = monotonic_ns().saturating_sub(now_ns);
        s.compute_ns = compute_ns.min(u32::MAX as u64) as u32;
        st.counters.max_compute_ns = st.counters.max_compute_ns.max(compute_ns);
        if self.snapshots.push(st.snapshot).is_err() {
            st.counters.snapshots_dropped += 1;
        }
        // A state this tick read itself (it came after the wait ended) goes out now.
        self.forward_arrival(st);
        let cpu_ns = thread_cpu_ns().saturating_sub(cpu_start_ns);
        let t_end = monotonic_ns();
        let policy_ns = self.controller.policy_step_ns();
        let mut phase_ns = [0; 5];
        phase_ns[RECEIVE] = t_received.saturating_sub(now_ns);
        phase_ns[CONTROL] = t_controlled
            .saturating_sub(t_received)
            .saturating_sub(policy_ns.unwrap_or(0));
        phase_ns[POLICY] = policy_ns.unwrap_or(0);
        phase_ns[SEND] = t_sent.saturating_sub(t_controlled);
        phase_ns[SNAPSHOT] = t_end.saturating_sub(t_sent);
        let timing = TickTiming {
            tick: st.counters.ticks,
            late_ns: st.late_ns,
            phase_ns: phase_ns.map(saturate_u32),
            wall_ns: saturate_u32(t_end.saturating_sub(now_ns)),
            cpu_ns: saturate_u32(cpu_ns),
            policy: policy_ns.is_some(),
        };
        if self.timings.push(timing).is_err() {
            st.counters.timings_dropped += 1;
        }
        st.counters.ticks += 1;
    }
}

fn saturate_u32(ns: u64) -> u32 {
    ns.min(u32::MAX as u64) as u32
}
