//! The real-time tick allocates nothing in steady state: a counting global allocator watches the
//! loop's thread while it walks and docks against the stub plant, policy steps and the per-tick
//! timing (phases, CPU time) included, and while it waits for the robot's answer and hands it
//! over between ticks.
//! (ONNX Runtime's C++ core has its own allocator inside `Run`; that is outside Rust's view.)

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Duration;

use himha::clock::monotonic_ns;
use himha::config::Config;
use himha::control::rt::{LoopState, RtLoop};
use himha::control::{Controller, Envelope, Mode, Request};
use himha::ipc::ring;
use himha::ipc::wake::Wake;
use himha::plant::PlantHandle;
use himha::policy::OnnxPolicy;
use himha::robot::udp::RobotLink;

struct Counting;

static ALLOCATIONS: AtomicU64 = AtomicU64::new(0);

thread_local! {
    static WATCHED: Cell<bool> = const { Cell::new(false) };
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if WATCHED.with(Cell::get) {
            ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        }
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if WATCHED.with(Cell::get) {
            ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        }
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn steady_state_ticks_allocate_nothing() {
    let mut cfg = Config {
        base_dir: std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("config"),
        ..Config::default()
    };
    cfg.safety.silence_timeout_ms = 1000.0;
    cfg.modes.stand_duration_s = 0.5;
    let plant = PlantHandle::spawn(&cfg.plant, "127.0.0.1:0".parse().unwrap()).unwrap();
    let link = RobotLink::open("127.0.0.1:0".parse().unwrap(), plant.addr()).unwrap();
    let (engine, contract) = OnnxPolicy::load(&cfg.resolve(&cfg.policy.model), &cfg).unwrap();
    let (snap_tx, mut snap_rx) = ring::channel(64);
    let (arr_tx, mut arr_rx) = ring::channel(64);
    let wake = Arc::new(Wake::new().unwrap());
    let (mut req_tx, req_rx) = ring::channel(8);
    let (rep_tx, mut rep_rx) = ring::channel(8);
    let (timing_tx, mut timing_rx) = ring::channel(64);
    let mut rt = RtLoop {
        link,
        controller: Controller::new(&cfg, engine, contract),
        period_ns: 2_000_000,
        snapshots: snap_tx,
        arrivals: arr_tx,
        wake: Arc::clone(&wake),
        requests: req_rx,
        urgent: ring::channel(1).1,
        replies: rep_tx,
        timings: timing_tx,
        stop: Arc::new(AtomicBool::new(false)),
        max_ticks: None,
        shutdown_damping_ns: 1_000_000_000,
    };
    let mut st = LoopState::new(monotonic_ns());
    let timed_policy_steps = Cell::new(0u64);
    let mut run = |rt: &mut RtLoop<OnnxPolicy>, ticks: u32, watch: bool| -> u64 {
        let before = ALLOCATIONS.load(Ordering::Relaxed);
        for _ in 0..ticks {
            WATCHED.with(|w| w.set(watch));
            rt.tick(&mut st, monotonic_ns());
            rt.await_state(&mut st, monotonic_ns() + 1_500_000);
            rt.wake.signal();
            WATCHED.with(|w| w.set(false));
            // The IPC side, off the watched thread section.
            wake.clear();
            while snap_rx.pop().is_some() {}
            while let Some(t) = timing_rx.pop() {
                let t: himha::control::timing::TickTiming = t;
                if watch && t.policy && t.phase_ns[himha::control::timing::POLICY] > 0 {
                    timed_policy_steps.set(timed_policy_steps.get() + 1);
                }
            }
            while arr_rx.pop().is_some() {}
            while let Some((_, reply)) = rep_rx.pop() {
                let r: himha::control::Reply = reply;
                assert!(r.refused.is_none(), "{r}");
            }
            std::thread::sleep(Duration::from_micros(500));
        }
        ALLOCATIONS.load(Ordering::Relaxed) - before
    };

    run(&mut rt, 50, false);
    req_tx
        .push((1, Envelope::operator(Request::Stand, monotonic_ns())))
        .unwrap();
    run(&mut rt, 300, false);
    req_tx
        .push((
            2,
            Envelope::operator(
                Request::Walk {
                    vx_mps: 0.3,
                    vy_mps: 0.0,
                    wz_radps: 0.1,
                    hold_s: 30.0,
                },
                monotonic_ns(),
            ),
        ))
        .unwrap();
    // Warm-up: the first policy steps touch ONNX Runtime's lazily built state.
    run(&mut rt, 100, false);
    assert_eq!(rt.controller.mode(), Mode::Locomotion);

    let steps_before = rt.controller.policy().last().steps;
    let walking = run(&mut rt, 500, true);
    assert!(
        rt.controller.policy().last().steps >= steps_before + 45,
        "policy steps ran"
    );
    assert_eq!(walking, 0, "allocations in 500 walking ticks");
    assert!(
        timed_policy_steps.get() >= 45,
        "the timing saw the policy steps: {}",
        timed_policy_steps.get()
    );

    req_tx
        .push((
            3,
            Envelope::operator(Request::DockOn { lease_s: 10.0 }, monotonic_ns()),
        ))
        .unwrap();
    let docking = run(&mut rt, 300, true);
    assert_eq!(rt.controller.mode(), Mode::Docking);
    assert_eq!(
        docking, 0,
        "allocations in 300 ticks around a docking request"
    );
    assert!(rt.controller.supervisor().latched().is_none());
}
