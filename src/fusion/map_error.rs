//! Map error as augmented states, considered (Schmidt–Kalman) by default.
//!
//! Each mapped plane in use gets the error states `c = (δd, e1, e2)` of
//! [`crate::map::Plane::perturbed`]: a random constant with the map's 1σ as prior, correlated
//! with the navigation error state through every update that used the plane. Repeated sightings
//! of one wall therefore cannot average its map error away: the state–map cross-covariance
//! remembers that the wall was already used.
//!
//! By default the states are *considered*: the update's gain rows for `c` are zero, so `ĉ`
//! stays 0 and `P_cc` the prior, while `P_xx` and `P_xc` follow the Joseph form exactly for that
//! gain (a Schmidt–Kalman filter). Optionally they are *estimated* (full gain), which refines the
//! map but is exposed to a second-order effect: the position Jacobian of ρ uses the mapped
//! normal, and a normal error times metres of along-track error is of the order of a line's σ.
//! The filter's along-track observability constraint (see `Filter`) removes the first-order
//! part of that effect.
//!
//! The states have no process noise, so between updates `P_xc(t) = Φ(t, t₀) P_xc(t₀)`: the
//! product of Φs is accumulated and applied lazily. Planes no longer in use are marginalized
//! (their rows and columns dropped, which is exact) when the active set is full.

use crate::conventions::TimeNs;
use crate::ins::error_model::Mat15;
use crate::map::Plane;
use nalgebra::{DMatrix, Vector3};

#[derive(Debug, Clone)]
pub struct Slot {
    pub plane_id: u32,
    /// Estimate of `(δd, e1, e2)`.
    pub e_hat: Vector3<f64>,
    pub last_used: TimeNs,
}

#[derive(Debug, Clone)]
pub struct MapErrors {
    pub slots: Vec<Slot>,
    /// Cross-covariance of the 15 navigation error states (and the `extra` states after them,
    /// e.g. the wheel scale factor) with the map states ((15 + extra) × 3m).
    pub pxc: DMatrix<f64>,
    /// Covariance of the map states (3m × 3m).
    pub pcc: DMatrix<f64>,
    phi_acc: Mat15,
    phi_pending: bool,
    max_slots: usize,
    /// Rows of `pxc` after the 15 INS states: states with no coupling in `F` (random walks), so
    /// their cross-covariance with the (constant) map states does not change between updates.
    extra: usize,
    pub marginalized: u64,
}

impl MapErrors {
    pub fn new(max_slots: usize) -> Self {
        Self {
            slots: Vec::new(),
            pxc: DMatrix::zeros(15, 0),
            pcc: DMatrix::zeros(0, 0),
            phi_acc: Mat15::identity(),
            phi_pending: false,
            max_slots,
            extra: 0,
            marginalized: 0,
        }
    }

    /// Carry `extra` more non-map states in `pxc` (new rows start uncorrelated).
    pub fn set_extra_rows(&mut self, extra: usize) {
        let pxc = std::mem::replace(&mut self.pxc, DMatrix::zeros(0, 0));
        self.pxc = pxc.resize_vertically(15 + extra, 0.0);
        self.extra = extra;
    }

    pub fn len(&self) -> usize {
        self.slots.len()
    }

    pub fn is_empty(&self) -> bool {
        self.slots.is_empty()
    }

    pub fn on_propagate(&mut self, phi: &Mat15) {
        if !self.slots.is_empty() {
            self.phi_acc = phi * self.phi_acc;
            self.phi_pending = true;
        }
    }

    /// Bring `P_xc` to the current time.
    pub fn sync(&mut self) {
        if self.phi_pending {
            let phi = DMatrix::from_column_slice(15, 15, self.phi_acc.as_slice());
            if self.extra == 0 {
                self.pxc = &phi * &self.pxc;
            } else {
                let top = &phi * self.pxc.rows(0, 15);
                self.pxc.rows_mut(0, 15).copy_from(&top);
            }
        }
        self.phi_acc = Mat15::identity();
        self.phi_pending = false;
    }

    pub fn find(&self, plane_id: u32) -> Option<usize> {
        self.slots.iter().position(|s| s.plane_id == plane_id)
    }

    /// The plane as currently estimated: the map's plane corrected by its error estimate.
    pub fn effective(&self, plane: &Plane) -> Plane {
        match self.find(plane.id) {
            Some(i) => {
                let e = self.slots[i].e_hat;
                plane.perturbed(e.x, e.y, e.z)
            }
            None => *plane,
        }
    }

    /// Prior covariance of a plane's map states.
    pub fn prior(plane: &Plane) -> Vector3<f64> {
        Vector3::from(plane.error_variances())
    }

    /// The slot of `plane`, created uncorrelated with its prior if needed (marginalizing the
    /// least recently used plane when full); `None` for a plane without map error. Call after
    /// [`Self::sync`].
    pub fn slot_for(&mut self, plane: &Plane, t_ns: TimeNs) -> Option<usize> {
        if plane.sigma_d == 0.0 && plane.sigma_normal == 0.0 || self.max_slots == 0 {
            return None;
        }
        if let Some(i) = self.find(plane.id) {
            self.slots[i].last_used = t_ns;
            return Some(i);
        }
        if self.slots.len() >= self.max_slots {
            let (i, _) = self
                .slots
                .iter()
                .enumerate()
                .min_by_key(|(_, s)| (s.last_used, s.plane_id))
                .expect("non-empty");
            self.remove(i);
        }
        let m = self.slots.len();
        self.slots.push(Slot {
            plane_id: plane.id,
            e_hat: Vector3::zeros(),
            last_used: t_ns,
        });
        let pxc = std::mem::replace(&mut self.pxc, DMatrix::zeros(0, 0));
        self.pxc = pxc.resize_horizontally(3 * m + 3, 0.0);
        let pcc = std::mem::replace(&mut self.pcc, DMatrix::zeros(0, 0));
        let mut pcc = pcc.resize(3 * m + 3, 3 * m + 3, 0.0);
        let pr = Self::prior(plane);
        for k in 0..3 {
            pcc[(3 * m + k, 3 * m + k)] = pr[k];
        }
        self.pcc = pcc;
        Some(m)
    }

    /// Marginalize slot `i` out (exact: drop its rows and columns).
    fn remove(&mut self, i: usize) {
        self.slots.remove(i);
        let pxc = std::mem::replace(&mut self.pxc, DMatrix::zeros(0, 0));
        self.pxc = pxc.remove_columns(3 * i, 3);
        let pcc = std::mem::replace(&mut self.pcc, DMatrix::zeros(0, 0));
        self.pcc = pcc.remove_rows(3 * i, 3).remove_columns(3 * i, 3);
        self.marginalized += 1;
    }

    /// Marginalize the states of every plane for which `keep` is false (planes changed or
    /// retired in a map update: their error estimate no longer describes them).
    pub fn retain(&mut self, keep: impl Fn(u32) -> bool) {
        self.sync();
        for i in (0..self.slots.len()).rev() {
            if !keep(self.slots[i].plane_id) {
                self.remove(i);
            }
        }
    }

    /// Drop every map state (after the map changed under the filter).
    pub fn clear(&mut self) {
        let extra = self.extra;
        *self = MapErrors::new(self.max_slots);
        self.set_extra_rows(extra);
    }
}
