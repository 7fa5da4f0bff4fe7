//! Wire messages: round trips, malformed payloads, and the schema document kept in step.

mod common;

use lidar_ins::map::Plane;
use lidar_ins::msg::*;
use proptest::prelude::*;

fn plane() -> Plane {
    Plane {
        sigma_d: 0.03,
        sigma_normal: 0.0035,
        ..Plane::vertical_wall(7, [10.0, 0.0], [10.0, 20.0], -12.0, 1.0)
    }
}

/// The canonical example of every message, as documented in `schemas/messages.md`.
pub fn examples() -> Vec<(&'static str, Vec<u8>)> {
    vec![
        (
            "ImuMsg",
            encode(&ImuMsg {
                t_ns: 5_000_000,
                gyro: [0.01, -0.02, 0.5],
                accel: [0.1, 0.2, -9.8],
            }),
        ),
        (
            "ScanMsg",
            encode(&ScanMsg {
                t_ns: 50_000_000,
                seq: 1,
                sensor: "right".into(),
                angle_min: -1.5,
                angle_increment: 0.5,
                range_min: 0.3,
                range_max: 30.0,
                ranges: vec![4.0, f32::NAN, 30.0],
                time_increment_ns: 138_889,
                scan_time_ns: 50_000_000,
            }),
        ),
        (
            "LinesMsg",
            encode(&LinesMsg {
                t_ns: 50_000_000,
                seq: 1,
                sensor: "right".into(),
                lines: vec![LineMsg {
                    phi: 0.1,
                    rho: 8.5,
                    cov: [1e-6, 2e-7, 1e-4],
                    n_points: 120,
                    endpoints: [[8.0, -3.0], [8.2, 4.0]],
                    rms_m: 0.02,
                }],
                valid: 700,
                invalid: 21,
                sweep: lidar_ins::fusion::deskew::Sweep {
                    angle_min: -1.5,
                    angle_increment: 0.5,
                    beams: 3,
                    time_increment_ns: 138_889,
                },
            }),
        ),
        (
            "GnssMsg",
            encode(&GnssMsg {
                t_ns: 1_000_000_000,
                seq: 300,
                p_g_ant: [2700.0, -15.0, -0.3],
                sigma_h: 0.05,
                sigma_v: 0.1,
            }),
        ),
        (
            "OdomMsg",
            encode(&OdomMsg {
                t_ns: 1_020_000_000,
                speed_mps: 8.25,
            }),
        ),
        (
            "NavMsg",
            encode(&NavMsg {
                t_ns: 5_000_000,
                p_g_i: [1.0, 2.0, 3.0],
                v_g_i: [4.0, 0.0, 0.0],
                q_g_i: [1.0, 0.0, 0.0, 0.0],
                sigma_p: [0.1, 0.1, 0.2],
                sigma_v: [0.01, 0.01, 0.02],
                sigma_att: [0.001, 0.001, 0.002],
                base_t_ns: 0,
                status: lidar_ins::msg::NavStatus::Fused,
                integrity: lidar_ins::msg::Integrity::Degraded,
            }),
        ),
        (
            "FusionStateMsg",
            encode(&FusionStateMsg {
                t_ns: 1,
                p_g_i: [0.0; 3],
                v_g_i: [0.0; 3],
                q_g_i: [1.0, 0.0, 0.0, 0.0],
                b_a: [0.0; 3],
                b_g: [0.0; 3],
                cov_upper: diagonal_upper(0.5),
                integrity: lidar_ins::msg::Integrity::Fused,
            }),
        ),
        (
            "LidarReportMsg",
            encode(&LidarReportMsg {
                t_ns: 50_000_000,
                sensor: "right".into(),
                lines: vec![LineMsg {
                    phi: 0.1,
                    rho: 5.0,
                    cov: [1e-4, 0.0, 4e-4],
                    n_points: 40,
                    endpoints: [[5.0, -1.0], [4.9, 1.0]],
                    rms_m: 0.01,
                }],
                uses: vec![LineUseMsg {
                    plane_id: Some(7),
                    residual: Some([0.001, -0.02]),
                    s: Some([2e-4, 0.0, 8e-4]),
                    nis: Some(0.5),
                }],
                predictions: vec![(7, 0.099, 5.02)],
            }),
        ),
        (
            "ResumeMsg",
            encode(&ResumeMsg {
                state: FusionStateMsg {
                    t_ns: 5_000_000,
                    p_g_i: [1.0, 2.0, 3.0],
                    v_g_i: [0.0; 3],
                    q_g_i: [1.0, 0.0, 0.0, 0.0],
                    b_a: [0.0; 3],
                    b_g: [0.0; 3],
                    cov_upper: vec![0.25; 120],
                    integrity: lidar_ins::msg::Integrity::Lost,
                },
                imu: ImuMsg {
                    t_ns: 5_000_000,
                    gyro: [0.0; 3],
                    accel: [0.0, 0.0, -9.8],
                },
            }),
        ),
        (
            "MapQuery",
            encode(&MapQuery {
                center_ne_m: [100.0, 200.0],
                radius_m: 80.0,
            }),
        ),
        (
            "MapReply",
            encode(&MapReply {
                version: 3,
                tiles: vec![TileVersion {
                    tile: [0, -1],
                    version: 3,
                }],
                planes: vec![plane()],
            }),
        ),
        (
            "MapUpdate",
            encode(&MapUpdate {
                id: "u1".into(),
                sender: "v7".into(),
                comment: "".into(),
                expected_tiles: vec![TileVersion {
                    tile: [0, -1],
                    version: 3,
                }],
                ops: vec![MapOp::Add(plane()), MapOp::Retire(2)],
            }),
        ),
        (
            "MapUpdateAck",
            encode(&MapUpdateAck::Applied {
                version: 4,
                tiles: vec![TileVersion {
                    tile: [0, -1],
                    version: 4,
                }],
            }),
        ),
        (
            "MapNotice",
            encode(&MapNotice {
                version: 4,
                tiles: vec![TileVersion {
                    tile: [0, -1],
                    version: 4,
                }],
            }),
        ),
        (
            "ProgressMsg",
            encode(&ProgressMsg {
                gnss_t_ns: 1_000_000_000,
                lines_seq: vec![("right".into(), 20)],
                snapshots: 9,
                done: false,
                odom_t_ns: 1_020_000_000,
            }),
        ),
        ("ControlMsg", encode(&ControlMsg::EndOfLog)),
        (
            "MapEvidenceMsg",
            encode(&lidar_ins::msg::MapEvidenceMsg {
                vehicle: "v7".into(),
                pass: 2,
                map_version: 4,
                evidence: lidar_ins::map::change::PassEvidence {
                    planes: vec![lidar_ins::map::change::PlaneEvidence {
                        plane_id: 1,
                        in_view: 20,
                        seen: 0,
                        offset: Some(lidar_ins::map::change::Offset {
                            m: 0.5,
                            sigma_m: 0.03,
                            scans: 12,
                        }),
                    }],
                    new_walls: vec![lidar_ins::map::change::NewWall {
                        a_ne: [10.0, 5.0],
                        b_ne: [30.0, 5.0],
                        down_top: -4.0,
                        down_bottom: 1.5,
                        sigma_d_m: 0.03,
                        sigma_azimuth_rad: 0.005,
                        scans: 30,
                    }],
                },
            }),
        ),
    ]
}

