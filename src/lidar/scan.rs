//! The raw scan and its conversion to points in L (`^L p_i = R_i [cos θ_i, sin θ_i]ᵀ`, Sec. V-B).

use super::fit::BeamNoise;
use crate::conventions::TimeNs;
use serde::{Deserialize, Serialize};

/// `f32` arrays whose NaN is spelled `null` in human-readable formats (JSON); binary formats
/// (postcard) carry NaN as it is and read as plain `f32`.
mod nan_as_null {
    use serde::de::{Deserializer, SeqAccess, Visitor};
    use serde::Deserialize;

    struct Floats;

    impl<'de> Visitor<'de> for Floats {
        type Value = Vec<f32>;
        fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
            f.write_str("an array of numbers or null (no return)")
        }
        fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Vec<f32>, A::Error> {
            let mut v = Vec::with_capacity(seq.size_hint().unwrap_or(0).min(1 << 16));
            while let Some(r) = seq.next_element::<Option<f32>>()? {
                v.push(r.unwrap_or(f32::NAN));
            }
            Ok(v)
        }
    }

    pub fn ranges<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<f32>, D::Error> {
        if d.is_human_readable() {
            d.deserialize_seq(Floats)
        } else {
            Vec::deserialize(d)
        }
    }

    pub fn intensities<'de, D: Deserializer<'de>>(d: D) -> Result<Option<Vec<f32>>, D::Error> {
        if !d.is_human_readable() {
            return Option::deserialize(d);
        }
        struct Wrapped(Vec<f32>);
        impl<'de> Deserialize<'de> for Wrapped {
            fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
                d.deserialize_seq(Floats).map(Wrapped)
            }
        }
        Ok(Option::<Wrapped>::deserialize(d)?.map(|w| w.0))
    }
}

/// One 2D scan as a scanner driver delivers it. Beam `k` is at `angle_min + k·angle_increment`
/// (rad, from L's x axis towards y), measured at `t_ns + k·time_increment_ns` (a sweeping
/// scanner; 0: all beams at `t_ns`, the paper's instantaneous scan).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Scan {
    pub t_ns: TimeNs,
    pub sensor: String,
    pub angle_min: f64,
    pub angle_increment: f64,
    /// Returns at or beyond `range_max` are no-returns.
    pub range_min: f64,
    pub range_max: f64,
    /// Ranges (m); NaN, ±inf, ≤ 0 and out-of-limit values are invalid returns. JSON has no
    /// NaN: serde_json writes it `null`, and `null` reads back as NaN.
    #[serde(deserialize_with = "nan_as_null::ranges")]
    pub ranges: Vec<f32>,
    #[serde(default, deserialize_with = "nan_as_null::intensities")]
    pub intensities: Option<Vec<f32>>,
    /// Time between consecutive beams (ns; ROS `time_increment`); 0 (the default, and absent
    /// in logs written before it) is an instantaneous scan. Negative: beam 0 is measured last.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub time_increment_ns: TimeNs,
    /// Time between scans (ns; ROS `scan_time`); 0: not given. Informational only.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub scan_time_ns: TimeNs,
}

fn is_zero(t: &TimeNs) -> bool {
    *t == 0
}

/// A sweep longer than this (first to last beam) is not a 2D scanner's.
pub const MAX_SWEEP_NS: TimeNs = 1_000_000_000;

impl Scan {
    /// Beam angle of index `k`.
    pub fn angle(&self, k: usize) -> f64 {
        self.angle_min + k as f64 * self.angle_increment
    }

