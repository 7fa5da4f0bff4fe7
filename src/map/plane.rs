//! A mapped plane `Π_i = {x ∈ G | π_i · x = d_i}` (Sec. V-A), bounded by a rectangle and carrying
//! its map uncertainty.

use crate::conventions::Vec3;
use serde::{Deserialize, Serialize};

/// A rectangle `origin + s·u + t·v`, `s, t ∈ [0, 1]`, in G (m).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Rect {
    pub origin: Vec3,
    pub u: Vec3,
    pub v: Vec3,
}

impl Rect {
    /// Rectangle coordinates `(s, t)` of the point's projection.
    pub fn coords(&self, p: &Vec3) -> (f64, f64) {
        let d = p - self.origin;
        (
            d.dot(&self.u) / self.u.norm_squared(),
            d.dot(&self.v) / self.v.norm_squared(),
        )
    }

    /// The four corners: origin, +u, +v, +u+v.
    pub fn corners(&self) -> [Vec3; 4] {
        [
            self.origin,
            self.origin + self.u,
            self.origin + self.v,
            self.origin + self.u + self.v,
        ]
    }

    pub fn center(&self) -> Vec3 {
        self.origin + (self.u + self.v) * 0.5
    }

    /// Radius of the circumscribed sphere (m).
    pub fn radius(&self) -> f64 {
        (self.u + self.v).norm() * 0.5
    }
}

/// Tangents and pivot of a mapped plane's error parameters (see [`Plane::perturbed`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ErrorFrame {
    pub t1: Vec3,
    pub t2: Vec3,
    pub pivot: Vec3,
}