/// The upper triangle (120 values) of `v` times the 15×15 identity.
fn diagonal_upper(v: f64) -> Vec<f64> {
    (0..15)
        .flat_map(|i| (i..15).map(move |j| if i == j { v } else { 0.0 }))
        .collect()
}

/// Snapshots a stranger could publish to steer the propagator (issue 15's attacks): each is
/// refused by validation, with its reason.
#[test]
fn implausible_fusion_states_are_refused() {
    let good = FusionStateMsg {
        t_ns: 1_000_000_000,
        p_g_i: [1.0, 2.0, 3.0],
        v_g_i: [0.0; 3],
        q_g_i: [1.0, 0.0, 0.0, 0.0],
        b_a: [0.0; 3],
        b_g: [0.0; 3],
        cov_upper: diagonal_upper(0.01),
        integrity: lidar_ins::msg::Integrity::Fused,
    };
    assert!(decode::<FusionStateMsg>(&encode(&good)).is_ok());
    let singular = FusionStateMsg {
        cov_upper: vec![0.5; 120],
        ..good.clone()
    };
    let mut negative = diagonal_upper(0.01);
    negative[0] = -1.0;
    let mut nan = good.clone();
    nan.cov_upper[5] = f64::NAN;
    for (what, m) in [
        (
            "zero quaternion",
            FusionStateMsg {
                q_g_i: [0.0; 4],
                ..good.clone()
            },
        ),
        (
            "negative variance",
            FusionStateMsg {
                cov_upper: negative,
                ..good.clone()
            },
        ),
        ("singular covariance", singular),
        ("NaN in the covariance", nan),
        (
            "negative time",
            FusionStateMsg {
                t_ns: -5,
                ..good.clone()
            },
        ),
        (
            "short covariance",
            FusionStateMsg {
                cov_upper: vec![0.01; 10],
                ..good.clone()
            },
        ),
        (
            "a state that says it is initializing",
            FusionStateMsg {
                integrity: lidar_ins::msg::Integrity::Initializing,
                ..good.clone()
            },
        ),
    ] {
        let e = decode::<FusionStateMsg>(&encode(&m)).unwrap_err();
        assert_eq!(e.reason(), "invalid", "{what}: {e}");
    }
    // the integrity is the last byte: an index past `lost` does not decode
    let mut bytes = encode(&good);
    *bytes.last_mut().unwrap() = 4;
    let e = decode::<FusionStateMsg>(&bytes).unwrap_err();
    assert_eq!(e.reason(), "malformed", "integrity 4: {e}");
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

/// A type that changes without its document (and version) fails here: the document lists the
/// exact bytes of every canonical example under the current schema version.
#[test]
fn schema_document_matches_the_wire() {
    let doc = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/schemas/messages.md"))
        .unwrap();
    assert!(
        doc.contains(&format!("Schema version: **{SCHEMA_VERSION}**")),
        "document the schema version"
    );
    let mut missing = Vec::new();
    for (name, bytes) in examples() {
        let line = format!("`{name}` example: `{}`", hex(&bytes));
        if !doc.contains(&line) {
            missing.push(line);
        }
    }
    assert!(
        missing.is_empty(),
        "schemas/messages.md is out of date (bump SCHEMA_VERSION when a type changes):\n{}",
        missing.join("\n")
    );
}

/// The flat messages' documented examples, decoded by an independent decoder written from
/// `schemas/messages.md` alone (`tests/python/decode_messages.py`: its layout rules, field
/// tables and examples), give every field the Rust decoder gives: a field missing from a
/// table, or out of place, shows here (the byte test above only sees the example's bytes).
#[test]
fn an_independent_decoder_reads_the_documented_examples() {
    fn ours<T: serde::de::DeserializeOwned + Validate + serde::Serialize>(
        b: &[u8],
    ) -> serde_json::Value {
        serde_json::to_value(decode::<T>(b).unwrap()).unwrap()
    }
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let names = ["ImuMsg", "ScanMsg", "GnssMsg", "OdomMsg"];
    let out = std::process::Command::new(common::python())
        .arg(root.join("tests/python/decode_messages.py"))
        .arg(root.join("schemas/messages.md"))
        .args(names)
        .output()
        .expect("run the Python decoder");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "decode_messages.py: {stderr}");
    let theirs: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(theirs["schema"], SCHEMA_VERSION);
    for (name, bytes) in examples().iter().filter(|(n, _)| names.contains(n)) {
        let want = match *name {
            "ImuMsg" => ours::<ImuMsg>(bytes),
            "ScanMsg" => ours::<ScanMsg>(bytes),
            "GnssMsg" => ours::<GnssMsg>(bytes),
            _ => ours::<OdomMsg>(bytes),
        };
        assert_eq!(theirs[name], want, "{name}");
    }
    assert_eq!(theirs["GnssMsg"]["seq"], 300, "the fix number");
}

