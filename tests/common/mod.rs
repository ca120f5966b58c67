//! A `himha run` child process driven through the CLI, the way a person would: shared by the
//! service tests against the stub plant and the MuJoCo plant tests. Also the suite's bounded
//! waits: every child process runs under a [`Proc`] (killed on drop, on a timeout, and when the
//! test thread that started it dies), every thread join has a deadline ([`join_within`]), and
//! every test that runs a service holds a [`Bound`] that ends the whole test binary, with a
//! diagnosis, if the test runs past it.
//!
//! Each test binary that says `mod common;` uses part of it.
#![allow(dead_code)]

use std::cell::RefCell;
use std::io::Read;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Output, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use serde_json::Value;

pub const BIN: &str = env!("CARGO_BIN_EXE_himha");

/// How long one CLI command (`himha status`, `stand`, ...) may take on a loaded machine.
pub const CLI_TIMEOUT: Duration = Duration::from_secs(30);

pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// One service at a time: each runs a 500 Hz loop (and the MuJoCo plant a 1 kHz physics), and
/// two cores are all a CI machine has.
pub static ONE_AT_A_TIME: Mutex<()> = Mutex::new(());

static N: AtomicU32 = AtomicU32::new(0);

/// An instance name no other test in this process uses.
pub fn unique_instance(prefix: &str) -> String {
    format!(
        "{prefix}-{}-{}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    )
}

/// The children every [`Proc`] of this process started and has not reaped: a [`Bound`] that
/// fires kills them before the binary exits.
static LIVE: Mutex<Vec<(u32, String)>> = Mutex::new(Vec::new());

fn live() -> std::sync::MutexGuard<'static, Vec<(u32, String)>> {
    LIVE.lock().unwrap_or_else(|e| e.into_inner())
}

/// A child process started by a test: its output is drained on threads of its own (a full
/// pipe never blocks it), it is SIGKILLed when the thread that started it dies (the kernel's
/// parent-death signal: a test binary that panics or exits leaves nothing running), and
/// dropping it kills it. Waiting on it always has a deadline.
pub struct Proc {
    child: Option<Child>,
    what: String,
    stdout: Option<JoinHandle<()>>,
    stderr: Option<JoinHandle<()>>,
    /// What it has printed so far on each stream, for a diagnosis while it runs.
    printed: [Arc<Mutex<Vec<u8>>>; 2],
    /// Each line of standard output as it is printed.
    lines: Option<mpsc::Receiver<String>>,
}

/// Reads `r` to its end on a thread into `into`; each complete line also goes to `tx`.
fn drain(
    r: Option<impl Read + Send + 'static>,
    into: &Arc<Mutex<Vec<u8>>>,
    tx: Option<mpsc::Sender<String>>,
) -> Option<JoinHandle<()>> {
    let into = Arc::clone(into);
    r.map(|mut r| {
        std::thread::spawn(move || {
            let mut buf = [0u8; 4096];
            let mut line = Vec::new();
            while let Ok(n) = r.read(&mut buf) {
                if n == 0 {
                    break;
                }
                into.lock()
                    .unwrap_or_else(|e| e.into_inner())
                    .extend_from_slice(&buf[..n]);
                for &b in &buf[..n] {
                    if b != b'\n' {
                        line.push(b);
                    } else if let Some(tx) = &tx {
                        let _ = tx.send(String::from_utf8_lossy(&line).into_owned());
                        line.clear();
                    } else {
                        line.clear();
                    }
                }
            }
        })
    })
}

