//! Wake-ups between threads without polling: an eventfd that one thread signals and another
//! waits on (beside other file descriptors, e.g. iceoryx2 listeners), and [`wait_readable`] over
//! a set of descriptors. `signal` is one `write(2)` of 8 bytes: no allocation, no lock, and it
//! never waits (a saturated counter means a wake-up is pending anyway), so the real-time thread
//! may call it. The clocks every process stamps its wake-ups and requests with live here too.

use std::io;
use std::os::fd::{AsRawFd, FromRawFd, OwnedFd, RawFd};
use std::time::Duration;

/// A counting wake-up; many signals before one wait wake the waiter once.
#[derive(Debug)]
pub struct Wake {
    fd: OwnedFd,
}

impl Wake {
    pub fn new() -> io::Result<Wake> {
        // SAFETY: plain syscall; a non-negative result is a new descriptor we own.
        let fd = unsafe { libc::eventfd(0, libc::EFD_NONBLOCK | libc::EFD_CLOEXEC) };
        if fd < 0 {
            return Err(io::Error::last_os_error());
        }
        // SAFETY: fd was just created and nothing else owns it.
        Ok(Wake {
            fd: unsafe { OwnedFd::from_raw_fd(fd) },
        })
    }

    /// Wakes the waiter (now, or at its next wait).
    pub fn signal(&self) {
        let one = 1u64;
        // SAFETY: writes 8 bytes from a valid u64. EAGAIN (counter saturated) is a pending
        // wake-up already; nothing else can fail on a valid eventfd.
        unsafe { libc::write(self.fd.as_raw_fd(), (&raw const one).cast(), 8) };
    }

    /// Takes the pending wake-ups; returns how many signals there were (0: none).
    pub fn clear(&self) -> u64 {
        let mut n = 0u64;
        // SAFETY: reads 8 bytes into a valid u64; EAGAIN (nothing pending) leaves n = 0.
        let r = unsafe { libc::read(self.fd.as_raw_fd(), (&raw mut n).cast(), 8) };
        if r == 8 { n } else { 0 }
    }

    pub fn fd(&self) -> RawFd {
        self.fd.as_raw_fd()
    }
}

/// The most descriptors [`wait_readable`] takes.
pub const MAX_WAIT_FDS: usize = 4;

/// Waits until one of `fds` is readable or `timeout` has passed (EINTR ends the wait early).
/// Returns which ones are readable. Allocation-free.
pub fn wait_readable(fds: &[RawFd], timeout: Duration) -> io::Result<[bool; MAX_WAIT_FDS]> {
    assert!(
        fds.len() <= MAX_WAIT_FDS,
        "at most {MAX_WAIT_FDS} descriptors"
    );
    let mut p = [libc::pollfd {
        fd: -1,
        events: 0,
        revents: 0,
    }; MAX_WAIT_FDS];
    for (slot, &fd) in p.iter_mut().zip(fds) {
        slot.fd = fd;
        slot.events = libc::POLLIN;
    }
    let ts = libc::timespec {
        tv_sec: timeout.as_secs().min(i32::MAX as u64) as libc::time_t,
        tv_nsec: timeout.subsec_nanos() as libc::c_long,
    };
    // SAFETY: p holds fds.len() valid pollfd entries; ts is a valid timespec; no signal mask.
    let r = unsafe {
        libc::ppoll(
            p.as_mut_ptr(),
            fds.len() as libc::nfds_t,
            &ts,
            std::ptr::null(),
        )
    };
    let mut ready = [false; MAX_WAIT_FDS];
    if r < 0 {
        let e = io::Error::last_os_error();
        return if e.kind() == io::ErrorKind::Interrupted {
            Ok(ready)
        } else {
            Err(e)
        };
    }
    for (r, slot) in ready.iter_mut().zip(&p[..fds.len()]) {
        *r = slot.revents != 0;
    }
    Ok(ready)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Instant;

    #[test]
    fn signals_coalesce_and_wake_a_waiter_on_another_thread() {
        let w = std::sync::Arc::new(Wake::new().unwrap());
        assert!(!wait_readable(&[w.fd()], Duration::ZERO).unwrap()[0]);
        w.signal();
        w.signal();
        assert!(wait_readable(&[w.fd()], Duration::from_secs(5)).unwrap()[0]);
        assert_eq!(w.clear(), 2);
        assert_eq!(w.clear(), 0);
        let t = {
            let w = std::sync::Arc::clone(&w);
            std::thread::spawn(move || {
                std::thread::sleep(Duration::from_millis(20));
                w.signal();
            })
        };
        let t0 = Instant::now();
        let ready = wait_readable(&[w.fd()], Duration::from_secs(30)).unwrap();
        assert!(ready[0] && t0.elapsed() < Duration::from_secs(30));
        t.join().unwrap();
    }
}
