//! The flight recorder against a real service run (stub plant over UDP on 127.0.0.1, real
//! iceoryx2): every tick lands in the file, the file reads back, a SIGKILLed recorder leaves a
//! file that still opens, a file cut inside a chunk is recovered up to the last complete chunk,
//! and replay runs on the rebuilt state frames.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};
use std::time::{Duration, Instant};

use himha::config::Config;
use himha::control::service::{RunSummary, ServiceOptions, run_service};
use himha::ipc::service as ipcsvc;
use himha::ipc::types::{CommandMsg, kind};
use himha::plant::PlantHandle;
use himha::policy::OnnxPolicy;
use himha::record::cdr;
use himha::record::mcap::{Channel, Compression, McapWriter};
use himha::record::recorder::{
    METADATA_RECORDER, TOPIC_IMU, TOPIC_JOINT_COMMANDS, TOPIC_JOINT_STATES, TOPIC_POLICY,
    TOPIC_STATE,
};
use himha::record::{
    RecordOptions, RecordReport, RecorderSettings, frames_from_mcap, read_messages,
};
use himha::robot::wire::LowState;

mod common;
use common::{BIN, Proc, ServiceThread, bound};

static N: AtomicU32 = AtomicU32::new(0);

fn instance(tag: &str) -> String {
    format!(
        "rec-{tag}-{}-{}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    )
}

fn config(instance: &str, plant: &PlantHandle) -> Config {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("config/stub.toml");
    let mut cfg = Config::load(&path).unwrap();
    cfg.robot.address = plant.addr();
    cfg.robot.bind = "127.0.0.1:0".parse().unwrap();
    cfg.ipc.instance = instance.to_owned();
    cfg.link.enabled = false;
    // A shared VM can stall a thread for tens of ms: a generous timeout keeps the run out of Damping.
    cfg.safety.silence_timeout_ms = 400.0;
    cfg.modes.stand_duration_s = 0.5;
    // The motors close the loop on the targets: a loop held back by a loaded machine (stalls of
    // 100-200 ms seen with two suites at once) leaves no stale torque on the stub's legs to
    // drive them into a joint limit. These tests are about the recording, not the host PD.
    cfg.policy.pd = himha::config::PdMode::Motor;
    cfg.record.chunk_interval_s = 0.2;
    cfg.validate().unwrap();
    cfg
}

type Service = ServiceThread<Result<RunSummary, himha::control::service::ServiceError>>;

/// The service on a thread of its own, running until its stop flag is set (dropping the
/// handle sets it): a test that fails stops it instead of hanging in a join.
fn service(cfg: &Config, inst: &str) -> Service {
    let stop = Arc::new(AtomicBool::new(false));
    let (cfg, inst) = (cfg.clone(), inst.to_owned());
    let flag = Arc::clone(&stop);
    ServiceThread::spawn(format!("the service {inst}"), stop, move || {
        run_service(
            &cfg,
            ServiceOptions {
                instance: inst,
                duration: None,
                stop: flag,
            },
        )
    })
}

/// Stand, then walk with a velocity command, then dock: the policy runs. On a failure the
/// service is stopped and the test fails with what the service itself says of its run
/// (its modes, trips and link counters), within the bound.
fn drive(instance: &str, svc: Service) -> Service {
    if let Err(e) = requests(instance, &svc) {
        let summary = svc.stop(Duration::from_secs(20));
        panic!("{e}; the service's own account: {summary:#?}");
    }
    svc
}

fn requests(instance: &str, svc: &Service) -> Result<(), String> {
    // Generous: a debug-build service among other test processes on a loaded 2-core machine
    // can take several seconds to start answering.
    let deadline = Instant::now() + Duration::from_secs(30);
    let say = |k: u32, args: [f32; 4]| loop {
        match ipcsvc::request_once(
            instance,
            CommandMsg {
                kind: k,
                source: 0,
                args,
            },
        ) {
            // Every step must be accepted. Standing waits for the robot's first state, and
            // walking and docking for the stand-up to finish, which a loaded machine (a loop
            // held back, skipping periods) can make later than planned.
            Ok(r) if r.accepted != 0 => return Ok(()),
            Ok(r) if Instant::now() > deadline => return Err(format!("refused: {}", r.text())),
            Ok(r) => {
                eprintln!("{instance}: {} (asking again)", r.text());
                std::thread::sleep(Duration::from_millis(50));
            }
            Err(e) if Instant::now() > deadline || svc.is_finished() => {
                return Err(format!("service did not answer: {e}"));
            }
            Err(_) => std::thread::sleep(Duration::from_millis(20)),
        }
    };
    say(kind::STAND, [0.0; 4])?;
    std::thread::sleep(Duration::from_millis(700));
    say(kind::WALK, [0.3, 0.0, 0.0, 5.0])?;
    std::thread::sleep(Duration::from_millis(600));
    say(kind::DOCK_ON, [5.0, 0.0, 0.0, 0.0])
}

/// A service run with the recorder on its own thread, driven to walk and dock, then run for
/// `secs` more.
fn recorded_run(tag: &str, secs: f64) -> (RunSummary, RecordReport, tempfile::TempDir, Config) {
    recorded_run_with(tag, secs, |_| {})
}

fn recorded_run_with(
    tag: &str,
    secs: f64,
    tweak: impl FnOnce(&mut RecorderSettings),
) -> (RunSummary, RecordReport, tempfile::TempDir, Config) {
    let _bound = bound(Duration::from_secs(150));
    let inst = instance(tag);
    let plant = PlantHandle::spawn(
        &himha::config::PlantConfig::default(),
        "127.0.0.1:0".parse().unwrap(),
    )
    .unwrap();
    let cfg = config(&inst, &plant);
    let dir = tempfile::tempdir().unwrap();
    let mut settings = RecorderSettings::from_config(&cfg);
    settings.dir = dir.path().to_owned();
    tweak(&mut settings);
    let stop = Arc::new(AtomicBool::new(false));
    let rec = {
        let flag = Arc::clone(&stop);
        ServiceThread::spawn("the recorder", stop, move || {
            himha::record::record(
                &settings,
                &RecordOptions {
                    wait_for_service: Some(Duration::from_secs(30)),
                    exit_when_idle: None,
                    duration: None,
                    stop: flag,
                    honour_signals: false,
                },
            )
        })
    };
    // The service runs until told to stop, `secs` after the last request was accepted: a
    // loaded machine that is slow to stand the robot up cannot end the run before it walks.
    let svc = drive(&inst, service(&cfg, &inst));
    std::thread::sleep(Duration::from_secs_f64(secs));
    let summary = svc.stop(Duration::from_secs(20)).unwrap();
    // Everything the service published is queued for the recorder by now.
    let report = rec.stop(Duration::from_secs(30)).unwrap();
    plant.stop();
    (summary, report, dir, cfg)
}

#[derive(Default)]
struct Read {
    by_topic: BTreeMap<String, Vec<(u32, u64, Vec<u8>)>>,
    metadata: Vec<(String, BTreeMap<String, String>)>,
    closed: bool,
    damaged_at: Option<u64>,
    chunks: u64,
    channels: BTreeMap<String, Channel>,
}

fn read(path: &Path) -> Read {
    let mut r = Read::default();
    let rep = read_messages(path, |m| {
        r.by_topic
            .entry(m.channel.topic.clone())
            .or_default()
            .push((m.sequence, m.log_time_ns, m.data.to_vec()));
    })
    .unwrap();
    r.metadata = rep.metadata;
    r.closed = rep.closed;
    r.damaged_at = rep.damaged_at;
    r.chunks = rep.chunks;
    r.channels = rep
        .channels
        .into_values()
        .map(|c| (c.topic.clone(), c))
        .collect();
    r
}

#[test]
fn a_service_run_is_recorded_tick_by_tick_and_reads_back() {
    let (summary, report, _dir, cfg) = recorded_run("run", 4.0);
    assert_eq!(report.files.len(), 1, "{report}");
    let f = &report.files[0];
    let r = read(&f.path);
    assert!(r.closed, "the file was closed with its summary");
    assert!(r.chunks >= 5, "0.2 s chunks over 4 s: {} chunks", r.chunks);

    // Every tick the recorder saw is in the file, once per topic.
    let n = report.ticks_recorded as usize;
    for t in [
        TOPIC_IMU,
        TOPIC_JOINT_STATES,
        TOPIC_JOINT_COMMANDS,
        TOPIC_STATE,
    ] {
        assert_eq!(r.by_topic[t].len(), n, "{t}");
    }
    assert_eq!(
        f.first_tick + f.ticks_recorded + f.ticks_dropped - f.ticks_repeated,
        f.last_tick + 1,
        "{report}"
    );
    // The recorder kept up with the loop (its queue holds a second of ticks).
    assert_eq!(report.ticks_dropped, 0, "{report}");
    assert_eq!(f.last_tick, summary.last.tick, "the service's last state");
    assert_eq!(
        f.last_tick + f.ticks_repeated + 1,
        summary.counters.ticks,
        "{report}"
    );
    let meta = &r
        .metadata
        .iter()
        .find(|(n, _)| n == METADATA_RECORDER)
        .expect("recorder metadata")
        .1;
    assert_eq!(meta["ticks_recorded"], f.ticks_recorded.to_string());
    assert_eq!(meta["ticks_dropped"], "0");

    // State ticks are consecutive; log time follows the loop clock.
    let states: Vec<serde_json::Value> = r.by_topic[TOPIC_STATE]
        .iter()
        .map(|(_, _, d)| serde_json::from_slice(d).unwrap())
        .collect();
    for w in states.windows(2) {
        let (a, b) = (
            w[0]["tick"].as_u64().unwrap(),
            w[1]["tick"].as_u64().unwrap(),
        );
        assert!(b == a + 1 || b == a, "tick {a} then {b}");
    }
    assert!(
        states
            .iter()
            .any(|s| s["mode_name"] == "Docking" && s["docking"] == 1)
    );

    // The last tick's IMU and joints are the service's last state, bit for bit (f32 -> f64).
    let last = &summary.last;
    let imu = cdr::read_imu(&r.by_topic[TOPIC_IMU].last().unwrap().2).unwrap();
    assert_eq!(imu.q_wxyz.map(|v| v as f32), last.quaternion_wxyz);
    assert_eq!(imu.gyro_radps.map(|v| v as f32), last.gyroscope_radps);
    let js = cdr::read_joint_state(&r.by_topic[TOPIC_JOINT_STATES].last().unwrap().2).unwrap();
    assert_eq!(js.name[0], "FR_hip");
    let q: Vec<f32> = js.position.iter().map(|&v| v as f32).collect();
    assert_eq!(q, last.q_rad);

    // One policy message per policy step, carrying the network input.
    let policy = &r.by_topic[TOPIC_POLICY];
    assert!(policy.len() > 50, "{} policy steps", policy.len());
    let first_steps = states[0]["policy_steps"].as_u64().unwrap();
    assert_eq!(policy.len() as u64, last.policy_steps - first_steps);
    let p: serde_json::Value = serde_json::from_slice(&policy.last().unwrap().2).unwrap();
    assert_eq!(p["obs"].as_array().unwrap().len(), 276);
    assert_eq!(p["policy_steps"].as_u64().unwrap(), last.policy_steps);

    // The file carries its torque limits for the plots.
    let lim = &r.channels[TOPIC_JOINT_COMMANDS].metadata["effort_limit_nm"];
    assert_eq!(lim.split(',').count(), 12);

    // Rebuilt state frames: one per tick, valid, equal to what the loop saw.
    let frames = frames_from_mcap(&f.path).unwrap();
    assert_eq!(frames.len() as u64, f.ticks_recorded);
    let st = LowState::decode(frames.last().unwrap()).unwrap();
    assert_eq!(st.imu.quaternion_wxyz, last.quaternion_wxyz);
    assert_eq!(st.imu.rpy_rad, last.rpy_rad);
    for i in 0..12 {
        assert_eq!(st.motors[i].q_rad, last.q_rad[i]);
        assert_eq!(st.motors[i].dq_radps, last.dq_radps[i]);
        assert_eq!(st.motors[i].tau_est_nm, last.tau_est_nm[i]);
    }
    // ... and the existing replay runs on them.
    let (engine, contract) = OnnxPolicy::load(&cfg.resolve(&cfg.policy.model), &cfg).unwrap();
    let mut out = Vec::new();
    let steps = himha::replay::replay(
        &cfg,
        engine,
        contract,
        &frames,
        [0.3, 0.0, 0.0],
        true,
        &mut out,
    )
    .unwrap();
    assert_eq!(steps, frames.len().div_ceil(10));

    // The figures draw from it.
    let figs = tempfile::tempdir().unwrap();
    let pngs = himha::record::plot::plot_recording(&f.path, figs.path()).unwrap();
    assert_eq!(pngs.len(), 4);
    for p in pngs {
        let b = std::fs::read(&p).unwrap();
        assert_eq!(&b[1..4], b"PNG", "{}", p.display());
        assert!(b.len() > 20_000, "{}: {} bytes", p.display(), b.len());
    }
}

/// Files follow each other without losing a tick, and each reads as a closed file.
fn check_rotation(report: &RecordReport, dir: &Path) {
    assert_eq!(report.ticks_dropped, 0, "{report}");
    let files = himha::record::recordings_in(dir).unwrap();
    let paths: Vec<PathBuf> = report.files.iter().map(|f| f.path.clone()).collect();
    assert_eq!(files, paths, "names sort in recording order");
    for w in report.files.windows(2) {
        assert_eq!(w[1].first_tick, w[0].last_tick + 1, "{report}");
    }
    let mut total = 0;
    for f in &report.files {
        let name = f.path.file_name().unwrap().to_string_lossy().into_owned();
        assert!(name.starts_with("himha-rec-"), "{name}");
        assert!(name.ends_with("Z.mcap"), "{name}");
        let r = read(&f.path);
        assert!(r.closed);
        assert_eq!(r.by_topic[TOPIC_IMU].len() as u64, f.ticks_recorded);
        total += f.ticks_recorded;
    }
    assert_eq!(total, report.ticks_recorded);
}

#[test]
fn files_rotate_by_duration_without_losing_ticks() {
    let (_, report, dir, _) = recorded_run_with("rotd", 3.5, |s| {
        s.max_file_duration = Duration::from_secs(1);
    });
    assert!(report.files.len() >= 3, "{report}");
    check_rotation(&report, dir.path());
}

#[test]
fn files_rotate_by_size_without_losing_ticks() {
    const MAX: u64 = 300_000;
    let (_, report, dir, _) = recorded_run_with("rots", 3.5, |s| {
        s.max_file_bytes = MAX;
    });
    assert!(report.files.len() >= 2, "{report}");
    for f in &report.files {
        // The check counts the open chunk before compression, so a file ends below the limit
        // plus its summary.
        assert!(f.bytes <= MAX + 32_000, "{report}");
    }
    check_rotation(&report, dir.path());
}

#[test]
fn a_recorder_killed_with_sigkill_leaves_a_file_that_reads() {
    let _bound = bound(Duration::from_secs(150));
    let inst = instance("kill");
    let plant = PlantHandle::spawn(
        &himha::config::PlantConfig::default(),
        "127.0.0.1:0".parse().unwrap(),
    )
    .unwrap();
    let cfg = config(&inst, &plant);
    let dir = tempfile::tempdir().unwrap();
    let child = Proc::spawn(
        Command::new(BIN)
            .args(["record", "--instance", &inst, "--out"])
            .arg(dir.path())
            .env("HIMHA_LOG", "warn")
            .stdout(Stdio::null())
            .stderr(Stdio::piped()),
        "himha record",
    );
    let svc = drive(&inst, service(&cfg, &inst));
    std::thread::sleep(Duration::from_millis(1500));
    child.kill_and_collect(); // SIGKILL
    svc.stop(Duration::from_secs(20)).unwrap();
    plant.stop();

    let files = himha::record::recordings_in(dir.path()).unwrap();
    assert_eq!(files.len(), 1, "{files:?}");
    let r = read(&files[0]);
    assert!(!r.closed, "killed: no summary");
    // The provisional footer ends the file: nothing is cut.
    assert_eq!(r.damaged_at, None);
    let n = r.by_topic[TOPIC_IMU].len();
    assert!(n > 500, "{n} ticks recovered");
    for t in [TOPIC_JOINT_STATES, TOPIC_JOINT_COMMANDS, TOPIC_STATE] {
        assert_eq!(r.by_topic[t].len(), n, "chunks hold whole ticks: {t}");
    }
    let seqs: Vec<u32> = r.by_topic[TOPIC_IMU].iter().map(|m| m.0).collect();
    assert!(
        seqs.windows(2).all(|w| w[1] == w[0] + 1),
        "consecutive ticks"
    );
    assert!(frames_from_mcap(&files[0]).unwrap().len() == n);
}

fn synthetic(path: &Path, chunks: usize, per_chunk: usize, compression: Compression) -> u64 {
    let channels = vec![Channel {
        id: 1,
        schema_id: 0,
        topic: "/x".into(),
        message_encoding: "json".into(),
        metadata: BTreeMap::new(),
    }];
    let mut w = McapWriter::create(path, "", compression, vec![], channels).unwrap();
    let mut k = 0u32;
    for _ in 0..chunks {
        for _ in 0..per_chunk {
            let data = format!("{{\"k\":{k},\"pad\":\"{}\"}}", "x".repeat(200));
            w.add_message(1, k, 1_000 + k as u64, 1_000 + k as u64, data.as_bytes());
            k += 1;
        }
        w.flush_chunk().unwrap();
    }
    w.close(&[]).unwrap()
}

fn count(path: &Path) -> (u64, himha::record::ReadReport) {
    let mut n = 0;
    let rep = read_messages(path, |_| n += 1).unwrap();
    (n, rep)
}

#[test]
fn a_file_cut_inside_a_chunk_is_read_up_to_the_last_complete_chunk() {
    for compression in [Compression::Lz4, Compression::None] {
        let dir = tempfile::tempdir().unwrap();
        let whole: PathBuf = dir.path().join("whole.mcap");
        let size = synthetic(&whole, 4, 100, compression);
        let (n, rep) = count(&whole);
        assert_eq!((n, rep.chunks, rep.closed), (400, 4, true));
        let bytes = std::fs::read(&whole).unwrap();
        assert_eq!(bytes.len() as u64, size);

        // Find where each chunk starts (opcode 0x06) by reading the file's own records.
        let mut starts = Vec::new();
        let mut at = 8usize;
        while at + 9 <= bytes.len() {
            let len = u64::from_le_bytes(bytes[at + 1..at + 9].try_into().unwrap()) as usize;
            if bytes[at] == 0x06 {
                starts.push(at);
            }
            if bytes[at] == 0x02 {
                break;
            }
            at += 9 + len;
        }
        assert_eq!(starts.len(), 4);
        // Cut in the middle of the third chunk: two chunks survive.
        let cut = dir.path().join("cut.mcap");
        std::fs::write(&cut, &bytes[..starts[2] + 500]).unwrap();
        let (n, rep) = count(&cut);
        assert_eq!(n, 200, "{compression:?}");
        assert!(!rep.closed);
        assert_eq!(rep.damaged_at, Some(starts[2] as u64));
        // Cut right after the header: nothing but no error.
        std::fs::write(&cut, &bytes[..starts[0]]).unwrap();
        assert_eq!(count(&cut).0, 0);
    }
}

#[test]
fn an_unclosed_file_stays_valid_after_every_chunk() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("open.mcap");
    let channels = vec![Channel {
        id: 1,
        schema_id: 0,
        topic: "/x".into(),
        message_encoding: "json".into(),
        metadata: BTreeMap::new(),
    }];
    let mut w = McapWriter::create(&path, "", Compression::Lz4, vec![], channels).unwrap();
    for c in 0..3u32 {
        for k in 0..10u32 {
            w.add_message(1, c * 10 + k, (c * 10 + k) as u64, 0, b"{}");
        }
        w.flush_chunk().unwrap();
        // The writer is still open: what is on disk reads as a complete file so far.
        let (n, rep) = count(&path);
        assert_eq!(n, (c as u64 + 1) * 10);
        assert_eq!(rep.damaged_at, None);
        let b = std::fs::read(&path).unwrap();
        assert_eq!(&b[b.len() - 8..], &himha::record::mcap::MAGIC);
    }
    drop(w);
}

#[test]
fn record_settings_are_validated_naming_their_keys() {
    let parse = |t: &str| Config::parse(t, Path::new("t.toml")).map_err(|e| e.to_string());
    assert!(!parse("").unwrap().record.enabled, "off unless asked for");
    let e = parse("[record]\ncompression = \"zstd\"\nqueue_samples = 4096\nmax_file_size_mb = 0\n")
        .unwrap_err();
    for key in [
        "record.compression",
        "record.queue_samples",
        "record.max_file_size_mb",
    ] {
        assert!(e.contains(key), "{e}");
    }
    let e = parse("[record]\nmax_files = 3\n").unwrap_err();
    assert!(e.contains("max_files") && e.contains("t.toml"), "{e}");
}
