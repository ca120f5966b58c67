//! The UAV side on a bench: asks for docking (refreshing the lease), prints what arrives with
//! its age, and checks the calm part of the Safety Period itself from the IMU messages, the
//! way a UAV would, without trusting the robot's own verdict.

use std::io::Write;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use serde_json::json;
use zenoh::Wait;
use zenoh::handlers::RingChannel;
use zenoh::qos::{CongestionControl, Priority};

use crate::link::calm::{CalmParams, CalmWindow, roll_pitch};
use crate::link::cdr::{self, Imu, TwistStamped};
use crate::link::status::DockingStatus;
use crate::link::{LinkError, parse_attachment, utc_now_ns, zconf};

/// What to ask for.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum DockPlan {
    /// `true` at the refresh rate for the whole run.
    On,
    /// `false` at the refresh rate until the status shows docking off.
    Off,
    /// On for `on_s`, off for `off_s`, again and again.
    Cycle { on_s: f64, off_s: f64 },
}

#[derive(Debug, Clone)]
pub struct UavOptions {
    pub mode: String,
    pub listen: Vec<String>,
    pub connect: Vec<String>,
    pub zenoh_config: Option<PathBuf>,
    pub request_key: String,
    pub imu_key: String,
    pub velocity_key: String,
    pub status_key: String,
    pub dock: Option<DockPlan>,
    pub refresh_hz: f64,
    pub duration: Duration,
    /// The Safety Period's calm part, as this UAV sees it.
    pub calm: CalmParams,
    /// Data older than this is treated as lost.
    pub max_age: Duration,
    /// One JSON line per message instead of a summary line twice a second.
    pub json: bool,
}

/// Per key: how many, how old, how many lost in between.
#[derive(Debug, Clone, Default)]
pub struct KeyStats {
    pub count: u64,
    pub malformed: u64,
    /// Messages missing between consecutive sequence numbers.
    pub seq_gaps: u64,
    pub ages_ms: Vec<f64>,
    last_seq: Option<u64>,
}

impl KeyStats {
    fn seen(&mut self, seq: Option<u64>, age_ms: Option<f64>) {
        self.count += 1;
        if let (Some(s), Some(last)) = (seq, self.last_seq)
            && s > last + 1
        {
            self.seq_gaps += s - last - 1;
        }
        if seq.is_some() {
            self.last_seq = seq;
        }
        if let Some(a) = age_ms {
            self.ages_ms.push(a);
        }
    }

    /// The `q`-quantile of the ages (0..=1), if any.
    pub fn age_quantile_ms(&self, q: f64) -> Option<f64> {
        if self.ages_ms.is_empty() {
            return None;
        }
        let mut v = self.ages_ms.clone();
        v.sort_by(f64::total_cmp);
        let i = ((v.len() - 1) as f64 * q).round() as usize;
        Some(v[i])
    }
}

/// What a run saw.
#[derive(Debug, Clone, Default)]
pub struct UavSummary {
    pub imu: KeyStats,
    pub velocity: KeyStats,
    pub status: KeyStats,
    pub requests_sent: u64,
    pub last_status: Option<DockingStatus>,
    /// This side's verdict at the end, and how long it held in total.
    pub ready: bool,
    pub ready_s: f64,
    /// Seconds from the start to the first "ready".
    pub first_ready_s: Option<f64>,
    pub metric: Option<f64>,
    /// The robot said ready at least once.
    pub robot_ready_seen: bool,
    pub elapsed_s: f64,
}

fn zerr(e: zenoh::Error) -> LinkError {
    LinkError::Open(e.to_string())
}

fn age_ms(stamp_ns: u64, now_ns: u64) -> f64 {
    (now_ns as f64 - stamp_ns as f64) * 1e-6
}

/// Why this side is not ready (None = ready).
fn not_ready_because(
    calm: &CalmWindow,
    status: Option<&(Instant, DockingStatus)>,
    last_imu: Option<(Instant, f64)>,
    max_age: Duration,
    now: Instant,
) -> Option<&'static str> {
    let Some((at, age_ms)) = last_imu else {
        return Some("no IMU");
    };
    if now - at > max_age || age_ms > max_age.as_secs_f64() * 1e3 {
        return Some("IMU stale");
    }
    match status {
        None => return Some("no status"),
        Some((t, _)) if now - *t > max_age.max(Duration::from_millis(600)) => {
            return Some("status stale");
        }
        Some((_, s)) if !s.docking => return Some("robot not docking"),
        Some((_, s)) if !s.lease_valid => return Some("lease expired"),
        _ => {}
    }
    if !calm.full() {
        return Some("window not full");
    }
    if !calm.calm() {
        return Some("not calm");
    }
    None
}

