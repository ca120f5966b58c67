//! The laptop's side of the UDP link: one connected, non-blocking socket. Each poll drains the
//! socket and keeps the newest valid state, as Unitree's SDK does, but a bad datagram is counted
//! and never replaces a good state. Datagrams carry the kernel's receive time stamp
//! (`SO_TIMESTAMPNS`, CLOCK_REALTIME), read with `recvmsg` into a preallocated control buffer.

use std::io;
use std::net::{SocketAddr, UdpSocket};
use std::os::fd::AsRawFd;

use std::fmt;

use crate::robot::wire::{DecodeError, LOWCMD_LEN, LowCmd, LowState};

/// A command frame cleared for the wire: [`RobotLink::send`] takes nothing else. Sealed within
/// the crate; the safety supervisor's `SafeCmd` is the one implementation.
pub trait Approved: sealed::Sealed {
    fn frame(&self) -> &LowCmd;
}

pub(crate) mod sealed {
    pub trait Sealed {}
}

/// An IMU quaternion whose norm is further than this from 1 is not an attitude.
pub const QUATERNION_NORM_TOLERANCE: f32 = 0.1;
/// A measured joint speed beyond this is no measurement: the Aliengo's joints reach about
/// 20 rad/s, and the configured limit (`joints.velocity_limit_radps`) trips well before.
pub const MAX_PLAUSIBLE_DQ_RADPS: f32 = 100.0;
/// The most datagrams one drain reads: a flood from the robot's address must not hold the
/// loop (the robot sends one per command; the rest waits for the next drain).
pub const MAX_DATAGRAMS_PER_DRAIN: u64 = 32;

/// Why a well-formed state frame (length, level and CRC fine) was still refused.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Implausible {
    /// A NaN or infinite IMU value or joint position, velocity.
    NonFinite,
    /// The IMU quaternion's norm (all zeros: 0).
    QuaternionNorm(f32),
    /// A joint velocity no joint can have (rad/s, beyond [`MAX_PLAUSIBLE_DQ_RADPS`]).
    JointVelocity(f32),
}

impl Implausible {
    /// The offending value, as a trip reports it (NaN for a non-finite frame).
    pub fn value(self) -> f32 {
        match self {
            Implausible::NonFinite => f32::NAN,
            Implausible::QuaternionNorm(n) => n,
            Implausible::JointVelocity(dq) => dq,
        }
    }

    /// Checks what the length, level and CRC cannot.
    pub fn of(state: &LowState) -> Option<Implausible> {
        if !state.is_finite() {
            return Some(Implausible::NonFinite);
        }
        let n = state
            .imu
            .quaternion_wxyz
            .iter()
            .map(|v| v * v)
            .sum::<f32>()
            .sqrt();
        if (n - 1.0).abs() > QUATERNION_NORM_TOLERANCE {
            return Some(Implausible::QuaternionNorm(n));
        }
        state
            .motors
            .iter()
            .map(|m| m.dq_radps)
            .find(|dq| dq.abs() > MAX_PLAUSIBLE_DQ_RADPS)
            .map(Implausible::JointVelocity)
    }
}

impl fmt::Display for Implausible {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Implausible::NonFinite => write!(f, "a non-finite value"),
            Implausible::QuaternionNorm(n) => write!(f, "IMU quaternion norm {n:.3}, not 1"),
            Implausible::JointVelocity(dq) => write!(f, "a joint velocity of {dq:.0} rad/s"),
        }
    }
}

/// Counters of what the link received and sent.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LinkStats {
    pub datagrams: u64,
    pub accepted: u64,
    pub wrong_length: u64,
    pub wrong_level: u64,
    pub bad_crc: u64,
    pub old_firmware: u64,
    pub non_finite: u64,
    /// Frames whose IMU quaternion is not of unit length.
    pub bad_quaternion: u64,
    /// Frames with a joint velocity no joint can have.
    pub bad_velocity: u64,
    /// Drains that stopped at [`MAX_DATAGRAMS_PER_DRAIN`] with datagrams still waiting.
    pub floods: u64,
    /// Valid states that a newer one in the same drain made obsolete.
    pub superseded: u64,
    pub recv_errors: u64,
    pub sent: u64,
    pub send_errors: u64,
}

impl LinkStats {
    /// Datagrams that were refused, for any reason.
    pub fn rejected(&self) -> u64 {
        self.wrong_length + self.wrong_level + self.bad_crc + self.old_firmware + self.implausible()
    }

