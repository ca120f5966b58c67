//! rmw_zenoh's wire format, for `link.key_style = "rmw_zenoh"`: what a zenoh program must send
//! to be a ROS 2 node to `rmw_zenoh_cpp` (Jazzy >= 0.2.4, Kilted, Rolling >= 0.6; Humble >= 0.1.2
//! has the same attachment but no type hashes): the data keys, the 33-byte attachment on every
//! sample, the entities' GIDs and the liveliness tokens that `ros2 node list` and `ros2 topic
//! list` read. docs/uav-link.md has the whole format with its sources.

use crate::config::LinkConfig;

/// How the link names its zenoh keys.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum KeyStyle {
    /// The `[link]` keys as they are, with the 16-byte attachment.
    Plain,
    /// rmw_zenoh's keys, attachment and liveliness tokens.
    RmwZenoh,
}

impl KeyStyle {
    pub fn from_config(s: &str) -> KeyStyle {
        if s == "rmw_zenoh" {
            KeyStyle::RmwZenoh
        } else {
            KeyStyle::Plain
        }
    }
}

/// A ROS 2 message type as rmw_zenoh names it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RosType {
    /// `pkg/msg/Type`, as `ros2 topic echo` takes it.
    pub name: &'static str,
    /// `pkg::msg::dds_::Type_`: the type in keys and tokens.
    pub dds_name: &'static str,
    /// RIHS01: rosidl's `calculate_type_hash` (SHA-256 of the type description's canonical JSON,
    /// referenced types included). tools/tests/test_rmw_zenoh.py recomputes each from the
    /// message definitions; they hold on Jazzy, Kilted and Rolling while the .msg files do.
    pub hash: &'static str,
}

pub const IMU: RosType = RosType {
    name: "sensor_msgs/msg/Imu",
    dds_name: "sensor_msgs::msg::dds_::Imu_",
    hash: "RIHS01_7d9a00ff131080897a5ec7e26e315954b8eae3353c3f995c55faf71574000b5b",
};
pub const TWIST_STAMPED: RosType = RosType {
    name: "geometry_msgs/msg/TwistStamped",
    dds_name: "geometry_msgs::msg::dds_::TwistStamped_",
    hash: "RIHS01_5f0fcd4f81d5d06ad9b4c4c63e3ea51b82d6ae4d0558f1d475229b1121db6f64",
};
pub const STRING: RosType = RosType {
    name: "std_msgs/msg/String",
    dds_name: "std_msgs::msg::dds_::String_",
    hash: "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18",
};
pub const BOOL: RosType = RosType {
    name: "std_msgs/msg/Bool",
    dds_name: "std_msgs::msg::dds_::Bool_",
    hash: "RIHS01_feb91e995ff9ebd09c0cb3d2aed18b11077585839fb5db80193b62d74528f6c9",
};

/// The fully qualified ROS name of `key` (a relative name) in `namespace` (`/` or `/a/b`).
pub fn topic_name(namespace: &str, key: &str) -> String {
    let ns = namespace.trim_end_matches('/');
    format!("{ns}/{key}")
}

/// `<domain>/<topic without its leading and trailing '/'>/<dds type>/<hash>`.
pub fn data_key(domain_id: u32, topic: &str, t: &RosType) -> String {
    let topic = topic.strip_prefix('/').unwrap_or(topic);
    let topic = topic.strip_suffix('/').unwrap_or(topic);
    format!("{domain_id}/{topic}/{}/{}", t.dds_name, t.hash)
}

/// A ROS name inside one chunk of a token: every `/` becomes `%`.
pub fn mangle(s: &str) -> String {
    s.replace('/', "%")
}

pub use crate::config::is_ros_name_token as is_name_token;

/// rmw's numbers for the QoS policies (rmw/types.h).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Reliability {
    Reliable = 1,
    BestEffort = 2,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Durability {
    TransientLocal = 1,
    Volatile = 2,
}

/// The QoS an entity announces. Deadline, lifespan and liveliness are always ROS's defaults
/// (infinite, automatic): the link offers none of them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Qos {
    pub reliability: Reliability,
    pub durability: Durability,
    /// KEEP_LAST with this depth.
    pub depth: u32,
}

