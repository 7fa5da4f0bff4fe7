//! rmw_zenoh's wire format, as `ros2/rmw_zenoh` `docs/design.md` defines it (sections "Topic and
//! Service name mapping to Zenoh key expressions", "Graph Cache", "Publishers"; documented with
//! the citations in `schemas/ros.md`). Pure: key expressions, liveliness-token key expressions,
//! the attachment's bytes and the type table; the Zenoh session is the service's
//! (`service::ros_bridge`).
//!
//! - Topic data: `<domain_id>/<fully qualified name without its leading '/'>/<type name>/<type
//!   hash>`, the type name as DDS declares it (`sensor_msgs::msg::dds_::Imu_`), the hash REP-2016's
//!   `RIHS01_<sha256 hex>`.
//! - Graph: liveliness tokens `@ros2_lv/<domain_id>/<session_id>/<node_id>/<entity_id>/<kind>/
//!   <enclave>/<namespace>/<node>[/<topic>/<type>/<hash>/<qos>]`, every name "mangled" ('/' → '%',
//!   an empty one `%`).
//! - Attachment of every sample: sequence number (i64 LE), source timestamp (ns since the UNIX
//!   epoch, i64 LE), the GID's length (one byte, 16) and the 16-byte publisher GID: 33 bytes.

use std::fmt;

/// The ROS 2 message types the bridge reads or writes, with their DDS names and RIHS01 hashes.
///
/// The hashes are REP-2016's (ROS 2 Jazzy's `rosidl` type descriptions). They were computed by
/// Python `rosbags` 0.11.9 (`Typestore.hash_rihs01`, an implementation independent of rosidl),
/// which gives `std_msgs/msg/String`'s hash exactly as the design document's example shows;
/// `tests/ros_bridge.rs` checks every one against `rosbags` again.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MsgType {
    /// `package/msg/Name`.
    pub ros_name: &'static str,
    /// `package::msg::dds_::Name_`.
    pub dds_name: &'static str,
    /// `RIHS01_` and the SHA-256 of the type description, hex.
    pub hash: &'static str,
}

pub const IMU: MsgType = MsgType {
    ros_name: "sensor_msgs/msg/Imu",
    dds_name: "sensor_msgs::msg::dds_::Imu_",
    hash: "RIHS01_7d9a00ff131080897a5ec7e26e315954b8eae3353c3f995c55faf71574000b5b",
};
pub const LASER_SCAN: MsgType = MsgType {
    ros_name: "sensor_msgs/msg/LaserScan",
    dds_name: "sensor_msgs::msg::dds_::LaserScan_",
    hash: "RIHS01_64c191398013af96509d518dac71d5164f9382553fce5c1f8cca5be7924bd828",
};
pub const NAV_SAT_FIX: MsgType = MsgType {
    ros_name: "sensor_msgs/msg/NavSatFix",
    dds_name: "sensor_msgs::msg::dds_::NavSatFix_",
    hash: "RIHS01_62223ab3fe210a15976021da7afddc9e200dc9ec75231c1b6a557fc598a65404",
};
pub const ODOMETRY: MsgType = MsgType {
    ros_name: "nav_msgs/msg/Odometry",
    dds_name: "nav_msgs::msg::dds_::Odometry_",
    hash: "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0",
};
pub const TWIST_WITH_COVARIANCE_STAMPED: MsgType = MsgType {
    ros_name: "geometry_msgs/msg/TwistWithCovarianceStamped",
    dds_name: "geometry_msgs::msg::dds_::TwistWithCovarianceStamped_",
    hash: "RIHS01_77b67434531e6529b7a0091357b186b6ebdb17fd9ffd3e0c7ce9d3fb11a44563",
};
pub const POSE_WITH_COVARIANCE_STAMPED: MsgType = MsgType {
    ros_name: "geometry_msgs/msg/PoseWithCovarianceStamped",
    dds_name: "geometry_msgs::msg::dds_::PoseWithCovarianceStamped_",
    hash: "RIHS01_26432f9803e43727d3c8f668d1fdb3c630f548af631e2f4e31382371bfea3b6e",
};
pub const TF_MESSAGE: MsgType = MsgType {
    ros_name: "tf2_msgs/msg/TFMessage",
    dds_name: "tf2_msgs::msg::dds_::TFMessage_",
    hash: "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087",
};
pub const DIAGNOSTIC_ARRAY: MsgType = MsgType {
    ros_name: "diagnostic_msgs/msg/DiagnosticArray",
    dds_name: "diagnostic_msgs::msg::dds_::DiagnosticArray_",
    hash: "RIHS01_5a8a36efb05fb25070fa0fb3810290c0e6cd4862b54a8fb975a1ee8dc55a333e",
};

