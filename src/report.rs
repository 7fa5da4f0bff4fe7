//! Static plots of a finished run as SVG: the paper's Fig. 4 (residuals with ±3σ of the
//! innovation and the points per line) and Fig. 5 (1σ of north, east, down and yaw), plus the
//! errors against truth. [`figures`] defines what each plot shows; [`svg`] only draws.

use crate::conventions::{ns_to_s, TimeNs};
use crate::eval::Scored;
use crate::replay::RunOutput;
use serde::Serialize;

/// One curve or point set.
#[derive(Debug, Clone, Serialize)]
pub struct Series {
    pub name: String,
    pub points: Vec<[f64; 2]>,
    pub color: &'static str,
    /// Dots instead of a line.
    pub dots: bool,
}

/// A panel: axes and series.
#[derive(Debug, Clone, Serialize)]
pub struct Panel {
    pub title: String,
    pub y_label: String,
    pub series: Vec<Series>,
}

/// A figure: panels stacked over a shared time axis.
#[derive(Debug, Clone, Serialize)]
pub struct Figure {
    pub name: String,
    pub title: String,
    pub panels: Vec<Panel>,
}

fn t(ns: TimeNs) -> f64 {
    ns_to_s(ns)
}

/// What each plot shows (shared with any live view).
pub mod figures {
    use super::*;

    fn series(name: &str, color: &'static str, dots: bool, points: Vec<[f64; 2]>) -> Series {
        Series {
            name: name.into(),
            points,
            color,
            dots,
        }
    }

    /// Fig. 4: LIDAR residuals (red) with ±3σ of the innovation S (blue), and points per line.
    pub fn residuals(out: &RunOutput) -> Figure {
        let (mut rphi, mut sphi, mut rrho, mut srho, mut npts) =
            (vec![], vec![], vec![], vec![], vec![]);
        for st in &out.lidar {
            for lr in &st.report.lines {
                if let (Some(r), Some(s)) = (lr.residual, lr.s) {
                    let x = t(st.t_ns);
                    rphi.push([x, r[0].to_degrees()]);
                    sphi.push([x, 3.0 * s[0].sqrt().to_degrees()]);
                    rrho.push([x, r[1]]);
                    srho.push([x, 3.0 * s[3].sqrt()]);
                    npts.push([x, st.lines[lr.line].n_points as f64]);
                }
            }
        }
        let neg = |v: &Vec<[f64; 2]>| v.iter().map(|p| [p[0], -p[1]]).collect::<Vec<_>>();
        Figure {
            name: "fig4_residuals".into(),
            title: "LIDAR residuals (red), ±3σ of the innovation (blue), points per line (Fig. 4)"
                .into(),
            panels: vec![
                Panel {
                    title: "φ residual".into(),
                    y_label: "deg".into(),
                    series: vec![
                        series("+3σ", "#2060c0", true, sphi.clone()),
                        series("−3σ", "#2060c0", true, neg(&sphi)),
                        series("r_φ", "#d02020", true, rphi),
                    ],
                },
                Panel {
                    title: "ρ residual".into(),
                    y_label: "m".into(),
                    series: vec![
                        series("+3σ", "#2060c0", true, srho.clone()),
                        series("−3σ", "#2060c0", true, neg(&srho)),
                        series("r_ρ", "#d02020", true, rrho),
                    ],
                },
                Panel {
                    title: "points per line".into(),
                    y_label: "points".into(),
                    series: vec![series("n", "#2060c0", true, npts)],
                },
            ],
        }
    }

    /// The figures' definitions without data (titles, panels, series, units, colours): what the
    /// live view fills from the running service, so page and report show the same plots.
    pub fn layouts() -> Vec<Figure> {
        vec![residuals(&RunOutput::default()), sigmas(&[])]
    }

    /// Fig. 5: the filter's 1σ of north, east, down and yaw.
    pub fn sigmas(scored: &[Scored]) -> Figure {
        let pick = |f: &dyn Fn(&Scored) -> f64| {
            scored.iter().map(|s| [t(s.t_ns), f(s)]).collect::<Vec<_>>()
        };
        Figure {
            name: "fig5_sigma".into(),
            title: "Standard deviation (1σ) of the estimated position and yaw (Fig. 5)".into(),
            panels: vec![
                Panel {
                    title: "north".into(),
                    y_label: "m".into(),
                    series: vec![series("σ_N", "#2060c0", false, pick(&|s| s.sigma.n_m))],
                },
                Panel {
                    title: "east".into(),
                    y_label: "m".into(),
                    series: vec![series("σ_E", "#2060c0", false, pick(&|s| s.sigma.e_m))],
                },
                Panel {
                    title: "down".into(),
                    y_label: "m".into(),
                    series: vec![series("σ_D", "#2060c0", false, pick(&|s| s.sigma.d_m))],
                },
                Panel {
                    title: "yaw".into(),
                    y_label: "deg".into(),
                    series: vec![series("σ_ψ", "#2060c0", false, pick(&|s| s.sigma.yaw_deg))],
                },
            ],
        }
    }