/// rmw_zenoh's defaults: a component equal to them is left empty in the token.
const DEFAULT_QOS: Qos = Qos {
    reliability: Reliability::Reliable,
    durability: Durability::Volatile,
    depth: 42,
};

/// `rel:dur:hist,depth:dl_s,dl_ns:life_s,life_ns:liv,lease_s,lease_ns`, defaults empty.
pub fn qos_field(q: &Qos) -> String {
    let num = |differs: bool, v: u32| {
        if differs {
            v.to_string()
        } else {
            String::new()
        }
    };
    let d = DEFAULT_QOS;
    format!(
        "{}:{}:,{}:,:,:,,",
        num(q.reliability != d.reliability, q.reliability as u32),
        num(q.durability != d.durability, q.durability as u32),
        num(q.depth != d.depth, q.depth),
    )
}

/// Sensor data and status: what the zenoh publishers really do. Their reliability is zenoh's
/// default, reliable (best effort is not settable without zenoh's unstable API), with the
/// congestion control Drop: rmw_zenoh's own mapping of RELIABLE + KEEP_LAST. A reliable
/// publisher also matches every subscriber, reliable or best effort, where a best-effort one
/// would be incompatible with reliable subscribers. Depth 1: only the newest sample matters,
/// and a volatile publisher keeps none.
pub const STATE_QOS: Qos = Qos {
    reliability: Reliability::Reliable,
    durability: Durability::Volatile,
    depth: 1,
};

/// The kinds of entity the link has.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EntityKind {
    Publisher,
    Subscription,
}

impl EntityKind {
    fn token_code(self) -> &'static str {
        match self {
            EntityKind::Publisher => "MP",
            EntityKind::Subscription => "MS",
        }
    }
}

/// The node the link appears as.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Node {
    pub domain_id: u32,
    /// The zenoh session id, as zenoh prints it.
    pub zid: String,
    /// Node id within the session.
    pub id: u32,
    /// `/` unless SROS2 is in use.
    pub enclave: String,
    pub namespace: String,
    pub name: String,
}

impl Node {
    /// `@ros2_lv/<domain>/<zid>/<nid>/<nid>/NN/<enclave>/<namespace>/<node>`.
    pub fn token(&self) -> String {
        format!(
            "@ros2_lv/{}/{}/{}/{}/NN/{}/{}/{}",
            self.domain_id,
            self.zid,
            self.id,
            self.id,
            mangle(&self.enclave),
            mangle(&self.namespace),
            mangle(&self.name)
        )
    }

    /// `@ros2_lv/<domain>/<zid>/<nid>/<eid>/{MP|MS}/<enclave>/<ns>/<node>/<topic>/<type>/<hash>/<qos>`.
    pub fn entity_token(
        &self,
        id: u32,
        kind: EntityKind,
        topic: &str,
        t: &RosType,
        qos: &Qos,
    ) -> String {
        format!(
            "@ros2_lv/{}/{}/{}/{id}/{}/{}/{}/{}/{}/{}/{}/{}",
            self.domain_id,
            self.zid,
            self.id,
            kind.token_code(),
            mangle(&self.enclave),
            mangle(&self.namespace),
            mangle(&self.name),
            mangle(topic),
            mangle(t.dds_name),
            mangle(t.hash),
            qos_field(qos)
        )
    }
}

/// An entity's GID: XXH3-128 of its whole liveliness token, low 64 bits then high, each
/// little-endian (the u128 in little-endian order).
pub fn gid(token: &str) -> [u8; 16] {
    xxhash_rust::xxh3::xxh3_128(token.as_bytes()).to_le_bytes()
}

/// One publisher or subscription of the link.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Entity {
    pub topic: String,
    pub key: String,
    pub token: String,
    pub gid: [u8; 16],
}

/// Everything the link declares in that style, for one zenoh session.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Graph {
    pub node: Node,
    pub imu: Entity,
    pub velocity: Entity,
    pub status: Entity,
    pub requests: Entity,
}

