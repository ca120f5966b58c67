//! End-to-end latency of the UAV link, measured from outside: an independent fake robot (a UDP
//! socket on 127.0.0.1 answering each of the loop's commands with a state frame) notes when it
//! sends each frame, and a separate zenoh session on loopback (no scouting) playing the UAV notes
//! when the Imu message carrying that frame arrives. The frame number rides in the frame's
//! accelerometer (x: low 16 bits, y: high bits); the send times stay in a side table.
//! The service (stub config, test policy, Passive: nothing moves) and the link run in-process;
//! the link publishes always.
//!
//! Two phases: the configured 50 Hz for `HIMHA_BENCH_SECONDS` (default 20), and 100 Hz until
//! `HIMHA_BENCH_SAMPLES` Imu messages (default 10 000, about 100 s) so that p99.9 has enough
//! samples behind it. Each slot publishes the next state to arrive, waiting at most half a
//! period: at 100 Hz that is 5 ms, more than a late loop tick usually is, so each sample is still
//! a fresh frame's trip (at 200 Hz and above, late ticks would make the link give up and send
//! the frame that was waiting, and that wait would show in the tail). Split of each sample: datagram sent -> kernel receive stamp (the Imu header stamp) ->
//! link send (the attachment) -> UAV. "stamp -> UAV" is what this bench reported before, when the
//! stamp was the loop's poll time at its next tick.
//!
//! `cargo bench --bench link_latency`

mod common;

use std::net::{SocketAddr, TcpListener, UdpSocket};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use himha::config::Config;
use himha::control::service::{ServiceOptions, run_service};
use himha::link::cdr::Imu;
use himha::link::zconf;
use himha::link::{parse_attachment, utc_now_ns};
use himha::robot::wire::{LOWSTATE_LEN, LowState};
use zenoh::Wait;

/// Frames the side table holds (about 4 minutes at 500 Hz).
const TABLE: usize = 1 << 17;

/// The robot's side: answers every datagram with the next numbered state frame.
struct FakeRobot {
    addr: SocketAddr,
    sent_utc_ns: Arc<Vec<AtomicU64>>,
    stop: Arc<AtomicBool>,
    thread: std::thread::JoinHandle<u64>,
}

impl FakeRobot {
    fn spawn() -> FakeRobot {
        let socket = UdpSocket::bind("127.0.0.1:0").unwrap();
        socket
            .set_read_timeout(Some(Duration::from_millis(100)))
            .unwrap();
        let addr = socket.local_addr().unwrap();
        let sent_utc_ns: Arc<Vec<AtomicU64>> =
            Arc::new((0..TABLE).map(|_| AtomicU64::new(0)).collect());
        let stop = Arc::new(AtomicBool::new(false));
        let thread = {
            let table = Arc::clone(&sent_utc_ns);
            let stop = Arc::clone(&stop);
            std::thread::spawn(move || {
                let mut buf = [0u8; 2048];
                let mut frame = [0u8; LOWSTATE_LEN];
                let mut n = 0u64;
                while !stop.load(Ordering::Relaxed) {
                    let Ok((_, from)) = socket.recv_from(&mut buf) else {
                        continue;
                    };
                    n += 1;
                    let mut s = LowState {
                        tick: n as u32,
                        ..LowState::default()
                    };
                    s.imu.accelerometer_mps2 = [(n & 0xFFFF) as f32, (n >> 16) as f32, 9.81];
                    s.encode(&mut frame);
                    table[n as usize % TABLE].store(utc_now_ns(), Ordering::Relaxed);
                    let _ = socket.send_to(&frame, from);
                }
                n
            })
        };
        FakeRobot {
            addr,
            sent_utc_ns,
            stop,
            thread,
        }
    }
}

#[derive(Default)]
struct Samples {
    total_ms: Vec<f64>,
    to_stamp_ms: Vec<f64>,
    stamp_to_send_ms: Vec<f64>,
    zenoh_ms: Vec<f64>,
    stamp_to_uav_ms: Vec<f64>,
    /// Imu messages whose header stamp is before the frame was sent (must stay 0).
    stamp_before_send: u64,
}