    /// Well-formed frames refused for their content ([`Implausible`]).
    pub fn implausible(&self) -> u64 {
        self.non_finite + self.bad_quaternion + self.bad_velocity
    }
}

/// Room for one `SCM_TIMESTAMPNS` control message (`CMSG_SPACE(16)` = 32 bytes), aligned.
const CONTROL_WORDS: usize = 8;

/// The robot link. Owns the socket; plain methods, no threads.
pub struct RobotLink {
    socket: UdpSocket,
    robot: SocketAddr,
    buf: [u8; 2048],
    control: [u64; CONTROL_WORDS],
    latest: Option<LowState>,
    /// Receive time of `latest`, ns since the Unix epoch.
    latest_arrival_utc_ns: u64,
    /// A valid state arrived since the last [`RobotLink::poll`].
    fresh: bool,
    stats: LinkStats,
    last_error: Option<DecodeError>,
    last_implausible: Option<Implausible>,
    /// Frames refused for their form (length, level, CRC, firmware) since the newest valid
    /// state.
    bad_run: u32,
}

impl RobotLink {
    /// Binds `bind`, connects to `robot` (so only the robot's datagrams are received) and makes
    /// the socket non-blocking.
    pub fn open(bind: SocketAddr, robot: SocketAddr) -> io::Result<RobotLink> {
        let socket = UdpSocket::bind(bind)?;
        socket.connect(robot)?;
        socket.set_nonblocking(true)?;
        let on: libc::c_int = 1;
        // SAFETY: valid socket and option value. Without stamps, the read time stands in.
        unsafe {
            libc::setsockopt(
                socket.as_raw_fd(),
                libc::SOL_SOCKET,
                libc::SO_TIMESTAMPNS,
                (&raw const on).cast(),
                size_of::<libc::c_int>() as libc::socklen_t,
            )
        };
        Ok(RobotLink {
            socket,
            robot,
            buf: [0; 2048],
            control: [0; CONTROL_WORDS],
            latest: None,
            latest_arrival_utc_ns: 0,
            fresh: false,
            stats: LinkStats::default(),
            last_error: None,
            last_implausible: None,
            bad_run: 0,
        })
    }

    pub fn local_addr(&self) -> io::Result<SocketAddr> {
        self.socket.local_addr()
    }

    pub fn robot_addr(&self) -> SocketAddr {
        self.robot
    }

    /// Drains every pending datagram. Returns true if at least one valid state arrived since the
    /// previous poll (here or in a [`RobotLink::drain`] in between); the newest of them is then
    /// [`RobotLink::latest`].
    pub fn poll(&mut self) -> bool {
        self.drain();
        std::mem::take(&mut self.fresh)
    }

    /// Reads every pending datagram into the link's state without ending the poll period: the
    /// next [`RobotLink::poll`] reports what was read here as if it had read it itself. Returns
    /// the number of datagrams read.
    pub fn drain(&mut self) -> u64 {
        let before = self.stats.datagrams;
        loop {
            if self.stats.datagrams - before >= MAX_DATAGRAMS_PER_DRAIN {
                self.stats.floods += 1;
                break;
            }
            let (n, stamp) = match self.recv() {
                Ok(r) => r,
                Err(e) if e.kind() == io::ErrorKind::WouldBlock => break,
                // An ICMP "port unreachable" from an earlier send surfaces here; it is not data.
                Err(_) => {
                    self.stats.recv_errors += 1;
                    break;
                }
            };
            self.stats.datagrams += 1;
            match LowState::decode(&self.buf[..n]) {
                Ok(state) => match Implausible::of(&state) {
                    None => {
                        if self.fresh {
                            self.stats.superseded += 1;
                        }
                        self.latest = Some(state);
                        self.latest_arrival_utc_ns = stamp;
                        self.stats.accepted += 1;
                        self.fresh = true;
                        self.bad_run = 0;
                    }
                    Some(what) => {
                        match what {
                            Implausible::NonFinite => self.stats.non_finite += 1,
                            Implausible::QuaternionNorm(_) => self.stats.bad_quaternion += 1,
                            Implausible::JointVelocity(_) => self.stats.bad_velocity += 1,
                        }
                        self.last_implausible = Some(what);
                    }
                },
                Err(e) => {
                    match e {
                        DecodeError::WrongLength { .. } => self.stats.wrong_length += 1,
                        DecodeError::WrongLevel(_) => self.stats.wrong_level += 1,
                        DecodeError::BadCrc { .. } => self.stats.bad_crc += 1,
                        DecodeError::OldFirmware => self.stats.old_firmware += 1,
                    }
                    self.last_error = Some(e);
                    self.bad_run = self.bad_run.saturating_add(1);
                }
            }
        }
        self.stats.datagrams - before
    }