impl Graph {
    /// The node is id 0 and its entities 1 to 4, as rmw_zenoh counts them in a session of one
    /// node. `request_depth` is the link's request queue.
    pub fn new(cfg: &LinkConfig, zid: &str, request_depth: u32) -> Graph {
        let node = Node {
            domain_id: cfg.ros_domain_id,
            zid: zid.to_owned(),
            id: 0,
            enclave: "/".into(),
            namespace: cfg.ros_namespace.clone(),
            name: cfg.ros_node_name.clone(),
        };
        let entity = |id: u32, kind: EntityKind, key: &str, t: &RosType, qos: &Qos| {
            let topic = topic_name(&cfg.ros_namespace, key);
            let token = node.entity_token(id, kind, &topic, t, qos);
            Entity {
                key: data_key(cfg.ros_domain_id, &topic, t),
                gid: gid(&token),
                token,
                topic,
            }
        };
        let requests_qos = Qos {
            depth: request_depth,
            ..STATE_QOS
        };
        Graph {
            imu: entity(1, EntityKind::Publisher, &cfg.imu_key, &IMU, &STATE_QOS),
            velocity: entity(
                2,
                EntityKind::Publisher,
                &cfg.velocity_key,
                &TWIST_STAMPED,
                &STATE_QOS,
            ),
            status: entity(
                3,
                EntityKind::Publisher,
                &cfg.status_key,
                &STRING,
                &STATE_QOS,
            ),
            requests: entity(
                4,
                EntityKind::Subscription,
                &cfg.request_key,
                &BOOL,
                &requests_qos,
            ),
            node,
        }
    }
}

/// The attachment's length: i64 sequence number, i64 source timestamp, then the GID as a
/// zenoh-ext sequence (a length byte 16 and 16 bytes), little-endian.
pub const ATTACHMENT_BYTES: usize = 33;

/// rmw_zenoh's attachment since rmw_zenoh#601 (Jazzy 0.2.4, Humble 0.1.2, Kilted).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Attachment {
    /// From 1, +1 per sample of a publisher.
    pub sequence_number: i64,
    /// ns since the Unix epoch, when the sample was sent.
    pub source_timestamp_ns: i64,
    pub gid: [u8; 16],
}

/// Why a request's attachment was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum AttachmentReject {
    #[error("no attachment (rmw_zenoh drops such a sample too)")]
    Missing,
    #[error(
        "the labelled attachment of rmw_zenoh before Jazzy 0.2.4 / Humble 0.1.2: update the UAV's rmw_zenoh"
    )]
    OldFormat,
    #[error("not an rmw_zenoh attachment: {0}")]
    Malformed(&'static str),
}

impl Attachment {
    pub fn encode(&self) -> [u8; ATTACHMENT_BYTES] {
        let mut a = [0u8; ATTACHMENT_BYTES];
        a[..8].copy_from_slice(&self.sequence_number.to_le_bytes());
        a[8..16].copy_from_slice(&self.source_timestamp_ns.to_le_bytes());
        a[16] = 16;
        a[17..].copy_from_slice(&self.gid);
        a
    }

