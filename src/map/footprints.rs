//! Building footprints (GeoJSON, RFC 7946) → a map of vertical planes anchored at a WGS84 datum.
//!
//! Each footprint ring (outer boundary and holes, of Polygons and MultiPolygons) is taken to
//! the map's frame G through [`crate::geo::Datum`] exactly, simplified (nearly collinear nodes
//! of one wall dropped), and every edge at least `min_edge_m` long becomes a vertical plane from
//! the ground (the ring's altitudes, or the datum's height) to the roof (`height` or
//! `building:levels`, or a default).
//!
//! Accuracy rule (the map's 1σ, Sec. V-A's map error): a footprint vertex is `σ_h` off
//! horizontally (per-feature property `accuracy_m`, else [`FootprintParams::accuracy_m`]).
//! The wall's offset gets `σ_d = σ_h` (a common shift of the whole outline, as from a
//! misregistered orthophoto, moves the wall by σ_h; independent vertex errors would give only
//! σ_h/√2 at its centre — the larger is stated). Its azimuth gets `σ_normal = √2 σ_h / L`
//! (independent errors of the two end vertices across an edge of length L), at most 0.5 rad.

use crate::geo::{Datum, GeoError, Geodetic};
use crate::map::store::{MapStore, StoreError};
use crate::map::Plane;
use ::geo::{Coord, LineString, Polygon, Simplify, Validation};
use geojson::{GeoJson, Geometry, JsonObject, Value};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// How footprints become planes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FootprintParams {
    /// Edges shorter than this (m) are not mapped: too short to give the extractor a line.
    pub min_edge_m: f64,
    /// Roof height above the ground when a feature has neither `height` nor `building:levels` (m).
    pub default_height_m: f64,
    /// Storey height for `building:levels` (m).
    pub level_height_m: f64,
    /// Default horizontal 1σ of a footprint vertex (m). 1 m: outlines traced from aerial
    /// imagery (OpenStreetMap, most city GIS layers) are typically a metre or more off; a
    /// surveyed cadastre should say `accuracy_m` (0.1–0.3 m) per feature or here.
    pub accuracy_m: f64,
    /// Nodes within this distance (m) of the line through their neighbours are dropped
    /// (Ramer–Douglas–Peucker), so a wall drawn with extra nodes stays one plane.
    pub simplify_m: f64,
    /// The first plane id; the rest follow in file order.
    pub first_id: u32,
}

impl Default for FootprintParams {
    fn default() -> Self {
        FootprintParams {
            min_edge_m: 3.0,
            default_height_m: 10.0,
            level_height_m: 3.0,
            accuracy_m: 1.0,
            simplify_m: 0.05,
            first_id: 1,
        }
    }
}

/// `map-import --geojson FILE --datum LAT,LON,H --out MAP.json`.
#[derive(Debug, Clone)]
pub struct ImportOpts {
    pub geojson: PathBuf,
    pub datum: Datum,
    pub out: PathBuf,
    pub params: FootprintParams,
}

/// Why a feature (or part of one) was not mapped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SkipReason {
    /// Point, LineString, GeometryCollection …: not a footprint.
    NotAPolygon,
    NoGeometry,
    /// A position that is not `[lon, lat(, h)]` with finite values in range.
    BadCoordinate,
    /// `height`, `building:levels` or `accuracy_m` present but not a positive number.
    BadProperty,
    /// Self-intersecting ring, a hole outside its shell, fewer than 3 distinct nodes …
    InvalidPolygon,
    /// Edge shorter than `min_edge_m`.
    ShortEdge,
    /// An edge longer than the map accepts (5 km).
    LongEdge,
}

/// Where a building's height came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum HeightSource {
    Height,
    Levels,
    Default,
}

/// What an import did, counted.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ImportSummary {
    pub features: usize,
    pub polygons: usize,
    pub rings: usize,
    pub planes: usize,
    /// Total length of the mapped walls (m).
    pub facade_length_m: f64,
    pub height_from: BTreeMap<HeightSource, usize>,
    pub skipped: BTreeMap<SkipReason, usize>,
}

