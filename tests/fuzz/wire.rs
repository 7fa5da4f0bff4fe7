//! Every wire message (`msg::decode`) from arbitrary bytes, and validation of decoded messages.
//!
//! Input: a selector byte, then either raw bytes that every message type decodes (selector <
//! 128), or bytes from which `arbitrary` builds a message of type `selector % 16` that is encoded,
//! possibly cut, and decoded.

use super::engine::Target;
use super::gen::Gen;
use arbitrary::Unstructured;
use lidar_ins::msg::*;
use serde::{de::DeserializeOwned, Serialize};

/// The documented examples of `schemas/messages.md` (`` `Name` example: `hex` ``).
pub fn documented_examples() -> Vec<Vec<u8>> {
    let doc = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/schemas/messages.md"))
        .expect("schemas/messages.md");
    let hex = |h: &str| -> Vec<u8> {
        (0..h.len() / 2)
            .map(|i| u8::from_str_radix(&h[2 * i..2 * i + 2], 16).unwrap())
            .collect()
    };
    doc.lines()
        .filter_map(|l| l.split_once("` example: `"))
        .map(|(_, rest)| hex(rest.trim_end_matches('`')))
        .collect()
}

fn seeds() -> Vec<Vec<u8>> {
    let examples = documented_examples();
    assert!(
        examples.len() >= 15,
        "documented examples: {}",
        examples.len()
    );
    let mut seeds: Vec<Vec<u8>> = examples
        .into_iter()
        .map(|e| [vec![0u8], e].concat())
        .collect();
    for k in 0..15u8 {
        let bytes: Vec<u8> = (0..96u32).map(|i| (i * 37 + k as u32 * 11) as u8).collect();
        seeds.push([vec![128 + k], bytes].concat());
    }
    seeds
}

pub fn target() -> Target {
    Target {
        name: "wire",
        seeds: seeds(),
        max_len: 1 << 16,
        // postcard pre-allocates at most 1 MiB for a sequence whose length it has not read yet
        alloc_bound: |n| (2 << 20) + 64 * n,
    }
}

/// What a decoded message is used for downstream, run so that it is exercised too.
trait Use {
    fn use_it(&self) {}
}
impl Use for ImuMsg {
    fn use_it(&self) {
        let _ = lidar_ins::ins::ImuSample::from(self);
    }
}
impl Use for ScanMsg {
    fn use_it(&self) {
        let _ = self.to_scan().layout_error();
    }
}
impl Use for LinesMsg {
    fn use_it(&self) {
        for l in &self.lines {
            let line = l.to_line(self.t_ns);
            assert!(line.cov.determinant() > 0.0, "a valid line's P_χ is SPD");
        }
    }
}
impl Use for NavMsg {
    fn use_it(&self) {
        let _ = quat_from_wire(&self.q_g_i);
    }
}
impl Use for FusionStateMsg {
    fn use_it(&self) {
        let (x, p) = self.to_filter();
        assert!(x.q_g_i.norm().is_finite() && (x.q_g_i.norm() - 1.0).abs() < 1e-9);
        assert!(p.iter().all(|v| v.is_finite()) && p.diagonal().iter().all(|v| *v > 0.0));
    }
}
impl Use for ResumeMsg {
    fn use_it(&self) {
        self.state.use_it();
    }
}
impl Use for GnssMsg {
    fn use_it(&self) {
        let _ = lidar_ins::fusion::GnssFix::from(self);
        // fusion counts the fixes lost by `seq`: any number, after any other, must not panic
        let mut gaps = lidar_ins::service::gaps::StepGaps::of_step(1);
        let _ = gaps.observe_seq(self.seq.wrapping_sub(1)) + gaps.observe_seq(self.seq);
    }
}
impl Use for OdomMsg {
    fn use_it(&self) {
        let _ = lidar_ins::fusion::WheelSpeed::from(self);
    }
}
impl Use for LidarReportMsg {}
impl Use for MapQuery {}
impl Use for MapReply {}
impl Use for MapUpdate {}
impl Use for MapUpdateAck {}
impl Use for MapNotice {}
impl Use for ProgressMsg {}
impl Use for ControlMsg {}

/// A decoded message is valid, re-encodes to bytes that decode again, and re-encodes the same.
fn decodes<T: Serialize + DeserializeOwned + Validate + Use>(bytes: &[u8]) -> bool {
    let Ok(m) = decode::<T>(bytes) else {
        return false;
    };
    assert!(m.validate().is_ok(), "decode returned an invalid message");
    super::engine::reached();
    m.use_it();
    let again = encode(&m);
    let m2: T = decode(&again).expect("a decoded message re-encodes to a decodable payload");
    assert_eq!(encode(&m2), again, "re-encoding is stable");
    true
}

fn decode_all(bytes: &[u8]) {
    let ok = [
        decodes::<ImuMsg>(bytes),
        decodes::<ScanMsg>(bytes),
        decodes::<LinesMsg>(bytes),
        decodes::<LidarReportMsg>(bytes),
        decodes::<GnssMsg>(bytes),
        decodes::<OdomMsg>(bytes),
        decodes::<NavMsg>(bytes),
        decodes::<FusionStateMsg>(bytes),
        decodes::<ResumeMsg>(bytes),
        decodes::<MapQuery>(bytes),
        decodes::<MapReply>(bytes),
        decodes::<MapUpdate>(bytes),
        decodes::<MapUpdateAck>(bytes),
        decodes::<MapNotice>(bytes),
        decodes::<ProgressMsg>(bytes),
        decodes::<ControlMsg>(bytes),
    ];
    let _ = ok;
}

/// A built message crosses the wire exactly when it is valid, unchanged; any cut of its
/// encoding is refused with a typed error.
fn built<T: Gen + Serialize + DeserializeOwned + Validate + Use + PartialEq>(u: &mut Unstructured) {
    let Ok(m) = T::gen(u) else { return };
    let bytes = encode(&m);
    let back = decode::<T>(&bytes);
    match (m.validate(), &back) {
        (Ok(()), Ok(b)) => assert_eq!(encode(b), bytes, "a valid message crosses unchanged"),
        (Err(why), Err(DecodeError::Invalid(got))) => assert_eq!(why, *got),
        (v, b) => panic!("validate {v:?} but decode {:?}", b.as_ref().err()),
    }
    if let Ok(cut) = u.int_in_range(0..=bytes.len().saturating_sub(1)) {
        if cut < bytes.len() {
            assert!(decode::<T>(&bytes[..cut]).is_err(), "a cut payload decodes");
        }
    }
}

pub fn check(data: &[u8]) {
    let Some((&sel, rest)) = data.split_first() else {
        return decode_all(data);
    };
    if sel < 128 {
        return decode_all(rest);
    }
    let u = &mut Unstructured::new(rest);
    match sel % 16 {
        0 => built::<ImuMsg>(u),
        1 => built::<ScanMsg>(u),
        2 => built::<LinesMsg>(u),
        3 => built::<LidarReportMsg>(u),
        4 => built::<GnssMsg>(u),
        5 => built::<NavMsg>(u),
        6 => built::<FusionStateMsg>(u),
        7 => built::<ResumeMsg>(u),
        8 => built::<MapQuery>(u),
        9 => built::<MapReply>(u),
        10 => built::<MapUpdate>(u),
        11 => built::<MapUpdateAck>(u),
        12 => built::<MapNotice>(u),
        13 => built::<ProgressMsg>(u),
        14 => built::<OdomMsg>(u),
        _ => built::<ControlMsg>(u),
    }
}
