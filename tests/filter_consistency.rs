//! The filter's covariance claims, checked by Monte Carlo against χ² bands, and its invariants.

use lidar_ins::conventions::{correct_attitude, from_yaw_pitch_roll, idx, skew, Vec3};
use lidar_ins::eval::{score, summarize, EPOCH_NS};
use lidar_ins::fusion::{Filter, FilterConfig, GnssFix};
use lidar_ins::ins::error_model::Mat15;
use lidar_ins::ins::NavState;
use lidar_ins::replay::{run, Aiding};
use lidar_ins::sim::scenario::Scenario;
use lidar_ins::sim::sensors::{simulate, ScanPolicy};
use lidar_ins::stats::chi2_mean_band;

mod common;

fn short(name: &str, seconds: f64) -> Scenario {
    common::scenario(name, Some(seconds))
}

/// Monte Carlo NEES of position and attitude over K runs lies in the 95% band of χ²(3K)/K
/// (averaged over the epochs), for GNSS-only and for GNSS + LIDAR aiding through the extractor.
#[test]
fn nees_is_consistent_on_the_paper_experiment() {
    let sc = short("paper-parking-lot", 100.0);
    for aiding in [Aiding::Gnss, Aiding::GnssLidar] {
        let k = 6;
        let mut runs = Vec::new();
        let mut header = None;
        for seed in 0..k {
            let (h, recs) = simulate(&sc, 100 + seed, ScanPolicy::AidingOnly, 10.0).unwrap();
            let out = run(&h, &recs, aiding, EPOCH_NS).unwrap();
            runs.push((score(&h, &recs, &out), out));
            header = Some(h);
        }
        let rep = summarize(&header.unwrap(), &runs, aiding, 0.0);
        // the mean over all epochs and runs of a χ²(3) variable: band of χ²(3·N)/N with N the number
        // of (nearly independent) runs — epochs within a run are correlated, so use K, not K·epochs
        let (lo, hi) = chi2_mean_band(3.0, k as usize, 0.99);
        assert!(
            rep.nees_pos_mean > lo && rep.nees_pos_mean < hi,
            "{aiding:?}: position NEES {} outside [{lo:.2}, {hi:.2}]",
            rep.nees_pos_mean
        );
        assert!(
            rep.nees_att_mean > lo && rep.nees_att_mean < hi,
            "{aiding:?}: attitude NEES {} outside [{lo:.2}, {hi:.2}]",
            rep.nees_att_mean
        );
        if aiding == Aiding::GnssLidar {
            assert!(rep.lidar.lines_associated > 0);
            assert!(
                rep.lidar.residuals_within_3sigma > 0.97,
                "{}",
                rep.lidar.residuals_within_3sigma
            );
            // Fig. 5: after GNSS is lost the wall holds north, east and down grow
            let (a, b) = (
                rep.sigma.at_gnss_off.unwrap(),
                rep.sigma.at_outage_end.unwrap(),
            );
            assert!(b.n_m <= 2.0 * a.n_m, "north σ {} -> {}", a.n_m, b.n_m);
            assert!(
                b.e_m >= 5.0 * a.e_m && b.d_m >= 5.0 * a.d_m,
                "east {} -> {}, down {} -> {}",
                a.e_m,
                b.e_m,
                a.d_m,
                b.d_m
            );
        }
    }
}

/// Map error is accounted for: on a city drive with 3 cm / 0.2° map error, the filter that
/// estimates the map error stays consistent, and one that takes the map as exact does not.
#[test]
fn map_error_states_keep_the_city_drive_honest() {
    let mut sc = short("urban-canyon", 260.0);
    sc.gnss.outages_s = vec![[120.0, 260.0]];
    let (h, recs) = simulate(&sc, 3, ScanPolicy::AidingOnly, 10.0).unwrap();
    let with = run(&h, &recs, Aiding::GnssLidar, EPOCH_NS).unwrap();
    let rep_with = summarize(
        &h,
        &[(score(&h, &recs, &with), with)],
        Aiding::GnssLidar,
        0.0,
    );
    let mut h_exact = h.clone();
    h_exact.filter.map_error_states = false;
    let without = run(&h_exact, &recs, Aiding::GnssLidar, EPOCH_NS).unwrap();
    let rep_without = summarize(
        &h_exact,
        &[(score(&h_exact, &recs, &without), without)],
        Aiding::GnssLidar,
        0.0,
    );
    assert!(
        rep_with.nees_pos_mean < 4.5,
        "with map states: position NEES {}",
        rep_with.nees_pos_mean
    );
    assert!(
        rep_with.outage.rms_lateral_m < 0.2,
        "lateral RMS in the outage {}",
        rep_with.outage.rms_lateral_m
    );
    assert!(
        rep_without.nees_pos_mean > 2.0 * rep_with.nees_pos_mean,
        "exact-map filter NEES {} vs {}",
        rep_without.nees_pos_mean,
        rep_with.nees_pos_mean
    );
}

