//! The wire: every message of the service as a serde type, encoded with postcard, its schema
//! version, and the key expressions it travels on ([`keys`]). Knows nothing of Zenoh or tokio.
//! `schemas/messages.md` documents each message's fields, units, frames, key, rate and exact
//! postcard layout; a test fails when a type changes without that document and the version.

pub mod keys;
pub mod types;

pub use types::*;

/// Schema version of every message; bumped whenever any wire type changes.
pub const SCHEMA_VERSION: u16 = 7;

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DecodeError {
    #[error("payload does not decode: {0}")]
    Malformed(String),
    #[error("schema version {got}, expected {expected}")]
    Version { got: u16, expected: u16 },
    #[error("invalid value: {0}")]
    Invalid(&'static str),
}

impl DecodeError {
    /// A short label for metrics (`reason` label of the failure counters).
    pub fn reason(&self) -> &'static str {
        match self {
            DecodeError::Malformed(_) => "malformed",
            DecodeError::Version { .. } => "version",
            DecodeError::Invalid(_) => "invalid",
        }
    }
}

/// A message that can be checked after decoding.
pub trait Validate {
    fn validate(&self) -> Result<(), &'static str>;
}

/// Encode `msg` behind the schema version (a postcard `u16` varint).
pub fn encode<T: serde::Serialize>(msg: &T) -> Vec<u8> {
    postcard::to_stdvec(&(SCHEMA_VERSION, msg))
        .expect("in-memory serialization of plain data does not fail")
}

/// Decode and validate; never panics on arbitrary bytes.
pub fn decode<T: serde::de::DeserializeOwned + Validate>(bytes: &[u8]) -> Result<T, DecodeError> {
    let (version, rest): (u16, &[u8]) =
        postcard::take_from_bytes(bytes).map_err(|e| DecodeError::Malformed(e.to_string()))?;
    if version != SCHEMA_VERSION {
        return Err(DecodeError::Version {
            got: version,
            expected: SCHEMA_VERSION,
        });
    }
    let (msg, tail): (T, &[u8]) =
        postcard::take_from_bytes(rest).map_err(|e| DecodeError::Malformed(e.to_string()))?;
    if !tail.is_empty() {
        return Err(DecodeError::Malformed(format!(
            "{} trailing bytes",
            tail.len()
        )));
    }
    msg.validate().map_err(DecodeError::Invalid)?;
    Ok(msg)
}