    /// One datagram into `buf`, with its kernel receive time (ns since the Unix epoch; without
    /// a kernel stamp, the time it was read).
    fn recv(&mut self) -> io::Result<(usize, u64)> {
        let mut iov = libc::iovec {
            iov_base: self.buf.as_mut_ptr().cast(),
            iov_len: self.buf.len(),
        };
        // SAFETY: msghdr is plain data; all-zero is "no name, no control".
        let mut msg: libc::msghdr = unsafe { std::mem::zeroed() };
        msg.msg_iov = &raw mut iov;
        msg.msg_iovlen = 1;
        msg.msg_control = self.control.as_mut_ptr().cast();
        msg.msg_controllen = size_of_val(&self.control) as _;
        // SAFETY: iov and control point into buffers we own for the duration of the call.
        let n = unsafe { libc::recvmsg(self.socket.as_raw_fd(), &raw mut msg, 0) };
        if n < 0 {
            return Err(io::Error::last_os_error());
        }
        let mut stamp = None;
        // SAFETY: the kernel filled msg_controllen bytes of well-formed control messages; the
        // CMSG_* walk stays inside them, and the payload is read unaligned.
        unsafe {
            let mut c = libc::CMSG_FIRSTHDR(&msg);
            while !c.is_null() {
                if (*c).cmsg_level == libc::SOL_SOCKET && (*c).cmsg_type == libc::SCM_TIMESTAMPNS {
                    let ts: libc::timespec = std::ptr::read_unaligned(libc::CMSG_DATA(c).cast());
                    stamp = Some(ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64);
                }
                c = libc::CMSG_NXTHDR(&msg, c);
            }
        }
        let stamp = stamp.unwrap_or_else(|| {
            std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0, |d| d.as_nanos() as u64)
        });
        Ok((n as usize, stamp))
    }

    /// The socket's descriptor, to wait on until a datagram is ready to read.
    pub fn fd(&self) -> std::os::fd::RawFd {
        self.socket.as_raw_fd()
    }

    /// Kernel receive time of [`RobotLink::latest`], ns since the Unix epoch (0: no state yet).
    pub fn latest_arrival_utc_ns(&self) -> u64 {
        self.latest_arrival_utc_ns
    }

    /// The newest valid state received so far.
    pub fn latest(&self) -> Option<&LowState> {
        self.latest.as_ref()
    }

    pub fn stats(&self) -> &LinkStats {
        &self.stats
    }

    /// Frames refused for their form (length, level, CRC, firmware) since the newest valid
    /// state: a run of them is a broken link, not silence.
    pub fn bad_frame_run(&self) -> u32 {
        self.bad_run
    }

    /// The most recent frame refused for its content.
    pub fn last_implausible(&self) -> Option<Implausible> {
        self.last_implausible
    }

    /// The most recent rejection, for reports off the real-time path.
    pub fn last_error(&self) -> Option<DecodeError> {
        self.last_error
    }

    /// Encodes and sends one approved command frame.
    pub fn send(&mut self, cmd: &impl Approved) -> io::Result<()> {
        let mut frame = [0; LOWCMD_LEN];
        if let Err(e) = cmd.frame().encode(&mut frame) {
            // Approval means finite values: never here, and never a half-encoded frame out.
            self.stats.send_errors += 1;
            return Err(io::Error::new(io::ErrorKind::InvalidData, e.to_string()));
        }
        self.send_unsupervised(&frame)
    }

    /// Sends raw bytes, no supervisor asked: for tools and tests that speak to a plant. The
    /// service's loop sends only through [`RobotLink::send`].
    pub fn send_unsupervised(&mut self, frame: &[u8; LOWCMD_LEN]) -> io::Result<()> {
        match self.socket.send(frame) {
            Ok(_) => {
                self.stats.sent += 1;
                Ok(())
            }
            // Nobody listening yet (ICMP refused): a real robot comes and goes; keep sending.
            Err(e) => {
                self.stats.send_errors += 1;
                Err(e)
            }
        }
    }
}