    /// Errors against truth: lateral, along track, down and yaw.
    pub fn errors(scored: &[Scored]) -> Figure {
        let pick = |f: &dyn Fn(&Scored) -> f64| {
            scored.iter().map(|s| [t(s.t_ns), f(s)]).collect::<Vec<_>>()
        };
        Figure {
            name: "errors".into(),
            title: "Errors against truth".into(),
            panels: vec![
                Panel {
                    title: "lateral".into(),
                    y_label: "m".into(),
                    series: vec![series("lateral", "#d02020", false, pick(&|s| s.lateral))],
                },
                Panel {
                    title: "along track".into(),
                    y_label: "m".into(),
                    series: vec![series("along", "#d02020", false, pick(&|s| s.along))],
                },
                Panel {
                    title: "down".into(),
                    y_label: "m".into(),
                    series: vec![series("down", "#d02020", false, pick(&|s| s.down))],
                },
                Panel {
                    title: "yaw".into(),
                    y_label: "deg".into(),
                    series: vec![series(
                        "yaw",
                        "#d02020",
                        false,
                        pick(&|s| s.yaw_err.to_degrees()),
                    )],
                },
            ],
        }
    }
}

/// Drawing a [`Figure`] as a standalone SVG document.
pub mod svg {
    use super::*;
    use std::fmt::Write;

    const W: f64 = 900.0;
    const PANEL_H: f64 = 170.0;
    const LEFT: f64 = 80.0;
    const RIGHT: f64 = 20.0;
    const TOP: f64 = 40.0;
    const GAP: f64 = 36.0;

    fn nice_ticks(lo: f64, hi: f64, n: usize) -> Vec<f64> {
        let span = (hi - lo).max(1e-12);
        let raw = span / n as f64;
        let mag = 10f64.powf(raw.log10().floor());
        let step = [1.0, 2.0, 5.0, 10.0]
            .iter()
            .map(|m| m * mag)
            .find(|s| *s >= raw)
            .unwrap_or(10.0 * mag);
        let mut v = (lo / step).ceil() * step;
        let mut out = Vec::new();
        while v <= hi + 1e-9 * span {
            out.push(v);
            v += step;
        }
        out
    }

    fn esc(s: &str) -> String {
        s.replace('&', "&amp;")
            .replace('<', "&lt;")
            .replace('>', "&gt;")
    }

