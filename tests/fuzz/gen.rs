//! Structure-aware inputs: values built from fuzz bytes with `arbitrary::Unstructured`, biased
//! towards the values decoders get wrong (NaN, ±inf, −0, huge, tiny, subnormal, boundaries).

use arbitrary::{Result, Unstructured};
use lidar_ins::conventions::Vec3;
use lidar_ins::fusion::deskew::Sweep;
use lidar_ins::map::{Plane, Rect};
use lidar_ins::msg::*;

use super::engine::INTERESTING_F64 as SPECIAL;

/// A real number: a special value, a moderate one, or any bit pattern.
pub fn real(u: &mut Unstructured) -> Result<f64> {
    Ok(match u.int_in_range(0u8..=9)? {
        0..=2 => SPECIAL[u.int_in_range(0..=SPECIAL.len() - 1)?],
        3..=7 => u.arbitrary::<i32>()? as f64 / 1000.0,
        8 => u.arbitrary::<i16>()? as f64 * 1e-6,
        _ => f64::from_bits(u.arbitrary()?),
    })
}

/// A length: mostly small, sometimes large (up to `max`).
pub fn len(u: &mut Unstructured, max: usize) -> Result<usize> {
    Ok(match u.int_in_range(0u8..=15)? {
        0..=13 => u.int_in_range(0..=8.min(max))?,
        _ => u.int_in_range(0..=max)?,
    })
}

/// A value built from fuzz bytes.
pub trait Gen: Sized {
    fn gen(u: &mut Unstructured) -> Result<Self>;
}

impl Gen for f64 {
    fn gen(u: &mut Unstructured) -> Result<Self> {
        real(u)
    }
}
impl Gen for f32 {
    fn gen(u: &mut Unstructured) -> Result<Self> {
        Ok(real(u)? as f32)
    }
}
macro_rules! gen_arbitrary {
    ($($t:ty),*) => { $(impl Gen for $t {
        fn gen(u: &mut Unstructured) -> Result<Self> { u.arbitrary() }
    })* };
}
gen_arbitrary!(u8, u16, u32, u64, i32, i64, bool);

impl Gen for String {
    fn gen(u: &mut Unstructured) -> Result<Self> {
        const NAMES: [&str; 5] = ["front", "right", "", "a/b*", "ünï"];
        if u.ratio(1u8, 4)? {
            return u.arbitrary();
        }
        Ok(NAMES[u.int_in_range(0..=NAMES.len() - 1)?].into())
    }
}
impl<T: Gen> Gen for Vec<T> {
    fn gen(u: &mut Unstructured) -> Result<Self> {
        let n = len(u, 300)?;
        (0..n).map(|_| T::gen(u)).collect()
    }
}
impl<T: Gen> Gen for Option<T> {
    fn gen(u: &mut Unstructured) -> Result<Self> {
        Ok(if u.arbitrary()? {
            Some(T::gen(u)?)
        } else {
            None
        })
    }
}
impl<T: Gen + Copy + Default, const N: usize> Gen for [T; N] {
    fn gen(u: &mut Unstructured) -> Result<Self> {
        let mut a = [T::default(); N];
        for v in a.iter_mut() {
            *v = T::gen(u)?;
        }
        Ok(a)
    }
}
impl<A: Gen, B: Gen> Gen for (A, B) {
    fn gen(u: &mut Unstructured) -> Result<Self> {
        Ok((A::gen(u)?, B::gen(u)?))
    }
}
impl<A: Gen, B: Gen, C: Gen> Gen for (A, B, C) {
    fn gen(u: &mut Unstructured) -> Result<Self> {
        Ok((A::gen(u)?, B::gen(u)?, C::gen(u)?))
    }
}
impl Gen for Vec3 {
    fn gen(u: &mut Unstructured) -> Result<Self> {
        Ok(Vec3::from(<[f64; 3]>::gen(u)?))
    }
}

