//! A map's quality for the person deciding where it can be trusted (issue 13 §3): its planes
//! and façade length, the spread of its 1σ, where along a driven route both lateral and
//! along-track position are observable (two non-parallel walls in view: parallel façades alone
//! leave the along-track error unobserved, Sec. V-D), and against a truth map the errors and
//! their NEES under the map's own σ. Pure: the caller reads the files.

use super::plane::Plane;
use crate::conventions::Vec3;
use crate::stats::chi2_mean_band;
use nalgebra::Vector2;
use serde::{Deserialize, Serialize};

type Vec2 = Vector2<f64>;

/// What counts as in view and as the same surface.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ReportParams {
    /// A wall is in view within this range of the route (m): the scanner's.
    pub range_m: f64,
    /// Two walls are non-parallel when their azimuths differ by at least this (deg).
    pub min_angle_deg: f64,
    /// The route is judged every this many metres.
    pub route_step_m: f64,
    /// A built plane is a truth plane's within this azimuth (deg) and offset (m).
    pub match_azimuth_deg: f64,
    pub match_offset_m: f64,
    /// Truth façades at least this long count for completeness (m).
    pub min_facade_m: f64,
}

impl Default for ReportParams {
    fn default() -> Self {
        ReportParams {
            range_m: 40.0,
            min_angle_deg: 30.0,
            route_step_m: 1.0,
            match_azimuth_deg: 5.0,
            match_offset_m: 1.0,
            min_facade_m: 10.0,
        }
    }
}

/// Counts of a 1σ between bin edges (`counts[k]` for `edges[k] ≤ σ < edges[k + 1]`, the last
/// bin open).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Histogram {
    pub edges: Vec<f64>,
    pub counts: Vec<usize>,
}

impl Histogram {
    fn of(edges: &[f64], values: impl Iterator<Item = f64>) -> Histogram {
        let mut counts = vec![0; edges.len()];
        for v in values {
            let k = edges.iter().rposition(|e| v >= *e).unwrap_or(0);
            counts[k] += 1;
        }
        Histogram {
            edges: edges.to_vec(),
            counts,
        }
    }
}

/// How a point of the route sees the map.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum View {
    /// Two non-parallel walls in view: lateral and along-track observable.
    Observable,
    /// Walls in view, all parallel: lateral only.
    LateralOnly,
    /// No wall in view.
    Blind,
}

/// The route's share of each view.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Coverage {
    pub route_m: f64,
    pub samples: usize,
    pub observable: f64,
    pub lateral_only: f64,
    pub blind: f64,
}

/// The map against a truth map.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TruthComparison {
    /// Built planes with a truth plane, and without (phantoms).
    pub matched: usize,
    pub phantoms: usize,
    /// Truth façades ≥ `min_facade_m` in view of the route (all of them without a route), and
    /// those with a built plane.
    pub facades: usize,
    pub recovered: usize,
    pub rms_offset_m: f64,
    pub rms_azimuth_deg: f64,
    /// Mean of `(δd/σ_d)² + (δα/σ_n)²` over the matched planes with a σ, and its 95% band.
    pub nees: Option<f64>,
    pub nees_band: Option<[f64; 2]>,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MapReport {
    pub planes: usize,
    pub vertical: usize,
    pub facade_length_m: f64,
    pub sigma_d_m: Histogram,
    pub sigma_normal_deg: Histogram,
    pub coverage: Option<Coverage>,
    pub truth: Option<TruthComparison>,
}

/// σ_d bin edges (m) and σ_normal bin edges (deg).
const SIGMA_D_EDGES: [f64; 8] = [0.0, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5];
const SIGMA_N_EDGES: [f64; 7] = [0.0, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0];

/// The report, and each route sample with its view (for the plot).
pub fn report(
    planes: &[Plane],
    route: &[Vec3],
    truth: Option<&[Plane]>,
    p: &ReportParams,
) -> (MapReport, Vec<(Vec2, View)>) {
    let samples = resample(route, p.route_step_m);
    let walls = Walls::of(planes);
    let views: Vec<(Vec2, View)> = samples.iter().map(|q| (*q, walls.view(q, p))).collect();
    let r = MapReport {
        planes: planes.len(),
        vertical: planes.iter().filter(|x| x.vertical).count(),
        facade_length_m: walls.segs.iter().map(|s| (s.b - s.a).norm()).sum(),
        sigma_d_m: Histogram::of(&SIGMA_D_EDGES, planes.iter().map(|x| x.sigma_d)),
        sigma_normal_deg: Histogram::of(
            &SIGMA_N_EDGES,
            planes.iter().map(|x| x.sigma_normal.to_degrees()),
        ),
        coverage: (!samples.is_empty()).then(|| coverage(&views, p.route_step_m)),
        truth: truth.map(|t| compare(planes, t, &samples, p)),
    };
    (r, views)
}

