//! The extractor (`lidar::Extractor`) on arbitrary scans: ranges mixing walls with junk (NaN,
//! ±inf, negative, zero, huge, tiny), arbitrary angles and limits, tiny to large beam counts,
//! and configurations at and beyond their bounds. Two scans per input, so a learned noise model
//! carries from one to the next.

use super::engine::Target;
use super::gen::{len, real};
use super::seeds;
use arbitrary::{Result, Unstructured};
use lidar_ins::lidar::{ExtractedLine, Extractor, ExtractorConfig, NoiseMode, Scan};
use lidar_ins::log::Record;

pub fn target() -> Target {
    let mut seeds: Vec<Vec<u8>> = (0..8u8)
        .map(|k| {
            (0..512u32)
                .map(|i| (i * 131 + k as u32 * 17) as u8)
                .collect()
        })
        .collect();
    // the simulator's scans, as `f32` ranges after a selector byte (mode 0: mutate a real scan)
    for r in &seeds::small_drive().1 {
        if let Record::Scan { scan, .. } = r {
            let mut s = vec![0u8];
            s.extend(scan.ranges.iter().flat_map(|v| v.to_le_bytes()));
            seeds.push(s);
        }
    }
    Target {
        name: "extractor",
        seeds,
        max_len: 1 << 16,
        alloc_bound: |_| 16 << 20,
    }
}

const JUNK: [f32; 12] = [
    f32::NAN,
    f32::INFINITY,
    f32::NEG_INFINITY,
    -1.0,
    0.0,
    -0.0,
    1e30,
    1e-30,
    f32::MAX,
    f32::MIN_POSITIVE,
    1e-45,
    81.83,
];

/// Ranges of walls seen from the origin (`ρ / cos(θ − φ)`), noise and junk. When the input's
/// bytes run out, `arbitrary` yields the low end of each range: walls, not junk.
fn ranges(u: &mut Unstructured, n: usize, angle: impl Fn(usize) -> f64) -> Result<Vec<f32>> {
    let mut out = Vec::with_capacity(n);
    let (mut phi, mut rho, mut left) = (0.0f64, 5.0f64, 0usize);
    while out.len() < n {
        if left == 0 {
            phi = angle(out.len()) + u.int_in_range(0u32..=300)? as f64 / 100.0 - 1.5;
            rho = 1.0 + u.int_in_range(0u32..=5900)? as f64 / 100.0;
            left = 12 + u.int_in_range(0usize..=200)?;
        }
        left -= 1;
        let k = out.len();
        let r = match u.int_in_range(0u8..=15)? {
            15 => JUNK[u.int_in_range(0..=JUNK.len() - 1)?],
            14 => real(u)? as f32,
            _ => {
                let c = (angle(k) - phi).cos();
                let noise = u.int_in_range(0i32..=200)? as f64 * 2e-4 - 0.02;
                (rho / c + noise) as f32
            }
        };
        out.push(r);
    }
    Ok(out)
}

const INCREMENTS: [f64; 10] = [
    0.0,
    1e-9,
    1e-4,
    0.004363,
    0.017453,
    0.2,
    0.2000001,
    -0.01,
    f64::NAN,
    f64::INFINITY,
];

fn beams(u: &mut Unstructured) -> Result<usize> {
    // mostly small scans (the per-input cost), now and then a full or a huge one
    Ok(match u.int_in_range(0u16..=511)? {
        0..=63 => u.int_in_range(0..=5)?,
        64..=479 => u.int_in_range(6..=300)?,
        480..=509 => u.int_in_range(301..=1200)?,
        510 => u.int_in_range(1201..=20_000)?,
        _ => 100_001,
    })
}

fn scan(u: &mut Unstructured) -> Result<Scan> {
    let n = beams(u)?;
    let angle_increment = if u.ratio(1u8, 2)? {
        INCREMENTS[u.int_in_range(0..=INCREMENTS.len() - 1)?]
    } else {
        real(u)?
    };
    let angle_min = if u.ratio(1u8, 2)? { -2.35 } else { real(u)? };
    let (range_min, range_max) = match u.int_in_range(0u8..=3)? {
        0 => (0.05, 30.0),
        1 => (0.0, f64::INFINITY),
        _ => (real(u)?, real(u)?),
    };
    let inc = if angle_increment.is_finite() {
        angle_increment
    } else {
        0.01
    };
    let ranges = ranges(u, n, |k| angle_min + k as f64 * inc)?;
    let intensities = match u.int_in_range(0u8..=7)? {
        0 => Some(vec![1.0; len(u, n + 1)?]),
        1 => Some(vec![100.0; n]),
        _ => None,
    };
    Ok(Scan {
        t_ns: u.arbitrary()?,
        sensor: "fuzz".into(),
        angle_min,
        angle_increment,
        range_min,
        range_max,
        ranges,
        intensities,
        time_increment_ns: 0,
        scan_time_ns: 0,
    })
}

