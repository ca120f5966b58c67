//! Where each tick's time goes: the loop measures its phases, its wall time and its own CPU
//! time per tick ([`TickTiming`], handed to the IPC thread by a ring like the snapshots), the
//! IPC thread keeps them in fixed histograms ([`TickStats`]) and publishes their percentiles
//! once a second on `himha/<instance>/timing` ([`TimingMsg`]) for `himha status`.
//! [`FloorSleeper`] measures the machine's own wake-up lateness beside the loop.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;

use crate::clock::{monotonic_ns, sleep_until, thread_cpu_ns};
use crate::control::stats::{Histogram, Percentiles};
use crate::ipc::service::{IpcError, iox, latest_subscriber, node, service_name};

/// The phases of a tick, in order; they add up to the tick's wall time.
pub const PHASES: [&str; 5] = [
    "receive_decode",
    "supervisor_mode",
    "policy_step",
    "encode_send",
    "snapshot",
];
/// A tick that starts later than this fraction of a period after its deadline is late.
pub(crate) const LATE_FRACTION: u64 = 10;

pub const RECEIVE: usize = 0;
pub const CONTROL: usize = 1;
pub const POLICY: usize = 2;
pub const SEND: usize = 3;
pub const SNAPSHOT: usize = 4;

/// What one tick cost, as the loop measured it.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct TickTiming {
    pub tick: u64,
    /// How late the tick woke after its deadline, ns.
    pub late_ns: u64,
    /// Wall time of each phase ([`PHASES`]), ns.
    pub phase_ns: [u32; 5],
    /// Wall time from the wake-up to the snapshot handed over, ns.
    pub wall_ns: u32,
    /// The loop thread's CPU time over the same span (`CLOCK_THREAD_CPUTIME_ID`), ns: wall
    /// minus CPU is time the thread was not running (preempted).
    pub cpu_ns: u32,
    /// A policy step ran in this tick.
    pub policy: bool,
}

/// The figures of one kind of tick (policy ticks or the others).
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct KindTiming {
    pub ticks: u64,
    pub receive_decode: Percentiles,
    pub supervisor_mode: Percentiles,
    pub policy_step: Percentiles,
    pub encode_send: Percentiles,
    pub snapshot: Percentiles,
    pub wall: Percentiles,
    pub cpu: Percentiles,
}

impl KindTiming {
    fn from_parts(phases: [Percentiles; 5], wall: Percentiles, cpu: Percentiles) -> KindTiming {
        let [
            receive_decode,
            supervisor_mode,
            policy_step,
            encode_send,
            snapshot,
        ] = phases;
        KindTiming {
            ticks: wall.count,
            receive_decode,
            supervisor_mode,
            policy_step,
            encode_send,
            snapshot,
            wall,
            cpu,
        }
    }

    fn phases(&self) -> [&Percentiles; 5] {
        [
            &self.receive_decode,
            &self.supervisor_mode,
            &self.policy_step,
            &self.encode_send,
            &self.snapshot,
        ]
    }

    /// One readable line: wall and CPU, then each phase's p50 / p99.
    pub fn line(&self) -> String {
        let mut s = format!(
            "n {}: wall p50 {:.1} p99 {:.1} max {:.1} us, cpu p50 {:.1} p99 {:.1} max {:.1} us; phases p50/p99 us:",
            self.ticks,
            self.wall.p50_us,
            self.wall.p99_us,
            self.wall.max_us,
            self.cpu.p50_us,
            self.cpu.p99_us,
            self.cpu.max_us
        );
        for (name, p) in PHASES.iter().zip(self.phases()) {
            if p.count > 0 && p.max_us > 0.0 {
                s += &format!(" {name} {:.1}/{:.1}", p.p50_us, p.p99_us);
            }
        }
        s
    }
}

/// Where the time went over a run (or so far).
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct TimingSummary {
    pub policy_ticks: KindTiming,
    pub other_ticks: KindTiming,
    /// How late each tick woke after its deadline.
    pub lateness: Percentiles,
}

/// The histograms behind a [`TimingSummary`] (kept by the IPC thread).
#[derive(Default)]
pub struct TickStats {
    /// Index 0: ticks without a policy step, 1: with.
    phases: [[Histogram; 5]; 2],
    wall: [Histogram; 2],
    cpu: [Histogram; 2],
    lateness: Histogram,
}

impl TickStats {
    pub fn record(&mut self, t: &TickTiming) {
        let k = t.policy as usize;
        for (h, &ns) in self.phases[k].iter_mut().zip(&t.phase_ns) {
            h.record_ns(ns as u64);
        }
        self.wall[k].record_ns(t.wall_ns as u64);
        self.cpu[k].record_ns(t.cpu_ns as u64);
        self.lateness.record_ns(t.late_ns);
    }