/// Points every `step` metres along the route's ground track (interpolated between its rows,
/// which may be seconds apart).
fn resample(route: &[Vec3], step: f64) -> Vec<Vec2> {
    let mut out: Vec<Vec2> = route.first().map(|p| p.xy()).into_iter().collect();
    let mut left = step; // distance to the next sample
    for w in route.windows(2) {
        let (a, b) = (w[0].xy(), w[1].xy());
        let len = (b - a).norm();
        let mut at = left;
        while at <= len {
            out.push(a + (b - a) * (at / len));
            at += step;
        }
        left = at - len;
    }
    out
}

fn coverage(views: &[(Vec2, View)], step: f64) -> Coverage {
    let n = views.len();
    let share = |v: View| views.iter().filter(|x| x.1 == v).count() as f64 / n as f64;
    Coverage {
        route_m: n.saturating_sub(1) as f64 * step,
        samples: n,
        observable: share(View::Observable),
        lateral_only: share(View::LateralOnly),
        blind: share(View::Blind),
    }
}

/// A vertical plane's ground trace.
#[derive(Debug, Clone, Copy)]
struct Seg {
    a: Vec2,
    b: Vec2,
    /// Azimuth of the normal, folded to [0, π).
    azimuth: f64,
}

/// Vertical planes as ground traces: what blocks and what is seen.
struct Walls {
    segs: Vec<Seg>,
    /// Index of each segment's plane.
    of_plane: Vec<usize>,
}

impl Walls {
    fn of(planes: &[Plane]) -> Walls {
        let mut w = Walls {
            segs: Vec::new(),
            of_plane: Vec::new(),
        };
        for (k, p) in planes.iter().enumerate().filter(|(_, p)| p.vertical) {
            let (a, b) = (p.extent.origin.xy(), (p.extent.origin + p.extent.u).xy());
            let azimuth = p
                .normal
                .y
                .atan2(p.normal.x)
                .rem_euclid(std::f64::consts::PI);
            w.segs.push(Seg { a, b, azimuth });
            w.of_plane.push(k);
        }
        w
    }

    /// Segments within `range` of `q`.
    fn near(&self, q: &Vec2, range: f64) -> Vec<usize> {
        (0..self.segs.len())
            .filter(|&k| dist_to_seg(q, &self.segs[k]) <= range)
            .collect()
    }

    /// Segments of `near` of which some point within range is in line of sight of `q`.
    fn visible(&self, q: &Vec2, range: f64) -> Vec<usize> {
        let near = self.near(q, range);
        (near.iter().copied())
            .filter(|&k| sight_points(q, &self.segs[k], range).any(|s| self.clear(q, &s, k, &near)))
            .collect()
    }

    /// Nothing of `near` but segment `own` crosses the sight line `q → s`.
    fn clear(&self, q: &Vec2, s: &Vec2, own: usize, near: &[usize]) -> bool {
        near.iter()
            .filter(|&&j| j != own)
            .all(|&j| !crosses(q, s, &self.segs[j]))
    }

    fn view(&self, q: &Vec2, p: &ReportParams) -> View {
        let seen = self.visible(q, p.range_m);
        let min = p.min_angle_deg.to_radians();
        let az: Vec<f64> = seen.iter().map(|&k| self.segs[k].azimuth).collect();
        let apart = |a: f64, b: f64| {
            let d = (a - b).abs();
            d.min(std::f64::consts::PI - d) >= min
        };
        if az.iter().any(|a| az.iter().any(|b| apart(*a, *b))) {
            View::Observable
        } else if az.is_empty() {
            View::Blind
        } else {
            View::LateralOnly
        }
    }
}

fn dist_to_seg(q: &Vec2, s: &Seg) -> f64 {
    (q - closest(q, s)).norm()
}

fn closest(q: &Vec2, s: &Seg) -> Vec2 {
    let d = s.b - s.a;
    let t = ((q - s.a).dot(&d) / d.norm_squared().max(1e-12)).clamp(0.0, 1.0);
    s.a + d * t
}

/// Up to 5 points of the segment within `range` of `q`: its closest point and points spread
/// over the rest (a long façade is partly hidden more often than wholly).
fn sight_points<'a>(q: &'a Vec2, s: &'a Seg, range: f64) -> impl Iterator<Item = Vec2> + 'a {
    let c = closest(q, s);
    let pts = [0.05, 0.275, 0.5, 0.725, 0.95].map(|t| s.a + (s.b - s.a) * t);
    std::iter::once(c).chain(pts.into_iter().filter(move |p| (p - q).norm() <= range))
}