#[test]
fn messages_round_trip() {
    let m = ImuMsg {
        t_ns: 7,
        gyro: [0.1, 0.2, 0.3],
        accel: [1.0, 2.0, 3.0],
    };
    assert_eq!(decode::<ImuMsg>(&encode(&m)).unwrap(), m);
    let u = MapUpdate {
        id: "x".into(),
        sender: String::new(),
        comment: "why".into(),
        expected_tiles: vec![],
        ops: vec![MapOp::Change(plane()), MapOp::Retire(1)],
    };
    assert_eq!(decode::<MapUpdate>(&encode(&u)).unwrap(), u);
    let r = MapReply {
        version: 2,
        tiles: vec![],
        planes: vec![plane(), plane()],
    };
    assert_eq!(decode::<MapReply>(&encode(&r)).unwrap(), r);
}

#[test]
fn bad_payloads_are_typed_errors() {
    let good = encode(&GnssMsg {
        t_ns: 1,
        seq: 1,
        p_g_ant: [1.0, 2.0, 3.0],
        sigma_h: 1.0,
        sigma_v: 1.0,
    });
    assert!(matches!(
        decode::<GnssMsg>(&good[..good.len() - 1]),
        Err(DecodeError::Malformed(_))
    ));
    let mut extra = good.clone();
    extra.push(0);
    assert!(matches!(
        decode::<GnssMsg>(&extra),
        Err(DecodeError::Malformed(_))
    ));
    let mut wrong_version = good.clone();
    wrong_version[0] = 9;
    assert!(matches!(
        decode::<GnssMsg>(&wrong_version),
        Err(DecodeError::Version { got: 9, .. })
    ));
    let nan = encode(&GnssMsg {
        t_ns: 1,
        seq: 2,
        p_g_ant: [f64::NAN, 2.0, 3.0],
        sigma_h: 1.0,
        sigma_v: 1.0,
    });
    assert_eq!(decode::<GnssMsg>(&nan).unwrap_err().reason(), "invalid");
    // the wire checks its bounds; a plane's rules are the store's (its reason names the plane)
    let no_ops = MapUpdate {
        id: "e".into(),
        sender: String::new(),
        comment: String::new(),
        expected_tiles: vec![],
        ops: vec![],
    };
    assert!(matches!(
        decode::<MapUpdate>(&encode(&no_ops)),
        Err(DecodeError::Invalid(_))
    ));
    let bad_line = LinesMsg {
        t_ns: 1,
        seq: 0,
        sensor: "s".into(),
        lines: vec![LineMsg {
            phi: 0.0,
            rho: 1.0,
            cov: [-1.0, 0.0, 1.0],
            n_points: 3,
            endpoints: [[0.0; 2]; 2],
            rms_m: 0.0,
        }],
        valid: 3,
        invalid: 0,
        sweep: Default::default(),
    };
    assert!(matches!(
        decode::<LinesMsg>(&encode(&bad_line)),
        Err(DecodeError::Invalid(_))
    ));
}