fn quantile(sorted: &[f64], q: f64) -> f64 {
    sorted[((sorted.len() as f64 * q) as usize).min(sorted.len() - 1)]
}

/// p50, p90, p99, p99.9 (None below 10 000 samples: it would be the maximum's neighbour), max.
fn summary(v: &mut [f64]) -> Option<(f64, f64, f64, Option<f64>, f64)> {
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let p999 = (v.len() >= 10_000).then(|| quantile(v, 0.999));
    Some((
        quantile(v, 0.5),
        quantile(v, 0.9),
        quantile(v, 0.99),
        p999,
        v[v.len() - 1],
    ))
}

fn line(name: &str, v: &mut [f64]) {
    let Some((p50, p90, p99, p999, max)) = summary(v) else {
        println!("  {name:<28} no samples");
        return;
    };
    let p999 = p999.map_or("      -".to_owned(), |p| format!("{p:>7.3}"));
    println!(
        "  {name:<28} n {:>6}  p50 {p50:>7.3}  p90 {p90:>7.3}  p99 {p99:>7.3}  p99.9 {p999}  max {max:>7.3} ms",
        v.len()
    );
}

fn main() {
    let env = |k: &str, d: f64| {
        std::env::var(k)
            .ok()
            .and_then(|s| s.parse().ok())
            .unwrap_or(d)
    };
    let secs = env("HIMHA_BENCH_SECONDS", 20.0);
    let want_samples = env("HIMHA_BENCH_SAMPLES", 10_000.0) as usize;
    let port = TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let mut cfg = Config::load(&root.join("config/stub.toml")).expect("config/stub.toml");
    cfg.ipc.instance = format!("uavlink-bench-{}", std::process::id());
    cfg.robot.bind = "127.0.0.1:0".parse().unwrap();
    cfg.link.listen = vec![format!("tcp/127.0.0.1:{port}")];
    cfg.link.connect = Vec::new();
    cfg.link.publish_always = true;
    let robot = FakeRobot::spawn();
    cfg.robot.address = robot.addr;

    let stop_service = Arc::new(AtomicBool::new(false));
    let service = {
        let cfg = cfg.clone();
        let opts = ServiceOptions {
            instance: cfg.ipc.instance.clone(),
            duration: Some(Duration::from_secs_f64(secs + 600.0)),
            stop: Arc::clone(&stop_service),
        };
        std::thread::spawn(move || run_service(&cfg, opts))
    };

    println!(
        "link_latency: robot state datagram sent (fake robot, UDP 127.0.0.1) -> Imu message received by a zenoh subscriber (tcp 127.0.0.1)"
    );
    println!("machine: {}", common::machine());
    if let Ok(load) = std::fs::read_to_string("/proc/loadavg") {
        println!("load average at start: {}", load.trim());
    }
    let mut table_row = None;
    for (rate_hz, phase) in [
        (50.0f32, Phase::Seconds(secs)),
        (100.0, Phase::Samples(want_samples)),
    ] {
        cfg.link.publish_rate_hz = rate_hz;
        let stop_link = Arc::new(AtomicBool::new(false));
        let link =
            himha::link::spawn(&cfg.link, &cfg.ipc.instance, Arc::clone(&stop_link)).expect("link");

        // The UAV: its own session, connecting to the link over loopback, no scouting.
        let zc = zconf::connect_only(&[format!("tcp/127.0.0.1:{port}")]).unwrap();
        let session = zenoh::open(zc).wait().unwrap();
        let samples = Arc::new(Mutex::new(Samples::default()));
        let recording = Arc::new(AtomicBool::new(false));
        let sub = {
            let samples = Arc::clone(&samples);
            let recording = Arc::clone(&recording);
            let table = Arc::clone(&robot.sent_utc_ns);
            session
                .declare_subscriber(cfg.link.imu_key.clone())
                .callback(move |s| {
                    let now = utc_now_ns();
                    if !recording.load(Ordering::Relaxed) {
                        return;
                    }
                    let Ok(m) = Imu::decode(&s.payload().to_bytes()) else {
                        return;
                    };
                    let [lo, hi, _] = m.linear_acceleration_mps2;
                    let n = lo as u64 | (hi as u64) << 16;
                    let sent = table[n as usize % TABLE].load(Ordering::Relaxed);
                    if n == 0 || sent == 0 {
                        return;
                    }
                    let stamp = m.stamp.utc_ns();
                    let ms = |a: u64, b: u64| (b as f64 - a as f64) * 1e-6;
                    let mut v = samples.lock().unwrap();
                    v.total_ms.push(ms(sent, now));
                    v.to_stamp_ms.push(ms(sent, stamp));
                    v.stamp_to_uav_ms.push(ms(stamp, now));
                    v.stamp_before_send += u64::from(stamp < sent);
                    if let Some((_, link_sent)) =
                        s.attachment().and_then(|a| parse_attachment(&a.to_bytes()))
                    {
                        v.stamp_to_send_ms.push(ms(stamp, link_sent));
                        v.zenoh_ms.push(ms(link_sent, now));
                    }
                })
                .wait()
                .unwrap()
        };
        // Warm-up: connections, the service's first states.
        std::thread::sleep(Duration::from_secs(2));
        recording.store(true, Ordering::Relaxed);
        let t0 = Instant::now();
        match phase {
            Phase::Seconds(s) => std::thread::sleep(Duration::from_secs_f64(s)),
            Phase::Samples(n) => {
                // Bounded: three times the nominal time.
                let bound = Duration::from_secs_f64(3.0 * n as f64 / rate_hz as f64);
                while samples.lock().unwrap().total_ms.len() < n && t0.elapsed() < bound {
                    std::thread::sleep(Duration::from_millis(100));
                }
            }
        }
        recording.store(false, Ordering::Relaxed);
        drop(sub);
        let mut s = std::mem::take(&mut *samples.lock().unwrap());
        println!(
            "publish rate {rate_hz} Hz, {:.1} s (latencies in ms):",
            t0.elapsed().as_secs_f64()
        );
        line("datagram sent -> UAV", &mut s.total_ms);
        line("  sent -> kernel stamp", &mut s.to_stamp_ms);
        line("  stamp -> link send", &mut s.stamp_to_send_ms);
        line("  link send -> UAV", &mut s.zenoh_ms);
        line("stamp -> UAV", &mut s.stamp_to_uav_ms);
        println!(
            "  Imu stamps before the datagram was sent: {}",
            s.stamp_before_send
        );
        if let Phase::Samples(_) = phase
            && let Some((p50, _, p99, p999, max)) = summary(&mut s.total_ms)
        {
            let p999 = p999.map_or("-".to_owned(), |p| format!("{p:.2} ms"));
            table_row = Some(format!(
                "| `link_latency` | robot state datagram sent → Imu at a zenoh subscriber, loopback, {rate_hz} Hz (n = {}) | {p50:.2} ms | {p99:.2} ms | {p999} | {max:.2} ms |",
                s.total_ms.len()
            ));
        }
        stop_link.store(true, Ordering::Relaxed);
        let report = link.join().unwrap();
        println!("  {}", report.to_string().replace('\n', "\n  "));
        let _ = session.close().wait();
    }
    stop_service.store(true, Ordering::Relaxed);
    let summary = service.join().unwrap().expect("service");
    let c = &summary.counters;
    println!(
        "loop during the run: {} ticks, {} late, {} overruns, {} snapshots and {} arrivals dropped; IPC thread woke {} times ({:.2} per tick)",
        c.ticks,
        c.late_ticks,
        c.overruns,
        c.snapshots_dropped,
        c.arrivals_dropped,
        summary.ipc_wakeups,
        summary.ipc_wakeups as f64 / c.ticks.max(1) as f64
    );
    robot.stop.store(true, Ordering::Relaxed);
    let frames = robot.thread.join().unwrap();
    println!("fake robot: {frames} state frames sent");
    if let Some(row) = table_row {
        println!("README row:\n{row}");
    }
}

#[derive(Clone, Copy)]
enum Phase {
    Seconds(f64),
    Samples(usize),
}