/// Does the open segment `p → q` properly cross segment `s` (touching at an end does not)?
fn crosses(p: &Vec2, q: &Vec2, s: &Seg) -> bool {
    let cross = |o: &Vec2, a: &Vec2, b: &Vec2| (a - o).perp(&(b - o));
    let (d1, d2) = (cross(&s.a, &s.b, p), cross(&s.a, &s.b, q));
    let (d3, d4) = (cross(p, q, &s.a), cross(p, q, &s.b));
    const EPS: f64 = 1e-9;
    ((d1 > EPS && d2 < -EPS) || (d1 < -EPS && d2 > EPS))
        && ((d3 > EPS && d4 < -EPS) || (d3 < -EPS && d4 > EPS))
}

/// A built plane's error against a truth plane: offset at the built plane's pivot (m) and
/// azimuth (rad), if they are the same surface (its centre on the truth's extent).
fn error_against(b: &Plane, t: &Plane, p: &ReportParams) -> Option<(f64, f64)> {
    let sign = t.normal.dot(&b.normal).signum();
    let n_t = t.normal * sign;
    let angle = n_t.dot(&b.normal).clamp(-1.0, 1.0).acos();
    if angle > p.match_azimuth_deg.to_radians() {
        return None;
    }
    // the offset at the built plane's pivot, about which its σ_normal is stated
    let offset = n_t.dot(&b.pivot()) - t.d * sign;
    let (s, _) = t.extent.coords(&b.extent.center());
    let margin = 2.0 / t.extent.u.norm().max(1e-9);
    let along = (-margin..=1.0 + margin).contains(&s);
    let azimuth = if b.vertical {
        n_t.cross(&b.normal).z.asin()
    } else {
        angle
    };
    (along && offset.abs() <= p.match_offset_m).then_some((offset, azimuth))
}

/// Match each built plane to its nearest truth plane; completeness over the truth façades in
/// view of the route (by the truth's own walls).
fn compare(built: &[Plane], truth: &[Plane], route: &[Vec2], p: &ReportParams) -> TruthComparison {
    let mut matched_truth = vec![false; truth.len()];
    let (mut n, mut sq_off, mut sq_az, mut nees, mut with_sigma) = (0, 0.0, 0.0, 0.0, 0);
    for b in built {
        let best = (truth.iter().enumerate())
            .filter_map(|(k, t)| error_against(b, t, p).map(|e| (k, e)))
            .min_by(|x, y| x.1 .0.abs().total_cmp(&y.1 .0.abs()));
        let Some((k, (off, az))) = best else { continue };
        matched_truth[k] = true;
        n += 1;
        sq_off += off * off;
        sq_az += az * az;
        if b.sigma_d > 0.0 && b.sigma_normal > 0.0 {
            nees += (off / b.sigma_d).powi(2) + (az / b.sigma_normal).powi(2);
            with_sigma += 1;
        }
    }
    let facades = facades_in_view(truth, route, p);
    let rms = |s: f64| if n > 0 { (s / n as f64).sqrt() } else { 0.0 };
    TruthComparison {
        matched: n,
        phantoms: built.len() - n,
        facades: facades.len(),
        recovered: facades.iter().filter(|&&k| matched_truth[k]).count(),
        rms_offset_m: rms(sq_off),
        rms_azimuth_deg: rms(sq_az).to_degrees(),
        nees: (with_sigma > 0).then(|| nees / with_sigma as f64),
        nees_band: (with_sigma > 0).then(|| {
            let (lo, hi) = chi2_mean_band(2.0, with_sigma, 0.95);
            [lo, hi]
        }),
    }
}

/// Truth façades at least `min_facade_m` long, in view of some route sample (every one without
/// a route).
fn facades_in_view(truth: &[Plane], route: &[Vec2], p: &ReportParams) -> Vec<usize> {
    let walls = Walls::of(truth);
    let long = |k: usize| (walls.segs[k].b - walls.segs[k].a).norm() >= p.min_facade_m;
    let mut seen = vec![route.is_empty(); walls.segs.len()];
    for q in route {
        for k in walls.visible(q, p.range_m) {
            seen[k] = true;
        }
    }
    (0..walls.segs.len())
        .filter(|&k| seen[k] && long(k))
        .map(|k| walls.of_plane[k])
        .collect()
}