proptest! {
    #[test]
    fn arbitrary_bytes_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..512)) {
        let _ = decode::<ImuMsg>(&bytes);
        let _ = decode::<ScanMsg>(&bytes);
        let _ = decode::<LinesMsg>(&bytes);
        let _ = decode::<GnssMsg>(&bytes);
        let _ = decode::<OdomMsg>(&bytes);
        let _ = decode::<NavMsg>(&bytes);
        let _ = decode::<FusionStateMsg>(&bytes);
        let _ = decode::<MapQuery>(&bytes);
        let _ = decode::<MapReply>(&bytes);
        let _ = decode::<MapUpdate>(&bytes);
        let _ = decode::<MapUpdateAck>(&bytes);
        let _ = decode::<MapNotice>(&bytes);
        let _ = decode::<ProgressMsg>(&bytes);
        let _ = decode::<ControlMsg>(&bytes);
    }
}

#[test]
#[ignore = "prints the canonical examples for schemas/messages.md"]
fn print_examples() {
    for (name, bytes) in examples() {
        println!("`{name}` example: `{}`", hex(&bytes));
    }
}

/// The snapshot check's Cholesky test of `corr − 1e-9·I` agrees with the smallest eigenvalue
/// (what it replaced) on correlation-like matrices whose smallest eigenvalue lies on either
/// side of the floor, from 1e-12 to 1e-3 (cases within 1e-3 of the floor, relative, skipped).
#[test]
fn the_positive_definite_check_agrees_with_the_eigenvalues() {
    use lidar_ins::ins::error_model::Mat15;
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    let floor = MIN_CORRELATION_EIGENVALUE;
    let (mut above, mut below) = (0, 0);
    for _ in 0..2000 {
        let a = Mat15::from_fn(|_, _| rng.random_range(-1.0..1.0));
        let q = a.qr().q();
        let lambda_min = 10f64.powf(rng.random_range(-12.0..-3.0));
        let mut d = nalgebra::SVector::<f64, 15>::from_fn(|_, _| rng.random_range(0.1..3.0));
        d[rng.random_range(0..15)] = lambda_min;
        let m = q * Mat15::from_diagonal(&d) * q.transpose();
        let m = (m + m.transpose()) * 0.5;
        let eig = m.symmetric_eigenvalues().min();
        if (eig / floor - 1.0).abs() < 1e-3 {
            continue;
        }
        let expected = eig > floor;
        assert_eq!(
            smallest_eigenvalue_above(m, floor),
            expected,
            "λ_min {eig:e}"
        );
        if expected {
            above += 1;
        } else {
            below += 1;
        }
    }
    assert!(above > 300 && below > 300, "{above} above, {below} below");
    // and not positive-definite at all
    let mut m = Mat15::identity();
    m[(0, 1)] = 1.5;
    m[(1, 0)] = 1.5;
    assert!(!smallest_eigenvalue_above(m, floor));
}