    pub fn render(fig: &Figure) -> String {
        let h = TOP + fig.panels.len() as f64 * (PANEL_H + GAP) + 20.0;
        let (mut x0, mut x1) = (f64::INFINITY, f64::NEG_INFINITY);
        for p in &fig.panels {
            for s in &p.series {
                for q in &s.points {
                    x0 = x0.min(q[0]);
                    x1 = x1.max(q[0]);
                }
            }
        }
        if !x0.is_finite() {
            (x0, x1) = (0.0, 1.0);
        }
        if x1 <= x0 {
            x1 = x0 + 1.0;
        }
        let mut o = String::new();
        let _ = write!(
            o,
            r#"<svg xmlns="http://www.w3.org/2000/svg" width="{W}" height="{h}" viewBox="0 0 {W} {h}" font-family="sans-serif" font-size="12"><rect width="100%" height="100%" fill="white"/><text x="{}" y="22" font-size="15" text-anchor="middle">{}</text>"#,
            W / 2.0,
            esc(&fig.title)
        );
        for (k, p) in fig.panels.iter().enumerate() {
            let top = TOP + k as f64 * (PANEL_H + GAP);
            let (mut y0, mut y1) = (f64::INFINITY, f64::NEG_INFINITY);
            for s in &p.series {
                for q in &s.points {
                    if q[1].is_finite() {
                        y0 = y0.min(q[1]);
                        y1 = y1.max(q[1]);
                    }
                }
            }
            if !y0.is_finite() {
                (y0, y1) = (0.0, 1.0);
            }
            if y1 <= y0 {
                y1 = y0 + 1e-9_f64.max(y0.abs() * 0.1);
                y0 -= 1e-9_f64.max(y0.abs() * 0.1);
            }
            let pad = 0.05 * (y1 - y0);
            let (y0, y1) = (y0 - pad, y1 + pad);
            let px = |x: f64| LEFT + (x - x0) / (x1 - x0) * (W - LEFT - RIGHT);
            let py = |y: f64| top + PANEL_H - (y - y0) / (y1 - y0) * PANEL_H;
            let _ = write!(
                o,
                r##"<rect x="{LEFT}" y="{top}" width="{}" height="{PANEL_H}" fill="none" stroke="#888"/>"##,
                W - LEFT - RIGHT
            );
            let _ = write!(
                o,
                r#"<text x="{}" y="{}" font-weight="bold">{}</text>"#,
                LEFT + 6.0,
                top - 6.0,
                esc(&p.title)
            );
            let _ = write!(
                o,
                r#"<text x="14" y="{}" transform="rotate(-90 14 {})" text-anchor="middle">{}</text>"#,
                top + PANEL_H / 2.0,
                top + PANEL_H / 2.0,
                esc(&p.y_label)
            );
            for v in nice_ticks(y0, y1, 4) {
                let y = py(v);
                let _ = write!(
                    o,
                    r##"<line x1="{LEFT}" x2="{}" y1="{y}" y2="{y}" stroke="#eee"/><text x="{}" y="{}" text-anchor="end">{}</text>"##,
                    W - RIGHT,
                    LEFT - 4.0,
                    y + 4.0,
                    fmt(v)
                );
            }
            for v in nice_ticks(x0, x1, 8) {
                let x = px(v);
                let _ = write!(
                    o,
                    r##"<line x1="{x}" x2="{x}" y1="{top}" y2="{}" stroke="#eee"/><text x="{x}" y="{}" text-anchor="middle">{}</text>"##,
                    top + PANEL_H,
                    top + PANEL_H + 14.0,
                    fmt(v)
                );
            }
            for (si, s) in p.series.iter().enumerate() {
                if s.dots {
                    for q in s.points.iter().filter(|q| q[1].is_finite()) {
                        let _ = write!(
                            o,
                            r#"<circle cx="{:.1}" cy="{:.1}" r="1.6" fill="{}"/>"#,
                            px(q[0]),
                            py(q[1]),
                            s.color
                        );
                    }
                } else {
                    let pts: Vec<String> = s
                        .points
                        .iter()
                        .filter(|q| q[1].is_finite())
                        .map(|q| format!("{:.1},{:.1}", px(q[0]), py(q[1])))
                        .collect();
                    let _ = write!(
                        o,
                        r#"<polyline fill="none" stroke="{}" stroke-width="1.3" points="{}"/>"#,
                        s.color,
                        pts.join(" ")
                    );
                }
                let _ = write!(
                    o,
                    r#"<text x="{}" y="{}" fill="{}" text-anchor="end">{}</text>"#,
                    W - RIGHT - 6.0,
                    top + 14.0 + 14.0 * si as f64,
                    s.color,
                    esc(&s.name)
                );
            }
        }
        let _ = write!(
            o,
            r#"<text x="{}" y="{}" text-anchor="middle">time (s)</text></svg>"#,
            W / 2.0,
            h - 4.0
        );
        o
    }

    fn fmt(v: f64) -> String {
        if v == 0.0 {
            "0".into()
        } else if v.abs() >= 1e5 || v.abs() < 1e-3 {
            format!("{v:.3e}")
        } else {
            format!("{v:.3}")
                .trim_end_matches('0')
                .trim_end_matches('.')
                .to_string()
        }
    }
}

/// Write the figures of one run to `dir`; returns the files written.
pub fn write_all(
    dir: &std::path::Path,
    out: &RunOutput,
    scored: &[Scored],
) -> std::io::Result<Vec<std::path::PathBuf>> {
    std::fs::create_dir_all(dir)?;
    let mut files = Vec::new();
    for fig in [
        figures::residuals(out),
        figures::sigmas(scored),
        figures::errors(scored),
    ] {
        let p = dir.join(format!("{}.svg", fig.name));
        std::fs::write(&p, svg::render(&fig))?;
        files.push(p);
    }
    Ok(files)
}