    pub fn ticks(&self) -> u64 {
        self.lateness.count()
    }

    pub fn summary(&self) -> TimingSummary {
        let kind = |k: usize| {
            KindTiming::from_parts(
                std::array::from_fn(|i| self.phases[k][i].percentiles()),
                self.wall[k].percentiles(),
                self.cpu[k].percentiles(),
            )
        };
        TimingSummary {
            policy_ticks: kind(1),
            other_ticks: kind(0),
            lateness: self.lateness.percentiles(),
        }
    }
}

/// What a clock read costs, ns (median of many back-to-back reads on the calling thread).
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct MeasureCost {
    pub monotonic_read_ns: f64,
    pub thread_cpu_read_ns: f64,
    /// What the timing adds to a tick without a policy step (4 monotonic and 2 CPU-clock
    /// reads; a policy tick adds 2 monotonic reads more), ns.
    pub per_tick_ns: f64,
}

/// Monotonic clock reads the timing adds to a tick without a policy step.
const TIMING_MONOTONIC_READS: f64 = 4.0;
const TIMING_CPU_READS: f64 = 2.0;

/// Median cost of one call of `read`, ns, timed in batches of 100.
fn read_cost_ns(read: fn() -> u64) -> f64 {
    let mut batches = [0.0; 51];
    for b in batches.iter_mut() {
        let t = Instant::now();
        for _ in 0..100 {
            std::hint::black_box(read());
        }
        *b = t.elapsed().as_nanos() as f64 / 100.0;
    }
    batches.sort_by(f64::total_cmp);
    batches[batches.len() / 2]
}

/// Measures the clocks the loop's timing reads, on the calling thread.
pub fn measure_cost() -> MeasureCost {
    let monotonic_read_ns = read_cost_ns(monotonic_ns);
    let thread_cpu_read_ns = read_cost_ns(thread_cpu_ns);
    MeasureCost {
        monotonic_read_ns,
        thread_cpu_read_ns,
        per_tick_ns: TIMING_MONOTONIC_READS * monotonic_read_ns
            + TIMING_CPU_READS * thread_cpu_read_ns,
    }
}

/// The percentiles `himha status` shows, as published on `himha/<instance>/timing`.
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("himha::LoopTiming_v1")]
pub struct TimingMsg {
    pub ticks: u64,
    /// `[kind][figure]` count: kind 0 = ticks without a policy step, 1 = with; figure = the
    /// five phases, wall, CPU.
    pub count: [[u64; 7]; 2],
    /// `[kind][figure][p50, p99, max, mean]`, µs.
    pub us: [[[f32; 4]; 7]; 2],
    pub lateness_us: [f32; 4],
    pub lateness_count: u64,
}

fn pack(p: &Percentiles) -> [f32; 4] {
    [p.p50_us, p.p99_us, p.max_us, p.mean_us].map(|v| v as f32)
}

fn unpack(count: u64, v: [f32; 4]) -> Percentiles {
    Percentiles {
        count,
        p50_us: v[0] as f64,
        p99_us: v[1] as f64,
        p999_us: None,
        max_us: v[2] as f64,
        mean_us: v[3] as f64,
    }
}

impl TimingMsg {
    pub fn from_summary(s: &TimingSummary) -> TimingMsg {
        let mut m = TimingMsg::default();
        for (k, kind) in [&s.other_ticks, &s.policy_ticks].into_iter().enumerate() {
            let figures = kind.phases().into_iter().chain([&kind.wall, &kind.cpu]);
            for (f, p) in figures.enumerate() {
                m.count[k][f] = p.count;
                m.us[k][f] = pack(p);
            }
        }
        m.ticks = s.lateness.count;
        m.lateness_count = s.lateness.count;
        m.lateness_us = pack(&s.lateness);
        m
    }

    /// The summary again (without p99.9, which is not published).
    pub fn summary(&self) -> TimingSummary {
        let kind = |k: usize| {
            let p = |f: usize| unpack(self.count[k][f], self.us[k][f]);
            KindTiming::from_parts(std::array::from_fn(p), p(5), p(6))
        };
        TimingSummary {
            policy_ticks: kind(1),
            other_ticks: kind(0),
            lateness: unpack(self.lateness_count, self.lateness_us),
        }
    }
}

pub type TimingPublisher = Publisher<ipc::Service, TimingMsg, ()>;