/// Runs until `duration` passes or `stop()` says so.
pub fn run(
    o: &UavOptions,
    stop: &dyn Fn() -> bool,
    out: &mut dyn Write,
) -> Result<UavSummary, LinkError> {
    let zcfg = zconf::build(&zconf::ZenohSettings {
        mode: &o.mode,
        listen: &o.listen,
        connect: &o.connect,
        multicast_scouting: false,
        gossip: false,
        file: o.zenoh_config.as_deref(),
    })?;
    let session = zenoh::open(zcfg).wait().map_err(zerr)?;
    let sub = |key: &str, n: usize| {
        session
            .declare_subscriber(key.to_owned())
            .with(RingChannel::new(n))
            .wait()
            .map_err(|e| LinkError::Declare {
                key: key.to_owned(),
                message: e.to_string(),
            })
    };
    let imu_sub = sub(&o.imu_key, 256)?;
    let vel_sub = sub(&o.velocity_key, 256)?;
    let status_sub = sub(&o.status_key, 64)?;
    // Requests must not be lost: block rather than drop, ahead of state traffic.
    let requests = session
        .declare_publisher(o.request_key.clone())
        .congestion_control(CongestionControl::Block)
        .priority(Priority::InteractiveHigh)
        .express(true)
        .wait()
        .map_err(|e| LinkError::Declare {
            key: o.request_key.clone(),
            message: e.to_string(),
        })?;

    let mut s = UavSummary::default();
    let mut calm = CalmWindow::new(o.calm);
    let mut last_status: Option<(Instant, DockingStatus)> = None;
    let mut last_imu: Option<(Instant, f64)> = None;
    let mut last_imu_msg: Option<Imu> = None;
    let mut last_vel: Option<TwistStamped> = None;
    let refresh = Duration::from_secs_f64(1.0 / o.refresh_hz.max(0.1));
    let mut next_request = Instant::now();
    let mut last_wanted: Option<bool> = None;
    let mut off_seen = false;
    let mut ready_since: Option<Instant> = None;
    let mut last_verdict: Option<Option<&'static str>> = None;
    let mut next_line = Instant::now() + Duration::from_millis(500);
    let t0 = Instant::now();
    let t = |at: Instant| (at - t0).as_secs_f64();

    while t0.elapsed() < o.duration && !stop() {
        let now = Instant::now();
        let el = t(now);
        let wanted = match o.dock {
            None => None,
            Some(DockPlan::On) => Some(true),
            Some(DockPlan::Off) => (!off_seen).then_some(false),
            Some(DockPlan::Cycle { on_s, off_s }) => {
                let phase = el % (on_s + off_s);
                if phase < on_s {
                    off_seen = false;
                    Some(true)
                } else {
                    (!off_seen).then_some(false)
                }
            }
        };
        if let Some(v) = wanted
            && (now >= next_request || last_wanted != Some(v))
        {
            match requests.put(cdr::encode_bool(v)).wait() {
                Ok(()) => s.requests_sent += 1,
                Err(e) => tracing::warn!("docking request: {e}"),
            }
            next_request = now + refresh;
            if last_wanted != Some(v) && o.json {
                let _ = writeln!(out, "{}", json!({"t_s": el, "request": v}));
            }
        }
        last_wanted = wanted;

        let now_ns = utc_now_ns();
        while let Ok(Some(sample)) = imu_sub.try_recv() {
            let seq = sample
                .attachment()
                .and_then(|a| parse_attachment(&a.to_bytes()))
                .map(|a| a.0);
            match Imu::decode(&sample.payload().to_bytes()) {
                Ok(m) => {
                    let age = age_ms(m.stamp.utc_ns(), now_ns);
                    s.imu.seen(seq, Some(age));
                    let [x, y, z, w] = m.orientation_xyzw;
                    let (roll, pitch) = roll_pitch([w, x, y, z]);
                    calm.push(m.stamp.utc_ns(), m.angular_velocity_radps, roll, pitch);
                    last_imu = Some((now, age));
                    if o.json {
                        let _ = writeln!(
                            out,
                            "{}",
                            json!({"t_s": el, "key": o.imu_key, "seq": seq, "age_ms": age,
                                   "stamp_ns": m.stamp.utc_ns(), "frame_id": m.frame_id,
                                   "orientation_xyzw": m.orientation_xyzw,
                                   "angular_velocity_radps": m.angular_velocity_radps,
                                   "linear_acceleration_mps2": m.linear_acceleration_mps2})
                        );
                    }
                    last_imu_msg = Some(m);
                }
                Err(e) => {
                    s.imu.malformed += 1;
                    tracing::warn!("{}: {e}", o.imu_key);
                }
            }
        }
        while let Ok(Some(sample)) = vel_sub.try_recv() {
            let seq = sample
                .attachment()
                .and_then(|a| parse_attachment(&a.to_bytes()))
                .map(|a| a.0);
            match TwistStamped::decode(&sample.payload().to_bytes()) {
                Ok(m) => {
                    let age = age_ms(m.stamp.utc_ns(), now_ns);
                    s.velocity.seen(seq, Some(age));
                    if o.json {
                        let _ = writeln!(
                            out,
                            "{}",
                            json!({"t_s": el, "key": o.velocity_key, "seq": seq, "age_ms": age,
                                   "stamp_ns": m.stamp.utc_ns(), "linear_mps": m.linear_mps,
                                   "angular_radps": m.angular_radps})
                        );
                    }
                    last_vel = Some(m);
                }
                Err(e) => {
                    s.velocity.malformed += 1;
                    tracing::warn!("{}: {e}", o.velocity_key);
                }
            }
        }
        while let Ok(Some(sample)) = status_sub.try_recv() {
            match DockingStatus::decode(&sample.payload().to_bytes()) {
                Ok(st) => {
                    let age = (st.stamp_ns > 0).then(|| age_ms(st.stamp_ns, now_ns));
                    s.status.seen(Some(st.seq), age);
                    s.robot_ready_seen |= st.ready;
                    if !st.docking && st.service {
                        off_seen = true;
                    }
                    if o.json {
                        let _ = writeln!(
                            out,
                            "{}",
                            json!({"t_s": el, "key": o.status_key, "seq": st.seq, "age_ms": age,
                                   "status": st})
                        );
                    }
                    last_status = Some((now, st));
                }
                Err(e) => {
                    s.status.malformed += 1;
                    tracing::warn!("{}: {e}", o.status_key);
                }
            }
        }

        let verdict = not_ready_because(&calm, last_status.as_ref(), last_imu, o.max_age, now);
        match (verdict, ready_since) {
            (None, None) => {
                ready_since = Some(now);
                s.first_ready_s.get_or_insert(el);
            }
            (Some(_), Some(since)) => {
                s.ready_s += (now - since).as_secs_f64();
                ready_since = None;
            }
            _ => {}
        }
        if last_verdict != Some(verdict) {
            last_verdict = Some(verdict);
            let metric = calm.metric();
            if o.json {
                let _ = writeln!(
                    out,
                    "{}",
                    json!({"t_s": el, "ready": verdict.is_none(), "why": verdict, "metric": metric})
                );
            } else {
                let _ = writeln!(
                    out,
                    "[{el:6.2} s] {}",
                    verdict.map_or("READY".to_owned(), |w| format!("not ready: {w}"))
                );
            }
        }
        if !o.json && now >= next_line {
            next_line = now + Duration::from_millis(500);
            let robot = last_status
                .as_ref()
                .map_or("robot: no status".to_owned(), |(_, st)| {
                    format!(
                        "robot {} lease {} ready {}",
                        st.mode,
                        if st.lease_valid { "ok" } else { "-" },
                        st.ready
                    )
                });
            let imu = last_imu_msg.as_ref().map_or("imu: none".to_owned(), |m| {
                let since = last_imu.map_or(Duration::ZERO, |l| now - l.0);
                let silent = if since > o.max_age {
                    format!(" (nothing for {:.1} s)", since.as_secs_f64())
                } else {
                    String::new()
                };
                format!(
                    "imu #{} age {:.1} ms{silent} gyro [{:+.3} {:+.3} {:+.3}]",
                    s.imu.count,
                    last_imu.map_or(f64::NAN, |l| l.1),
                    m.angular_velocity_radps[0],
                    m.angular_velocity_radps[1],
                    m.angular_velocity_radps[2]
                )
            });
            let vel = last_vel.as_ref().map_or("vel: none".to_owned(), |m| {
                format!(
                    "vel [{:+.2} {:+.2} {:+.2}] m/s",
                    m.linear_mps[0], m.linear_mps[1], m.linear_mps[2]
                )
            });
            let metric = calm.metric().map_or("-".to_owned(), |m| format!("{m:.4}"));
            let _ = writeln!(
                out,
                "[{el:6.2} s] {imu} | {vel} | {robot} | calm {metric}/{} over {:.2} s: {}",
                o.calm.bound,
                calm.covered_s(),
                verdict.map_or("READY".to_owned(), |w| format!("not ready ({w})"))
            );
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    let end = Instant::now();
    if let Some(since) = ready_since {
        s.ready_s += (end - since).as_secs_f64();
    }
    s.ready = ready_since.is_some();
    s.metric = calm.metric();
    s.elapsed_s = t(end);
    s.last_status = last_status.map(|(_, st)| st);
    drop((imu_sub, vel_sub, status_sub, requests));
    // Closing is bounded: a stuck peer must not hang the tool.
    let (tx, rx) = std::sync::mpsc::channel();
    let _ = std::thread::Builder::new().spawn(move || {
        let _ = session.close().wait();
        let _ = tx.send(());
    });
    let _ = rx.recv_timeout(Duration::from_secs(2));
    Ok(s)
}

impl UavSummary {
    /// Printable lines (or one JSON object).
    pub fn render(&self, o: &UavOptions, as_json: bool) -> String {
        let q = |k: &KeyStats, p: f64| k.age_quantile_ms(p);
        if as_json {
            let key = |name: &str, k: &KeyStats| {
                json!({"key": name, "count": k.count, "rate_hz": k.count as f64 / self.elapsed_s.max(1e-9),
                       "malformed": k.malformed, "seq_gaps": k.seq_gaps,
                       "age_ms": {"p50": q(k, 0.5), "p99": q(k, 0.99), "max": q(k, 1.0)}})
            };
            return json!({"summary": {
                "elapsed_s": self.elapsed_s,
                "requests_sent": self.requests_sent,
                "imu": key(&o.imu_key, &self.imu),
                "velocity": key(&o.velocity_key, &self.velocity),
                "status": key(&o.status_key, &self.status),
                "ready": self.ready, "ready_s": self.ready_s, "first_ready_s": self.first_ready_s,
                "metric": self.metric, "calm_bound": o.calm.bound,
                "robot_ready_seen": self.robot_ready_seen,
                "last_status": self.last_status,
            }})
            .to_string();
        }
        let line = |name: &str, k: &KeyStats| {
            let f = |v: Option<f64>| v.map_or("-".to_owned(), |v| format!("{v:.1}"));
            format!(
                "  {name}: {} messages ({:.1} Hz), {} malformed, {} missing by sequence; age p50 {} p99 {} max {} ms\n",
                k.count,
                k.count as f64 / self.elapsed_s.max(1e-9),
                k.malformed,
                k.seq_gaps,
                f(q(k, 0.5)),
                f(q(k, 0.99)),
                f(q(k, 1.0))
            )
        };
        let mut text = format!(
            "== himha uav: {:.1} s, {} docking requests sent ==\n",
            self.elapsed_s, self.requests_sent
        );
        text += &line(&o.imu_key, &self.imu);
        text += &line(&o.velocity_key, &self.velocity);
        text += &line(&o.status_key, &self.status);
        text += &format!(
            "  Safety Period (this side): {} at the end, ready for {:.2} s{}; metric {} (bound {})\n",
            if self.ready { "READY" } else { "not ready" },
            self.ready_s,
            self.first_ready_s
                .map_or(String::new(), |t| format!(", first after {t:.2} s")),
            self.metric.map_or("-".to_owned(), |m| format!("{m:.4}")),
            o.calm.bound
        );
        text += &format!(
            "  robot: {}",
            self.last_status
                .as_ref()
                .map_or("no status seen".to_owned(), |st| format!(
                    "{} docking {} lease {} ready {} (said ready at least once: {})",
                    st.mode, st.docking, st.lease_valid, st.ready, self.robot_ready_seen
                ))
        );
        text
    }
}
