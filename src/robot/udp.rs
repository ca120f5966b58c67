//! The laptop's side of the UDP link: one connected, non-blocking socket. Each poll drains the
//! socket and keeps the newest valid state, as Unitree's SDK does, but a bad datagram is counted
//! and never replaces a good state.

use std::io;
use std::net::{SocketAddr, UdpSocket};

use std::fmt;

use crate::robot::wire::{DecodeError, LOWCMD_LEN, LowState};

/// An IMU quaternion whose norm is further than this from 1 is not an attitude.
pub const QUATERNION_NORM_TOLERANCE: f32 = 0.1;

/// Why a well-formed state frame (length, level and CRC fine) was still refused.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Implausible {
    /// A NaN or infinite IMU value or joint position, velocity.
    NonFinite,
    /// The IMU quaternion's norm (all zeros: 0).
    QuaternionNorm(f32),
}

impl Implausible {
    /// The offending value, as a trip reports it (NaN for a non-finite frame).
    pub fn value(self) -> f32 {
        match self {
            Implausible::NonFinite => f32::NAN,
            Implausible::QuaternionNorm(n) => n,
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
        ((n - 1.0).abs() > QUATERNION_NORM_TOLERANCE).then_some(Implausible::QuaternionNorm(n))
    }
}

impl fmt::Display for Implausible {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Implausible::NonFinite => write!(f, "a non-finite value"),
            Implausible::QuaternionNorm(n) => write!(f, "IMU quaternion norm {n:.3}, not 1"),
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
        self.non_finite + self.bad_quaternion
    }
}

/// The robot link. Owns the socket; plain methods, no threads.
pub struct RobotLink {
    socket: UdpSocket,
    robot: SocketAddr,
    buf: [u8; 2048],
    latest: Option<LowState>,
    stats: LinkStats,
    last_error: Option<DecodeError>,
    last_implausible: Option<Implausible>,
}

impl RobotLink {
    /// Binds `bind`, connects to `robot` (so only the robot's datagrams are received) and makes
    /// the socket non-blocking.
    pub fn open(bind: SocketAddr, robot: SocketAddr) -> io::Result<RobotLink> {
        let socket = UdpSocket::bind(bind)?;
        socket.connect(robot)?;
        socket.set_nonblocking(true)?;
        Ok(RobotLink {
            socket,
            robot,
            buf: [0; 2048],
            latest: None,
            stats: LinkStats::default(),
            last_error: None,
            last_implausible: None,
        })
    }

    pub fn local_addr(&self) -> io::Result<SocketAddr> {
        self.socket.local_addr()
    }

    pub fn robot_addr(&self) -> SocketAddr {
        self.robot
    }

    /// Drains every pending datagram. Returns true if at least one valid state arrived; the
    /// newest of them is then [`RobotLink::latest`].
    pub fn poll(&mut self) -> bool {
        let mut fresh = false;
        loop {
            let n = match self.socket.recv(&mut self.buf) {
                Ok(n) => n,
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
                        if fresh {
                            self.stats.superseded += 1;
                        }
                        self.latest = Some(state);
                        self.stats.accepted += 1;
                        fresh = true;
                    }
                    Some(what) => {
                        match what {
                            Implausible::NonFinite => self.stats.non_finite += 1,
                            Implausible::QuaternionNorm(_) => self.stats.bad_quaternion += 1,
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
                }
            }
        }
        fresh
    }

    /// The newest valid state received so far.
    pub fn latest(&self) -> Option<&LowState> {
        self.latest.as_ref()
    }

    pub fn stats(&self) -> &LinkStats {
        &self.stats
    }

    /// The most recent frame refused for its content.
    pub fn last_implausible(&self) -> Option<Implausible> {
        self.last_implausible
    }

    /// The most recent rejection, for reports off the real-time path.
    pub fn last_error(&self) -> Option<DecodeError> {
        self.last_error
    }

    /// Sends one encoded command frame.
    pub fn send(&mut self, frame: &[u8; LOWCMD_LEN]) -> io::Result<()> {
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
