//! IMU samples lost in bursts (a ring channel under load drops them: the deploy soak lost 7–16%
//! on a loaded machine): each step over lost samples adds its integration error (`ins::gap`),
//! so the filter keeps taking the measurements that correct it. Before, 9.5% lost in bursts of
//! up to 100 ms left the filter km off and `lost` from 160 s, and its snapshots' covariance
//! stopped being positive-definite (1744 of 5391 refused by the wire's rules). Now it stays
//! `fused` with every snapshot valid; its worst horizontal error is 1.69 m for a moment (0.18 m
//! with every sample).

mod common;

use lidar_ins::fusion::engine::Output;
use lidar_ins::fusion::navigator::NavigatorConfig;
use lidar_ins::fusion::sequencer::{Input, Sequenced};
use lidar_ins::log::Record;
use lidar_ins::msg::{FusionStateMsg, Validate};
use lidar_ins::replay::{extractors_for, Aiding};
use lidar_ins::sim::sensors::ScanPolicy;
use rand::{Rng, SeedableRng};

/// Every record of the drive, but IMU samples dropped in bursts: each sample starts a burst
/// with probability `p`, of 1 … 2·`mean` samples.
fn with_imu_bursts_lost(recs: &[Record], p: f64, mean: f64, seed: u64) -> (Vec<Record>, usize) {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let (mut left, mut lost) = (0u32, 0);
    let kept = recs
        .iter()
        .filter(|r| {
            if !matches!(r, Record::Imu(_)) {
                return true;
            }
            if left == 0 && rng.random::<f64>() < p {
                left = (1.0 + rng.random::<f64>() * 2.0 * mean) as u32;
            }
            let drop = left > 0;
            left = left.saturating_sub(1);
            lost += drop as usize;
            !drop
        })
        .cloned()
        .collect();
    (kept, lost)
}

/// What a run of `recs` gives: snapshots, invalid snapshots, worst horizontal error (m) and
/// its time (s), gap steps, the status at the end.
fn run(h: &lidar_ins::log::Header, recs: &[Record]) -> (usize, usize, f64, f64, u64, String) {
    let aiding = Aiding::All;
    let nav = lidar_ins::selfinit::navigator(h, &NavigatorConfig::default(), aiding, 100_000_000);
    let mut seq = Sequenced::new(nav, aiding, 0);
    let mut ex = extractors_for(h).unwrap();
    let (mut outs, mut lines) = (Vec::new(), Vec::new());
    let (mut snapshots, mut invalid, mut worst_m, mut worst_t) = (0, 0, 0.0f64, 0.0);
    for r in recs {
        match r {
            Record::Imu(s) => seq.push(Input::Imu(*s), &mut outs),
            Record::Gnss(g) => seq.push(Input::Gnss(*g), &mut outs),
            Record::Odom(w) => seq.push(Input::Odometry(*w), &mut outs),
            Record::Scan { sensor, scan } => {
                ex[*sensor as usize].extract(scan, &mut lines);
                let sweep = lidar_ins::fusion::deskew::Sweep::of(scan);
                let (sensor, t_ns, lines) = (*sensor, scan.t_ns, lines.clone());
                seq.push(
                    Input::Lines {
                        sensor,
                        t_ns,
                        lines,
                        sweep,
                    },
                    &mut outs,
                );
            }
            Record::Truth(t) => {
                if let Some(e) = seq.nav.engine() {
                    let err = (e.filter.x.p_g_i - t.p_g_i).xy().norm();
                    if err > worst_m {
                        (worst_m, worst_t) = (err, t.t_ns as f64 * 1e-9);
                    }
                }
            }
            _ => {}
        }
        for o in outs.drain(..) {
            if let Output::Snapshot { state, cov } = o {
                snapshots += 1;
                let m = FusionStateMsg::from_filter(&state, &cov, seq.nav.status().into());
                invalid += m.validate().is_err() as usize;
            }
        }
    }
    let gaps = seq.nav.engine().map_or(0, |e| e.counts.imu_gap_steps);
    let status = format!("{:?}", seq.nav.status());
    (snapshots, invalid, worst_m, worst_t, gaps, status)
}

#[test]
fn bursts_of_lost_imu_samples_keep_the_filter_fused_and_its_snapshots_valid() {
    let (h, all) = common::drive_with("urban-canyon", 600.0, 1, ScanPolicy::AidingOnly);
    let (recs, lost) = with_imu_bursts_lost(&all, 0.01, 10.0, 1);
    let base = run(&h, &all);
    let (snapshots, invalid, worst_m, worst_t, gaps, status) = run(&h, &recs);
    println!("every sample: {base:?}; {lost} of 120 001 lost: {gaps} gap steps, worst horizontal error {worst_m:.3} m at {worst_t:.1} s, {invalid} of {snapshots} snapshots invalid, {status}");
    assert_eq!(base.4, 0, "gap steps without a gap");
    assert!(lost > 10_000 && gaps > 500, "{lost} lost, {gaps} gaps");
    assert_eq!(invalid, 0);
    assert_eq!(status, "Fused");
    assert!(
        // measured: 1.69 m at 122.7 s (a burst in a turn; every sample: 0.18 m): the quadratic
        // bound covers a bump's error, not all of a turn's; before, km off
        worst_m < 3.0,
        "{worst_m} m (every sample: {} m)",
        base.2
    );
}