fn filter() -> Filter {
    let x = NavState {
        t_ns: 0,
        p_g_i: Vec3::new(10.0, 20.0, -1.0),
        v_g_i: Vec3::new(5.0, 1.0, 0.0),
        q_g_i: from_yaw_pitch_roll(0.3, 0.02, -0.01),
        b_a: Vec3::zeros(),
        b_g: Vec3::zeros(),
    };
    let mut p = Mat15::identity() * 0.01;
    p[(0, 3)] = 0.005;
    p[(3, 0)] = 0.005;
    Filter::new(
        x,
        p,
        FilterConfig {
            gnss_lever_arm: Vec3::new(0.5, -0.3, -1.2),
            ..FilterConfig::default()
        },
    )
}

/// The GNSS lever-arm Jacobian matches central finite differences of the antenna position.
#[test]
fn gnss_jacobian_matches_finite_differences() {
    let f = filter();
    let l = f.cfg.gnss_lever_arm;
    let ant = |dp: Vec3, dth: Vec3| f.x.p_g_i + dp + correct_attitude(&f.x.q_g_i, &dth) * l;
    let lever_g = f.x.q_g_i * l;
    let h_th = -skew(&lever_g);
    let eps = 1e-6;
    for k in 0..3 {
        let mut e = Vec3::zeros();
        e[k] = eps;
        let fd = (ant(Vec3::zeros(), e) - ant(Vec3::zeros(), -e)) / (2.0 * eps);
        assert!((fd - h_th.column(k)).norm() < 1e-8, "θ column {k}");
        let fdp = (ant(e, Vec3::zeros()) - ant(-e, Vec3::zeros())) / (2.0 * eps);
        assert!((fdp - Vec3::ith(k, 1.0)).norm() < 1e-8);
    }
}

/// Joseph-form updates keep P symmetric positive definite over many updates, and reject
/// malformed fixes without touching the state.
#[test]
fn covariance_stays_spd_and_bad_fixes_change_nothing() {
    let mut f = filter();
    let mut s0 = lidar_ins::ins::ImuSample {
        t_ns: 0,
        gyro: Vec3::new(0.0, 0.0, 0.01),
        accel: f.x.q_g_i.inverse() * Vec3::new(0.0, 0.0, -9.80665),
    };
    f.propagate(&s0).unwrap();
    for k in 1..=2000 {
        let s1 = lidar_ins::ins::ImuSample {
            t_ns: k * 5_000_000,
            ..s0
        };
        f.propagate(&s1).unwrap();
        s0 = s1;
        if k % 20 == 0 {
            let fix = GnssFix {
                t_ns: f.time(),
                p_g_ant: f.x.p_g_i
                    + f.x.q_g_i * f.cfg.gnss_lever_arm
                    + Vec3::new(1e-3, -2e-3, 1e-3) * if k % 40 == 0 { 1.0 } else { -1.0 },
                sigma_h: 2e-3,
                sigma_v: 2e-3,
            };
            f.update_gnss(&fix).unwrap();
            let eig = f.p.symmetric_eigen().eigenvalues;
            assert!(eig.min() > 0.0, "P not PD after update {k}: {}", eig.min());
            assert!((f.p - f.p.transpose()).amax() < 1e-15 * f.p.amax().max(1e-30));
        }
    }
    let before = (f.x, f.p);
    for bad in [
        GnssFix {
            t_ns: f.time(),
            p_g_ant: Vec3::new(f64::NAN, 0.0, 0.0),
            sigma_h: 1.0,
            sigma_v: 1.0,
        },
        GnssFix {
            t_ns: f.time(),
            p_g_ant: f.x.p_g_i,
            sigma_h: 0.0,
            sigma_v: 1.0,
        },
        GnssFix {
            t_ns: f.time() + 1,
            p_g_ant: f.x.p_g_i,
            sigma_h: 1.0,
            sigma_v: 1.0,
        },
        GnssFix {
            t_ns: f.time(),
            p_g_ant: f.x.p_g_i + Vec3::new(500.0, 0.0, 0.0),
            sigma_h: 0.1,
            sigma_v: 0.1,
        },
    ] {
        assert!(f.update_gnss(&bad).is_err());
        assert_eq!((f.x, f.p), before);
    }
    // IMU samples that repeat or go backwards, or are non-finite, are refused and change nothing
    let s_bad = lidar_ins::ins::ImuSample {
        t_ns: f.time(),
        ..s0
    };
    assert!(f.propagate(&s_bad).is_err());
    let s_nan = lidar_ins::ins::ImuSample {
        t_ns: f.time() + 5_000_000,
        gyro: Vec3::new(f64::NAN, 0.0, 0.0),
        ..s0
    };
    assert!(f.propagate(&s_nan).is_err());
    assert_eq!((f.x, f.p), before);
    let _ = idx::P;
}