    pub fn parse(a: Option<&[u8]>) -> Result<Attachment, AttachmentReject> {
        let a = a.ok_or(AttachmentReject::Missing)?;
        // The old format labels each value with its name, "sequence_number" first.
        if a.windows(15).take(8).any(|w| w == b"sequence_number") {
            return Err(AttachmentReject::OldFormat);
        }
        if a.len() != ATTACHMENT_BYTES {
            return Err(AttachmentReject::Malformed("not 33 bytes"));
        }
        if a[16] != 16 {
            return Err(AttachmentReject::Malformed("the GID is not 16 bytes"));
        }
        let i64_at = |i: usize| {
            let mut b = [0u8; 8];
            b.copy_from_slice(&a[i..i + 8]);
            i64::from_le_bytes(b)
        };
        let mut gid = [0u8; 16];
        gid.copy_from_slice(&a[17..]);
        let sequence_number = i64_at(0);
        if sequence_number < 1 {
            return Err(AttachmentReject::Malformed("sequence number below 1"));
        }
        Ok(Attachment {
            sequence_number,
            source_timestamp_ns: i64_at(8),
            gid,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> LinkConfig {
        LinkConfig {
            key_style: "rmw_zenoh".into(),
            ..LinkConfig::default()
        }
    }

    #[test]
    fn keys_and_tokens_as_the_design_writes_them() {
        let g = Graph::new(&cfg(), "1234abcd", 256);
        assert_eq!(g.node.token(), "@ros2_lv/0/1234abcd/0/0/NN/%/%/himha");
        assert_eq!(
            g.imu.key,
            format!("0/quadruped/imu/sensor_msgs::msg::dds_::Imu_/{}", IMU.hash)
        );
        assert_eq!(g.imu.topic, "/quadruped/imu");
        assert_eq!(
            g.imu.token,
            format!(
                "@ros2_lv/0/1234abcd/0/1/MP/%/%/himha/%quadruped%imu/sensor_msgs::msg::dds_::Imu_/{}/::,1:,:,:,,",
                IMU.hash
            )
        );
        assert!(g.requests.token.starts_with("@ros2_lv/0/1234abcd/0/4/MS/"));
        assert!(g.requests.token.ends_with("/::,256:,:,:,,"));
        assert_eq!(g.imu.gid, gid(&g.imu.token));
        let ns = LinkConfig {
            ros_namespace: "/uav_pad".into(),
            ros_domain_id: 7,
            ..cfg()
        };
        let g = Graph::new(&ns, "ff", 1);
        assert_eq!(g.velocity.topic, "/uav_pad/quadruped/velocity");
        assert!(g.velocity.key.starts_with("7/uav_pad/quadruped/velocity/"));
        assert!(g.node.token().ends_with("/NN/%/%uav_pad/himha"));
    }

    #[test]
    fn qos_components_are_empty_where_default() {
        let q = Qos {
            depth: 7,
            ..DEFAULT_QOS
        };
        assert_eq!(qos_field(&q), "::,7:,:,:,,");
        let q = Qos {
            reliability: Reliability::BestEffort,
            durability: Durability::TransientLocal,
            depth: 42,
        };
        assert_eq!(qos_field(&q), "2:1:,:,:,:,,");
    }

    #[test]
    fn gid_is_xxh3_128_low_then_high() {
        // Python's xxhash (libxxhash): xxh3_128 of this token is 0xfb7eacab...c554.
        let g = gid("@ros2_lv/0/abc/0/0/NN/%/%/himha");
        assert_eq!(
            g,
            [
                0x54, 0xc5, 0xc6, 0x0b, 0x47, 0xfc, 0xd6, 0x45, 0xf8, 0xa6, 0x4b, 0xc1, 0xab, 0xac,
                0x7e, 0xfb
            ]
        );
    }

    #[test]
    fn attachment_bytes_and_rejections() {
        let a = Attachment {
            sequence_number: 1,
            source_timestamp_ns: 0x0102_0304_0506_0708,
            gid: [0xAB; 16],
        };
        let b = a.encode();
        assert_eq!(&b[..8], &[1, 0, 0, 0, 0, 0, 0, 0]);
        assert_eq!(&b[8..16], &[8, 7, 6, 5, 4, 3, 2, 1]);
        assert_eq!(b[16], 16);
        assert_eq!(Attachment::parse(Some(&b)), Ok(a));
        assert_eq!(Attachment::parse(None), Err(AttachmentReject::Missing));
        let mut old = vec![15u8];
        old.extend_from_slice(b"sequence_number");
        old.extend_from_slice(&1i64.to_le_bytes());
        assert_eq!(
            Attachment::parse(Some(&old)),
            Err(AttachmentReject::OldFormat)
        );
        assert!(matches!(
            Attachment::parse(Some(&b[..32])),
            Err(AttachmentReject::Malformed(_))
        ));
        let mut short_gid = b;
        short_gid[16] = 15;
        assert!(matches!(
            Attachment::parse(Some(&short_gid)),
            Err(AttachmentReject::Malformed(_))
        ));
        // The plain style's 16-byte attachment is not one.
        assert!(Attachment::parse(Some(&crate::link::attachment(1, 2))).is_err());
    }

    #[test]
    fn name_tokens() {
        assert!(is_name_token("himha_1"));
        for bad in ["", "1abc", "a-b", "a b", "a/b"] {
            assert!(!is_name_token(bad), "{bad:?}");
        }
    }
}