/// A mapped plane: unit normal `π` and offset `d ≥ 0` in G, its extent, and its 1σ errors.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Plane {
    pub id: u32,
    /// ^G π: unit normal.
    pub normal: Vec3,
    /// ^G d (m): distance of the plane from G's origin, ≥ 0.
    pub d: f64,
    pub extent: Rect,
    /// 1σ of d (m).
    #[serde(default)]
    pub sigma_d: f64,
    /// 1σ of the normal's direction, per tangent axis (rad); for a vertical plane, of its azimuth only.
    #[serde(default)]
    pub sigma_normal: f64,
    /// A façade mapped as vertical stays vertical: its normal can err in azimuth, not in tilt.
    #[serde(default)]
    pub vertical: bool,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PlaneError {
    #[error("plane {0}: non-finite value")]
    NonFinite(u32),
    #[error("plane {0}: normal is not unit length (|π| = {1})")]
    NotUnit(u32, f64),
    #[error("plane {0}: d must be >= 0 (negate π and d)")]
    NegativeOffset(u32),
    #[error("plane {0}: negative or non-finite 1σ")]
    BadSigma(u32),
    #[error("plane {0}: extent {1}")]
    BadExtent(u32, &'static str),
}

/// Largest extent accepted along one edge (m): a façade, not a continent.
pub const MAX_EDGE_M: f64 = 5_000.0;

impl Plane {
    /// A vertical wall over the ground segment `a → b` (north, east; m), between the down
    /// coordinates `down_top < down_bottom` (NED: up is negative). The normal is horizontal and
    /// chosen so that `d ≥ 0`.
    pub fn vertical_wall(
        id: u32,
        a: [f64; 2],
        b: [f64; 2],
        down_top: f64,
        down_bottom: f64,
    ) -> Plane {
        let u = Vec3::new(b[0] - a[0], b[1] - a[1], 0.0);
        let mut n = Vec3::new(-u.y, u.x, 0.0).normalize();
        let origin = Vec3::new(a[0], a[1], down_bottom);
        let mut d = n.dot(&origin);
        if d < 0.0 {
            n = -n;
            d = -d;
        }
        Plane {
            id,
            normal: n,
            d,
            extent: Rect {
                origin,
                u,
                v: Vec3::new(0.0, 0.0, down_top - down_bottom),
            },
            sigma_d: 0.0,
            sigma_normal: 0.0,
            vertical: true,
        }
    }

    /// Check everything a map update must satisfy.
    pub fn validate(&self) -> Result<(), PlaneError> {
        let e = &self.extent;
        let finite = self
            .normal
            .iter()
            .chain(e.origin.iter())
            .chain(e.u.iter())
            .chain(e.v.iter())
            .all(|v| v.is_finite())
            && self.d.is_finite();
        if !finite {
            return Err(PlaneError::NonFinite(self.id));
        }
        let n = self.normal.norm();
        if (n - 1.0).abs() > 1e-6 {
            return Err(PlaneError::NotUnit(self.id, n));
        }
        if self.d < 0.0 {
            return Err(PlaneError::NegativeOffset(self.id));
        }
        if !(self.sigma_d.is_finite()
            && self.sigma_d >= 0.0
            && self.sigma_normal.is_finite()
            && self.sigma_normal >= 0.0)
        {
            return Err(PlaneError::BadSigma(self.id));
        }
        if self.vertical && self.normal.z.abs() > 1e-6 {
            return Err(PlaneError::BadExtent(
                self.id,
                "a vertical plane needs a horizontal normal",
            ));
        }
        let (lu, lv) = (e.u.norm(), e.v.norm());
        if !(lu > 0.01 && lv > 0.01) {
            return Err(PlaneError::BadExtent(
                self.id,
                "edges must be longer than 1 cm",
            ));
        }
        if lu > MAX_EDGE_M || lv > MAX_EDGE_M {
            return Err(PlaneError::BadExtent(
                self.id,
                "edges must be shorter than 5 km",
            ));
        }
        if (e.u.dot(&self.normal) / lu).abs() > 0.02 || (e.v.dot(&self.normal) / lv).abs() > 0.02 {
            return Err(PlaneError::BadExtent(
                self.id,
                "edges must lie in the plane",
            ));
        }
        if (e.u.dot(&e.v) / (lu * lv)).abs() > 0.02 {
            return Err(PlaneError::BadExtent(
                self.id,
                "edges must be perpendicular",
            ));
        }
        if (self.normal.dot(&e.origin) - self.d).abs() > 1.0 {
            return Err(PlaneError::BadExtent(
                self.id,
                "origin is more than 1 m off the plane",
            ));
        }
        Ok(())
    }

    /// Prior variances of the error parameters `(δd, e1, e2)`.
    pub fn error_variances(&self) -> [f64; 3] {
        let tilt = if self.vertical {
            0.0
        } else {
            self.sigma_normal.powi(2)
        };
        [self.sigma_d.powi(2), self.sigma_normal.powi(2), tilt]
    }

    /// Two unit tangents `t1, t2` with `(t1, t2, π)` right-handed: the axes of the normal's error
    /// (for a vertical plane, `t1` is horizontal: e1 is the azimuth error, e2 the tilt).
    pub fn tangents(&self) -> (Vec3, Vec3) {
        let n = self.normal;
        let helper = if n.z.abs() < 0.9 {
            Vec3::z()
        } else {
            Vec3::x()
        };
        let t1 = helper.cross(&n).normalize();
        let t2 = n.cross(&t1);
        (t1, t2)
    }

    /// The frame of the map-error parameters `(δd, e1, e2)`: tangents and pivot.
    pub fn error_frame(&self) -> ErrorFrame {
        let (t1, t2) = self.tangents();
        ErrorFrame {
            t1,
            t2,
            pivot: self.pivot(),
        }
    }

    /// The point of the plane the normal's error pivots about: the extent's centre, projected.
    /// Pivoting about G's origin instead would turn a 0.2° normal error into metres of offset
    /// for a façade a kilometre from the origin.
    pub fn pivot(&self) -> Vec3 {
        let c = self.extent.center();
        c - self.normal * (self.normal.dot(&c) - self.d)
    }

    /// The plane with its parameters perturbed by `(δd, e1, e2)`: the normal tilts to
    /// `π' = normalize(π + e1 t1 + e2 t2)` about [`Self::pivot`], then the plane moves by `δd`
    /// along it (`d' = π'·c + δd`) — the map-error model the filter's consider states describe.
    pub fn perturbed(&self, dd: f64, e1: f64, e2: f64) -> Plane {
        let (t1, t2) = self.tangents();
        let c = self.pivot();
        let n = (self.normal + t1 * e1 + t2 * e2).normalize();
        Plane {
            normal: n,
            d: n.dot(&c) + dd,
            ..*self
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wall_geometry() {
        let w = Plane::vertical_wall(1, [10.0, 0.0], [10.0, 20.0], -12.0, 1.0);
        w.validate().unwrap();
        assert!((w.normal - Vec3::new(1.0, 0.0, 0.0)).norm() < 1e-12);
        assert!((w.d - 10.0).abs() < 1e-12);
        let (t1, t2) = w.tangents();
        assert!(
            t1.dot(&w.normal).abs() < 1e-12
                && t2.dot(&w.normal).abs() < 1e-12
                && t1.cross(&t2).dot(&w.normal) > 0.99
        );
        let (s, t) = w.extent.coords(&Vec3::new(10.0, 5.0, -5.5));
        assert!((s - 0.25).abs() < 1e-12 && (t - 0.5).abs() < 1e-12);
    }

    #[test]
    fn invalid_planes_are_rejected() {
        let w = Plane::vertical_wall(1, [10.0, 0.0], [10.0, 20.0], -12.0, 1.0);
        assert!(matches!(
            Plane {
                normal: Vec3::new(1.0, 0.1, 0.0),
                ..w
            }
            .validate(),
            Err(PlaneError::NotUnit(..))
        ));
        assert!(matches!(
            Plane { d: -1.0, ..w }.validate(),
            Err(PlaneError::NegativeOffset(_))
        ));
        assert!(matches!(
            Plane { d: f64::NAN, ..w }.validate(),
            Err(PlaneError::NonFinite(_))
        ));
        assert!(matches!(
            Plane { sigma_d: -0.1, ..w }.validate(),
            Err(PlaneError::BadSigma(_))
        ));
        let mut bad = w;
        bad.extent.u = Vec3::new(1e5, 0.0, 0.0);
        assert!(bad.validate().is_err());
        assert!(
            Plane { d: 30.0, ..w }.validate().is_err(),
            "extent far off the plane"
        );
    }
}
