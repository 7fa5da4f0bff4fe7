//! WGS84 geodesy: the one datum module. A [`Datum`] is the WGS84 origin of a map's local NED
//! frame G; GNSS fixes, building footprints and outputs in latitude/longitude all pass through
//! it (geodetic → ECEF → NED, exactly; no flat-earth approximation). Heights are ellipsoidal.

use crate::conventions::{Mat3, Vec3};
use serde::{Deserialize, Serialize};

/// WGS84 semi-major axis (m).
pub const WGS84_A: f64 = 6_378_137.0;
/// WGS84 flattening.
pub const WGS84_F: f64 = 1.0 / 298.257_223_563;

fn e2() -> f64 {
    WGS84_F * (2.0 - WGS84_F)
}

/// A geodetic position: latitude and longitude in degrees, ellipsoidal height in metres.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Geodetic {
    pub lat_deg: f64,
    pub lon_deg: f64,
    pub h_m: f64,
}

#[derive(Debug, Clone, thiserror::Error, PartialEq)]
pub enum GeoError {
    #[error("latitude {0}° outside [-90, 90]")]
    Latitude(f64),
    #[error("longitude {0}° outside [-180, 180]")]
    Longitude(f64),
    #[error("height {0} m is not finite or outside ±100 km of the ellipsoid")]
    Height(f64),
    #[error("datum mismatch: {0:?} vs {1:?}")]
    Mismatch(Geodetic, Geodetic),
}

impl Geodetic {
    pub fn new(lat_deg: f64, lon_deg: f64, h_m: f64) -> Result<Geodetic, GeoError> {
        let g = Geodetic {
            lat_deg,
            lon_deg,
            h_m,
        };
        g.validate()?;
        Ok(g)
    }

    pub fn validate(&self) -> Result<(), GeoError> {
        if !(self.lat_deg.abs() <= 90.0) {
            return Err(GeoError::Latitude(self.lat_deg));
        }
        if !(self.lon_deg.abs() <= 180.0) {
            return Err(GeoError::Longitude(self.lon_deg));
        }
        if !(self.h_m.abs() <= 1e5) {
            return Err(GeoError::Height(self.h_m));
        }
        Ok(())
    }

    /// Earth-centred, earth-fixed coordinates (m).
    pub fn to_ecef(&self) -> Vec3 {
        let (lat, lon) = (self.lat_deg.to_radians(), self.lon_deg.to_radians());
        let n = WGS84_A / (1.0 - e2() * lat.sin().powi(2)).sqrt();
        Vec3::new(
            (n + self.h_m) * lat.cos() * lon.cos(),
            (n + self.h_m) * lat.cos() * lon.sin(),
            (n * (1.0 - e2()) + self.h_m) * lat.sin(),
        )
    }

    /// From ECEF, by Bowring's initial value and Newton iterations on the latitude (converges
    /// to well below a micrometre within three iterations anywhere within ±100 km of the
    /// ellipsoid).
    pub fn from_ecef(p: &Vec3) -> Geodetic {
        let (a, e2) = (WGS84_A, e2());
        let b = a * (1.0 - WGS84_F);
        let ep2 = (a * a - b * b) / (b * b);
        let r = (p.x * p.x + p.y * p.y).sqrt();
        let lon = p.y.atan2(p.x);
        let th = (p.z * a).atan2(r * b);
        let mut lat = (p.z + ep2 * b * th.sin().powi(3)).atan2(r - e2 * a * th.cos().powi(3));
        let mut h = 0.0;
        for _ in 0..4 {
            let n = a / (1.0 - e2 * lat.sin().powi(2)).sqrt();
            h = if lat.cos().abs() > 1e-10 {
                r / lat.cos() - n
            } else {
                p.z.abs() / lat.sin().abs() - n * (1.0 - e2)
            };
            lat = p.z.atan2(r * (1.0 - e2 * n / (n + h)));
        }
        Geodetic {
            lat_deg: lat.to_degrees(),
            lon_deg: lon.to_degrees(),
            h_m: h,
        }
    }
}

/// The WGS84 origin of a local NED frame G, carried by every map file that is anchored on
/// Earth. `r_ned_ecef` maps ECEF vectors into NED at the origin.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Datum {
    pub origin: Geodetic,
}

impl Datum {
    pub fn new(origin: Geodetic) -> Result<Datum, GeoError> {
        origin.validate()?;
        Ok(Datum { origin })
    }