/// A road plane first seen with the height decimetres off (σ_D 0.4 m) and pitch 6 mrad uncertain,
/// from the rear scanner of `urban-canyon-road` (20° down), exact map, three scans at rest:
/// one scanner geometry observes one combination of height and pitch, so the pitch σ must stay
/// near its prior and the (D, roll, pitch) NEES inside its χ² band. A single EKF step per line
/// linearizes the first at the wrong height; the next line's `∂ρ/∂θ` differs and the pair
/// "observes" pitch: with one linearization (`fusion::iterated::MAX_LINEARIZATIONS = 1`) these
/// runs gave NEES 127.6 and σ_pitch 1.11 mrad; iterated, 2.81 and 4.39 mrad.
#[test]
fn a_road_plane_seen_far_off_in_height_leaves_pitch_honest() {
    use lidar_ins::fusion::plane_line::predict;
    use lidar_ins::lidar::ExtractedLine;
    use lidar_ins::map::{Plane, Rect};
    use nalgebra::{Matrix2, Matrix3, SMatrix, Vector3};
    use rand::SeedableRng;
    use rand_distr::{Distribution, StandardNormal};
    let ext = Scenario::load("urban-canyon-road").unwrap().lidar[2].extrinsics();
    let road = Plane {
        normal: Vec3::z(),
        d: 1.5,
        extent: Rect {
            origin: Vec3::new(-50.0, -50.0, 1.5),
            u: Vec3::new(100.0, 0.0, 0.0),
            v: Vec3::new(0.0, 100.0, 0.0),
        },
        sigma_d: 0.0,
        sigma_normal: 0.0,
        vertical: false,
        ..lidar_ins::map::Plane::vertical_wall(1, [0.0, 0.0], [1.0, 0.0], -1.0, 1.0)
    };
    let sigma = [
        0.3, 0.3, 0.4, 0.1, 0.1, 0.1, 2e-3, 6e-3, 1e-3, 0.01, 0.01, 0.01, 1e-4, 1e-4, 1e-4,
    ];
    let p0 = Mat15::from_diagonal(&SMatrix::<f64, 15, 1>::from_column_slice(
        &sigma.map(|s| s * s),
    ));
    let r = Matrix2::new(4.3e-4f64.powi(2), 0.0, 0.0, 1.3e-3f64.powi(2));
    let truth = NavState {
        t_ns: 0,
        p_g_i: Vec3::zeros(),
        v_g_i: Vec3::zeros(),
        q_g_i: from_yaw_pitch_roll(0.3, 0.0, 0.0),
        b_a: Vec3::zeros(),
        b_g: Vec3::zeros(),
    };
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let mut gauss = || -> f64 { StandardNormal.sample(&mut rng) };
    let runs = 200;
    let (mut nees, mut sigma_pitch, mut gated) = (0.0, 0.0, 0);
    for _ in 0..runs {
        let dx = SMatrix::<f64, 15, 1>::from_fn(|i, _| sigma[i] * gauss());
        let mut f = Filter::new(truth.corrected(&dx), p0, FilterConfig::default());
        for _ in 0..3 {
            let pr = predict(&road.normal, road.d, &truth.p_g_i, &truth.q_g_i, &ext).unwrap();
            let (phi, rho) = (
                pr.phi + r[(0, 0)].sqrt() * gauss(),
                pr.rho + r[(1, 1)].sqrt() * gauss(),
            );
            let (c, s) = (phi.cos(), phi.sin());
            let line = ExtractedLine {
                t_ns: 0,
                phi,
                rho,
                cov: r,
                n_points: 180,
                endpoints: [
                    [rho * c + 5.0 * s, rho * s - 5.0 * c],
                    [rho * c - 5.0 * s, rho * s + 5.0 * c],
                ],
                rms_m: 0.02,
                chi2_per_dof: 1.0,
                iterations: 1,
            };
            let rep = f
                .update_lidar(&[line], &ext, std::slice::from_ref(&road), 30.0)
                .unwrap();
            gated += 1 - rep.associated;
        }
        let q_err = truth.q_g_i * f.x.q_g_i.inverse();
        let th = q_err.scaled_axis();
        let e = Vector3::new(truth.p_g_i.z - f.x.p_g_i.z, th.x, th.y);
        let ix = [idx::P + 2, idx::TH, idx::TH + 1];
        let p = Matrix3::from_fn(|i, j| f.p[(ix[i], ix[j])]);
        nees += (e.transpose() * p.try_inverse().unwrap() * e)[0] / runs as f64;
        sigma_pitch += f.p[(idx::TH + 1, idx::TH + 1)].sqrt() / runs as f64;
    }
    let (lo, hi) = chi2_mean_band(3.0, runs, 0.99);
    println!(
        "(D, roll, pitch) NEES {nees:.2} (99% band {lo:.2}–{hi:.2}), mean σ_pitch {:.2} mrad, \
         {gated} lines gated out",
        sigma_pitch * 1e3
    );
    assert!(
        nees > lo && nees < hi,
        "NEES {nees:.2} outside [{lo:.2}, {hi:.2}]"
    );
    assert!(
        sigma_pitch > 4e-3,
        "σ_pitch {sigma_pitch}: one geometry observed pitch"
    );
}
