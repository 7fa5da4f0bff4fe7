//! Raw sensor synthesis from the exact truth: IMU (eqns 1, 2, 10), GNSS, and LIDAR ray casting.
//! Every random stream is seeded from the run seed and the sample's identity, so the same seed
//! gives the same data bit for bit, whichever subset of scans is generated.

use super::multipath::Multipath;
use super::scenario::{LidarSpec, Scenario, ScenarioError};
use super::trajectory::{Kinematics, Trajectory};
use super::world::{Nearby, World};
use crate::conventions::{exp_so3, s_to_ns, TimeNs, Vec3};
use crate::fusion::init::InitMode;
use crate::fusion::map_search::SearchPrior;
use crate::fusion::{FilterConfig, GnssFix};
use crate::ins::{ImuSample, NavState};
use crate::lidar::Scan;
use crate::log::{Header, LidarConfig, Record, Truth, FORMAT, VERSION};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

fn gauss3<R: Rng>(rng: &mut R) -> Vec3 {
    Vec3::new(
        StandardNormal.sample(rng),
        StandardNormal.sample(rng),
        StandardNormal.sample(rng),
    )
}

fn stream(seed: u64, kind: u64, k: u64) -> ChaCha8Rng {
    let mut r = ChaCha8Rng::seed_from_u64(
        seed ^ kind.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ k.wrapping_mul(0xD1B5_4A32_D192_ED03),
    );
    r.set_stream(kind);
    r
}

/// Which scans to synthesize.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ScanPolicy {
    /// Every scan at the scan rate (a full log).
    All,
    /// Only the scans the filter uses at the aiding rate (fast evaluation; identical data).
    AidingOnly,
}

/// Where the scanner is for one beam: its attitude and origin in G, and the road plane.
struct ScannerPose {
    q_g_l: crate::conventions::Quat,
    o: Vec3,
    ground: Option<(Vec3, f64)>,
}

impl ScannerPose {
    fn at(lidar: &LidarSpec, kin: &Kinematics, ground_below_imu: f64) -> ScannerPose {
        let ext = lidar.extrinsics();
        let (g, psi) = (kin.grade, kin.heading);
        let n_road = Vec3::new(g.sin() * psi.cos(), g.sin() * psi.sin(), g.cos());
        let road = kin.p_g_i + n_road * ground_below_imu;
        ScannerPose {
            q_g_l: kin.q_g_i * ext.q_i_l,
            o: kin.p_g_i + kin.q_g_i * ext.p_i_l,
            ground: Some((n_road, n_road.dot(&road))),
        }
    }
}

/// Beam `k` of `lidar` from `pose`: its noisy range (three draws from `rng`, in this order).
fn cast_beam(
    world: &World,
    near: &Nearby,
    lidar: &LidarSpec,
    pose: &ScannerPose,
    k: usize,
    rng: &mut ChaCha8Rng,
) -> f32 {
    let jitter: f64 = StandardNormal.sample(rng);
    let noise: f64 = StandardNormal.sample(rng);
    let drop = rng.random_bool(lidar.dropout_prob);
    let th =
        lidar.angle_min() + k as f64 * lidar.angle_increment() + jitter * lidar.sigma_angle_rad;
    let d = pose.q_g_l * Vec3::new(th.cos(), th.sin(), 0.0);
    let r = match world.cast(near, &pose.o, &d, pose.ground) {
        _ if drop => 0.0,
        Some((t, _)) if t < lidar.range_max_m => (t + noise * lidar.sigma_range_m).max(0.0),
        _ => lidar.range_max_m,
    };
    r as f32
}