#[derive(Debug, thiserror::Error)]
pub enum ImportError {
    #[error("{path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: not GeoJSON: {source}")]
    Parse {
        path: PathBuf,
        source: Box<geojson::Error>,
    },
    #[error("parameter {0} must be finite and > 0")]
    Param(&'static str),
    #[error("{path}: no footprint edge became a plane ({skipped:?})")]
    NoPlanes {
        path: PathBuf,
        skipped: BTreeMap<SkipReason, usize>,
    },
    #[error("{path}: {source}")]
    Write { path: PathBuf, source: StoreError },
}

/// Read the GeoJSON, make the planes, write the map (anchored at the datum).
pub fn import(opts: &ImportOpts) -> Result<ImportSummary, ImportError> {
    let text = std::fs::read_to_string(&opts.geojson).map_err(|source| ImportError::Read {
        path: opts.geojson.clone(),
        source,
    })?;
    let gj: GeoJson = text.parse().map_err(|e| ImportError::Parse {
        path: opts.geojson.clone(),
        source: Box::new(e),
    })?;
    let (planes, summary) = footprint_planes(&gj, &opts.datum, &opts.params)?;
    if planes.is_empty() {
        return Err(ImportError::NoPlanes {
            path: opts.geojson.clone(),
            skipped: summary.skipped,
        });
    }
    write_map(&opts.out, planes, opts.datum)?;
    Ok(summary)
}

fn write_map(out: &Path, planes: Vec<Plane>, datum: Datum) -> Result<(), ImportError> {
    MapStore::create_anchored(out, planes, Some(datum)).map_err(|source| ImportError::Write {
        path: out.to_path_buf(),
        source,
    })?;
    Ok(())
}

fn check_params(p: &FootprintParams) -> Result<(), ImportError> {
    let positive = |v: f64, name| {
        if v.is_finite() && v > 0.0 {
            Ok(())
        } else {
            Err(ImportError::Param(name))
        }
    };
    positive(p.min_edge_m, "min_edge_m")?;
    positive(p.default_height_m, "default_height_m")?;
    positive(p.level_height_m, "level_height_m")?;
    positive(p.accuracy_m, "accuracy_m")?;
    positive(p.simplify_m, "simplify_m")
}

/// The planes of every footprint in `gj`, in file order, with what was skipped and why.
pub fn footprint_planes(
    gj: &GeoJson,
    datum: &Datum,
    params: &FootprintParams,
) -> Result<(Vec<Plane>, ImportSummary), ImportError> {
    check_params(params)?;
    let mut b = Builder {
        datum,
        params,
        planes: Vec::new(),
        summary: ImportSummary::default(),
    };
    match gj {
        GeoJson::FeatureCollection(fc) => {
            for f in &fc.features {
                b.feature(f.geometry.as_ref(), f.properties.as_ref());
            }
        }
        GeoJson::Feature(f) => b.feature(f.geometry.as_ref(), f.properties.as_ref()),
        GeoJson::Geometry(g) => b.feature(Some(g), None),
    }
    Ok((b.planes, b.summary))
}

/// A building's vertical extent and accuracy, from its properties.
#[derive(Debug, Clone, Copy)]
struct BuildingProps {
    height_m: f64,
    accuracy_m: f64,
}

struct Builder<'a> {
    datum: &'a Datum,
    params: &'a FootprintParams,
    planes: Vec<Plane>,
    summary: ImportSummary,
}