    /// Problems with the scan's layout (not its ranges), as a reason string.
    pub fn layout_error(&self) -> Option<&'static str> {
        if !(self.angle_min.is_finite() && self.angle_increment.is_finite()) {
            return Some("non-finite angle layout");
        }
        if self.angle_increment <= 0.0 || self.angle_increment > 0.2 {
            return Some("angle_increment must be in (0, 0.2] rad");
        }
        if !(self.range_min.is_finite()
            && self.range_max.is_finite()
            && self.range_min >= 0.0
            && self.range_max > self.range_min)
        {
            return Some("range limits must be finite with 0 <= range_min < range_max");
        }
        if (self.ranges.len() as f64 - 1.0) * self.angle_increment > std::f64::consts::TAU + 1e-6 {
            return Some("scan spans more than 360 degrees");
        }
        if let Some(i) = &self.intensities {
            if i.len() != self.ranges.len() {
                return Some("intensities and ranges differ in length");
            }
        }
        if self
            .sweep_ns()
            .is_none_or(|t| t.unsigned_abs() > MAX_SWEEP_NS as u64)
            || self.scan_time_ns < 0
        {
            return Some("beams span more than 1 s (time_increment_ns), or scan_time_ns < 0");
        }
        None
    }

    /// Time from the first beam to the last (ns; negative when beam 0 is measured last);
    /// `None` on overflow.
    pub fn sweep_ns(&self) -> Option<TimeNs> {
        (self.ranges.len().saturating_sub(1) as TimeNs).checked_mul(self.time_increment_ns)
    }
}

/// Why returns were dropped, counted per scan.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct InvalidCounts {
    pub nan: u32,
    pub infinite: u32,
    pub non_positive: u32,
    pub below_min: u32,
    /// At or beyond `range_max` (no-return).
    pub beyond_max: u32,
}

impl InvalidCounts {
    pub fn total(&self) -> u32 {
        self.nan + self.infinite + self.non_positive + self.below_min + self.beyond_max
    }

    pub fn add(&mut self, o: &InvalidCounts) {
        self.nan += o.nan;
        self.infinite += o.infinite;
        self.non_positive += o.non_positive;
        self.below_min += o.below_min;
        self.beyond_max += o.beyond_max;
    }

    /// Classify one range: `true` if valid, otherwise count its reason and return `false`.
    pub fn classify(&mut self, r: f32, range_min: f64, range_max: f64) -> bool {
        let counter = if r.is_nan() {
            &mut self.nan
        } else if r.is_infinite() {
            &mut self.infinite
        } else if r <= 0.0 {
            &mut self.non_positive
        } else if (r as f64) < range_min {
            &mut self.below_min
        } else if (r as f64) >= range_max {
            &mut self.beyond_max
        } else {
            return true;
        };
        *counter += 1;
        false
    }
}

/// Valid points of one scan, as parallel arrays (reused across scans: only the first
/// [`Points::len`] entries are this scan's).
#[derive(Debug, Default, Clone)]
pub struct Points {
    pub x: Vec<f64>,
    pub y: Vec<f64>,
    pub r: Vec<f64>,
    pub cos: Vec<f64>,
    pub sin: Vec<f64>,
    /// Beam index of each valid point in the scan.
    pub beam: Vec<u32>,
    /// σ_R² of the point's range octave (eqn 22), set by [`to_points`].
    pub var_range: Vec<f64>,
    /// σ_θ² R² (eqn 22), set by [`to_points`].
    pub var_bearing: Vec<f64>,
    /// σ_R of the point's range octave, set by [`to_points`].
    pub sigma_range: Vec<f64>,
    n: usize,
}

impl Points {
    pub fn len(&self) -> usize {
        self.n
    }

    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    pub fn clear(&mut self) {
        self.n = 0;
    }

    /// Points at ranges `r` on beams `k · step` (tests of the modules using points).
    #[cfg(test)]
    pub(crate) fn set_polar_for_test(&mut self, r: &[f64], step: f64, noise: &BeamNoise) {
        self.ensure(r.len());
        for (k, &rk) in r.iter().enumerate() {
            let (s, c) = (k as f64 * step).sin_cos();
            (self.x[k], self.y[k], self.r[k]) = (rk * c, rk * s, rk);
            (self.cos[k], self.sin[k], self.beam[k]) = (c, s, k as u32);
            self.set_terms(k, noise.point_terms().at(rk));
        }
        self.n = r.len();
    }

    #[cfg(test)]
    fn set_terms(&mut self, m: usize, t: super::fit::PointTerms) {
        self.var_range[m] = t.var_range;
        self.sigma_range[m] = t.sigma_range;
        self.var_bearing[m] = t.var_bearing;
    }