impl Proc {
    /// Starts `cmd` with its standard output and error captured (set them on `cmd` to
    /// override) and standard input closed. `what` names it in every diagnosis.
    pub fn spawn(cmd: &mut Command, what: impl Into<String>) -> Proc {
        let what = what.into();
        // SAFETY: prctl(2) only, between fork and exec.
        unsafe {
            cmd.pre_exec(|| {
                libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL);
                Ok(())
            });
        }
        let mut child = cmd
            .stdin(Stdio::null())
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {what}: {e}"));
        live().push((child.id(), what.clone()));
        let (tx, rx) = mpsc::channel();
        let printed = [Arc::default(), Arc::default()];
        Proc {
            stdout: drain(child.stdout.take(), &printed[0], Some(tx)),
            stderr: drain(child.stderr.take(), &printed[1], None),
            printed,
            lines: Some(rx),
            child: Some(child),
            what,
        }
    }

    /// The next line of standard output that `pred` accepts, waiting at most `timeout`; the
    /// test fails, with the lines seen, if none comes.
    pub fn line_matching(&self, timeout: Duration, pred: impl Fn(&str) -> bool) -> String {
        let deadline = Instant::now() + timeout;
        let mut seen = Vec::new();
        let rx = self.lines.as_ref().expect("lines");
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            match rx.recv_timeout(left) {
                Ok(l) if pred(&l) => return l,
                Ok(l) => seen.push(l),
                Err(e) => panic!(
                    "{}: no such line within {timeout:?} ({e:?}); it printed {seen:?}",
                    self.what
                ),
            }
        }
    }

    /// Like [`Proc::spawn`] with both outputs piped.
    pub fn piped(cmd: &mut Command, what: impl Into<String>) -> Proc {
        Proc::spawn(cmd.stdout(Stdio::piped()).stderr(Stdio::piped()), what)
    }

    pub fn id(&self) -> u32 {
        self.child.as_ref().map_or(0, Child::id)
    }

    pub fn what(&self) -> &str {
        &self.what
    }

    /// The last `lines` lines it printed so far, both streams, for a diagnosis.
    pub fn tail(&self, lines: usize) -> String {
        let mut text = String::new();
        for (name, p) in ["stdout", "stderr"].iter().zip(&self.printed) {
            let b = p.lock().unwrap_or_else(|e| e.into_inner());
            let s = String::from_utf8_lossy(&b);
            let v: Vec<&str> = s.lines().collect();
            let from = v.len().saturating_sub(lines);
            text += &format!(
                "\n  --- {} {name}, last {} lines:\n  {}",
                self.what,
                v.len() - from,
                v[from..].join("\n  ")
            );
        }
        text
    }

    /// Whether it has exited (and its status, reaped).
    pub fn try_wait(&mut self) -> Option<ExitStatus> {
        let s = self.child.as_mut()?.try_wait().ok().flatten();
        if s.is_some() {
            let id = self.id();
            live().retain(|(p, _)| *p != id);
        }
        s
    }

    pub fn signal(&self, sig: i32) {
        if let Some(c) = &self.child {
            // SAFETY: plain kill(2) on our own, not yet reaped, child.
            unsafe { libc::kill(c.id() as i32, sig) };
        }
    }

    /// Waits for the exit; past `timeout` the child is killed and the test fails with what it
    /// printed so far.
    pub fn finish(mut self, timeout: Duration) -> Output {
        let deadline = Instant::now() + timeout;
        let status = loop {
            if let Some(s) = self.try_wait() {
                break Some(s);
            }
            if Instant::now() > deadline {
                break None;
            }
            std::thread::sleep(Duration::from_millis(5));
        };
        if status.is_none() {
            self.kill();
        }
        let out = self.collect(status);
        match status {
            Some(_) => out,
            None => panic!(
                "{} did not exit within {timeout:?} (killed); it printed:\n{}{}",
                self.what,
                String::from_utf8_lossy(&out.stdout),
                String::from_utf8_lossy(&out.stderr)
            ),
        }
    }

    /// Kills it now (SIGKILL) and returns what it printed.
    pub fn kill_and_collect(mut self) -> Output {
        self.kill();
        self.collect(None)
    }

    fn kill(&mut self) {
        if let Some(c) = &mut self.child {
            let _ = c.kill();
        }
    }

    fn collect(&mut self, status: Option<ExitStatus>) -> Output {
        let id = self.id();
        let status = match (status, self.child.take()) {
            (Some(s), _) => s,
            // Killed: SIGKILL cannot be ignored, so this wait ends.
            (None, Some(mut c)) => c.wait().expect("wait for a killed child"),
            (None, None) => ExitStatus::default(),
        };
        live().retain(|(p, _)| *p != id);
        for h in [self.stdout.take(), self.stderr.take()]
            .into_iter()
            .flatten()
        {
            join_within(h, Duration::from_secs(10), "an output reader", String::new);
        }
        let [out, err] = self
            .printed
            .each_ref()
            .map(|p| std::mem::take(&mut *p.lock().unwrap_or_else(|e| e.into_inner())));
        Output {
            status,
            stdout: out,
            stderr: err,
        }
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let id = c.id();
            let _ = c.kill();
            let _ = c.wait();
            live().retain(|(p, _)| *p != id);
        }
    }
}

/// Runs `cmd` to its end within `timeout` (killed and failed past it): `.output()` with a bound.
pub fn output_within(cmd: &mut Command, timeout: Duration) -> Output {
    let what = format!("{cmd:?}");
    Proc::piped(cmd, what).finish(timeout)
}