/// The map as an SVG plan (north up): façades coloured by σ_d (green 5 mm or less, red 10 cm
/// or more, log scale), other planes grey, the truth's façades dashed under them, and the route
/// coloured by what it sees (green observable, orange lateral only, red blind).
pub fn svg(planes: &[Plane], truth: Option<&[Plane]>, views: &[(Vec2, View)]) -> String {
    let walls = Walls::of(planes);
    let truth_walls = truth.map(Walls::of);
    let frame = Frame::around(
        walls
            .segs
            .iter()
            .flat_map(|s| [s.a, s.b])
            .chain(views.iter().map(|v| v.0)),
    );
    let mut out = frame.header();
    if let Some(t) = &truth_walls {
        for s in &t.segs {
            out += &frame.line(s, "#999", 1.0, " stroke-dasharray=\"4 3\"");
        }
    }
    for (s, &k) in walls.segs.iter().zip(&walls.of_plane) {
        out += &frame.line(s, &sigma_colour(planes[k].sigma_d), 2.5, "");
    }
    for (q, v) in views {
        let c = match v {
            View::Observable => "#2a2",
            View::LateralOnly => "#e90",
            View::Blind => "#d22",
        };
        let (x, y) = frame.px(q);
        out += &format!("<circle cx=\"{x:.1}\" cy=\"{y:.1}\" r=\"1.2\" fill=\"{c}\"/>\n");
    }
    out += &frame.legend();
    out + "</svg>\n"
}

/// Colour of a σ_d: green at ≤ 5 mm to red at ≥ 10 cm, log scale; grey without a σ.
fn sigma_colour(sigma_d: f64) -> String {
    if !(sigma_d > 0.0) {
        return "#555".into();
    }
    let t = ((sigma_d / 0.005).ln() / (0.1f64 / 0.005).ln()).clamp(0.0, 1.0);
    let (r, g) = (
        (255.0 * t.min(0.5) * 2.0) as u8,
        (255.0 * (1.0 - t).min(0.5) * 2.0) as u8,
    );
    format!("#{r:02x}{g:02x}30")
}

/// North-up drawing frame: east → x, north → −y, scaled to 1200 px across.
struct Frame {
    min: Vec2,
    max: Vec2,
    scale: f64,
}

impl Frame {
    const WIDTH: f64 = 1200.0;
    const MARGIN: f64 = 20.0;

    fn around(points: impl Iterator<Item = Vec2>) -> Frame {
        let (mut min, mut max) = (Vec2::repeat(f64::INFINITY), Vec2::repeat(f64::NEG_INFINITY));
        for p in points {
            min = min.inf(&p);
            max = max.sup(&p);
        }
        if !(min.x <= max.x) {
            (min, max) = (Vec2::zeros(), Vec2::repeat(1.0));
        }
        let span = (max.y - min.y).max(max.x - min.x).max(1.0);
        Frame {
            min,
            max,
            scale: (Self::WIDTH - 2.0 * Self::MARGIN) / span,
        }
    }

    /// Pixel of a (north, east) point.
    fn px(&self, p: &Vec2) -> (f64, f64) {
        (
            Self::MARGIN + (p.y - self.min.y) * self.scale,
            Self::MARGIN + (self.max.x - p.x) * self.scale,
        )
    }

    fn header(&self) -> String {
        let w = 2.0 * Self::MARGIN + (self.max.y - self.min.y) * self.scale;
        let h = 2.0 * Self::MARGIN + (self.max.x - self.min.x) * self.scale + 60.0;
        format!("<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w:.0}\" height=\"{h:.0}\" viewBox=\"0 0 {w:.0} {h:.0}\">\n<rect width=\"100%\" height=\"100%\" fill=\"white\"/>\n")
    }

    fn line(&self, s: &Seg, colour: &str, width: f64, extra: &str) -> String {
        let ((x1, y1), (x2, y2)) = (self.px(&s.a), self.px(&s.b));
        format!("<line x1=\"{x1:.1}\" y1=\"{y1:.1}\" x2=\"{x2:.1}\" y2=\"{y2:.1}\" stroke=\"{colour}\" stroke-width=\"{width}\"{extra}/>\n")
    }

    fn legend(&self) -> String {
        let y = 2.0 * Self::MARGIN + (self.max.x - self.min.x) * self.scale + 20.0;
        let item = |x: f64, c: &str, t: &str| {
            format!("<rect x=\"{x}\" y=\"{:.0}\" width=\"14\" height=\"6\" fill=\"{c}\"/><text x=\"{}\" y=\"{y:.0}\" font-size=\"12\" font-family=\"sans-serif\">{t}</text>\n", y - 8.0, x + 18.0)
        };
        [
            item(Self::MARGIN, &sigma_colour(0.005), "σ_d ≤ 5 mm"),
            item(150.0, &sigma_colour(0.022), "σ_d 2 cm"),
            item(260.0, &sigma_colour(0.1), "σ_d ≥ 10 cm"),
            item(400.0, "#2a2", "route: two non-parallel walls in view"),
            item(680.0, "#e90", "parallel walls only"),
            item(840.0, "#d22", "no wall in view"),
        ]
        .concat()
    }
}
