//! Arbitrary scans never panic and never give non-finite or non-SPD output.

use lidar_ins::lidar::{Extractor, ExtractorConfig, Scan};
use proptest::prelude::*;

fn range_value() -> impl Strategy<Value = f32> {
    prop_oneof![
        4 => 0.05f32..60.0,
        1 => Just(f32::NAN),
        1 => Just(f32::INFINITY),
        1 => Just(f32::NEG_INFINITY),
        1 => Just(0.0f32),
        1 => -100.0f32..0.0,
        1 => Just(f32::MAX),
        1 => 1e6f32..1e30,
        1 => Just(1e-30f32),
    ]
}

/// Mostly smooth ranges (walls) with arbitrary junk mixed in.
fn ranges() -> impl Strategy<Value = Vec<f32>> {
    (
        prop::collection::vec(range_value(), 0..1200),
        1.0f32..30.0,
        -0.02f32..0.02,
        any::<bool>(),
    )
        .prop_map(|(mut v, base, slope, smooth)| {
            if smooth {
                for (k, r) in v.iter_mut().enumerate() {
                    if k % 7 != 0 {
                        *r = base + slope * k as f32;
                    }
                }
            }
            v
        })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 300, ..ProptestConfig::default() })]
    #[test]
    fn arbitrary_scans_are_safe(r in ranges(), amin in -4.0f64..1.0, inc in prop_oneof![Just(0.0f64), 1e-4f64..0.05, Just(f64::NAN), Just(-0.01)], rmin in 0.0f64..1.0, rmax in prop_oneof![Just(f64::INFINITY), 5.0f64..100.0]) {
        let scan = Scan { t_ns: 1, sensor: "p".into(), angle_min: amin, angle_increment: inc, range_min: rmin, range_max: rmax, ranges: r, intensities: None, time_increment_ns: 0, scan_time_ns: 0 };
        let mut ex = Extractor::new(ExtractorConfig::default()).unwrap();
        let mut out = Vec::new();
        let oc = ex.extract(&scan, &mut out);
        prop_assert_eq!(oc.lines as usize, out.len());
        for l in &out {
            prop_assert!(l.phi.is_finite() && l.rho.is_finite() && l.rho > 0.0);
            prop_assert!(l.cov.iter().all(|v| v.is_finite()));
            prop_assert!((l.cov[(0, 1)] - l.cov[(1, 0)]).abs() <= 1e-12 * l.cov.amax());
            prop_assert!(l.cov[(0, 0)] > 0.0 && l.cov.determinant() > 0.0, "P_χ not SPD: {:?}", l.cov);
            prop_assert!(l.endpoints.iter().flatten().all(|v| v.is_finite()));
        }
        if scan.layout_error().is_none() {
            prop_assert_eq!((oc.valid + oc.invalid.total()) as usize, scan.ranges.len());
        }
    }
}

#[test]
fn invalid_returns_are_counted_by_reason() {
    let mut r = vec![5.0f32; 40];
    r[0] = f32::NAN;
    r[1] = f32::INFINITY;
    r[2] = 0.0;
    r[3] = -1.0;
    r[4] = 0.01;
    r[5] = 100.0;
    let scan = Scan {
        t_ns: 0,
        sensor: "s".into(),
        angle_min: -0.5,
        angle_increment: 0.01,
        range_min: 0.05,
        range_max: 30.0,
        ranges: r,
        intensities: None,
        time_increment_ns: 0,
        scan_time_ns: 0,
    };
    let mut ex = Extractor::new(ExtractorConfig::default()).unwrap();
    let mut out = Vec::new();
    let oc = ex.extract(&scan, &mut out);
    assert_eq!(
        (
            oc.invalid.nan,
            oc.invalid.infinite,
            oc.invalid.non_positive,
            oc.invalid.below_min,
            oc.invalid.beyond_max
        ),
        (1, 1, 2, 1, 1)
    );
    assert_eq!(oc.valid, 34);
    // an empty scan and a short one give no lines and a reason
    for n in [0usize, 3] {
        let s = Scan {
            ranges: vec![5.0; n],
            ..scan.clone()
        };
        let oc = ex.extract(&s, &mut out);
        assert!(out.is_empty());
        assert_eq!(
            oc.reason,
            Some(lidar_ins::lidar::extractor::NoLinesReason::TooFewValidReturns)
        );
    }
    let s = Scan {
        angle_increment: f64::NAN,
        ..scan
    };
    assert_eq!(
        ex.extract(&s, &mut out).reason,
        Some(lidar_ins::lidar::extractor::NoLinesReason::BadLayout)
    );
}