impl Builder<'_> {
    fn skip(&mut self, why: SkipReason) {
        *self.summary.skipped.entry(why).or_default() += 1;
    }

    fn feature(&mut self, geometry: Option<&Geometry>, props: Option<&JsonObject>) {
        self.summary.features += 1;
        let Some(g) = geometry else {
            return self.skip(SkipReason::NoGeometry);
        };
        let polygons: Vec<&Vec<Vec<Vec<f64>>>> = match &g.value {
            Value::Polygon(p) => vec![p],
            Value::MultiPolygon(ps) => ps.iter().collect(),
            _ => return self.skip(SkipReason::NotAPolygon),
        };
        let Some((building, source)) = self.building_props(props) else {
            return self.skip(SkipReason::BadProperty);
        };
        *self.summary.height_from.entry(source).or_default() += 1;
        for rings in polygons {
            self.polygon(rings, building);
        }
    }

    fn building_props(&self, props: Option<&JsonObject>) -> Option<(BuildingProps, HeightSource)> {
        let get = |key: &str| props.and_then(|p| p.get(key));
        let (height_m, source) = if let Some(h) = get("height") {
            (positive_number(h)?, HeightSource::Height)
        } else if let Some(l) = get("building:levels") {
            (
                positive_number(l)? * self.params.level_height_m,
                HeightSource::Levels,
            )
        } else {
            (self.params.default_height_m, HeightSource::Default)
        };
        let accuracy_m = match get("accuracy_m") {
            Some(a) => positive_number(a)?,
            None => self.params.accuracy_m,
        };
        Some((
            BuildingProps {
                height_m,
                accuracy_m,
            },
            source,
        ))
    }

    /// One polygon: its rings in G, checked as a polygon, then each ring's edges as walls.
    fn polygon(&mut self, rings: &[Vec<Vec<f64>>], building: BuildingProps) {
        self.summary.polygons += 1;
        let mut local = Vec::with_capacity(rings.len());
        for ring in rings {
            match self.ring_to_g(ring) {
                Some(r) => local.push(r),
                None => return self.skip(SkipReason::BadCoordinate),
            }
        }
        let Some((shell, holes)) = local.split_first() else {
            return self.skip(SkipReason::InvalidPolygon);
        };
        let poly = Polygon::new(ne_line(shell), holes.iter().map(|h| ne_line(h)).collect());
        if !poly.is_valid() {
            return self.skip(SkipReason::InvalidPolygon);
        }
        let simple = poly.simplify(self.params.simplify_m);
        let ground = RingGround::of(&local);
        for ring in std::iter::once(simple.exterior()).chain(simple.interiors()) {
            self.summary.rings += 1;
            self.ring_walls(ring, &ground, building);
        }
    }

    /// Positions `[lon, lat(, h)]` → points of G (north, east, down); `h` absent: the datum's.
    fn ring_to_g(&self, ring: &[Vec<f64>]) -> Option<Vec<[f64; 3]>> {
        ring.iter()
            .map(|pos| {
                let (lon, lat) = (*pos.first()?, *pos.get(1)?);
                let h = pos.get(2).copied().unwrap_or(self.datum.origin.h_m);
                let g = Geodetic::new(lat, lon, h).ok()?;
                let p = self.datum.to_ned(&g);
                Some([p.x, p.y, p.z])
            })
            .collect()
    }

    /// Each edge of a closed ring long enough → a vertical wall from `ground` up by the height.
    fn ring_walls(&mut self, ring: &LineString<f64>, ground: &RingGround, b: BuildingProps) {
        for edge in ring.lines() {
            let (a, c) = ([edge.start.x, edge.start.y], [edge.end.x, edge.end.y]);
            let len = (c[0] - a[0]).hypot(c[1] - a[1]);
            if len < self.params.min_edge_m {
                self.skip(SkipReason::ShortEdge);
                continue;
            }
            if len > crate::map::plane::MAX_EDGE_M {
                self.skip(SkipReason::LongEdge);
                continue;
            }
            let down_bottom = 0.5 * (ground.at(a) + ground.at(c));
            let id = self.params.first_id + self.planes.len() as u32;
            let wall = Plane::vertical_wall(id, a, c, down_bottom - b.height_m, down_bottom);
            self.planes.push(Plane {
                sigma_d: b.accuracy_m,
                sigma_normal: (std::f64::consts::SQRT_2 * b.accuracy_m / len).min(0.5),
                ..wall
            });
            self.summary.planes += 1;
            self.summary.facade_length_m += len;
        }
    }
}

/// The ground's down coordinate at a polygon's nodes: simplification keeps a subset of them, so
/// each kept node is looked up by position (the altitude written for the nearest input node).
struct RingGround {
    nodes: Vec<[f64; 3]>,
}

impl RingGround {
    fn of(rings: &[Vec<[f64; 3]>]) -> RingGround {
        RingGround {
            nodes: rings.iter().flatten().copied().collect(),
        }
    }

    fn at(&self, ne: [f64; 2]) -> f64 {
        self.nodes
            .iter()
            .min_by(|p, q| {
                let dp = (p[0] - ne[0]).hypot(p[1] - ne[1]);
                let dq = (q[0] - ne[0]).hypot(q[1] - ne[1]);
                dp.total_cmp(&dq)
            })
            .map_or(0.0, |p| p[2])
    }
}

fn ne_line(ring: &[[f64; 3]]) -> LineString<f64> {
    LineString::new(ring.iter().map(|p| Coord { x: p[0], y: p[1] }).collect())
}

/// A JSON number or numeric string ("12", "12.5 m"), finite and > 0.
fn positive_number(v: &serde_json::Value) -> Option<f64> {
    let x = match v {
        serde_json::Value::Number(n) => n.as_f64()?,
        serde_json::Value::String(s) => s.trim().trim_end_matches('m').trim().parse().ok()?,
        _ => return None,
    };
    (x.is_finite() && x > 0.0).then_some(x)
}