macro_rules! gen_struct {
    ($($t:ident { $($f:ident),* })*) => { $(impl Gen for $t {
        fn gen(u: &mut Unstructured) -> Result<Self> { Ok($t { $($f: Gen::gen(u)?),* }) }
    })* };
}
gen_struct! {
    ImuMsg { t_ns, gyro, accel }
    ScanMsg { t_ns, seq, sensor, angle_min, angle_increment, range_min, range_max, ranges, time_increment_ns, scan_time_ns }
    Sweep { angle_min, angle_increment, beams, time_increment_ns }
    LineMsg { phi, rho, cov, n_points, endpoints, rms_m }
    LinesMsg { t_ns, seq, sensor, lines, valid, invalid, sweep }
    LineUseMsg { plane_id, residual, s, nis }
    LidarReportMsg { t_ns, sensor, lines, uses, predictions }
    GnssMsg { t_ns, seq, p_g_ant, sigma_h, sigma_v }
    OdomMsg { t_ns, speed_mps }
    NavMsg { t_ns, p_g_i, v_g_i, q_g_i, sigma_p, sigma_v, sigma_att, base_t_ns, status, integrity }
    ResumeMsg { state, imu }
    MapQuery { center_ne_m, radius_m }
    MapReply { version, tiles, planes }
    MapUpdate { id, sender, comment, expected_tiles, ops }
    MapNotice { version, tiles }
    TileVersion { tile, version }
    ProgressMsg { gnss_t_ns, lines_seq, snapshots, done, odom_t_ns }
    Rect { origin, u, v }
    Plane { id, normal, d, extent, sigma_d, sigma_normal, vertical }
}

impl Gen for NavStatus {
    fn gen(u: &mut Unstructured) -> Result<Self> {
        Ok(if u.arbitrary()? {
            NavStatus::Fused
        } else {
            NavStatus::DeadReckoning
        })
    }
}

impl Gen for Integrity {
    fn gen(u: &mut Unstructured) -> Result<Self> {
        Ok(*u.choose(&Integrity::ALL)?)
    }
}

/// A fusion state near a valid one (unit quaternion, a positive diagonal covariance), with
/// fields then perturbed, so that validation is exercised past its first check.
impl Gen for FusionStateMsg {
    fn gen(u: &mut Unstructured) -> Result<Self> {
        let mut cov_upper = Vec::with_capacity(120);
        for i in 0..15 {
            for j in i..15 {
                cov_upper.push(if i == j { 0.25 } else { 0.0 });
            }
        }
        let mut m = FusionStateMsg {
            t_ns: u.arbitrary()?,
            p_g_i: Gen::gen(u)?,
            v_g_i: Gen::gen(u)?,
            q_g_i: [1.0, 0.0, 0.0, 0.0],
            b_a: [0.0; 3],
            b_g: [0.0; 3],
            cov_upper,
            integrity: Integrity::Fused,
        };
        for _ in 0..len(u, 4)? {
            match u.int_in_range(0u8..=4)? {
                0 => m.q_g_i = Gen::gen(u)?,
                1 => {
                    let k = u.int_in_range(0..=119)?;
                    let v = real(u)?;
                    if let Some(c) = m.cov_upper.get_mut(k) {
                        *c = v;
                    }
                }
                2 => m.cov_upper.truncate(len(u, 130)?),
                3 => m.integrity = Gen::gen(u)?,
                _ => m.b_g = Gen::gen(u)?,
            }
        }
        Ok(m)
    }
}

impl Gen for MapOp {
    fn gen(u: &mut Unstructured) -> Result<Self> {
        Ok(match u.int_in_range(0u8..=2)? {
            0 => MapOp::Add(Gen::gen(u)?),
            1 => MapOp::Change(Gen::gen(u)?),
            _ => MapOp::Retire(u.arbitrary()?),
        })
    }
}

impl Gen for MapUpdateAck {
    fn gen(u: &mut Unstructured) -> Result<Self> {
        Ok(match u.int_in_range(0u8..=2)? {
            0 => MapUpdateAck::Applied {
                version: u.arbitrary()?,
                tiles: Gen::gen(u)?,
            },
            1 => MapUpdateAck::Conflict {
                tiles: Gen::gen(u)?,
            },
            _ => MapUpdateAck::Rejected {
                reason: Gen::gen(u)?,
            },
        })
    }
}

impl Gen for ControlMsg {
    fn gen(_: &mut Unstructured) -> Result<Self> {
        Ok(ControlMsg::EndOfLog)
    }
}