    /// Every point's noise terms of eqn 22 from `noise` again (its σ_R(r) was estimated from
    /// these points).
    pub fn assign_noise(&mut self, noise: &BeamNoise) {
        let n = self.n;
        noise.point_terms().fill(
            &self.r[..n],
            &mut self.var_range[..n],
            &mut self.sigma_range[..n],
            &mut self.var_bearing[..n],
        );
    }

    /// Store the valid returns `ranges` of beams `k..` as points `m..`, column by column (a
    /// run of consecutive valid beams: every column a plain loop without index checks).
    fn store_run(&mut self, m: usize, k: usize, ranges: &[f32], trig: &TrigTable) {
        let (e, len) = (m + ranges.len(), ranges.len());
        let (cos, sin) = (&trig.cos[k..k + len], &trig.sin[k..k + len]);
        for (r, &v) in self.r[m..e].iter_mut().zip(ranges) {
            *r = v as f64;
        }
        let r = &self.r[m..e];
        for ((x, &r), &c) in self.x[m..e].iter_mut().zip(r).zip(cos) {
            *x = r * c;
        }
        for ((y, &r), &s) in self.y[m..e].iter_mut().zip(r).zip(sin) {
            *y = r * s;
        }
        self.cos[m..e].copy_from_slice(cos);
        self.sin[m..e].copy_from_slice(sin);
        for (b, k) in self.beam[m..e].iter_mut().zip(k as u32..) {
            *b = k;
        }
    }

    /// Make room for `n` points (grows the arrays once; later scans reuse them).
    fn ensure(&mut self, n: usize) {
        if self.x.len() < n {
            for v in [
                &mut self.x,
                &mut self.y,
                &mut self.r,
                &mut self.cos,
                &mut self.sin,
                &mut self.var_range,
                &mut self.var_bearing,
                &mut self.sigma_range,
            ] {
                v.resize(n, 0.0);
            }
            self.beam.resize(n, 0);
        }
    }
}

/// Cos/sin of every beam angle, recomputed only when the scan layout changes.
#[derive(Debug, Default, Clone)]
pub struct TrigTable {
    key: (usize, u64, u64),
    cos: Vec<f64>,
    sin: Vec<f64>,
}

/// Beams between exact `sin_cos` evaluations of [`TrigTable`]; the rotation recurrence in
/// between drifts by about one rounding per step (≤ 1e-14 here).
const TRIG_RESYNC: usize = 32;

impl TrigTable {
    /// Build the table for `scan`'s layout, unless it already holds it. Cheap enough for a
    /// first scan: one `sin_cos` per [`TRIG_RESYNC`] beams, a rotation by the step in between.
    pub fn prepare(&mut self, scan: &Scan) {
        let key = (
            scan.ranges.len(),
            scan.angle_min.to_bits(),
            scan.angle_increment.to_bits(),
        );
        if key == self.key && self.cos.len() == scan.ranges.len() {
            return;
        }
        let n = scan.ranges.len();
        self.cos.resize(n, 0.0);
        self.sin.resize(n, 0.0);
        let (sd, cd) = scan.angle_increment.sin_cos();
        let (mut s, mut c) = (0.0, 1.0);
        for k in 0..n {
            if k % TRIG_RESYNC == 0 {
                (s, c) = scan.angle(k).sin_cos();
            } else {
                (s, c) = (s * cd + c * sd, c * cd - s * sd);
            }
            self.cos[k] = c;
            self.sin[k] = s;
        }
        self.key = key;
    }

    pub fn cos(&self) -> &[f64] {
        &self.cos
    }

    pub fn sin(&self) -> &[f64] {
        &self.sin
    }
}