/// Every type of the table.
pub const TYPES: [MsgType; 8] = [
    IMU,
    LASER_SCAN,
    NAV_SAT_FIX,
    ODOMETRY,
    TWIST_WITH_COVARIANCE_STAMPED,
    POSE_WITH_COVARIANCE_STAMPED,
    TF_MESSAGE,
    DIAGNOSTIC_ARRAY,
];

/// The table's entry for a `package/msg/Name`.
pub fn msg_type(ros_name: &str) -> Option<MsgType> {
    TYPES.into_iter().find(|t| t.ros_name == ros_name)
}

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum NameError {
    #[error("ROS name '{0}': a fully qualified name starts with '/' and has non-empty tokens of A–Z a–z 0–9 _")]
    Topic(String),
    #[error(
        "ROS node name '{0}': use 1–64 characters of A–Z a–z 0–9 _, not starting with a digit"
    )]
    Node(String),
    #[error(
        "ROS namespace '{0}': empty, or '/' followed by tokens of A–Z a–z 0–9 _ separated by '/'"
    )]
    Namespace(String),
}

fn token_ok(t: &str) -> bool {
    !t.is_empty() && t.chars().all(|c| c.is_ascii_alphanumeric() || c == '_')
}

/// A fully qualified topic name (`/scan/right`): the only form that maps to one key expression
/// (no `~`, no substitutions, no empty tokens — each token becomes one key chunk).
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct TopicName(String);

impl TopicName {
    pub fn new(s: &str) -> Result<TopicName, NameError> {
        let ok = s.len() <= 255
            && s.strip_prefix('/')
                .is_some_and(|rest| rest.split('/').all(token_ok));
        if ok {
            Ok(TopicName(s.to_string()))
        } else {
            Err(NameError::Topic(s.to_string()))
        }
    }

    pub fn as_str(&self) -> &str {
        &self.0
    }

    /// The name without its leading '/', as it appears inside a data key expression.
    fn in_key(&self) -> &str {
        &self.0[1..]
    }
}

impl fmt::Display for TopicName {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

/// `<domain_id>/<topic>/<type name>/<type hash>`, the key a publisher puts on.
pub fn topic_key(domain_id: u32, topic: &TopicName, ty: &MsgType) -> String {
    format!("{domain_id}/{}/{}/{}", topic.in_key(), ty.dds_name, ty.hash)
}

/// `<domain_id>/<topic>/*/*`: a topic under any type and hash, so that a publisher of another
/// type (or another distribution's hash) is seen and counted rather than silently missed. It
/// matches no other topic: every data key ends in exactly two chunks, type and hash.
pub fn topic_key_any_type(domain_id: u32, topic: &TopicName) -> String {
    format!("{domain_id}/{}/*/*", topic.in_key())
}

/// How a received key's type and hash compare with the expected type.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum KeyMatch {
    Exact,
    /// Another type name (the publisher's, as its key names it).
    OtherType(String),
    /// The expected type name with another hash (another message definition).
    OtherHash(String),
    /// Not a key of this topic at all.
    NotThisTopic,
}

/// Check a received data key against `topic` and `ty`.
pub fn match_key(key: &str, domain_id: u32, topic: &TopicName, ty: &MsgType) -> KeyMatch {
    let prefix = format!("{domain_id}/{}/", topic.in_key());
    let Some(rest) = key.strip_prefix(&prefix) else {
        return KeyMatch::NotThisTopic;
    };
    let Some((type_name, hash)) = rest.split_once('/') else {
        return KeyMatch::NotThisTopic;
    };
    if hash.contains('/') {
        KeyMatch::NotThisTopic
    } else if type_name != ty.dds_name {
        KeyMatch::OtherType(type_name.to_string())
    } else if hash != ty.hash {
        KeyMatch::OtherHash(hash.to_string())
    } else {
        KeyMatch::Exact
    }
}

/// A name as one key chunk: every '/' becomes '%', and an empty name is `%`.
pub fn mangle(name: &str) -> String {
    if name.is_empty() {
        "%".to_string()
    } else {
        name.replace('/', "%")
    }
}

/// Byte length of an rmw_zenoh attachment.
pub const ATTACHMENT_LEN: usize = 33;
/// The length byte rmw_zenoh writes before the GID (`RMW_GID_STORAGE_SIZE`).
pub const GID_LEN: usize = 16;

/// The metadata rmw_zenoh attaches to every sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Attachment {
    /// Per publisher, from 1, consecutive.
    pub sequence_number: i64,
    /// When the publisher sent it (ns since the UNIX epoch, the publisher's clock).
    pub source_timestamp_ns: i64,
    pub gid: [u8; GID_LEN],
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum AttachmentError {
    #[error("no attachment (every rmw_zenoh sample carries one)")]
    Missing,
    #[error("attachment of {0} bytes, expected {ATTACHMENT_LEN}")]
    Length(usize),
    #[error("attachment GID length {0}, expected {GID_LEN}")]
    GidLength(u8),
}