/// Joins `h` within `timeout`; past it the test fails with `what` and `diagnosis()` (the thread
/// is left behind: the test binary's [`Bound`] or its exit ends it). A panic in the thread
/// fails the test with the thread's message.
pub fn join_within<T>(
    h: JoinHandle<T>,
    timeout: Duration,
    what: &str,
    diagnosis: impl Fn() -> String,
) -> T {
    let deadline = Instant::now() + timeout;
    while !h.is_finished() {
        assert!(
            Instant::now() < deadline,
            "{what} still running after {timeout:?}{}",
            diagnosis()
        );
        std::thread::sleep(Duration::from_millis(5));
    }
    match h.join() {
        Ok(v) => v,
        Err(p) => std::panic::resume_unwind(p),
    }
}

/// `f()` on a thread of its own, waited for at most `timeout`: a call that may block (opening
/// or closing a zenoh session) cannot hold the test. Past the bound the test fails with `what`.
pub fn within<T: Send + 'static>(
    timeout: Duration,
    what: &str,
    f: impl FnOnce() -> T + Send + 'static,
) -> T {
    doing(&test_name(), what);
    join_within(std::thread::spawn(f), timeout, what, String::new)
}

/// A thread running a service (or any loop that ends when its stop flag is set), in this
/// process. Dropping it sets the flag and waits up to 10 s for the end, so a test that fails
/// stops what it started instead of hanging in a join.
pub struct ServiceThread<T> {
    handle: Option<JoinHandle<T>>,
    stop: Arc<AtomicBool>,
    what: String,
}

impl<T: Send + 'static> ServiceThread<T> {
    /// Runs `f` on a thread; `stop` is the flag `f` watches.
    pub fn spawn(
        what: impl Into<String>,
        stop: Arc<AtomicBool>,
        f: impl FnOnce() -> T + Send + 'static,
    ) -> Self {
        ServiceThread {
            handle: Some(std::thread::spawn(f)),
            stop,
            what: what.into(),
        }
    }

    pub fn is_finished(&self) -> bool {
        self.handle.as_ref().is_none_or(JoinHandle::is_finished)
    }

    /// Its result, waiting at most `timeout` for it to end by itself.
    pub fn join(mut self, timeout: Duration) -> T {
        let h = self.handle.take().expect("joined once");
        join_within(h, timeout, &self.what, String::new)
    }

    /// Sets the stop flag and returns its result, waiting at most `timeout`.
    pub fn stop(self, timeout: Duration) -> T {
        self.stop.store(true, Ordering::Relaxed);
        self.join(timeout)
    }
}

impl<T> Drop for ServiceThread<T> {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(h) = self.handle.take() {
            let deadline = Instant::now() + Duration::from_secs(10);
            while !h.is_finished() && Instant::now() < deadline {
                std::thread::sleep(Duration::from_millis(5));
            }
            if !h.is_finished() {
                eprintln!("{} did not stop within 10 s of its stop flag", self.what);
            }
        }
    }
}

/// A limit on a whole test. Past it the test binary prints what the test was doing and which
/// children were alive, kills them and exits with status 124: a hung test fails the run, it
/// never holds it. Dropping the bound (the test's end, passed or failed) disarms it.
pub struct Bound {
    disarm: Option<mpsc::Sender<()>>,
}

/// What the running tests are waiting for, for a [`Bound`]'s diagnosis.
static DOING: Mutex<Vec<(String, String)>> = Mutex::new(Vec::new());

/// Notes what test `name` waits for now (shown if its bound fires).
pub fn doing(name: &str, what: &str) {
    let mut d = DOING.lock().unwrap_or_else(|e| e.into_inner());
    match d.iter_mut().find(|(n, _)| n == name) {
        Some(e) => e.1 = what.to_owned(),
        None => d.push((name.to_owned(), what.to_owned())),
    }
}

/// The current test's name as the harness gives it (its thread's name).
pub fn test_name() -> String {
    std::thread::current().name().unwrap_or("a test").to_owned()
}

pub fn bound(limit: Duration) -> Bound {
    let name = test_name();
    let (tx, rx) = mpsc::channel::<()>();
    std::thread::spawn(move || {
        if let Err(mpsc::RecvTimeoutError::Timeout) = rx.recv_timeout(limit) {
            let doing = DOING.lock().unwrap_or_else(|e| e.into_inner()).clone();
            let children = live().clone();
            eprintln!(
                "\nTEST BOUND: {name} ran past {limit:?}.\n  waiting for: {doing:?}\n  \
                 children killed: {children:?}"
            );
            for (pid, _) in &children {
                // SAFETY: kill(2) on children this process started and has not reaped.
                unsafe { libc::kill(*pid as i32, libc::SIGKILL) };
            }
            std::process::exit(124);
        }
    });
    Bound { disarm: Some(tx) }
}