/// Polar to Cartesian for the valid returns of `scan`, counting the invalid ones by reason, with
/// each point's noise terms of eqn 22 from `noise` ([`super::fit::NoiseTerms`]). The common case, a
/// return inside the limits, is one range test; valid returns are stored a run of consecutive
/// beams at a time, and only invalid ones go through [`InvalidCounts::classify`] for their reason.
pub fn to_points(
    scan: &Scan,
    trig: &mut TrigTable,
    noise: &BeamNoise,
    out: &mut Points,
) -> InvalidCounts {
    trig.prepare(scan);
    let n = scan.ranges.len();
    out.ensure(n);
    let (lo, hi) = (scan.range_min, scan.range_max);
    let mut bad = InvalidCounts::default();
    let (mut k, mut m) = (0, 0);
    while k < n {
        let run = &scan.ranges[k..];
        let len = valid_run(run, lo, hi);
        out.store_run(m, k, &run[..len], trig);
        (k, m) = (k + len, m + len);
        if k < n {
            bad.classify(scan.ranges[k], lo, hi);
            k += 1;
        }
    }
    out.n = m;
    out.assign_noise(noise);
    bad
}

/// Whether a return is inside the limits `[lo, hi)` and positive: NaN fails every comparison
/// and ±inf one of them (`hi` is finite), as in [`InvalidCounts::classify`].
#[inline(always)]
fn is_valid(r: f32, lo: f64, hi: f64) -> bool {
    let rf = r as f64;
    rf > 0.0 && rf >= lo && rf < hi
}

/// How many returns at the start of `ranges` are valid ([`is_valid`]), four at a time where the
/// CPU has AVX: the validity test was a third of [`to_points`], one return at a time.
fn valid_run(ranges: &[f32], lo: f64, hi: f64) -> usize {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx") {
        // SAFETY: the CPU has AVX, just detected
        return unsafe { valid_run_avx(ranges, lo, hi) };
    }
    valid_run_scalar(ranges, lo, hi)
}

/// [`valid_run`] one return at a time.
fn valid_run_scalar(ranges: &[f32], lo: f64, hi: f64) -> usize {
    let first_invalid = ranges.iter().position(|&r| !is_valid(r, lo, hi));
    first_invalid.unwrap_or(ranges.len())
}

