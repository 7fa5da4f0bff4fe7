//! Shared by the service tests: two trajectories are the same to 1e-9.

use lidar_ins::replay::Row;

/// Positions, velocities, attitudes to 1e-9 and position covariances to 1e-12, row by row.
pub fn assert_same_trajectory(rows: &[Row], offline: &[Row], what: &str) {
    assert_eq!(rows.len(), offline.len(), "{what}: row count");
    for (a, b) in rows.iter().zip(offline) {
        assert_eq!(a.t_ns, b.t_ns, "{what}");
        assert!(
            (a.p_g_i - b.p_g_i).norm() < 1e-9,
            "{what} at {}: {:?} vs {:?}",
            a.t_ns,
            a.p_g_i,
            b.p_g_i
        );
        assert!((a.v_g_i - b.v_g_i).norm() < 1e-9, "{what} at {}", a.t_ns);
        assert!(a.q_g_i.angle_to(&b.q_g_i) < 1e-9, "{what} at {}", a.t_ns);
        assert!((a.p_pos - b.p_pos).norm() < 1e-12, "{what} at {}", a.t_ns);
    }
}