/// A scan of `lidar` stamped `t_ns` with the given ranges and beam timing.
fn scan_of(lidar: &LidarSpec, t_ns: TimeNs, ranges: Vec<f32>, time_increment_ns: TimeNs) -> Scan {
    Scan {
        t_ns,
        sensor: lidar.name.clone(),
        angle_min: lidar.angle_min(),
        angle_increment: lidar.angle_increment(),
        range_min: lidar.range_min_m,
        range_max: lidar.range_max_m,
        ranges,
        intensities: None,
        time_increment_ns,
        scan_time_ns: if time_increment_ns == 0 {
            0
        } else {
            s_to_ns(1.0 / lidar.scan_rate_hz)
        },
    }
}

/// One instantaneous scan of `lidar` at the truth `kin`, ray cast against `world`.
pub fn scan_at(
    world: &World,
    near: &mut Nearby,
    lidar: &LidarSpec,
    kin: &Kinematics,
    ground_below_imu: f64,
    t_ns: TimeNs,
    rng: &mut ChaCha8Rng,
) -> Scan {
    let pose = ScannerPose::at(lidar, kin, ground_below_imu);
    world.gather(&pose.o, lidar.range_max_m, near);
    let ranges = (0..lidar.beams)
        .map(|k| cast_beam(world, near, lidar, &pose, k, rng))
        .collect();
    scan_of(lidar, t_ns, ranges, 0)
}

/// One sweeping scan of `lidar` stamped `t_ns` (its first beam): beam `k` ray cast from the
/// true pose at `t_ns + k·time_increment_ns` ([`LidarSpec::scan_time_s`]; 0 gives the poses of
/// [`scan_at`], though at `t_ns` rounded to ns rather than at the caller's exact time).
pub fn sweep_at(
    world: &World,
    near: &mut Nearby,
    lidar: &LidarSpec,
    tr: &Trajectory,
    ground_below_imu: f64,
    t_ns: TimeNs,
    rng: &mut ChaCha8Rng,
) -> Scan {
    let dt_ns = lidar.time_increment_ns();
    let kin_at = |k: usize| tr.at(crate::conventions::ns_to_s(t_ns + k as TimeNs * dt_ns));
    // everything within range of any pose of the sweep: the mid pose, plus half the travel
    let (first, last) = (kin_at(0), kin_at(lidar.beams - 1));
    let mid = ScannerPose::at(lidar, &kin_at(lidar.beams / 2), ground_below_imu);
    let reach = lidar.range_max_m + (last.p_g_i - first.p_g_i).norm();
    world.gather(&mid.o, reach, near);
    let ranges = (0..lidar.beams)
        .map(|k| {
            let pose = ScannerPose::at(lidar, &kin_at(k), ground_below_imu);
            cast_beam(world, near, lidar, &pose, k, rng)
        })
        .collect();
    scan_of(lidar, t_ns, ranges, dt_ns)
}

/// A prior centre displaced uniformly within `radius_m` of the true start (its own stream).
fn coarse_prior(p_true: &Vec3, radius_m: f64, seed: u64) -> SearchPrior {
    let mut rng = stream(seed, 4, 0);
    let (u, a): (f64, f64) = (rng.random(), rng.random());
    let (r, th) = (radius_m * u.sqrt(), a * std::f64::consts::TAU);
    SearchPrior {
        center: p_true + Vec3::new(r * th.cos(), r * th.sin(), 0.0),
        radius_m,
    }
}

/// The filter configuration a scenario implies (its noise models, lever arm, gravity).
pub fn filter_config(sc: &Scenario) -> FilterConfig {
    FilterConfig {
        imu_noise: sc.imu.noise,
        gravity: sc.gravity_mps2,
        gnss_lever_arm: Vec3::from(sc.gnss.lever_arm_m),
        odometry: sc
            .odometry
            .as_ref()
            .map(|o| o.filter_config())
            .unwrap_or_default(),
        ..FilterConfig::default()
    }
}

/// Simulate a run of `sc` with noise seed `seed`: the log header and the time-ordered records.
pub fn simulate(
    sc: &Scenario,
    seed: u64,
    policy: ScanPolicy,
    truth_rate_hz: f64,
) -> Result<(Header, Vec<Record>), ScenarioError> {
    sc.validate()?;
    let tr: Trajectory = sc.trajectory()?;
    let world = sc.world(&tr);
    let map = sc.noisy_map(&world, seed);
    simulate_world(sc, seed, policy, truth_rate_hz, &world, map)
}

