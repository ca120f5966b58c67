//! The laptop's side of the UDP link: one connected, non-blocking socket. Each poll drains the
//! socket and keeps the newest valid state, as Unitree's SDK does, but a bad datagram is counted
//! and never replaces a good state.

use std::io;
use std::net::{SocketAddr, UdpSocket};

use crate::robot::wire::{DecodeError, LOWCMD_LEN, LowState};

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
    /// Valid states that a newer one in the same drain made obsolete.
    pub superseded: u64,
    pub recv_errors: u64,
    pub sent: u64,
    pub send_errors: u64,
}

impl LinkStats {
    /// Datagrams that were refused, for any reason.
    pub fn rejected(&self) -> u64 {
        self.wrong_length + self.wrong_level + self.bad_crc + self.old_firmware + self.non_finite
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
                Ok(state) if state.is_finite() => {
                    if fresh {
                        self.stats.superseded += 1;
                    }
                    self.latest = Some(state);
                    self.stats.accepted += 1;
                    fresh = true;
                }
                Ok(_) => self.stats.non_finite += 1,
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
