//! Map error as Schmidt consider states.
//!
//! Each mapped plane's error `c = (δd, e1, e2)` (see [`crate::map::Plane::perturbed`]) is a
//! constant the filter never estimates but whose correlation with the state it tracks: the
//! augmented covariance is `[[P_xx, P_xc], [P_cx, P_cc]]`, updates use gains with zero rows for
//! `c` (Schmidt–Kalman), so `P_cc` stays the prior and `P_xc` carries the memory that the same
//! wall was already used. Without it, re-observing a wall with a fixed map error would shrink
//! `P_xx` as if the error averaged away, and the NEES would blow up.
//!
//! `c` has no process noise and is uncorrelated with the IMU noise, so between updates
//! `P_xc(t) = Φ(t, t₀) P_xc(t₀)`: the product of Φs is accumulated and applied lazily.

use crate::conventions::TimeNs;
use crate::ins::error_model::Mat15;
use crate::map::Plane;
use nalgebra::{SMatrix, Vector3};

pub type Mat15x3 = SMatrix<f64, 15, 3>;

#[derive(Debug, Clone)]
pub struct Slot {
    pub plane_id: u32,
    /// Prior variances of `(δd, e1, e2)`.
    pub pcc: Vector3<f64>,
    /// Cross-covariance with the error state, as of the last [`Consider::sync`].
    pub pxc: Mat15x3,
    pub last_used: TimeNs,
}

#[derive(Debug, Clone)]
pub struct Consider {
    pub slots: Vec<Slot>,
    phi_acc: Mat15,
    max_slots: usize,
    pub evictions: u64,
}

impl Consider {
    pub fn new(max_slots: usize) -> Self {
        Self { slots: Vec::new(), phi_acc: Mat15::identity(), max_slots, evictions: 0 }
    }

    pub fn on_propagate(&mut self, phi: &Mat15) {
        if !self.slots.is_empty() {
            self.phi_acc = phi * self.phi_acc;
        }
    }

    /// Bring every `P_xc` to the current time.
    pub fn sync(&mut self) {
        if self.slots.is_empty() {
            self.phi_acc = Mat15::identity();
            return;
        }
        if self.phi_acc != Mat15::identity() {
            for s in &mut self.slots {
                s.pxc = self.phi_acc * s.pxc;
            }
            self.phi_acc = Mat15::identity();
        }
    }

    pub fn find(&self, plane_id: u32) -> Option<usize> {
        self.slots.iter().position(|s| s.plane_id == plane_id)
    }

    /// The slot of `plane`, created (uncorrelated, with its prior) if needed; `None` for a plane
    /// without map error. Call after [`Self::sync`].
    pub fn slot_for(&mut self, plane: &Plane, t_ns: TimeNs) -> Option<usize> {
        if plane.sigma_d == 0.0 && plane.sigma_normal == 0.0 || self.max_slots == 0 {
            return None;
        }
        if let Some(i) = self.find(plane.id) {
            self.slots[i].last_used = t_ns;
            return Some(i);
        }
        if self.slots.len() >= self.max_slots {
            // forget the least recently used plane: its correlations are lost
            let (i, _) = self.slots.iter().enumerate().min_by_key(|(_, s)| s.last_used).expect("non-empty");
            self.slots.swap_remove(i);
            self.evictions += 1;
        }
        self.slots.push(Slot {
            plane_id: plane.id,
            pcc: Vector3::new(plane.sigma_d.powi(2), plane.sigma_normal.powi(2), plane.sigma_normal.powi(2)),
            pxc: Mat15x3::zeros(),
            last_used: t_ns,
        });
        Some(self.slots.len() - 1)
    }

    /// Drop all correlations (after the map changed under the filter).
    pub fn clear(&mut self) {
        self.slots.clear();
        self.phi_acc = Mat15::identity();
    }
}