/// The service's timing publisher: a late subscriber gets the newest sample; it never waits.
pub fn timing_publisher(
    node: &Node<ipc::Service>,
    instance: &str,
) -> Result<TimingPublisher, IpcError> {
    let svc = node
        .service_builder(&service_name(instance, "timing")?)
        .publish_subscribe::<TimingMsg>()
        .history_size(1)
        .subscriber_max_buffer_size(2)
        .enable_safe_overflow(true)
        .max_publishers(1)
        .open_or_create()
        .map_err(iox("timing service"))?;
    svc.publisher_builder()
        .backpressure_strategy(BackpressureStrategy::DiscardData)
        .create()
        .map_err(iox("timing publisher"))
}

/// The subscribing side, for `himha status`.
pub type TimingSubscriber = Subscriber<ipc::Service, TimingMsg, ()>;

/// A subscriber to the service's timing; `Ok(None)` while no service publishes it (yet).
pub fn timing_subscriber(
    node: &Node<ipc::Service>,
    instance: &str,
) -> Result<Option<TimingSubscriber>, IpcError> {
    latest_subscriber(
        node,
        &service_name(instance, "timing")?,
        2,
        ["open timing service", "timing subscriber"],
    )
}

/// The newest sample waiting on `sub`, if any.
pub fn receive_latest(sub: &TimingSubscriber) -> Result<Option<TimingMsg>, IpcError> {
    let mut latest = None;
    while let Some(s) = sub.receive().map_err(iox("receive timing"))? {
        latest = Some(*s.payload());
    }
    Ok(latest)
}

/// The newest timing a running service published; `Ok(None)` if it publishes none (yet).
pub fn latest_timing(instance: &str, timeout: Duration) -> Result<Option<TimingMsg>, IpcError> {
    let node = node(instance, &format!("himha_timing_{}", std::process::id()))?;
    let Some(sub) = timing_subscriber(&node, instance)? else {
        return Ok(None);
    };
    let deadline = Instant::now() + timeout;
    loop {
        let latest = receive_latest(&sub)?;
        if latest.is_some() || Instant::now() > deadline {
            return Ok(latest);
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// How late a bare absolute-deadline sleeper woke: the machine's floor for the loop.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct Floor {
    pub lateness: Percentiles,
    /// Wake-ups later than a tenth of a period (the loop's "late").
    pub late: u64,
}

/// A thread that only sleeps to absolute deadlines at the loop's period (half a period out of
/// phase with it, so the two do not compete for a core at the same instant) and records how
/// late it woke.
pub struct FloorSleeper {
    stop: Arc<AtomicBool>,
    handle: std::thread::JoinHandle<Histogram>,
    period_ns: u64,
}

impl FloorSleeper {
    pub fn start(period_ns: u64) -> std::io::Result<FloorSleeper> {
        let stop = Arc::new(AtomicBool::new(false));
        let handle = {
            let stop = Arc::clone(&stop);
            std::thread::Builder::new()
                .name("himha-floor".into())
                .spawn(move || {
                    let mut h = Histogram::default();
                    let mut deadline = monotonic_ns() + period_ns + period_ns / 2;
                    while !stop.load(Ordering::Relaxed) {
                        sleep_until(deadline);
                        let late = monotonic_ns().saturating_sub(deadline);
                        h.record_ns(late);
                        // Like the loop: missed periods are skipped.
                        deadline += (late / period_ns + 1) * period_ns;
                    }
                    h
                })?
        };
        Ok(FloorSleeper {
            stop,
            handle,
            period_ns,
        })
    }

    pub fn finish(self) -> Floor {
        self.stop.store(true, Ordering::Relaxed);
        let h = self.handle.join().unwrap_or_default();
        Floor {
            lateness: h.percentiles(),
            late: h.count_above_ns(self.period_ns / LATE_FRACTION),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_published_message_carries_the_summary() {
        let mut stats = TickStats::default();
        for k in 0..100u64 {
            stats.record(&TickTiming {
                tick: k,
                late_ns: 3000 + k,
                phase_ns: [2000, 1000, if k % 10 == 0 { 15_000 } else { 0 }, 4000, 500],
                wall_ns: if k % 10 == 0 { 22_500 } else { 7500 },
                cpu_ns: 7000,
                policy: k % 10 == 0,
            });
        }
        let s = stats.summary();
        assert_eq!(s.policy_ticks.ticks, 10);
        assert_eq!(s.other_ticks.ticks, 90);
        assert_eq!(s.policy_ticks.policy_step.p50_us, 15.0);
        assert_eq!(s.other_ticks.policy_step.max_us, 0.0);
        let back = TimingMsg::from_summary(&s).summary();
        assert_eq!(back.policy_ticks.wall.p50_us, 22.5);
        assert_eq!(back.other_ticks.receive_decode.count, 90);
        assert_eq!(back.lateness.count, 100);
        assert!(back.policy_ticks.line().contains("policy_step 15.0/15.0"));
        assert!(!back.other_ticks.line().contains("policy_step"));
    }
}
