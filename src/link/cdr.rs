//! The docking request of the link; the ROS 2 messages themselves are in [`crate::cdr`].

pub use crate::cdr::{
    CDR_LE_HEADER, DecodeError, Imu, Reader, Stamp, TwistStamped, Writer, decode_string,
    encode_bool, encode_string,
};

/// The largest docking request accepted: a Bool is 5 bytes, 8 with padding.
pub const MAX_REQUEST_BYTES: usize = 64;

/// Why a docking request was dropped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum RequestReject {
    #[error("{0} bytes is more than a std_msgs/msg/Bool ({MAX_REQUEST_BYTES} at most)")]
    Oversized(usize),
    #[error("not a CDR std_msgs/msg/Bool: {0}")]
    Malformed(&'static str),
}

/// A docking request: CDR `std_msgs/msg/Bool`. Any CDR representation is accepted (a Bool reads
/// the same in all), plus up to 3 zero padding bytes; anything else is refused.
pub fn decode_bool_request(p: &[u8]) -> Result<bool, RequestReject> {
    if p.len() > MAX_REQUEST_BYTES {
        return Err(RequestReject::Oversized(p.len()));
    }
    if p.len() < 5 {
        return Err(RequestReject::Malformed(
            "shorter than a 4-byte header and one byte",
        ));
    }
    // CDR_BE, CDR_LE, PLAIN_CDR2_BE, PLAIN_CDR2_LE; the options bytes may carry a padding count.
    if p[0] != 0 || !matches!(p[1], 0x00 | 0x01 | 0x06 | 0x07) {
        return Err(RequestReject::Malformed(
            "unknown CDR encapsulation identifier",
        ));
    }
    let value = match p[4] {
        0 => false,
        1 => true,
        _ => return Err(RequestReject::Malformed("value byte is neither 0 nor 1")),
    };
    let rest = &p[5..];
    if rest.len() > 3 || rest.iter().any(|&b| b != 0) {
        return Err(RequestReject::Malformed("bytes after the value"));
    }
    Ok(value)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn le(v: f64) -> [u8; 8] {
        v.to_le_bytes()
    }

    #[test]
    fn bool_is_header_and_one_byte() {
        assert_eq!(encode_bool(true), [0, 1, 0, 0, 1]);
        assert_eq!(encode_bool(false), [0, 1, 0, 0, 0]);
    }

    #[test]
    fn twist_stamped_bytes_by_hand() {
        let m = TwistStamped {
            stamp: Stamp {
                sec: 0x0102_0304,
                nanosec: 5,
            },
            frame_id: "ab".into(),
            linear_mps: [1.0, 2.0, 3.0],
            angular_radps: [-1.0, 0.5, 0.25],
        };
        let b = m.encode_into(Vec::new());
        let mut want = vec![0x00, 0x01, 0x00, 0x00]; // encapsulation
        want.extend_from_slice(&[0x04, 0x03, 0x02, 0x01]); // sec @0
        want.extend_from_slice(&[5, 0, 0, 0]); // nanosec @4
        want.extend_from_slice(&[3, 0, 0, 0]); // length incl. NUL @8
        want.extend_from_slice(b"ab\0"); // @12..15
        want.push(0); // pad 15 -> 16 for f64
        for v in [1.0, 2.0, 3.0, -1.0, 0.5, 0.25] {
            want.extend_from_slice(&le(v));
        }
        assert_eq!(b, want);
        assert_eq!(b.len(), 4 + 16 + 48);
        assert_eq!(TwistStamped::decode(&b).unwrap(), m);
    }

    #[test]
    fn imu_bytes_by_hand() {
        // frame_id of 8 bytes + NUL: body offset 12 + 9 = 21, padded to 24.
        let m = Imu {
            stamp: Stamp::from_utc_ns(1_700_000_000_123_456_789),
            frame_id: "imu_link".into(),
            orientation_xyzw: [0.1, 0.2, 0.3, 0.9],
            orientation_covariance: [0.0; 9],
            angular_velocity_radps: [0.01, -0.02, 0.03],
            angular_velocity_covariance: [0.0; 9],
            linear_acceleration_mps2: [0.0, 0.0, 9.81],
            linear_acceleration_covariance: [0.0; 9],
        };
        let b = m.encode_into(Vec::new());
        let mut want = vec![0x00, 0x01, 0x00, 0x00];
        want.extend_from_slice(&1_700_000_000i32.to_le_bytes());
        want.extend_from_slice(&123_456_789u32.to_le_bytes());
        want.extend_from_slice(&9u32.to_le_bytes());
        want.extend_from_slice(b"imu_link\0");
        want.extend_from_slice(&[0, 0, 0]);
        for v in [0.1, 0.2, 0.3, 0.9] {
            want.extend_from_slice(&le(v));
        }
        want.extend_from_slice(&[0; 72]);
        for v in [0.01, -0.02, 0.03] {
            want.extend_from_slice(&le(v));
        }
        want.extend_from_slice(&[0; 72]);
        for v in [0.0, 0.0, 9.81] {
            want.extend_from_slice(&le(v));
        }
        want.extend_from_slice(&[0; 72]);
        assert_eq!(b, want);
        assert_eq!(b.len(), 4 + 24 + 37 * 8);
        assert_eq!(Imu::decode(&b).unwrap(), m);
    }

    #[test]
    fn frame_id_that_ends_aligned_needs_no_padding() {
        // 12 + 4 ("abc\0") = 16: the doubles start right away.
        let m = TwistStamped {
            stamp: Stamp::default(),
            frame_id: "abc".into(),
            linear_mps: [0.0; 3],
            angular_radps: [0.0; 3],
        };
        let b = m.encode_into(Vec::new());
        assert_eq!(&b[16..20], b"abc\0");
        assert_eq!(b.len(), 4 + 16 + 48);
        // An empty frame id: 12 + 1 = 13, padded to 16.
        let m = TwistStamped {
            frame_id: String::new(),
            ..m
        };
        let b = m.encode_into(Vec::new());
        assert_eq!(&b[12..17], &[1, 0, 0, 0, 0]);
        assert_eq!(b.len(), 4 + 16 + 48);
    }

    #[test]
    fn string_message() {
        let b = encode_string("{}", Vec::new());
        assert_eq!(b, [0, 1, 0, 0, 3, 0, 0, 0, b'{', b'}', 0]);
        assert_eq!(decode_string(&b).unwrap(), "{}");
    }

    #[test]
    fn stamp_split_and_back() {
        let s = Stamp::from_utc_ns(1_234_567_890_987_654_321);
        assert_eq!(
            s,
            Stamp {
                sec: 1_234_567_890,
                nanosec: 987_654_321
            }
        );
        assert_eq!(s.utc_ns(), 1_234_567_890_987_654_321);
    }

    #[test]
    fn decoders_refuse_damage() {
        let m = TwistStamped {
            stamp: Stamp::default(),
            frame_id: "x".into(),
            linear_mps: [0.0; 3],
            angular_radps: [0.0; 3],
        };
        let b = m.encode_into(Vec::new());
        assert_eq!(
            TwistStamped::decode(&b[..b.len() - 1]),
            Err(DecodeError::Short)
        );
        let mut be = b.clone();
        be[1] = 0;
        assert!(matches!(
            TwistStamped::decode(&be),
            Err(DecodeError::Encapsulation(0, 0))
        ));
        let mut nul = b.clone();
        nul[17] = b'y'; // the NUL after "x"
        assert_eq!(TwistStamped::decode(&nul), Err(DecodeError::BadString));
        let mut long = b.clone();
        long.extend_from_slice(&[0; 8]);
        assert_eq!(TwistStamped::decode(&long), Err(DecodeError::Trailing(8)));
        let mut huge = b.clone();
        huge[12..16].copy_from_slice(&u32::MAX.to_le_bytes());
        assert_eq!(TwistStamped::decode(&huge), Err(DecodeError::Short));
        assert_eq!(Imu::decode(&b), Err(DecodeError::Short));
    }

    #[test]
    fn bool_requests() {
        assert_eq!(decode_bool_request(&[0, 1, 0, 0, 1]), Ok(true));
        assert_eq!(decode_bool_request(&[0, 1, 0, 0, 0]), Ok(false));
        // Padded to 4 bytes, big-endian, XCDR2.
        assert_eq!(decode_bool_request(&[0, 1, 0, 3, 1, 0, 0, 0]), Ok(true));
        assert_eq!(decode_bool_request(&[0, 0, 0, 0, 1]), Ok(true));
        assert_eq!(decode_bool_request(&[0, 7, 0, 0, 0]), Ok(false));
        for bad in [
            &[][..],
            &[0, 1, 0, 0],
            &[0, 1, 0, 0, 2],
            &[1, 0, 0, 0, 1],
            &[0, 2, 0, 0, 1],
            &[0, 1, 0, 0, 1, 1],
            &[0, 1, 0, 0, 1, 0, 0, 0, 0],
            b"true",
            b"{\"data\": true}",
        ] {
            assert!(
                matches!(decode_bool_request(bad), Err(RequestReject::Malformed(_))),
                "{bad:?}"
            );
        }
        assert_eq!(
            decode_bool_request(&[0; 65]),
            Err(RequestReject::Oversized(65))
        );
    }
}