/// [`simulate`] in a given true scene with a given map (a map that may differ from the scene:
/// change detection's changed world).
pub fn simulate_world(
    sc: &Scenario,
    seed: u64,
    policy: ScanPolicy,
    truth_rate_hz: f64,
    world: &World,
    map: Vec<crate::map::Plane>,
) -> Result<(Header, Vec<Record>), ScenarioError> {
    sc.validate()?;
    let tr: Trajectory = sc.trajectory()?;
    let duration = sc.duration(&tr);
    let imu_dt = 1.0 / sc.imu.rate_hz;
    let n_imu = (duration / imu_dt).floor() as u64;
    let t_of = |k: u64, dt: f64| s_to_ns(k as f64 * dt);
    // initial estimate: truth with errors drawn from the init 1σ; biases estimated as zero
    let mut rng = stream(seed, 3, 0);
    let k0 = tr.at(0.0);
    let (ip, iv) = (sc.init.sigma_pos_m, sc.init.sigma_vel_mps);
    let (irp, iy) = (
        sc.init.sigma_roll_pitch_deg.to_radians(),
        sc.init.sigma_yaw_deg.to_radians(),
    );
    let dth = gauss3(&mut rng).component_mul(&Vec3::new(irp, irp, iy));
    let b_a_true = gauss3(&mut rng) * sc.imu.accel_bias_sigma;
    let b_g_true = gauss3(&mut rng) * sc.imu.gyro_bias_sigma;
    let init_state = NavState {
        t_ns: 0,
        p_g_i: k0.p_g_i + gauss3(&mut rng) * ip,
        v_g_i: k0.v_g_i + gauss3(&mut rng) * iv,
        q_g_i: exp_so3(&(-dth)) * k0.q_g_i,
        b_a: Vec3::zeros(),
        b_g: Vec3::zeros(),
    };
    let (sba, sbg) = (sc.imu.accel_bias_sigma, sc.imu.gyro_bias_sigma);
    let init_sigma = [
        ip, ip, ip, iv, iv, iv, irp, irp, iy, sba, sba, sba, sbg, sbg, sbg,
    ];
    let lidars = sc
        .lidar
        .iter()
        .map(|l| LidarConfig {
            name: l.name.clone(),
            extrinsics: l.extrinsics(),
            range_max_m: l.range_max_m,
            aiding_rate_hz: l.aiding_rate_hz,
            extractor: l.extractor_config(&sc.extractor),
        })
        .collect();
    let header = Header {
        format: FORMAT.into(),
        version: VERSION,
        source: format!("{} seed {seed}", sc.name),
        filter: filter_config(sc),
        lidars,
        map,
        init_state: (sc.init.mode == InitMode::Given).then_some(init_state),
        init_sigma,
        init_prior: match (sc.init.mode, sc.init.prior_radius_m) {
            (InitMode::SelfAlign, Some(r)) => Some(coarse_prior(&k0.p_g_i, r, seed)),
            _ => None,
        },
        gnss_outages_s: sc.gnss.outages_s.clone(),
        datum: None,
    };
    let mut recs: Vec<(TimeNs, u8, Record)> = Vec::new();
    // IMU: one sequential stream for white noise and bias random walks
    let mut rng = stream(seed, 1, 0);
    let (mut b_a, mut b_g) = (b_a_true, b_g_true);
    let sq = sc.imu.rate_hz.sqrt();
    let walk = imu_dt.sqrt();
    let n = &sc.imu.noise;
    let truth_every = ((sc.imu.rate_hz / truth_rate_hz).round() as u64).max(1);
    for k in 0..=n_imu {
        let t = k as f64 * imu_dt;
        let kin = tr.at(t);
        let t_ns = t_of(k, imu_dt);
        let gyro = kin.omega_i + b_g + gauss3(&mut rng) * (n.gyro_noise * sq);
        let accel = kin.f_i + b_a + gauss3(&mut rng) * (n.accel_noise * sq);
        recs.push((t_ns, 20, Record::Imu(ImuSample { t_ns, gyro, accel })));
        if k % truth_every == 0 {
            recs.push((
                t_ns,
                21,
                Record::Truth(Truth {
                    t_ns,
                    p_g_i: kin.p_g_i,
                    v_g_i: kin.v_g_i,
                    q_g_i: kin.q_g_i,
                }),
            ));
        }
        b_a += gauss3(&mut rng) * (n.accel_bias_walk * walk);
        b_g += gauss3(&mut rng) * (n.gyro_bias_walk * walk);
    }
    // GNSS
    let lever = Vec3::from(sc.gnss.lever_arm_m);
    let n_gnss = (duration * sc.gnss.rate_hz).floor() as u64;
    let mut multipath = sc.gnss.multipath.clone().map(Multipath::new);
    let mut mp_rng = stream(seed, 5, 0);
    for k in 0..=n_gnss {
        let t = k as f64 / sc.gnss.rate_hz;
        let kin = tr.at(t);
        // the canyon error runs on through outages (one sequential stream)
        let mp = multipath.as_mut().map_or(Vec3::zeros(), |m| {
            m.error(world, t, &kin.p_g_i, kin.heading, &mut mp_rng)
        });
        if sc.in_gnss_outage(t) {
            continue;
        }
        let mut rng = stream(seed, 2, k);
        let e = gauss3(&mut rng).component_mul(&Vec3::new(
            sc.gnss.sigma_h_m,
            sc.gnss.sigma_h_m,
            sc.gnss.sigma_v_m,
        )) + mp;
        let t_ns = t_of(k, 1.0 / sc.gnss.rate_hz);
        recs.push((
            t_ns,
            0,
            Record::Gnss(GnssFix {
                t_ns,
                p_g_ant: kin.p_g_i + kin.q_g_i * lever + e,
                sigma_h: sc.gnss.sigma_h_m,
                sigma_v: sc.gnss.sigma_v_m,
            }),
        ));
    }
    // wheel speed: before the IMU sample of the same time, after the scans
    if let Some(o) = &sc.odometry {
        let mut rng = stream(seed, 4, 0);
        for w in super::odometry::synthesize(o, &tr, duration, sc.gravity_mps2, &mut rng) {
            recs.push((w.t_ns, 15, Record::Odom(w)));
        }
    }
    // LIDAR
    let mut near = Nearby::default();
    for (si, l) in sc.lidar.iter().enumerate() {
        let n_scans = (duration * l.scan_rate_hz).floor() as u64;
        let every = if policy == ScanPolicy::AidingOnly && l.aiding_rate_hz > 0.0 {
            ((l.scan_rate_hz / l.aiding_rate_hz).round() as u64).max(1)
        } else {
            1
        };
        for k in (0..=n_scans).step_by(every as usize) {
            let t = k as f64 / l.scan_rate_hz;
            let t_ns = t_of(k, 1.0 / l.scan_rate_hz);
            let mut rng = stream(seed, 10 + si as u64, k);
            let h = sc.imu_height_m;
            let scan = if l.time_increment_ns() == 0 {
                scan_at(world, &mut near, l, &tr.at(t), h, t_ns, &mut rng)
            } else {
                sweep_at(world, &mut near, l, &tr, h, t_ns, &mut rng)
            };
            recs.push((
                t_ns,
                1 + si as u8,
                Record::Scan {
                    sensor: si as u8,
                    scan,
                },
            ));
        }
    }
    // measurements before the IMU sample of the same time: they apply at that sample
    recs.sort_by_key(|r| (r.0, r.1));
    Ok((header, recs.into_iter().map(|r| r.2).collect()))
}