impl Drop for Bound {
    fn drop(&mut self) {
        if let Some(tx) = self.disarm.take() {
            let _ = tx.send(());
        }
        DOING
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .retain(|(n, _)| *n != test_name());
    }
}

/// How long a test that runs a service may take, its waits for the shared turn excluded.
pub const SERVICE_TEST_BOUND: Duration = Duration::from_secs(240);

/// A running `himha run`; dropping it ends it with SIGTERM (damping, shared memory released),
/// SIGKILL if it has not exited 3 s later.
pub struct Running {
    pub child: Option<Proc>,
    /// `himha walk` processes running in the background (they renew their command).
    walkers: RefCell<Vec<Proc>>,
    pub instance: String,
    _dir: tempfile::TempDir,
    _bound: Bound,
}

impl Running {
    /// Writes `config` to a file and starts `himha run` on it against the robot at `robot`.
    /// The test that calls it is bounded from here by [`SERVICE_TEST_BOUND`].
    pub fn spawn(
        config: &str,
        robot: std::net::SocketAddr,
        instance: String,
        args: &[&str],
    ) -> Self {
        let bound = bound(SERVICE_TEST_BOUND);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("test.toml");
        std::fs::write(&path, config).unwrap();
        let child = Proc::piped(
            Command::new(BIN)
                .args(["run", "--config"])
                .arg(&path)
                .args(["--robot", &robot.to_string(), "--bind", "127.0.0.1:0"])
                .args(["--instance", &instance])
                .args(args)
                .env("HIMHA_LOG", "warn"),
            format!("himha run --instance {instance}"),
        );
        Running {
            child: Some(child),
            walkers: RefCell::new(Vec::new()),
            instance,
            _dir: dir,
            _bound: bound,
        }
    }

    pub fn dir(&self) -> &Path {
        self._dir.path()
    }

    /// A CLI command against this service, run to its end within [`CLI_TIMEOUT`].
    pub fn cli(&self, args: &[&str]) -> Output {
        output_within(
            Command::new(BIN)
                .args(args)
                .args(["--instance", &self.instance]),
            CLI_TIMEOUT,
        )
    }

    /// A CLI command left running, its output discarded; killed when dropped.
    pub fn cli_running(&self, args: &[&str]) -> Proc {
        Proc::spawn(
            Command::new(BIN)
                .args(args)
                .args(["--instance", &self.instance])
                .stdout(Stdio::null())
                .stderr(Stdio::piped()),
            format!("himha {args:?}"),
        )
    }

    /// Runs a CLI command that must be accepted; returns its output.
    pub fn ok(&self, args: &[&str]) -> String {
        let out = self.cli(args);
        let text = String::from_utf8_lossy(&out.stdout).to_string();
        assert!(
            out.status.success(),
            "himha {args:?} failed: {text}{}",
            String::from_utf8_lossy(&out.stderr)
        );
        text
    }

    pub fn status(&self) -> Option<Value> {
        let out = self.cli(&["status", "--json"]);
        out.status
            .success()
            .then(|| serde_json::from_slice(&out.stdout).unwrap())
    }

    pub fn must_status(&self) -> Value {
        self.status().expect("status")
    }