/// [`valid_run`] four returns per AVX register: the same comparisons on the same `f64` values
/// (the widening is exact), the first invalid lane from the mask; the last few one at a time.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
fn valid_run_avx(ranges: &[f32], lo: f64, hi: f64) -> usize {
    use super::quad::F4;
    let (zero, lo4, hi4) = (F4::splat(0.0), F4::splat(lo), F4::splat(hi));
    let quads = ranges.as_chunks::<4>().0;
    for (q, v) in quads.iter().enumerate() {
        let r = F4::load_f32(v);
        let ok = zero.lt_mask(r) & lo4.le_mask(r) & r.lt_mask(hi4);
        if ok != 0b1111 {
            return 4 * q + (!ok).trailing_zeros() as usize;
        }
    }
    let done = 4 * quads.len();
    done + valid_run_scalar(&ranges[done..], lo, hi)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Readings that are not ranges (with `range_min` 0.1 m): NaN, ±inf, zero, negative, just
    /// short.
    const NOT_RANGES: [f32; 7] = [
        f32::NAN,
        f32::INFINITY,
        f32::NEG_INFINITY,
        0.0,
        -0.0,
        -1.0,
        0.0999,
    ];
    /// Around the edges of `[0.1, 40]` m and of f32.
    const EDGE_RANGES: [f32; 6] = [0.1, 39.999, 40.0, 41.0, f32::MIN_POSITIVE, f32::MAX];

    /// The four-lane run of valid returns ends where the one-by-one one does: every kind of
    /// invalid return, at every offset modulo the lanes, and runs to the end.
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn avx_valid_runs_are_the_scalar_ones() {
        use rand::Rng;
        let Some(mut rng) = crate::lidar::quad::rng_if_avx(13) else {
            return;
        };
        let (special, more) = (NOT_RANGES, EDGE_RANGES);
        let mut ends = [0usize; 2];
        for _ in 0..2000 {
            let ranges: Vec<f32> = (0..rng.random_range(0..40))
                .map(|_| match rng.random_range(0..20) {
                    0 => special[rng.random_range(0..special.len())],
                    1 => more[rng.random_range(0..more.len())],
                    _ => rng.random_range(0.1..40.0),
                })
                .collect();
            let want = valid_run_scalar(&ranges, 0.1, 40.0);
            // SAFETY: AVX detected above
            let got = unsafe { valid_run_avx(&ranges, 0.1, 40.0) };
            assert_eq!(got, want, "{ranges:?}");
            ends[(want == ranges.len()) as usize] += 1;
        }
        assert!(ends.iter().all(|&n| n > 100), "{ends:?}");
    }

    /// The one-test fast path of `to_points` keeps exactly the returns `classify` accepts and
    /// counts the others by the same reasons.
    #[test]
    fn to_points_agrees_with_classify() {
        let special: Vec<f32> = NOT_RANGES.iter().chain(&EDGE_RANGES).copied().collect();
        let ranges: Vec<f32> = (0..1081)
            .map(|k| special.get(k % 29).copied().unwrap_or(0.05 * k as f32))
            .collect();
        let scan = scan_270(ranges);
        let (mut trig, mut pts) = (TrigTable::default(), Points::default());
        let noise = BeamNoise::uniform(0.02, 2e-4);
        let bad = to_points(&scan, &mut trig, &noise, &mut pts);
        let mut want = InvalidCounts::default();
        let kept: Vec<u32> = (0..scan.ranges.len() as u32)
            .filter(|&k| want.classify(scan.ranges[k as usize], 0.1, 40.0))
            .collect();
        assert_eq!(bad, want);
        assert_eq!(&pts.beam[..pts.len()], &kept[..]);
        assert!(bad.nan > 0 && bad.infinite > 0 && bad.non_positive > 0);
        assert!(bad.below_min > 0 && bad.beyond_max > 0);
    }

    /// Points stored a run at a time carry the bits `NoiseTerms::at` gives point by point, for
    /// a constant σ_R (the filled fast path), one per octave and one linear in range.
    #[test]
    fn run_stored_points_match_point_by_point_terms() {
        use super::super::fit::RangeSigma;
        let ranges: Vec<f32> = (0..1081)
            .map(|k| {
                if k % 13 == 0 {
                    f32::NAN
                } else {
                    0.11 + 0.037 * k as f32
                }
            })
            .collect();
        let scan = scan_270(ranges);
        let steps = std::array::from_fn(|b| 0.01 * (1.0 + b as f64));
        for range in [
            RangeSigma::steps([0.02; super::super::noise::BINS]),
            RangeSigma::steps(steps),
            RangeSigma::linear(0.004, 0.0017),
        ] {
            let noise = BeamNoise {
                range,
                sigma_angle: 3e-4,
            };
            let (mut trig, mut pts) = (TrigTable::default(), Points::default());
            to_points(&scan, &mut trig, &noise, &mut pts);
            for i in 0..pts.len() {
                let k = pts.beam[i] as usize;
                let r = scan.ranges[k] as f64;
                let t = noise.point_terms().at(r);
                let want = [r, r * trig.cos()[k], r * trig.sin()[k], t.var_range];
                let got = [pts.r[i], pts.x[i], pts.y[i], pts.var_range[i]];
                assert_eq!(got.map(f64::to_bits), want.map(f64::to_bits), "point {i}");
                assert_eq!(pts.sigma_range[i].to_bits(), t.sigma_range.to_bits());
                assert_eq!(pts.var_bearing[i].to_bits(), t.var_bearing.to_bits());
            }
        }
    }

    /// A 270° scan of 1081 beams, 0.1–40 m.
    fn scan_270(ranges: Vec<f32>) -> Scan {
        Scan {
            t_ns: 0,
            sensor: "t".into(),
            angle_min: -2.356_194_490_192_345,
            angle_increment: 0.004_363_323_129_985_824,
            range_min: 0.1,
            range_max: 40.0,
            ranges,
            intensities: None,
            time_increment_ns: 0,
            scan_time_ns: 0,
        }
    }

    #[test]
    fn trig_table_matches_sin_cos() {
        let scan = scan_270(vec![1.0; 1081]);
        let mut t = TrigTable::default();
        t.prepare(&scan);
        for k in 0..1081 {
            let (s, c) = scan.angle(k).sin_cos();
            assert!(
                (t.cos()[k] - c).abs() < 1e-14 && (t.sin()[k] - s).abs() < 1e-14,
                "beam {k}"
            );
        }
    }
}