impl Attachment {
    pub fn encode(&self) -> [u8; ATTACHMENT_LEN] {
        let mut out = [0u8; ATTACHMENT_LEN];
        out[..8].copy_from_slice(&self.sequence_number.to_le_bytes());
        out[8..16].copy_from_slice(&self.source_timestamp_ns.to_le_bytes());
        out[16] = GID_LEN as u8;
        out[17..].copy_from_slice(&self.gid);
        out
    }

    /// Parse a sample's attachment; `None` is [`AttachmentError::Missing`].
    pub fn decode(bytes: Option<&[u8]>) -> Result<Attachment, AttachmentError> {
        let b = bytes.ok_or(AttachmentError::Missing)?;
        if b.len() != ATTACHMENT_LEN {
            return Err(AttachmentError::Length(b.len()));
        }
        if b[16] as usize != GID_LEN {
            return Err(AttachmentError::GidLength(b[16]));
        }
        let i64_at = |i: usize| {
            let mut a = [0u8; 8];
            a.copy_from_slice(&b[i..i + 8]);
            i64::from_le_bytes(a)
        };
        let mut gid = [0u8; GID_LEN];
        gid.copy_from_slice(&b[17..]);
        Ok(Attachment {
            sequence_number: i64_at(0),
            source_timestamp_ns: i64_at(8),
            gid,
        })
    }
}

/// A publisher GID derived from its session and entity ids: unique per entity of a session
/// (rmw_zenoh draws them at random; any 16 bytes unique in the graph do). FNV-1a 128 over the
/// session id and the entity id — a fixed function, so the same bridge has the same GIDs.
pub fn gid(session_id: &str, entity_id: u32) -> [u8; GID_LEN] {
    const OFFSET: u128 = 0x6c62272e07bb014262b821756295c58d;
    const PRIME: u128 = 0x0000000001000000000000000000013B;
    let mut h = OFFSET;
    for b in session_id.bytes().chain(entity_id.to_le_bytes()) {
        h ^= b as u128;
        h = h.wrapping_mul(PRIME);
    }
    h.to_le_bytes()
}

/// The node a bridge appears as in the ROS graph.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Node {
    pub domain_id: u32,
    /// The Zenoh session id (the session's `zid`, as Zenoh prints it).
    pub session_id: String,
    /// The node's id within the session (rmw_zenoh counts from 0).
    pub node_id: u32,
    /// SROS enclave ("" when not set).
    pub enclave: String,
    /// "" or a namespace such as `/vehicle1`.
    pub namespace: String,
    pub name: String,
}

impl Node {
    /// Check the node's names (they become key chunks).
    pub fn validate(&self) -> Result<(), NameError> {
        let n = &self.name;
        let name_ok = token_ok(n) && n.len() <= 64 && !n.starts_with(|c: char| c.is_ascii_digit());
        if !name_ok {
            return Err(NameError::Node(n.clone()));
        }
        for v in [&self.namespace, &self.enclave] {
            if !(v.is_empty() || TopicName::new(v).is_ok()) {
                return Err(NameError::Namespace(v.clone()));
            }
        }
        Ok(())
    }

    /// `@ros2_lv/<domain>/<session>/<node_id>/<node_id>/NN/<enclave>/<namespace>/<name>`.
    pub fn token(&self) -> String {
        format!(
            "{}/NN/{}/{}/{}",
            self.prefix(self.node_id),
            mangle(&self.enclave),
            mangle(&self.namespace),
            self.name
        )
    }

    fn prefix(&self, entity_id: u32) -> String {
        format!(
            "@ros2_lv/{}/{}/{}/{entity_id}",
            self.domain_id, self.session_id, self.node_id
        )
    }

    /// The token of one of the node's publishers or subscriptions.
    pub fn entity_token(
        &self,
        entity_id: u32,
        kind: EntityKind,
        topic: &TopicName,
        ty: &MsgType,
        qos: &Qos,
    ) -> String {
        format!(
            "{}/{}/{}/{}/{}/{}/{}/{}/{}",
            self.prefix(entity_id),
            kind.code(),
            mangle(&self.enclave),
            mangle(&self.namespace),
            self.name,
            mangle(topic.as_str()),
            ty.dds_name,
            ty.hash,
            qos.keyexpr()
        )
    }
}

/// What kind of graph entity a token announces (the node itself: [`Node::token`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EntityKind {
    Publisher,
    Subscription,
}

impl EntityKind {
    pub fn code(self) -> &'static str {
        match self {
            EntityKind::Publisher => "MP",
            EntityKind::Subscription => "MS",
        }
    }
}

/// The QoS the bridge declares: reliable, volatile, keep-last `depth`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Qos {
    pub depth: u32,
}