    /// Waits for `cond`; on a timeout the panic shows the service's status, whether the
    /// service is still running, and `context`.
    pub fn wait_until(
        &self,
        what: &str,
        timeout: Duration,
        mut cond: impl FnMut() -> bool,
        context: impl Fn() -> String,
    ) {
        doing(&test_name(), what);
        let start = Instant::now();
        while !cond() {
            if start.elapsed() >= timeout {
                let status = self.cli(&["status", "--json"]);
                panic!(
                    "timed out after {timeout:?} waiting for {what}; himha status said: {}{}; {}{}",
                    String::from_utf8_lossy(&status.stdout),
                    String::from_utf8_lossy(&status.stderr),
                    self.liveness(),
                    context()
                );
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Whether the service process still runs (a diagnosis for a failed wait).
    pub fn liveness(&self) -> String {
        match &self.child {
            Some(c) => {
                // SAFETY: kill(2) with signal 0 only checks that the process exists.
                let alive = unsafe { libc::kill(c.id() as i32, 0) } == 0;
                let state = if alive { "is running" } else { "has EXITED" };
                format!("{} {state}{}", c.what(), c.tail(12))
            }
            None => "the service was terminated".to_owned(),
        }
    }

    /// `himha stand`, then waits for the stand-up ramp to finish.
    pub fn stand(&self) {
        assert!(self.ok(&["stand"]).contains("stand: mode StandUp"));
        self.wait_until(
            "the stand-up ramp",
            Duration::from_secs(10),
            || self.must_status()["ramp_done"] == true,
            String::new,
        );
    }

    /// Starts `himha walk ARGS` (it runs for `--for` seconds, renewing its command) and waits
    /// until the service walks.
    pub fn walk_in_background(&self, args: &[&str]) -> u32 {
        let child = Proc::piped(
            Command::new(BIN)
                .arg("walk")
                .args(args)
                .args(["--instance", &self.instance]),
            format!("himha walk {args:?}"),
        );
        let pid = child.id();
        self.walkers.borrow_mut().push(child);
        self.wait_until(
            "the walk to start",
            Duration::from_secs(5),
            || {
                let v = self.must_status();
                v["mode"] == "Locomotion" || v["mode"] == "Docking"
            },
            String::new,
        );
        pid
    }

    /// The output and exit code of a background walk, which must end within `timeout`.
    pub fn walker_output(&self, pid: u32, timeout: Duration) -> (Option<i32>, String) {
        let mut walkers = self.walkers.borrow_mut();
        let k = walkers.iter().position(|c| c.id() == pid).unwrap();
        let out = walkers.swap_remove(k).finish(timeout);
        (
            out.status.code(),
            String::from_utf8_lossy(&out.stdout).into_owned(),
        )
    }

    /// Sends SIGTERM to the service and returns its process, to wait on.
    pub fn terminate(&mut self) -> Proc {
        let child = self.child.take().expect("the service runs");
        child.signal(libc::SIGTERM);
        child
    }
}

impl Drop for Running {
    fn drop(&mut self) {
        self.walkers.borrow_mut().clear();
        // SIGTERM first, so the service ends in damping and releases its shared memory.
        if let Some(mut c) = self.child.take() {
            c.signal(libc::SIGTERM);
            let deadline = Instant::now() + Duration::from_secs(3);
            while c.try_wait().is_none() && Instant::now() < deadline {
                std::thread::sleep(Duration::from_millis(10));
            }
        }
    }
}

/// A lock on a resource the whole machine shares (`/dev/cpu_dma_latency`, say), so that a
/// test measuring it is alone on it even when two suites run at once: an exclusive `flock` on
/// a file named after it in the temporary directory, asked for every 10 ms for at most
/// `timeout`. Dropping the file releases it (and so does the kernel if the test dies).
pub fn machine_lock(name: &str, timeout: Duration) -> std::fs::File {
    use std::os::fd::AsRawFd;
    let path = std::env::temp_dir().join(format!("himha-test-{name}.lock"));
    let file = std::fs::File::create(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let deadline = Instant::now() + timeout;
    // SAFETY: flock(2) on a descriptor we own.
    while unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) } != 0 {
        assert!(
            Instant::now() < deadline,
            "{} held by another test for {timeout:?}",
            path.display()
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    file
}

/// Settings for a service whose test is about something other than the loop's timing (the
/// link, the recorder), so that it holds on a machine two suites share:
/// - the stand's full two seconds: the ramp counts loop ticks, while a starved plant drops the
///   physics time it is behind (past 50 ms); with two suites at once a 0.5 s ramp ended with a
///   calf still near its hanging pose and the stop, and the first check after it tripped;
/// - a silence timeout of 1 s: two suites at once held the plant back 401 ms;
/// - the motor-side PD: a loop held back leaves no stale host-PD torque on the stub's legs.
pub fn tolerant_of_load(cfg: &mut himha::config::Config) {
    cfg.modes.stand_duration_s = 2.0;
    cfg.safety.silence_timeout_ms = 1000.0;
    cfg.policy.pd = himha::config::PdMode::Motor;
}

/// A damping frame: no stiffness, no torque, no velocity target, some damping on every motor.
pub fn is_damping(c: &himha::robot::wire::LowCmd) -> bool {
    c.motors[..12]
        .iter()
        .all(|m| m.kp == 0.0 && m.kd > 0.0 && m.tau_nm == 0.0 && m.dq_radps == 0.0)
}
