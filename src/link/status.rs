//! The docking status message on `link.status_key`: one JSON object (UTF-8, no trailing
//! newline), or the same text inside a CDR `std_msgs/msg/String` with
//! `link.status_format = "ros_string"`. Fields are documented in docs/uav-link.md.

use serde::{Deserialize, Serialize};

use crate::link::cdr;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DockingStatus {
    /// Counts every status message sent by this link, from 0.
    pub seq: u64,
    /// UTC of the state frame described, ns since the Unix epoch (0 = no state seen).
    pub stamp_ns: u64,
    /// UTC when the link sent the message, ns.
    pub sent_ns: u64,
    /// True while states arrive from the service over the IPC.
    pub service: bool,
    /// Passive, StandUp, Locomotion, Docking, SitDown, Damping, or "unknown" without a service.
    pub mode: String,
    /// D = 1 in the policy input.
    pub docking: bool,
    /// Docking with a lease that has not run out.
    pub lease_valid: bool,
    /// Docking with a lease that ran out: level posture held, zero velocity command.
    pub lease_expired: bool,
    /// (1/T_s) ∫ (w_ω‖ω‖ + w_φ|φ| + w_θ|θ|) dτ over the covered part of the window (null
    /// before two states).
    pub calm_metric: Option<f64>,
    pub calm_bound: f64,
    pub calm_window_s: f64,
    /// How much of the window the states cover (the metric counts once this reaches T_s).
    pub calm_covered_s: f64,
    /// The metric is within the bound over a full window.
    pub calm: bool,
    /// Docking, lease valid, service seen, and calm: the robot's side of the Safety Period.
    pub ready: bool,
    /// The policy's body-frame velocity estimate, m/s.
    pub est_vel_mps: [f32; 3],
    /// Docking requests that reached the link, and those it dropped (malformed, oversized,
    /// queue full) or the service refused.
    pub requests_received: u64,
    pub requests_rejected: u64,
    /// The operator holds the robot (after `stand`, `sit`, `damp`, `dock off`, a trip or
    /// `clear`): docking requests are refused until the operator's next `walk` or `dock on`.
    #[serde(default)]
    pub held_by_operator: bool,
    /// Why docking requests are refused now, for the UAV to read (null: they are not).
    #[serde(default)]
    pub refusal: Option<String>,
    /// Of those rejected, rmw_zenoh style: requests without a valid attachment, and those with
    /// the labelled attachment of rmw_zenoh before Jazzy 0.2.4 / Humble 0.1.2.
    #[serde(default)]
    pub requests_bad_attachment: u64,
    #[serde(default)]
    pub requests_old_attachment: u64,
}

/// How the status travels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StatusFormat {
    Json,
    RosString,
}

impl StatusFormat {
    pub fn from_config(s: &str) -> StatusFormat {
        if s == "ros_string" {
            StatusFormat::RosString
        } else {
            StatusFormat::Json
        }
    }
}

impl DockingStatus {
    pub fn encode(&self, format: StatusFormat, buf: Vec<u8>) -> Vec<u8> {
        let text = serde_json::to_string(self).expect("a status always serializes");
        match format {
            StatusFormat::Json => {
                let mut buf = buf;
                buf.clear();
                buf.extend_from_slice(text.as_bytes());
                buf
            }
            StatusFormat::RosString => cdr::encode_string(&text, buf),
        }
    }

    /// Either encoding.
    pub fn decode(bytes: &[u8]) -> Result<DockingStatus, String> {
        if bytes.first() == Some(&b'{') {
            serde_json::from_slice(bytes).map_err(|e| e.to_string())
        } else {
            let text = cdr::decode_string(bytes).map_err(|e| e.to_string())?;
            serde_json::from_str(&text).map_err(|e| e.to_string())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn both_encodings_round_trip() {
        let s = DockingStatus {
            seq: 7,
            stamp_ns: 1,
            sent_ns: 2,
            service: true,
            mode: "Docking".into(),
            docking: true,
            lease_valid: true,
            lease_expired: false,
            calm_metric: Some(0.01),
            calm_bound: 0.15,
            calm_window_s: 1.0,
            calm_covered_s: 1.0,
            calm: true,
            ready: true,
            est_vel_mps: [0.1, 0.0, 0.0],
            requests_received: 3,
            requests_rejected: 0,
            held_by_operator: false,
            refusal: None,
            requests_bad_attachment: 0,
            requests_old_attachment: 0,
        };
        for f in [StatusFormat::Json, StatusFormat::RosString] {
            let b = s.encode(f, Vec::new());
            assert_eq!(DockingStatus::decode(&b).unwrap(), s);
        }
        let json = s.encode(StatusFormat::Json, Vec::new());
        let v: serde_json::Value = serde_json::from_slice(&json).unwrap();
        assert_eq!(v["mode"], "Docking");
        assert_eq!(v["ready"], true);
        let ros = s.encode(StatusFormat::RosString, Vec::new());
        assert_eq!(&ros[..4], &[0, 1, 0, 0]);
        assert_eq!(&ros[8..], &[&json[..], &[0]].concat()[..]);
    }
}