impl Qos {
    /// rmw_zenoh's compact form (`qos_to_keyexpr`): `<reliability>:<durability>:<history>,
    /// <depth>:<deadline s>,<ns>:<lifespan s>,<ns>:<liveliness>,<lease s>,<ns>`, each field empty
    /// when it is rmw_zenoh's default (reliable, transient-local, keep-last 42, infinite
    /// durations, automatic liveliness). Volatile durability is `2` (`rmw_qos_durability_policy_e`).
    pub fn keyexpr(&self) -> String {
        let depth = if self.depth == 42 {
            String::new()
        } else {
            self.depth.to_string()
        };
        format!(":2:,{depth}:,:,:,,")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn topic(s: &str) -> TopicName {
        TopicName::new(s).unwrap()
    }

    #[test]
    fn keys_follow_the_design_document() {
        // design.md's example: `chatter` in domain 0 and under the /robot1 namespace
        let string = MsgType {
            ros_name: "std_msgs/msg/String",
            dds_name: "std_msgs::msg::dds_::String_",
            hash: "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18",
        };
        assert_eq!(
            topic_key(0, &topic("/robot1/chatter"), &string),
            "0/robot1/chatter/std_msgs::msg::dds_::String_/RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
        );
        assert_eq!(
            topic_key(0, &topic("/imu/data"), &IMU),
            format!("0/imu/data/sensor_msgs::msg::dds_::Imu_/{}", IMU.hash)
        );
        assert_eq!(topic_key_any_type(3, &topic("/scan")), "3/scan/*/*");
        for bad in ["scan", "/", "/a//b", "/a/", "/a b", "/a/*", "/~/x", "/a$b"] {
            assert!(TopicName::new(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn keys_are_matched_by_type_and_hash() {
        let t = topic("/scan");
        let k = topic_key(0, &t, &LASER_SCAN);
        assert_eq!(match_key(&k, 0, &t, &LASER_SCAN), KeyMatch::Exact);
        assert_eq!(
            match_key(&k, 0, &t, &IMU),
            KeyMatch::OtherType(LASER_SCAN.dds_name.into())
        );
        let humble = "0/scan/sensor_msgs::msg::dds_::LaserScan_/TypeHashNotSupported";
        assert_eq!(
            match_key(humble, 0, &t, &LASER_SCAN),
            KeyMatch::OtherHash("TypeHashNotSupported".into())
        );
        assert_eq!(match_key(&k, 1, &t, &LASER_SCAN), KeyMatch::NotThisTopic);
        assert_eq!(
            match_key(&k, 0, &topic("/scan/right"), &LASER_SCAN),
            KeyMatch::NotThisTopic
        );
    }

    #[test]
    fn tokens_follow_the_design_document() {
        // design.md's examples (`listener`, domain 2): the node and its subscription
        let node = Node {
            domain_id: 2,
            session_id: "aac3178e146ba6f1fc6e6a4085e77f21".into(),
            node_id: 0,
            enclave: String::new(),
            namespace: String::new(),
            name: "listener".into(),
        };
        node.validate().unwrap();
        assert_eq!(
            node.token(),
            "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener"
        );
        let tok = node.entity_token(
            10,
            EntityKind::Subscription,
            &topic("/chatter"),
            &IMU,
            &Qos { depth: 10 },
        );
        assert_eq!(
            tok,
            format!(
                "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/10/MS/%/%/listener/%chatter/sensor_msgs::msg::dds_::Imu_/{}/:2:,10:,:,:,,",
                IMU.hash
            )
        );
        assert_eq!(mangle("/robot1/scan"), "%robot1%scan");
        let bad = Node {
            name: "9lives".into(),
            ..node.clone()
        };
        assert!(bad.validate().is_err());
        let bad_ns = Node {
            namespace: "robot1".into(),
            ..node
        };
        assert!(bad_ns.validate().is_err());
    }

    #[test]
    fn attachments_round_trip_and_refuse_other_layouts() {
        let a = Attachment {
            sequence_number: 7,
            source_timestamp_ns: 1_700_000_000_123_456_789,
            gid: gid("abc", 3),
        };
        let b = a.encode();
        assert_eq!(&b[..8], &7i64.to_le_bytes());
        assert_eq!(b[16], 16);
        assert_eq!(Attachment::decode(Some(&b)), Ok(a));
        assert_eq!(Attachment::decode(None), Err(AttachmentError::Missing));
        assert_eq!(
            Attachment::decode(Some(&b[..32])),
            Err(AttachmentError::Length(32))
        );
        let mut c = b;
        c[16] = 24;
        assert_eq!(
            Attachment::decode(Some(&c)),
            Err(AttachmentError::GidLength(24))
        );
        assert_ne!(gid("abc", 3), gid("abc", 4));
        assert_ne!(gid("abc", 3), gid("abd", 3));
    }
}