/// Parse `LAT,LON,H` (degrees, degrees, m) into a datum.
pub fn parse_datum(s: &str) -> Result<Datum, DatumArgError> {
    let parts: Vec<f64> = s
        .split(',')
        .map(|p| p.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|_| DatumArgError::Syntax(s.to_string()))?;
    let [lat, lon, h] = parts[..] else {
        return Err(DatumArgError::Syntax(s.to_string()));
    };
    Ok(Datum::new(Geodetic::new(lat, lon, h)?)?)
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DatumArgError {
    #[error("datum '{0}': expected LAT,LON,H (degrees, degrees, metres)")]
    Syntax(String),
    #[error("datum: {0}")]
    Range(#[from] GeoError),
}

#[cfg(test)]
mod tests {
    use super::*;

    fn datum() -> Datum {
        parse_datum("48.137, 11.575, 520").unwrap()
    }

    /// A square building of side `s` metres, north-east of the datum, as GeoJSON text.
    fn square(props: &str, holes: bool) -> String {
        let d = datum();
        let at = |n: f64, e: f64| {
            let g = d.to_geodetic(&crate::conventions::Vec3::new(n, e, 0.0));
            format!("[{:.12},{:.12}]", g.lon_deg, g.lat_deg)
        };
        let outer = format!(
            "[{},{},{},{},{}]",
            at(0.0, 0.0),
            at(0.0, 20.0),
            at(20.0, 20.0),
            at(20.0, 0.0),
            at(0.0, 0.0)
        );
        let hole = format!(
            "[{},{},{},{},{}]",
            at(5.0, 5.0),
            at(15.0, 5.0),
            at(15.0, 15.0),
            at(5.0, 15.0),
            at(5.0, 5.0)
        );
        let rings = if holes {
            format!("[{outer},{hole}]")
        } else {
            format!("[{outer}]")
        };
        format!(
            r#"{{"type":"Feature","properties":{props},"geometry":{{"type":"Polygon","coordinates":{rings}}}}}"#
        )
    }

    fn planes(text: &str) -> (Vec<Plane>, ImportSummary) {
        let gj: GeoJson = text.parse().unwrap();
        footprint_planes(&gj, &datum(), &FootprintParams::default()).unwrap()
    }

    #[test]
    fn a_square_with_a_courtyard_gives_eight_walls() {
        let (p, s) = planes(&square(r#"{"building:levels":"4"}"#, true));
        assert_eq!((p.len(), s.rings), (8, 2));
        assert_eq!(s.height_from[&HeightSource::Levels], 1);
        for w in &p {
            w.validate().unwrap();
            assert!((w.extent.v.z + 12.0).abs() < 1e-9, "4 levels × 3 m");
            assert!((w.sigma_d - 1.0).abs() < 1e-12);
        }
        assert!(
            (s.facade_length_m - 120.0).abs() < 1e-4,
            "{}",
            s.facade_length_m
        );
        let ids: Vec<u32> = p.iter().map(|w| w.id).collect();
        assert_eq!(ids, (1..=8).collect::<Vec<_>>());
    }

    #[test]
    fn heights_accuracy_and_bad_properties() {
        let (p, s) = planes(&square(r#"{"height":"25 m","accuracy_m":0.2}"#, false));
        assert_eq!(s.height_from[&HeightSource::Height], 1);
        assert!(p.iter().all(|w| (w.extent.v.z + 25.0).abs() < 1e-9));
        assert!(p.iter().all(|w| (w.sigma_d - 0.2).abs() < 1e-12));
        let sn = std::f64::consts::SQRT_2 * 0.2 / 20.0;
        assert!(p.iter().all(|w| (w.sigma_normal - sn).abs() < 1e-9));
        let (p, s) = planes(&square("{}", false));
        assert_eq!(s.height_from[&HeightSource::Default], 1);
        assert!(p.iter().all(|w| (w.extent.v.z + 10.0).abs() < 1e-9));
        for bad in [
            r#"{"height":-3}"#,
            r#"{"height":"tall"}"#,
            r#"{"accuracy_m":0}"#,
        ] {
            let (p, s) = planes(&square(bad, false));
            assert!(
                p.is_empty() && s.skipped[&SkipReason::BadProperty] == 1,
                "{bad}"
            );
        }
    }

    #[test]
    fn bad_geometries_are_counted_not_fatal() {
        let bow = r#"{"type":"Polygon","coordinates":[[[11.575,48.137],[11.576,48.138],[11.576,48.137],[11.575,48.138],[11.575,48.137]]]}"#;
        let (p, s) = planes(bow);
        assert!(p.is_empty() && s.skipped[&SkipReason::InvalidPolygon] == 1);
        let far = r#"{"type":"Polygon","coordinates":[[[11.575,48.137],[11.576,95.0],[11.577,48.137],[11.575,48.137]]]}"#;
        assert_eq!(planes(far).1.skipped[&SkipReason::BadCoordinate], 1);
        let pt = r#"{"type":"Point","coordinates":[11.575,48.137]}"#;
        assert_eq!(planes(pt).1.skipped[&SkipReason::NotAPolygon], 1);
        assert!("{not json".parse::<GeoJson>().is_err());
    }

    #[test]
    fn datum_arguments() {
        assert!(parse_datum("48.1,11.5,500").is_ok());
        assert!(matches!(
            parse_datum("48.1,11.5"),
            Err(DatumArgError::Syntax(_))
        ));
        assert!(matches!(
            parse_datum("a,b,c"),
            Err(DatumArgError::Syntax(_))
        ));
        assert!(matches!(
            parse_datum("98,11.5,0"),
            Err(DatumArgError::Range(_))
        ));
    }
}