/// A simulator scan whose ranges are the input's `f32`s (mode 0: seeds are real scans).
fn real_scan_with(ranges: &[u8]) -> Scan {
    let mut s = seeds::small_drive()
        .1
        .iter()
        .find_map(|r| match r {
            Record::Scan { scan, .. } => Some(scan.clone()),
            _ => None,
        })
        .expect("the seed drive has a scan");
    s.ranges = ranges
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    s
}

/// The default configuration or the CARMEN one, now and then learning its noise (a fresh
/// extractor per input, so that inputs stay independent) or estimating it per scan, or with a
/// field at or past its bound.
fn config(u: &mut Unstructured) -> Result<ExtractorConfig> {
    let mut c = if u.arbitrary()? {
        ExtractorConfig::default()
    } else {
        lidar_ins::lidar::carmen::default_config()
    };
    c.noise = match u.int_in_range(0u8..=15)? {
        0 => NoiseMode::Learned,
        1 | 2 => NoiseMode::PerScan,
        _ => NoiseMode::Configured,
    };
    if u.ratio(1u8, 32)? {
        match u.int_in_range(0u8..=7)? {
            0 => c.sigma_range_m = real(u)?,
            1 => c.min_points = u.int_in_range(0..=40)?,
            2 => c.min_piece_points = u.int_in_range(0..=40)?,
            3 => c.breakpoint_sigma = real(u)?,
            4 => c.fit_tolerance = real(u)?,
            5 => c.max_iterations = u.int_in_range(0..=200)?,
            6 => c.merge_max_gap_m = real(u)?,
            _ => c.min_length_m = real(u)?,
        }
    }
    Ok(c)
}

fn check_lines(scan: &Scan, oc: &lidar_ins::lidar::ScanOutcome, out: &[ExtractedLine]) {
    assert_eq!(oc.lines as usize, out.len());
    for l in out {
        assert!(
            l.phi.is_finite() && l.rho.is_finite() && l.rho > 0.0,
            "{l:?}"
        );
        assert!(l.cov.iter().all(|v| v.is_finite()), "{l:?}");
        assert!(
            l.cov[(0, 0)] > 0.0 && l.cov.determinant() > 0.0,
            "P_χ not SPD: {l:?}"
        );
        assert!(l.endpoints.iter().flatten().all(|v| v.is_finite()), "{l:?}");
    }
    if scan.layout_error().is_none() {
        assert_eq!((oc.valid + oc.invalid.total()) as usize, scan.ranges.len());
        assert!(oc.assigned_points <= oc.valid);
    } else {
        assert!(out.is_empty());
    }
}

/// Extractors of the configurations that learn nothing, kept between inputs: building one
/// tabulates χ² quantiles, the bulk of an input's cost otherwise.
#[derive(Default)]
pub struct Extractors {
    kept: Vec<(ExtractorConfig, Extractor)>,
}

impl Extractors {
    fn extract_twice(&mut self, cfg: ExtractorConfig, scans: &[Scan]) {
        let mut fresh;
        let ex = if cfg.noise == NoiseMode::Learned {
            let Ok(e) = Extractor::new(cfg) else { return };
            fresh = e;
            &mut fresh
        } else if let Some(k) = self.kept.iter().position(|(c, _)| *c == cfg) {
            &mut self.kept[k].1
        } else {
            let Ok(e) = Extractor::new(cfg.clone()) else {
                return;
            };
            self.kept.truncate(8);
            self.kept.push((cfg, e));
            &mut self.kept.last_mut().expect("just pushed").1
        };
        let mut out = Vec::new();
        for s in scans {
            let oc = ex.extract(s, &mut out);
            check_lines(s, &oc, &out);
            if oc.lines > 0 {
                super::engine::reached();
            }
        }
    }

    pub fn check(&mut self, data: &[u8]) {
        if let Some((0, rest)) = data.split_first() {
            let s = real_scan_with(rest);
            return self.extract_twice(ExtractorConfig::default(), &[s.clone(), s]);
        }
        let u = &mut Unstructured::new(data);
        let Ok(cfg) = config(u) else { return };
        let (Ok(a), Ok(b)) = (scan(u), scan(u)) else {
            return;
        };
        self.extract_twice(cfg, &[a, b]);
    }
}