    /// Rotation ECEF → NED at the origin.
    pub fn r_ned_ecef(&self) -> Mat3 {
        let (lat, lon) = (
            self.origin.lat_deg.to_radians(),
            self.origin.lon_deg.to_radians(),
        );
        let (sl, cl, so, co) = (lat.sin(), lat.cos(), lon.sin(), lon.cos());
        Mat3::new(
            -sl * co,
            -sl * so,
            cl,
            -so,
            co,
            0.0,
            -cl * co,
            -cl * so,
            -sl,
        )
    }

    /// A geodetic position in the local NED frame G (m).
    pub fn to_ned(&self, g: &Geodetic) -> Vec3 {
        self.r_ned_ecef() * (g.to_ecef() - self.origin.to_ecef())
    }

    /// A point of G as a geodetic position.
    pub fn to_geodetic(&self, p_g: &Vec3) -> Geodetic {
        Geodetic::from_ecef(&(self.origin.to_ecef() + self.r_ned_ecef().transpose() * p_g))
    }

    /// Two maps or a map and a GNSS stream may be combined only on the same datum; datums within
    /// a millimetre of each other are the same.
    pub fn ensure_same(&self, other: &Datum) -> Result<(), GeoError> {
        if (self.origin.to_ecef() - other.origin.to_ecef()).norm() <= 1e-3 {
            Ok(())
        } else {
            Err(GeoError::Mismatch(self.origin, other.origin))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ecef_round_trip_everywhere() {
        for lat in [-89.9, -60.0, -33.9, 0.0, 12.5, 45.0, 51.48, 78.2, 90.0] {
            for lon in [-179.9, -73.97, 0.0, 10.0, 139.7] {
                for h in [-100.0, 0.0, 35.0, 8848.0] {
                    let g = Geodetic::new(lat, lon, h).unwrap();
                    let back = Geodetic::from_ecef(&g.to_ecef());
                    let d = back.to_ecef() - g.to_ecef();
                    assert!(d.norm() < 1e-6, "{g:?} -> {back:?}");
                    assert!((back.h_m - h).abs() < 1e-6, "{g:?} -> {back:?}");
                }
            }
        }
    }

    #[test]
    fn ecef_reference_values() {
        // The equator at the prime meridian is one semi-major axis along x; the pole is b along z.
        let p = Geodetic::new(0.0, 0.0, 0.0).unwrap().to_ecef();
        assert!((p - Vec3::new(WGS84_A, 0.0, 0.0)).norm() < 1e-9);
        let b = WGS84_A * (1.0 - WGS84_F);
        let p = Geodetic::new(90.0, 0.0, 0.0).unwrap().to_ecef();
        assert!((p - Vec3::new(0.0, 0.0, b)).norm() < 1e-6);
        assert!((b - 6_356_752.314_245).abs() < 1e-5);
    }

    #[test]
    fn ned_axes_point_north_east_down() {
        let d = Datum::new(Geodetic::new(37.0, -122.0, 10.0).unwrap()).unwrap();
        // a little north: +N; a little east: +E; higher: −D
        let n = d.to_ned(&Geodetic::new(37.0001, -122.0, 10.0).unwrap());
        assert!(n.x > 11.0 && n.y.abs() < 1e-6, "{n:?}");
        let e = d.to_ned(&Geodetic::new(37.0, -121.9999, 10.0).unwrap());
        assert!(e.y > 8.0 && e.x.abs() < 1e-3, "{e:?}");
        let u = d.to_ned(&Geodetic::new(37.0, -122.0, 20.0).unwrap());
        assert!((u - Vec3::new(0.0, 0.0, -10.0)).norm() < 1e-9, "{u:?}");
        let back = d.to_geodetic(&Vec3::new(123.0, -456.0, 7.0));
        assert!((d.to_ned(&back) - Vec3::new(123.0, -456.0, 7.0)).norm() < 1e-6);
    }

    #[test]
    fn refuses_bad_coordinates_and_other_datums() {
        assert!(Geodetic::new(91.0, 0.0, 0.0).is_err());
        assert!(Geodetic::new(f64::NAN, 0.0, 0.0).is_err());
        assert!(Geodetic::new(0.0, 181.0, 0.0).is_err());
        assert!(Geodetic::new(0.0, 0.0, f64::INFINITY).is_err());
        let a = Datum::new(Geodetic::new(37.0, -122.0, 0.0).unwrap()).unwrap();
        let b = Datum::new(Geodetic::new(37.00001, -122.0, 0.0).unwrap()).unwrap();
        assert!(a.ensure_same(&a).is_ok());
        assert!(matches!(a.ensure_same(&b), Err(GeoError::Mismatch(..))));
    }
}
