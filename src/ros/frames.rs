//! The `/tf_static` tree: rigid transforms between ROS frames (FLU, as REP-103 defines them),
//! resolved to the vehicle frame `base_link`. Conversion to FRD happens once, in the import, via
//! [`crate::conventions::ros`].

use crate::conventions::{Quat, Vec3};
use crate::ros::cdr::Transform;
use std::collections::HashMap;

/// `p_parent = q · p_child + t`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rigid {
    pub q: Quat,
    pub t: Vec3,
}

impl Rigid {
    pub fn identity() -> Rigid {
        Rigid {
            q: Quat::identity(),
            t: Vec3::zeros(),
        }
    }

    /// `self ∘ b`: b's child in self's parent.
    pub fn then(&self, b: &Rigid) -> Rigid {
        Rigid {
            q: self.q * b.q,
            t: self.q * b.t + self.t,
        }
    }

    pub fn inverse(&self) -> Rigid {
        let qi = self.q.inverse();
        Rigid {
            q: qi,
            t: -(qi * self.t),
        }
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FrameError {
    #[error("/tf_static has no chain from '{base}' to frame '{frame}'")]
    Missing { frame: String, base: String },
    #[error("/tf_static: the chain from '{base}' to '{frame}' loops")]
    Cycle { frame: String, base: String },
    #[error("/tf_static: transform '{parent}' → '{child}' is not finite or its rotation is not a unit quaternion")]
    Bad { parent: String, child: String },
}

/// Static transforms by child frame (a child has one parent in a tf tree).
#[derive(Debug, Clone, Default)]
pub struct Frames {
    by_child: HashMap<String, (String, Rigid)>,
}

impl Frames {
    pub fn add(&mut self, t: &Transform) -> Result<(), FrameError> {
        let bad = || FrameError::Bad {
            parent: t.parent.clone(),
            child: t.child.clone(),
        };
        let q = t.rotation.unit().ok_or_else(bad)?;
        if !t.translation.iter().all(|x| x.is_finite()) {
            return Err(bad());
        }
        self.by_child.insert(
            t.child.clone(),
            (
                t.parent.clone(),
                Rigid {
                    q,
                    t: t.translation,
                },
            ),
        );
        Ok(())
    }

    pub fn is_empty(&self) -> bool {
        self.by_child.is_empty()
    }

    /// `frame` in `base` (`p_base = q · p_frame + t`); an empty frame id means `base` itself.
    pub fn resolve(&self, base: &str, frame: &str) -> Result<Rigid, FrameError> {
        let mut acc = Rigid::identity();
        let mut at = frame;
        for _ in 0..64 {
            if at == base || at.is_empty() {
                return Ok(acc);
            }
            let Some((parent, t)) = self.by_child.get(at) else {
                return Err(FrameError::Missing {
                    frame: frame.to_string(),
                    base: base.to_string(),
                });
            };
            acc = t.then(&acc);
            at = parent;
        }
        Err(FrameError::Cycle {
            frame: frame.to_string(),
            base: base.to_string(),
        })
    }

    /// `b` in `a`, both resolved through `base`.
    pub fn between(&self, base: &str, a: &str, b: &str) -> Result<Rigid, FrameError> {
        Ok(self
            .resolve(base, a)?
            .inverse()
            .then(&self.resolve(base, b)?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ros::cdr::RawQuat;

    fn tf(parent: &str, child: &str, t: [f64; 3], yaw: f64) -> Transform {
        let q = Quat::from_euler_angles(0.0, 0.0, yaw);
        Transform {
            parent: parent.into(),
            child: child.into(),
            translation: Vec3::from(t),
            rotation: RawQuat([q.i, q.j, q.k, q.w]),
        }
    }

    #[test]
    fn chains_compose_parent_first_and_name_missing_frames() {
        let mut f = Frames::default();
        f.add(&tf(
            "base_link",
            "mount",
            [1.0, 0.0, 0.0],
            std::f64::consts::FRAC_PI_2,
        ))
        .unwrap();
        f.add(&tf("mount", "laser", [0.0, 2.0, 0.0], 0.0)).unwrap();
        // laser origin: mount's y (2 m) rotated 90° about z is −x in base, plus 1 m: (−1, 0, 0)
        let r = f.resolve("base_link", "laser").unwrap();
        assert!(
            (r.t - Vec3::new(-1.0, 0.0, 0.0)).norm() < 1e-12,
            "{:?}",
            r.t
        );
        // a point 1 m along laser x is along base y
        assert!((r.q * Vec3::x() - Vec3::y()).norm() < 1e-12);
        let back = f.between("base_link", "laser", "base_link").unwrap();
        assert!((back.then(&r).t).norm() < 1e-12);
        assert_eq!(
            f.resolve("base_link", "gps"),
            Err(FrameError::Missing {
                frame: "gps".into(),
                base: "base_link".into()
            })
        );
        f.add(&tf("laser", "mount", [0.0; 3], 0.0)).unwrap();
        assert!(matches!(
            f.resolve("base_link", "laser"),
            Err(FrameError::Cycle { .. })
        ));
    }
}
