//! End-to-end latency of the UAV link: from a state frame arriving at the loop
//! (`LocoState.state_utc_ns`, the IMU header stamp) to the matching IMU message arriving at a
//! zenoh subscriber on loopback. The service runs in-process on the stub plant; the link
//! publishes always (no docking needed). Two bounded phases: the configured 50 Hz and 500 Hz.
//! Split: stamp -> link send (IPC + waiting for the next state) and link send -> arrival
//! (zenoh), from the send time in the attachment.
//!
//! `cargo bench --bench link_latency`; `HIMHA_BENCH_SECONDS` sets each phase (default 10).

use std::net::TcpListener;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use himha::config::Config;
use himha::control::service::{ServiceOptions, run_service};
use himha::link::cdr::Imu;
use himha::link::{parse_attachment, utc_now_ns};
use himha::plant::PlantHandle;
use zenoh::Wait;

#[derive(Default)]
struct Samples {
    total_ms: Vec<f64>,
    to_send_ms: Vec<f64>,
    zenoh_ms: Vec<f64>,
}

fn quantile(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

fn line(name: &str, v: &mut [f64]) {
    if v.is_empty() {
        println!("  {name:<22} no samples");
        return;
    }
    println!(
        "  {name:<22} n {:>6}  p50 {:>7.3} ms  p99 {:>7.3} ms  p99.9 {:>7.3} ms  max {:>7.3} ms",
        v.len(),
        quantile(v, 0.5),
        quantile(v, 0.99),
        quantile(v, 0.999),
        quantile(v, 1.0)
    );
}

fn main() {
    let secs: f64 = std::env::var("HIMHA_BENCH_SECONDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(10.0);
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
    let plant = PlantHandle::spawn(&cfg.plant, "127.0.0.1:0".parse().unwrap()).unwrap();
    cfg.robot.address = plant.addr();

    let stop_service = Arc::new(AtomicBool::new(false));
    let service = {
        let cfg = cfg.clone();
        let opts = ServiceOptions {
            instance: cfg.ipc.instance.clone(),
            duration: Some(Duration::from_secs_f64(2.0 * secs + 60.0)),
            stop: Arc::clone(&stop_service),
        };
        std::thread::spawn(move || run_service(&cfg, opts))
    };

    println!(
        "link_latency: state frame at the loop -> IMU message at a zenoh subscriber (loopback, tcp)"
    );
    for rate_hz in [50.0f32, 500.0] {
        cfg.link.publish_rate_hz = rate_hz;
        let stop_link = Arc::new(AtomicBool::new(false));
        let link =
            himha::link::spawn(&cfg.link, &cfg.ipc.instance, Arc::clone(&stop_link)).expect("link");

        let mut zc = zenoh::Config::default();
        zc.insert_json5("mode", r#""peer""#).unwrap();
        zc.insert_json5("listen/endpoints", "[]").unwrap();
        zc.insert_json5("connect/endpoints", &format!(r#"["tcp/127.0.0.1:{port}"]"#))
            .unwrap();
        zc.insert_json5("scouting/multicast/enabled", "false")
            .unwrap();
        zc.insert_json5("scouting/gossip/enabled", "false").unwrap();
        let session = zenoh::open(zc).wait().unwrap();
        let samples = Arc::new(Mutex::new(Samples::default()));
        let recording = Arc::new(AtomicBool::new(false));
        let sub = {
            let samples = Arc::clone(&samples);
            let recording = Arc::clone(&recording);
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
                    let stamp = m.stamp.utc_ns();
                    let sent = s
                        .attachment()
                        .and_then(|a| parse_attachment(&a.to_bytes()))
                        .map(|a| a.1);
                    let mut v = samples.lock().unwrap();
                    v.total_ms.push((now as f64 - stamp as f64) * 1e-6);
                    if let Some(sent) = sent {
                        v.to_send_ms.push((sent as f64 - stamp as f64) * 1e-6);
                        v.zenoh_ms.push((now as f64 - sent as f64) * 1e-6);
                    }
                })
                .wait()
                .unwrap()
        };
        // Warm-up: connections, the service's first states.
        std::thread::sleep(Duration::from_secs(2));
        recording.store(true, Ordering::Relaxed);
        std::thread::sleep(Duration::from_secs_f64(secs));
        recording.store(false, Ordering::Relaxed);
        drop(sub);
        let mut s = std::mem::take(&mut *samples.lock().unwrap());
        println!("publish rate {rate_hz} Hz, {secs} s:");
        line("stamp -> arrival", &mut s.total_ms);
        line("  stamp -> link send", &mut s.to_send_ms);
        line("  link send -> arrival", &mut s.zenoh_ms);
        stop_link.store(true, Ordering::Relaxed);
        let report = link.join().unwrap();
        println!("  {}", report.to_string().replace('\n', "\n  "));
        let _ = session.close().wait();
    }
    stop_service.store(true, Ordering::Relaxed);
    let summary = service.join().unwrap().expect("service");
    println!(
        "loop during the run: {} ticks, {} late, {} overruns, {} snapshots dropped",
        summary.counters.ticks,
        summary.counters.late_ticks,
        summary.counters.overruns,
        summary.counters.snapshots_dropped
    );
    plant.stop();
}
