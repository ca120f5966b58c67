//! A `himha run` child process driven through the CLI, the way a person would: shared by the
//! service tests against the stub plant and the MuJoCo plant tests.
//!
//! Each test binary that says `mod common;` uses part of it.
#![allow(dead_code)]

use std::cell::RefCell;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::Mutex;
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{Duration, Instant};

use serde_json::Value;

pub const BIN: &str = env!("CARGO_BIN_EXE_himha");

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

/// A running `himha run`; dropping it ends it with SIGTERM (damping, shared memory released).
pub struct Running {
    pub child: Option<Child>,
    /// `himha walk` processes running in the background (they renew their command).
    walkers: RefCell<Vec<Child>>,
    pub instance: String,
    _dir: tempfile::TempDir,
}

impl Running {
    /// Writes `config` to a file and starts `himha run` on it against the robot at `robot`.
    pub fn spawn(
        config: &str,
        robot: std::net::SocketAddr,
        instance: String,
        args: &[&str],
    ) -> Self {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("test.toml");
        std::fs::write(&path, config).unwrap();
        let child = Command::new(BIN)
            .args(["run", "--config"])
            .arg(&path)
            .args(["--robot", &robot.to_string(), "--bind", "127.0.0.1:0"])
            .args(["--instance", &instance])
            .args(args)
            .env("HIMHA_LOG", "warn")
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        Running {
            child: Some(child),
            walkers: RefCell::new(Vec::new()),
            instance,
            _dir: dir,
        }
    }

    pub fn dir(&self) -> &Path {
        self._dir.path()
    }

    pub fn cli(&self, args: &[&str]) -> Output {
        Command::new(BIN)
            .args(args)
            .args(["--instance", &self.instance])
            .output()
            .unwrap()
    }

    /// A CLI command left running, its output discarded.
    pub fn cli_running(&self, args: &[&str]) -> Child {
        Command::new(BIN)
            .args(args)
            .args(["--instance", &self.instance])
            .stdout(Stdio::null())
            .spawn()
            .unwrap()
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

    /// Waits for `cond`; on a timeout the panic shows the service's status and `context`.
    pub fn wait_until(
        &self,
        what: &str,
        timeout: Duration,
        mut cond: impl FnMut() -> bool,
        context: impl Fn() -> String,
    ) {
        let start = Instant::now();
        while !cond() {
            assert!(
                start.elapsed() < timeout,
                "timed out waiting for {what}; status: {:?}{}",
                self.status(),
                context()
            );
            std::thread::sleep(Duration::from_millis(20));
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
        let child = Command::new(BIN)
            .arg("walk")
            .args(args)
            .args(["--instance", &self.instance])
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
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

    /// The output and exit code of a background walk that has ended.
    pub fn walker_output(&self, pid: u32) -> (Option<i32>, String) {
        let mut walkers = self.walkers.borrow_mut();
        let k = walkers.iter().position(|c| c.id() == pid).unwrap();
        let out = walkers.swap_remove(k).wait_with_output().unwrap();
        (
            out.status.code(),
            String::from_utf8_lossy(&out.stdout).into_owned(),
        )
    }

    /// Sends SIGTERM to the service and returns its process, to wait on.
    pub fn terminate(&mut self) -> Child {
        let child = self.child.take().expect("the service runs");
        sigterm(&child);
        child
    }
}

fn sigterm(child: &Child) {
    // SAFETY: plain kill(2) on our own child.
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
}

impl Drop for Running {
    fn drop(&mut self) {
        for mut w in self.walkers.borrow_mut().drain(..) {
            let _ = w.kill();
            let _ = w.wait();
        }
        // SIGTERM first, so the service ends in damping and releases its shared memory.
        if let Some(mut c) = self.child.take() {
            sigterm(&c);
            let deadline = Instant::now() + Duration::from_secs(3);
            while c.try_wait().ok().flatten().is_none() && Instant::now() < deadline {
                std::thread::sleep(Duration::from_millis(10));
            }
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// A damping frame: no stiffness, no torque, no velocity target, some damping on every motor.
pub fn is_damping(c: &himha::robot::wire::LowCmd) -> bool {
    c.motors[..12]
        .iter()
        .all(|m| m.kp == 0.0 && m.kd > 0.0 && m.tau_nm == 0.0 && m.dq_radps == 0.0)
}
