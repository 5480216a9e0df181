//! `mbmpc report DIR [DIR ...]`: figures (PNG and SVG, plotters with an embedded DejaVu
//! font, so nothing depends on the system's font libraries) and the thesis' comparison
//! tables from run directories.
//!
//! One run: `iterations` (state cost and success rate per iteration, thesis Figs.
//! 4.9–4.15), `cost_prediction` (state cost and prediction error, Figs. 4.4, 4.6, 4.8),
//! `episodes` (inputs, the task's main state variables and cost per step for episode 0
//! of the first and last iteration, Figs. 4.3, 4.5, 4.7) and `summary.md`. Several runs:
//! the methods overlaid (`compare_iterations`, `compare_prediction`), runs of one method
//! (seeds) drawn as mean with a ±σ band, and `summary.md` with Tables 4.1–4.3 per method.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::sync::Once;

use plotters::coord::Shift;
use plotters::prelude::*;

use crate::config::Config;
use crate::dataset;
use crate::task::Success;

/// Why a report could not be made.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {source}")]
    Csv { path: PathBuf, source: csv::Error },
    #[error("{path}: {why}")]
    Data { path: PathBuf, why: String },
    #[error("drawing {path}: {why}")]
    Draw { path: PathBuf, why: String },
    #[error(transparent)]
    Dataset(#[from] dataset::DatasetError),
}

/// One row of iterations.csv (the columns the report uses).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct IterRow {
    pub iteration: i32,
    pub episodes: f64,
    pub successes: f64,
    pub state_cost: f64,
    pub input_cost: f64,
    pub compute_ms_mean: f64,
    pub compute_ms_std: f64,
    /// The slowest planning step of the iteration (NaN when the column is absent).
    pub compute_ms_max: f64,
    pub prediction_error: f64,
    pub prediction_error_horizon: f64,
}

/// What the report knows of one run directory.
#[derive(Debug, Clone)]
pub struct RunData {
    pub dir: PathBuf,
    /// The method's name: DIR/label if present (written by `mbmpc sweep`), else the
    /// planner kind. Runs with one label are seeds of one method.
    pub label: String,
    pub config: Option<Config>,
    pub iterations: Vec<IterRow>,
    /// How the learning episodes ended, for a `points_near` task with a data set.
    pub endings: Option<Endings>,
}

/// Reads a run directory's config.toml (if it loads) and iterations.csv.
pub fn load_run(dir: &Path) -> Result<RunData, ReportError> {
    let config = crate::config::load(&dir.join("config.toml"), &[])
        .ok()
        .map(|l| l.config);
    let iterations = read_iterations(&dir.join("iterations.csv"))?;
    let label = std::fs::read_to_string(dir.join("label"))
        .ok()
        .map(|s| s.trim().to_string())
        .filter(|s| !s.is_empty())
        .or_else(|| config.as_ref().map(|c| c.planner.kind_name().to_string()))
        .unwrap_or_else(|| {
            dir.file_name()
                .map_or("run".into(), |n| n.to_string_lossy().into_owned())
        });
    let endings = match &config {
        Some(cfg) if matches!(cfg.task.success, Success::PointsNear { .. }) => {
            let data = dir.join("dataset.csv");
            if !data.exists() {
                None
            } else {
                // The endings are one section of the summary: a data set that cannot be
                // read leaves them out (the episode figure, which needs it, reports it).
                match dataset::read_rows(&data, cfg.state_dim(), cfg.action_dim()) {
                    Ok(rows) => endings(&rows, &cfg.task),
                    Err(e) => {
                        eprintln!("report: {e}: the episode endings of this run are left out");
                        None
                    }
                }
            }
        }
        _ => None,
    };
    Ok(RunData {
        dir: dir.to_path_buf(),
        label,
        config,
        iterations,
        endings,
    })
}

/// Reads iterations.csv by column name.
pub fn read_iterations(path: &Path) -> Result<Vec<IterRow>, ReportError> {
    let csv_err = |source| ReportError::Csv {
        path: path.to_path_buf(),
        source,
    };
    let mut r = csv::Reader::from_path(path).map_err(csv_err)?;
    let hdr = r.headers().map_err(csv_err)?.clone();
    let col = |name: &str| hdr.iter().position(|h| h == name);
    let need = |name: &str| {
        col(name).ok_or_else(|| ReportError::Data {
            path: path.to_path_buf(),
            why: format!("no column `{name}`"),
        })
    };
    let (ci, ce, cs, csc, cic) = (
        need("iteration")?,
        need("episodes")?,
        need("successes")?,
        need("state_cost")?,
        need("input_cost")?,
    );
    let (cm, csd, cmx, cp, cph) = (
        col("compute_ms_mean"),
        col("compute_ms_std"),
        col("compute_ms_max"),
        col("prediction_error"),
        col("prediction_error_horizon"),
    );
    let mut out = Vec::new();
    for rec in r.records() {
        let rec = rec.map_err(csv_err)?;
        let f = |c: Option<usize>| {
            c.and_then(|c| rec.get(c))
                .and_then(|v| v.trim().parse::<f64>().ok())
                .unwrap_or(f64::NAN)
        };
        out.push(IterRow {
            iteration: f(Some(ci)) as i32,
            episodes: f(Some(ce)),
            successes: f(Some(cs)),
            state_cost: f(Some(csc)),
            input_cost: f(Some(cic)),
            compute_ms_mean: f(cm),
            compute_ms_std: f(csd),
            compute_ms_max: f(cmx),
            prediction_error: f(cp),
            prediction_error_horizon: f(cph),
        });
    }
    Ok(out)
}

// ---------------------------------------------------------------------------------------
// Figures as data, drawn by one generic function for both backends.

/// (x, y) points of a line.
type Points = Vec<(f64, f64)>;
/// (x, low, high) of a band.
type Band = Vec<(f64, f64, f64)>;

/// A line on a panel; `band` is (x, low, high) drawn as a shaded area.
#[derive(Debug, Clone)]
struct Series {
    label: String,
    color: RGBColor,
    points: Vec<(f64, f64)>,
    band: Vec<(f64, f64, f64)>,
    markers: bool,
}

#[derive(Debug, Clone)]
struct Panel {
    title: String,
    x_desc: String,
    y_desc: String,
    /// Logarithmic y axis (non-positive values are left out).
    log_y: bool,
    /// Fixed y range (linear axes only).
    y_range: Option<(f64, f64)>,
    /// Integer x axis (iterations): whole-number labels, half a unit of margin.
    x_int: bool,
    /// The x axis starts at 0 (time).
    x_from_zero: bool,
    /// Legend in the lower right corner (else the upper right).
    legend_low: bool,
    series: Vec<Series>,
}

#[derive(Debug, Clone)]
struct Figure {
    title: String,
    rows: usize,
    cols: usize,
    size: (u32, u32),
    panels: Vec<Panel>,
}

const COLORS: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(23, 190, 207),
];

fn color(i: usize) -> RGBColor {
    COLORS[i % COLORS.len()]
}

static FONT: Once = Once::new();

/// Registers the embedded DejaVu Sans as plotters' "sans-serif".
fn register_font() {
    FONT.call_once(|| {
        let _ = plotters::style::register_font(
            "sans-serif",
            FontStyle::Normal,
            dejavu::sans::regular(),
        );
        let _ = plotters::style::register_font("sans-serif", FontStyle::Bold, dejavu::sans::bold());
    });
}

/// Writes `stem.png` and `stem.svg` in `dir`; returns the paths.
fn save(fig: &Figure, dir: &Path, stem: &str) -> Result<Vec<PathBuf>, ReportError> {
    register_font();
    let png = dir.join(format!("{stem}.png"));
    let svg = dir.join(format!("{stem}.svg"));
    {
        let root = BitMapBackend::new(&png, fig.size).into_drawing_area();
        draw_figure(&root, fig).map_err(|why| ReportError::Draw {
            path: png.clone(),
            why,
        })?;
        root.present().map_err(|e| ReportError::Draw {
            path: png.clone(),
            why: e.to_string(),
        })?;
    }
    {
        let root = SVGBackend::new(&svg, fig.size).into_drawing_area();
        draw_figure(&root, fig).map_err(|why| ReportError::Draw {
            path: svg.clone(),
            why,
        })?;
        root.present().map_err(|e| ReportError::Draw {
            path: svg.clone(),
            why: e.to_string(),
        })?;
    }
    Ok(vec![png, svg])
}

fn draw_figure<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    fig: &Figure,
) -> Result<(), String>
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE).map_err(|e| e.to_string())?;
    let body = root
        .titled(
            &fig.title,
            ("sans-serif", 26).into_font().style(FontStyle::Bold),
        )
        .map_err(|e| e.to_string())?;
    let areas = body.split_evenly((fig.rows, fig.cols));
    for (area, panel) in areas.iter().zip(&fig.panels) {
        draw_panel(area, panel)?;
    }
    Ok(())
}

/// "1e-3" style labels for a log10 axis.
fn pow10_label(v: f64) -> String {
    let p = 10f64.powf(v);
    if (v - v.round()).abs() < 1e-9 {
        let e = v.round() as i32;
        match e {
            0 => "1".into(),
            1 => "10".into(),
            2 => "100".into(),
            _ => format!("1e{e}"),
        }
    } else {
        format!("{p:.1e}")
    }
}

/// A tick label with as many decimals as the axis' span needs ("0" for what is zero at
/// that resolution).
fn linear_label(v: f64, span: f64) -> String {
    let span = span.abs().max(1e-300);
    if v.abs() < span * 1e-6 {
        return "0".into();
    }
    if !(1e-4..1e6).contains(&span) {
        return format!("{v:.1e}");
    }
    let decimals = (1.0 - span.log10().floor()).clamp(0.0, 8.0) as usize;
    format!("{v:.decimals$}")
}

fn draw_panel<DB: DrawingBackend>(area: &DrawingArea<DB, Shift>, p: &Panel) -> Result<(), String>
where
    DB::ErrorType: 'static,
{
    let tr = |y: f64| -> Option<f64> {
        if !y.is_finite() {
            None
        } else if p.log_y {
            (y > 0.0).then(|| y.log10())
        } else {
            Some(y)
        }
    };
    let mut xs: Vec<f64> = Vec::new();
    let mut ys: Vec<f64> = Vec::new();
    for s in &p.series {
        for &(x, y) in &s.points {
            if let (true, Some(y)) = (x.is_finite(), tr(y)) {
                xs.push(x);
                ys.push(y);
            }
        }
        for &(x, lo, hi) in &s.band {
            for v in [lo, hi] {
                if let (true, Some(y)) = (x.is_finite(), tr(v)) {
                    xs.push(x);
                    ys.push(y);
                }
            }
        }
    }
    let minmax = |v: &[f64]| {
        v.iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &x| {
                (a.min(x), b.max(x))
            })
    };
    let (mut x0, mut x1) = minmax(&xs);
    if !x0.is_finite() {
        (x0, x1) = (0.0, 1.0);
    }
    if p.x_from_zero {
        x0 = x0.min(0.0);
    }
    if p.x_int {
        x0 -= 0.4;
        x1 += 0.4;
    } else if x1 - x0 < 1e-12 {
        x0 -= 0.5;
        x1 += 0.5;
    }
    let (mut y0, mut y1) = minmax(&ys);
    if !y0.is_finite() {
        (y0, y1) = (0.0, 1.0);
    }
    if p.log_y {
        y0 = y0.floor();
        y1 = y1.ceil();
        if y1 - y0 < 1.0 {
            y1 = y0 + 1.0;
        }
    } else if let Some((a, b)) = p.y_range {
        (y0, y1) = (a, b);
    } else {
        let pad = ((y1 - y0) * 0.05).max(1e-9);
        if y1 - y0 < 1e-12 {
            y0 -= 1.0;
            y1 += 1.0;
        } else {
            y0 -= pad;
            y1 += pad;
        }
    }
    let mut chart = ChartBuilder::on(area)
        .caption(&p.title, ("sans-serif", 20))
        .margin(12)
        .x_label_area_size(48)
        .y_label_area_size(78)
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(|e| e.to_string())?;
    let decades = (y1 - y0).round() as usize + 1;
    let log_y = p.log_y;
    let span = y1 - y0;
    let y_fmt = move |v: &f64| {
        if log_y {
            pow10_label(*v)
        } else {
            linear_label(*v, span)
        }
    };
    let x_int = p.x_int;
    let x_span = x1 - x0;
    let x_fmt = move |v: &f64| {
        if x_int {
            if (v - v.round()).abs() < 1e-6 {
                format!("{}", v.round() as i64)
            } else {
                String::new()
            }
        } else {
            linear_label(*v, x_span)
        }
    };
    let mut mesh = chart.configure_mesh();
    mesh.x_label_formatter(&x_fmt);
    if x_int {
        let n = (x1 - x0).floor() as usize + 1;
        mesh.x_labels(n.clamp(2, 25));
    }
    mesh.x_desc(p.x_desc.as_str())
        .y_desc(p.y_desc.as_str())
        .label_style(("sans-serif", 15))
        .axis_desc_style(("sans-serif", 17))
        .y_label_formatter(&y_fmt)
        .light_line_style(WHITE.mix(0.0));
    if log_y && decades <= 12 {
        mesh.y_labels(decades);
    }
    mesh.draw().map_err(|e| e.to_string())?;
    let mut any_label = false;
    for s in &p.series {
        if !s.band.is_empty() {
            let mut poly: Vec<(f64, f64)> = Vec::new();
            for &(x, _, hi) in &s.band {
                poly.push((x, tr(hi).unwrap_or(y1).clamp(y0, y1)));
            }
            for &(x, lo, _) in s.band.iter().rev() {
                poly.push((x, tr(lo).unwrap_or(y0).clamp(y0, y1)));
            }
            chart
                .draw_series(std::iter::once(Polygon::new(
                    poly,
                    s.color.mix(0.2).filled(),
                )))
                .map_err(|e| e.to_string())?;
        }
        let pts: Vec<(f64, f64)> = s
            .points
            .iter()
            .filter_map(|&(x, y)| tr(y).map(|y| (x, y)))
            .collect();
        let style = s.color.stroke_width(2);
        let drawn = chart
            .draw_series(LineSeries::new(pts.clone(), style))
            .map_err(|e| e.to_string())?;
        if !s.label.is_empty() {
            any_label = true;
            let c = s.color;
            drawn.label(s.label.as_str()).legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 22, y)], c.stroke_width(3))
            });
        }
        if s.markers {
            chart
                .draw_series(
                    pts.iter()
                        .map(|&(x, y)| Circle::new((x, y), 4, s.color.filled())),
                )
                .map_err(|e| e.to_string())?;
        }
    }
    if any_label {
        chart
            .configure_series_labels()
            .label_font(("sans-serif", 15))
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK.mix(0.5))
            .position(if p.legend_low {
                SeriesLabelPosition::LowerRight
            } else {
                SeriesLabelPosition::UpperRight
            })
            .draw()
            .map_err(|e| e.to_string())?;
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------
// Units from the MJCF: slide joints are metres (force in newtons), hinges radians
// (torque in newton-metres).

/// The attributes of the first MJCF element `<tag ... name="name" ...>`.
fn mjcf_attrs(xml: &str, tag: &str, name: &str) -> Option<BTreeMap<String, String>> {
    let open = format!("<{tag}");
    let mut rest = xml;
    while let Some(i) = rest.find(&open) {
        let after = &rest[i + open.len()..];
        let end = after.find('>')?;
        let body = &after[..end];
        rest = &after[end..];
        if !body.starts_with(char::is_whitespace) {
            continue;
        }
        let mut attrs = BTreeMap::new();
        let mut s = body;
        while let Some(eq) = s.find("=\"") {
            let key = s[..eq].trim().to_string();
            let v = &s[eq + 2..];
            let Some(close) = v.find('"') else { break };
            attrs.insert(key, v[..close].to_string());
            s = &v[close + 1..];
        }
        if attrs.get("name").map(String::as_str) == Some(name) {
            return Some(attrs);
        }
    }
    None
}

/// Whether the joint is a slide joint (metres) rather than a hinge (radians).
fn joint_is_slide(xml: &str, joint: &str) -> bool {
    mjcf_attrs(xml, "joint", joint)
        .and_then(|a| a.get("type").cloned())
        .is_some_and(|t| t == "slide")
}

/// The unit of a state entry's name (`q_j`, `qd_j`, `p_site_x`, `pd_site_x`).
fn state_unit(xml: &str, name: &str) -> &'static str {
    if let Some(j) = name.strip_prefix("qd_") {
        if joint_is_slide(xml, j) {
            "m/s"
        } else {
            "rad/s"
        }
    } else if let Some(j) = name.strip_prefix("q_") {
        if joint_is_slide(xml, j) {
            "m"
        } else {
            "rad"
        }
    } else if name.starts_with("pd_") {
        "m/s"
    } else {
        "m"
    }
}

/// The unit of an actuator's input.
fn input_unit(xml: &str, actuator: &str) -> &'static str {
    let joint = ["motor", "general", "position", "velocity"]
        .iter()
        .find_map(|t| mjcf_attrs(xml, t, actuator))
        .and_then(|a| a.get("joint").cloned());
    match joint {
        Some(j) if joint_is_slide(xml, &j) => "N",
        Some(_) => "N·m",
        None => "",
    }
}

/// A readable name for a state entry (cart-pole names get their physical meaning).
fn pretty_state(name: &str, unit: &str) -> String {
    match (name, unit) {
        ("q_slider", _) => "cart position".into(),
        ("q_hinge", _) => "pole angle".into(),
        _ => name.to_string(),
    }
}

/// The unit of the task's evaluation state cost: the square of its entries' common unit.
fn cost_unit(cfg: &Config, xml: &str) -> String {
    let names = cfg.state_names();
    let mut units: Vec<&str> = cfg
        .task
        .eval
        .iter()
        .flat_map(|t| t.indices.iter())
        .filter_map(|&i| names.get(i).map(|n| state_unit(xml, n)))
        .collect();
    units.dedup();
    match units.as_slice() {
        [u] => format!("{u}²"),
        _ => String::new(),
    }
}

fn with_unit(desc: &str, unit: &str) -> String {
    if unit.is_empty() {
        desc.to_string()
    } else {
        format!("{desc} ({unit})")
    }
}

// ---------------------------------------------------------------------------------------
// The figures of one run.

fn iteration_panels(groups: &[(String, Vec<&RunData>)], cost_unit: &str) -> [Panel; 3] {
    let mut cost = Panel {
        title: "Average episode state cost".into(),
        x_desc: "iteration".into(),
        x_int: true,
        x_from_zero: false,
        legend_low: false,
        y_desc: with_unit("state cost", cost_unit),
        log_y: true,
        y_range: None,
        series: vec![],
    };
    let mut succ = Panel {
        title: "Success rate".into(),
        x_desc: "iteration".into(),
        x_int: true,
        x_from_zero: false,
        y_desc: "successful episodes (%)".into(),
        log_y: false,
        y_range: Some((-5.0, 105.0)),
        series: vec![],
        legend_low: true,
    };
    let mut pred = Panel {
        title: "Model prediction error".into(),
        x_desc: "iteration".into(),
        x_int: true,
        x_from_zero: false,
        legend_low: false,
        y_desc: "mean squared error (state units²)".into(),
        log_y: true,
        y_range: None,
        series: vec![],
    };
    let single = groups.len() == 1 && groups[0].1.len() == 1;
    for (gi, (label, runs)) in groups.iter().enumerate() {
        let c = color(gi);
        let stats = group_stats(runs);
        let line = |f: fn(&Stats) -> (f64, f64)| -> (Points, Band) {
            let pts = stats
                .iter()
                .map(|s| (f64::from(s.iteration), f(s).0))
                .collect();
            let band = if runs.len() > 1 {
                stats
                    .iter()
                    .map(|s| {
                        let (m, sd) = f(s);
                        (f64::from(s.iteration), m - sd, m + sd)
                    })
                    .collect()
            } else {
                vec![]
            };
            (pts, band)
        };
        let name = if runs.len() > 1 {
            format!("{label} (mean ± σ, {} runs)", runs.len())
        } else {
            label.clone()
        };
        let (p, b) = line(|s| s.state_cost);
        cost.series.push(Series {
            label: if single { String::new() } else { name.clone() },
            color: c,
            points: p,
            band: b,
            markers: true,
        });
        let (p, b) = line(|s| s.success_pct);
        succ.series.push(Series {
            label: if single { String::new() } else { name.clone() },
            color: c,
            points: p,
            band: b,
            markers: true,
        });
        let (p, b) = line(|s| s.prediction_error);
        pred.series.push(Series {
            label: if single {
                "one step ahead".into()
            } else {
                format!("{name}, one step")
            },
            color: c,
            points: p,
            band: b,
            markers: true,
        });
        if single {
            let (p, _) = line(|s| s.prediction_error_horizon);
            pred.series.push(Series {
                label: "open loop over the horizon".into(),
                color: color(gi + 3),
                points: p,
                band: vec![],
                markers: true,
            });
        }
    }
    [cost, succ, pred]
}

/// Mean and standard deviation across runs of one method, per iteration.
#[derive(Debug, Clone, Default)]
pub struct Stats {
    pub iteration: i32,
    pub runs: usize,
    pub successes: (f64, f64),
    pub success_pct: (f64, f64),
    pub state_cost: (f64, f64),
    pub input_cost: (f64, f64),
    pub compute_ms_mean: (f64, f64),
    pub compute_ms_std: (f64, f64),
    pub prediction_error: (f64, f64),
    pub prediction_error_horizon: (f64, f64),
}

/// Mean and sample standard deviation (n - 1; 0 for one value) of the finite values.
pub fn mean_sd(v: &[f64]) -> (f64, f64) {
    let v: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let n = v.len() as f64;
    let m = v.iter().sum::<f64>() / n;
    if v.len() < 2 {
        return (m, 0.0);
    }
    let var = v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0);
    (m, var.sqrt())
}

/// Per-iteration statistics of a group of runs (the iterations every run has).
pub fn group_stats(runs: &[&RunData]) -> Vec<Stats> {
    let mut its: Vec<i32> = runs
        .iter()
        .flat_map(|r| r.iterations.iter().map(|i| i.iteration))
        .collect();
    its.sort_unstable();
    its.dedup();
    let mut out = Vec::new();
    for it in its {
        let rows: Vec<&IterRow> = runs
            .iter()
            .filter_map(|r| r.iterations.iter().find(|i| i.iteration == it))
            .collect();
        let col = |f: fn(&IterRow) -> f64| mean_sd(&rows.iter().map(|r| f(r)).collect::<Vec<_>>());
        out.push(Stats {
            iteration: it,
            runs: rows.len(),
            successes: col(|r| r.successes),
            success_pct: col(|r| 100.0 * r.successes / r.episodes.max(1.0)),
            state_cost: col(|r| r.state_cost),
            input_cost: col(|r| r.input_cost),
            compute_ms_mean: col(|r| r.compute_ms_mean),
            compute_ms_std: col(|r| r.compute_ms_std),
            prediction_error: col(|r| r.prediction_error),
            prediction_error_horizon: col(|r| r.prediction_error_horizon),
        });
    }
    out
}

/// One episode's per-step series from dataset.csv.
struct EpisodeSteps {
    t: Vec<f64>,
    u: Vec<Vec<f64>>,
    vars: Vec<Vec<f64>>,
    cost: Vec<f64>,
}

/// The task's main state variables: the distances of the tracked points to their
/// targets for a `points_near` task, else the joint positions. (names, units)
fn main_variables(cfg: &Config, xml: &str) -> Vec<(String, String)> {
    match &cfg.task.success {
        Success::PointsNear { indices, .. } => {
            let names = cfg.state_names();
            indices
                .chunks(3)
                .map(|ix| {
                    let n = names.get(ix[0]).cloned().unwrap_or_default();
                    let site = n
                        .strip_prefix("p_")
                        .and_then(|s| s.strip_suffix("_x"))
                        .unwrap_or(&n)
                        .to_string();
                    (site, "m".into())
                })
                .collect()
        }
        Success::Survive => cfg
            .plant
            .joints
            .iter()
            .map(|j| {
                let n = format!("q_{j}");
                let unit = state_unit(xml, &n);
                (pretty_state(&n, unit), unit.to_string())
            })
            .collect(),
    }
}

fn episode_steps(
    cfg: &Config,
    rows: &[dataset::Row],
    iteration: i32,
    episode: i32,
) -> EpisodeSteps {
    let mut rows: Vec<&dataset::Row> = rows
        .iter()
        .filter(|r| r.iteration == iteration && r.episode == episode)
        .collect();
    rows.sort_by_key(|r| r.step);
    let dt = cfg.plant.control_period;
    let m = cfg.action_dim();
    let nj = cfg.plant.joints.len();
    let mut s = EpisodeSteps {
        t: vec![],
        u: vec![vec![]; m],
        vars: vec![],
        cost: vec![],
    };
    let var = |x: &[f64]| -> Vec<f64> {
        match &cfg.task.success {
            Success::PointsNear {
                indices, target, ..
            } => indices
                .chunks(3)
                .zip(target.chunks(3))
                .map(|(ix, t)| {
                    ix.iter()
                        .zip(t)
                        .map(|(&i, &ti)| (x.get(i).copied().unwrap_or(f64::NAN) - ti).powi(2))
                        .sum::<f64>()
                        .sqrt()
                })
                .collect(),
            Success::Survive => x.iter().take(nj).copied().collect(),
        }
    };
    for r in rows {
        s.t.push((r.step + 1) as f64 * dt);
        for (k, u) in r.u.iter().enumerate() {
            if let Some(col) = s.u.get_mut(k) {
                col.push(*u);
            }
        }
        let v = var(&r.x_next);
        if s.vars.is_empty() {
            s.vars = vec![vec![]; v.len()];
        }
        for (k, x) in v.into_iter().enumerate() {
            if let Some(col) = s.vars.get_mut(k) {
                col.push(x);
            }
        }
        s.cost.push(cfg.task.eval_cost(&r.x_next));
    }
    s
}

fn episodes_figure(run: &RunData, cfg: &Config) -> Result<Option<Figure>, ReportError> {
    let data = run.dir.join("dataset.csv");
    if !data.exists() || run.iterations.is_empty() {
        return Ok(None);
    }
    let rows = dataset::read_rows(&data, cfg.state_dim(), cfg.action_dim())?;
    let xml = std::fs::read_to_string(&cfg.plant.model).unwrap_or_default();
    let first = run.iterations.first().map_or(1, |i| i.iteration);
    let last = run.iterations.last().map_or(first, |i| i.iteration);
    let vars = main_variables(cfg, &xml);
    let inputs: Vec<(String, &str)> = cfg
        .plant
        .actuators
        .iter()
        .map(|a| (a.clone(), input_unit(&xml, a)))
        .collect();
    // Rows: inputs (one panel), one panel per main variable (one for all when there
    // are more than three), cost.
    // Point distances share one panel (one line per point), as do more than three
    // joints; up to three joints get a panel each (units differ: m, rad).
    let points = matches!(cfg.task.success, Success::PointsNear { .. });
    let var_panels = if !points && vars.len() <= 3 {
        vars.len()
    } else {
        1
    };
    let nrows = 2 + var_panels;
    let mut panels = Vec::new();
    let cunit = cost_unit(cfg, &xml);
    let steps: Vec<(i32, EpisodeSteps)> = [first, last]
        .iter()
        .map(|&it| (it, episode_steps(cfg, &rows, it, 0)))
        .collect();
    // Row-major: row r, column c.
    let mut grid: Vec<Vec<Panel>> = vec![Vec::new(); nrows];
    for (it, s) in &steps {
        let pts =
            |v: &[f64]| -> Vec<(f64, f64)> { s.t.iter().copied().zip(v.iter().copied()).collect() };
        let in_unit = inputs.first().map_or("", |i| i.1);
        let same_unit = inputs.iter().all(|i| i.1 == in_unit);
        grid[0].push(Panel {
            title: format!("iteration {it}, episode 0: input"),
            x_desc: "time (s)".into(),
            x_int: false,
            x_from_zero: true,
            legend_low: false,
            y_desc: with_unit(
                if inputs.len() == 1 {
                    "force / torque"
                } else {
                    "input"
                },
                if same_unit { in_unit } else { "" },
            )
            .replace("force / torque (N)", "force on the cart (N)"),
            log_y: false,
            y_range: Some((
                cfg.task
                    .action_low
                    .iter()
                    .copied()
                    .fold(f64::INFINITY, f64::min)
                    * 1.05,
                cfg.task
                    .action_high
                    .iter()
                    .copied()
                    .fold(f64::NEG_INFINITY, f64::max)
                    * 1.05,
            )),
            series: inputs
                .iter()
                .enumerate()
                .map(|(k, (name, _))| Series {
                    label: if inputs.len() > 1 {
                        name.clone()
                    } else {
                        String::new()
                    },
                    color: color(k),
                    points: pts(&s.u[k]),
                    band: vec![],
                    markers: false,
                })
                .collect(),
        });
        if var_panels == vars.len() {
            for (k, (name, unit)) in vars.iter().enumerate() {
                grid[1 + k].push(Panel {
                    title: format!("iteration {it}, episode 0: {name}"),
                    x_desc: "time (s)".into(),
                    x_int: false,
                    x_from_zero: true,
                    legend_low: false,
                    y_desc: with_unit(name, unit),
                    log_y: false,
                    y_range: None,
                    series: vec![Series {
                        label: String::new(),
                        color: color(k + 1),
                        points: pts(s.vars.get(k).map_or(&[][..], |v| v)),
                        band: vec![],
                        markers: false,
                    }],
                });
            }
        } else {
            grid[1].push(Panel {
                title: if points {
                    format!(
                        "iteration {it}, episode 0: distance of the peg points to their targets"
                    )
                } else {
                    format!("iteration {it}, episode 0: joint positions")
                },
                x_desc: "time (s)".into(),
                x_int: false,
                x_from_zero: true,
                legend_low: false,
                y_desc: with_unit(
                    if points {
                        "distance to target"
                    } else {
                        "position"
                    },
                    vars.first().map_or("", |v| v.1.as_str()),
                ),
                log_y: false,
                y_range: None,
                series: vars
                    .iter()
                    .enumerate()
                    .map(|(k, (name, _))| Series {
                        label: name.clone(),
                        color: color(k),
                        points: pts(s.vars.get(k).map_or(&[][..], |v| v)),
                        band: vec![],
                        markers: false,
                    })
                    .collect(),
            });
        }
        grid[nrows - 1].push(Panel {
            title: format!("iteration {it}, episode 0: state cost per step"),
            x_desc: "time (s)".into(),
            x_int: false,
            x_from_zero: true,
            legend_low: false,
            y_desc: with_unit("state cost", &cunit),
            log_y: true,
            y_range: None,
            series: vec![Series {
                label: String::new(),
                color: color(3),
                points: pts(&s.cost),
                band: vec![],
                markers: false,
            }],
        });
    }
    for row in grid {
        panels.extend(row);
    }
    Ok(Some(Figure {
        title: format!(
            "{} ({}): first and last iteration",
            cfg.task.name, run.label
        ),
        rows: nrows,
        cols: 2,
        size: (1400, 330 * nrows as u32 + 40),
        panels,
    }))
}

// ---------------------------------------------------------------------------------------
// Tables.

fn cell(v: (f64, f64), runs: usize, prec: usize, sci: bool) -> String {
    let f = |x: f64| {
        if !x.is_finite() {
            "–".to_string()
        } else if sci {
            format!("{x:.prec$e}")
        } else {
            format!("{x:.prec$}")
        }
    };
    if runs > 1 {
        format!("{} ± {}", f(v.0), f(v.1))
    } else {
        f(v.0)
    }
}

/// Per method: the chosen iteration of each run (final, or best = lowest state cost),
/// then mean ± σ across runs.
fn table_row(label: &str, runs: &[&RunData], best: bool) -> Option<String> {
    let picks: Vec<&IterRow> = runs
        .iter()
        .filter_map(|r| {
            if best {
                r.iterations
                    .iter()
                    .filter(|i| i.state_cost.is_finite())
                    .min_by(|a, b| a.state_cost.total_cmp(&b.state_cost))
            } else {
                r.iterations.last()
            }
        })
        .collect();
    if picks.is_empty() {
        return None;
    }
    let n = picks.len();
    let col = |f: fn(&IterRow) -> f64| mean_sd(&picks.iter().map(|r| f(r)).collect::<Vec<_>>());
    let its: Vec<String> = picks.iter().map(|p| p.iteration.to_string()).collect();
    let eps = picks.iter().map(|p| p.episodes).sum::<f64>() / n as f64;
    Some(format!(
        "| {label} | {n} | {} | {} | {} | {} | {} | {} / {:.0} |",
        its.join(", "),
        cell(col(|r| r.compute_ms_mean), n, 3, false),
        cell(col(|r| r.compute_ms_std), n, 3, false),
        cell(col(|r| r.state_cost), n, 2, true),
        cell(col(|r| r.input_cost), n, 0, false),
        cell(col(|r| r.successes), n, usize::from(n > 1), false),
        eps
    ))
}

/// The markdown summary of a set of runs grouped by method.
pub fn summary_markdown(groups: &[(String, Vec<&RunData>)]) -> String {
    let mut md = String::new();
    let _ = writeln!(md, "# mbmpc report\n");
    let _ = writeln!(md, "| method | run directories |\n| --- | --- |");
    for (label, runs) in groups {
        let dirs: Vec<String> = runs.iter().map(|r| r.dir.display().to_string()).collect();
        let _ = writeln!(md, "| {label} | {} |", dirs.join("<br>"));
    }
    let head = "| method | runs | iteration | compute ms (mean) | compute ms (σ within run) | state cost | input cost | successes / episodes |\n| --- | --- | --- | --- | --- | --- | --- | --- |";
    let note = "Several runs of one method (seeds): mean ± sample standard deviation across runs.";
    let _ = writeln!(
        md,
        "\n## Final iteration (thesis Table 4.1)\n\n{note}\n\n{head}"
    );
    for (label, runs) in groups {
        if let Some(r) = table_row(label, runs, false) {
            let _ = writeln!(md, "{r}");
        }
    }
    let _ = writeln!(
        md,
        "\n## Best iteration: lowest average state cost (thesis Tables 4.2, 4.3)\n\n{head}"
    );
    for (label, runs) in groups {
        if let Some(r) = table_row(label, runs, true) {
            let _ = writeln!(md, "{r}");
        }
    }
    let _ = writeln!(
        md,
        "\n## Per iteration\n\n| method | iteration | runs | successes | state cost | input cost | compute ms | prediction error (1 step) |\n| --- | --- | --- | --- | --- | --- | --- | --- |"
    );
    for (label, runs) in groups {
        for s in group_stats(runs) {
            let _ = writeln!(
                md,
                "| {label} | {} | {} | {} | {} | {} | {} | {} |",
                s.iteration,
                s.runs,
                cell(s.successes, s.runs, usize::from(s.runs > 1), false),
                cell(s.state_cost, s.runs, 2, true),
                cell(s.input_cost, s.runs, 0, false),
                cell(s.compute_ms_mean, s.runs, 3, false),
                cell(s.prediction_error, s.runs, 2, true),
            );
        }
    }
    md.push_str(&curves_markdown(groups));
    md.push_str(&endings_markdown(groups));
    md
}

/// One run's learning curve in the terms of the thesis' Figures 4.9 and 4.10: how soon
/// every episode of an iteration succeeds, and how reliably it does after that.
#[derive(Debug, Clone, PartialEq)]
pub struct LearningCurve {
    /// Successes per learning iteration, in order.
    pub successes: Vec<f64>,
    /// Their sum, and the episodes of those iterations.
    pub total: f64,
    pub episodes: f64,
    /// The first iteration in which every episode succeeded.
    pub first_full: Option<i32>,
    /// Of the iterations after `first_full`: how many had at most one failed episode,
    /// and how many there were.
    pub near_full_after: (usize, usize),
    /// The slowest planning step of the run, ms (NaN if not recorded).
    pub compute_ms_max: f64,
}

/// The learning curve of a run's iterations (iteration 0, the initial data, excluded).
pub fn learning_curve(rows: &[IterRow]) -> LearningCurve {
    let rows: Vec<&IterRow> = rows.iter().filter(|r| r.iteration >= 1).collect();
    let full = |r: &IterRow| r.episodes > 0.0 && r.successes >= r.episodes;
    let first = rows.iter().position(|r| full(r));
    let after = first.map_or(&[][..], |i| &rows[i + 1..]);
    LearningCurve {
        successes: rows.iter().map(|r| r.successes).collect(),
        total: rows.iter().map(|r| r.successes).sum(),
        episodes: rows.iter().map(|r| r.episodes).sum(),
        first_full: first.map(|i| rows[i].iteration),
        near_full_after: (
            after
                .iter()
                .filter(|r| r.successes >= r.episodes - 1.0)
                .count(),
            after.len(),
        ),
        compute_ms_max: rows
            .iter()
            .map(|r| r.compute_ms_max)
            .filter(|v| v.is_finite())
            .fold(f64::NAN, f64::max),
    }
}

/// A run's name in the tables: its directory's last component.
fn run_name(run: &RunData) -> String {
    run.dir.file_name().map_or_else(
        || run.dir.display().to_string(),
        |n| n.to_string_lossy().into_owned(),
    )
}

/// The markdown section with every run's learning curve.
fn curves_markdown(groups: &[(String, Vec<&RunData>)]) -> String {
    let mut md = String::from(
        "\n## Successes per iteration, per run (thesis Figures 4.9, 4.10)\n\n\
         \"First full\": the first iteration in which every episode succeeded; \"at most one \
         failure after\": of the iterations after it, those with at most one failed episode.\n\n\
         | method | run | successes per iteration | total | first full | at most one failure after | compute ms max |\n\
         | --- | --- | --- | --- | --- | --- | --- |\n",
    );
    for (label, runs) in groups {
        for run in runs {
            let c = learning_curve(&run.iterations);
            let per: Vec<String> = c.successes.iter().map(|v| format!("{v}")).collect();
            let after = match (c.first_full, c.near_full_after) {
                (None, _) => "–".to_string(),
                (Some(_), (_, 0)) => "(none after)".to_string(),
                (Some(_), (k, n)) => format!("{k} of {n} ({:.0} %)", 100.0 * k as f64 / n as f64),
            };
            let name = run_name(run);
            let _ = writeln!(
                md,
                "| {label} | {name} | {} | {} / {} | {} | {after} | {} |",
                per.join(" "),
                c.total,
                c.episodes,
                c.first_full.map_or("–".to_string(), |i| i.to_string()),
                if c.compute_ms_max.is_finite() {
                    format!("{:.1}", c.compute_ms_max)
                } else {
                    "–".to_string()
                },
            );
        }
    }
    md
}

/// How one run's learning episodes (iteration 1 on, not the initial data) ended, for a
/// task whose success is `points_near`. The distance is the one that decides success
/// ([`crate::task::TaskConfig::point_distance`]: the largest of the tracked points'
/// distances to their targets), after each step of the episode.
#[derive(Debug, Clone, PartialEq)]
pub struct Endings {
    /// The success radius, m.
    pub radius: f64,
    /// Episodes that ended within the radius.
    pub successes: usize,
    /// Of those, the median number of steps until every point was first within it.
    pub first_within_median: f64,
    /// Episodes that ended outside the radius.
    pub failures: usize,
    /// Their final distance: median and 90th percentile, m.
    pub final_median: f64,
    pub final_p90: f64,
    /// Their smallest distance over the episode, median, m.
    pub closest_median: f64,
    /// Failures that ended within twice the radius.
    pub within_twice: usize,
    /// Failures that were within the radius at some step and left it again.
    pub left: usize,
}

/// The `q`-quantile (0..1) of `v` by linear interpolation; NaN for no values.
fn quantile(v: &mut [f64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let pos = q.clamp(0.0, 1.0) * (v.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    if v[lo] == v[hi] {
        // Also two infinities, whose difference is NaN.
        return v[lo];
    }
    v[lo] + (v[hi] - v[lo]) * (pos - lo as f64)
}

/// [`Endings`] of the learning episodes in `rows` (a run's data set); None when the
/// task's success is not `points_near` or there are no learning episodes. An episode's
/// rows are taken in step order; a non-finite distance counts as outside the radius.
pub fn endings(rows: &[dataset::Row], task: &crate::task::TaskConfig) -> Option<Endings> {
    let Success::PointsNear { radius, .. } = task.success else {
        return None;
    };
    let mut episodes: BTreeMap<(i32, i32), Vec<(i64, f64)>> = BTreeMap::new();
    for r in rows.iter().filter(|r| r.iteration >= 1) {
        let d = task.point_distance(&r.x_next)?;
        episodes
            .entry((r.iteration, r.episode))
            .or_default()
            .push((r.step, d));
    }
    if episodes.is_empty() {
        return None;
    }
    let within = |d: f64| d <= radius;
    let (mut first, mut finals, mut closest) = (Vec::new(), Vec::new(), Vec::new());
    let (mut successes, mut within_twice, mut left) = (0, 0, 0);
    for steps in episodes.values_mut() {
        steps.sort_by_key(|&(step, _)| step);
        let last = steps.last().map_or(f64::NAN, |&(_, d)| d);
        let entered = steps.iter().position(|&(_, d)| within(d));
        if within(last) {
            successes += 1;
            // After row `step`'s action the episode has taken step + 1 steps (a gap in
            // the rows does not shift the count).
            first.push(entered.map_or(f64::NAN, |i| (steps[i].0 + 1) as f64));
        } else {
            finals.push(if last.is_nan() { f64::INFINITY } else { last });
            closest.push(
                steps
                    .iter()
                    .map(|&(_, d)| if d.is_nan() { f64::INFINITY } else { d })
                    .fold(f64::INFINITY, f64::min),
            );
            within_twice += usize::from(last <= 2.0 * radius);
            left += usize::from(entered.is_some());
        }
    }
    Some(Endings {
        radius,
        successes,
        first_within_median: quantile(&mut first, 0.5),
        failures: finals.len(),
        final_median: quantile(&mut finals, 0.5),
        final_p90: quantile(&mut finals, 0.9),
        closest_median: quantile(&mut closest, 0.5),
        within_twice,
        left,
    })
}

/// The markdown section with every run's [`Endings`] (empty when no run has them).
fn endings_markdown(groups: &[(String, Vec<&RunData>)]) -> String {
    let rows: Vec<(&str, &RunData, &Endings)> = groups
        .iter()
        .flat_map(|(label, runs)| runs.iter().map(move |r| (label.as_str(), *r)))
        .filter_map(|(label, r)| r.endings.as_ref().map(|e| (label, r, e)))
        .collect();
    let Some((_, _, e0)) = rows.first() else {
        return String::new();
    };
    let radius = if rows.iter().all(|(_, _, e)| e.radius == e0.radius) {
        format!("at most {:.1} mm", e0.radius * 1e3)
    } else {
        "within each run's radius, given beside its name".to_string()
    };
    let mut md = format!(
        "\n## How the learning episodes ended\n\n\
         Distance: the largest of the tracked points' distances to their targets (success: \
         {radius} after the last step). \"Steps to enter\": for the successes, the \
         median number of steps until every point was first within that radius. \
         \"Closest\": for the failures, the median of their smallest distance over the \
         episode; \"left\": failures that were within the radius at some step and ended \
         outside it.\n\n\
         | method | run | successes | steps to enter | failures | final distance, median / 90 % (mm) | closest, median (mm) | within 2 × radius | left |\n\
         | --- | --- | --- | --- | --- | --- | --- | --- | --- |\n",
    );
    let mm = |v: f64| {
        if v.is_finite() {
            format!("{:.1}", v * 1e3)
        } else {
            "–".to_string()
        }
    };
    let mixed = rows.iter().any(|(_, _, e)| e.radius != e0.radius);
    for (label, run, e) in rows {
        let mut name = run_name(run);
        if mixed {
            let _ = write!(name, " (radius {:.1} mm)", e.radius * 1e3);
        }
        let _ = writeln!(
            md,
            "| {label} | {name} | {} | {} | {} | {} / {} | {} | {} | {} |",
            e.successes,
            if e.first_within_median.is_finite() {
                format!("{:.0}", e.first_within_median)
            } else {
                "–".to_string()
            },
            e.failures,
            mm(e.final_median),
            mm(e.final_p90),
            mm(e.closest_median),
            e.within_twice,
            e.left,
        );
    }
    md
}

/// Groups runs by label, in the order the labels first appear.
pub fn group_runs(runs: &[RunData]) -> Vec<(String, Vec<&RunData>)> {
    let mut groups: Vec<(String, Vec<&RunData>)> = Vec::new();
    for r in runs {
        match groups.iter_mut().find(|g| g.0 == r.label) {
            Some(g) => g.1.push(r),
            None => groups.push((r.label.clone(), vec![r])),
        }
    }
    groups
}

/// What a report wrote.
#[derive(Debug, Clone)]
pub struct ReportOutput {
    pub dir: PathBuf,
    pub files: Vec<PathBuf>,
    pub summary: String,
}

/// Writes the figures and summary.md of `dirs` into `out` (default: DIR/report for one
/// run, `report/` in the runs' common parent for several).
pub fn report(dirs: &[PathBuf], out: Option<&Path>) -> Result<ReportOutput, ReportError> {
    let runs: Vec<RunData> = dirs.iter().map(|d| load_run(d)).collect::<Result<_, _>>()?;
    let out = match out {
        Some(o) => o.to_path_buf(),
        None if dirs.len() == 1 => dirs[0].join("report"),
        None => common_parent(dirs).join("report"),
    };
    std::fs::create_dir_all(&out).map_err(|source| ReportError::Io {
        path: out.clone(),
        source,
    })?;
    let groups = group_runs(&runs);
    let cfg0 = runs.iter().find_map(|r| r.config.clone());
    let xml = cfg0
        .as_ref()
        .and_then(|c| std::fs::read_to_string(&c.plant.model).ok())
        .unwrap_or_default();
    let cunit = cfg0.as_ref().map_or(String::new(), |c| cost_unit(c, &xml));
    let task = cfg0
        .as_ref()
        .map_or("run".to_string(), |c| c.task.name.clone());
    let mut files = Vec::new();
    let [cost, succ, pred] = iteration_panels(&groups, &cunit);
    let single = runs.len() == 1;
    let what = if single {
        format!("{task} ({})", runs[0].label)
    } else {
        format!("{task}, {} methods", groups.len())
    };
    let stem = |s: &str| {
        if single {
            s.to_string()
        } else {
            format!("compare_{s}")
        }
    };
    files.extend(save(
        &Figure {
            title: format!("{what}: state cost and success rate"),
            rows: 2,
            cols: 1,
            size: (1100, 900),
            panels: vec![cost.clone(), succ],
        },
        &out,
        &stem("iterations"),
    )?);
    files.extend(save(
        &Figure {
            title: format!("{what}: state cost and prediction error"),
            rows: 2,
            cols: 1,
            size: (1100, 900),
            panels: vec![cost, pred],
        },
        &out,
        &stem("prediction"),
    )?);
    if single {
        if let Some(cfg) = &runs[0].config {
            if let Some(fig) = episodes_figure(&runs[0], cfg)? {
                files.extend(save(&fig, &out, "episodes")?);
            }
        }
    }
    let summary = summary_markdown(&groups);
    let md = out.join("summary.md");
    std::fs::write(&md, &summary).map_err(|source| ReportError::Io {
        path: md.clone(),
        source,
    })?;
    files.push(md);
    Ok(ReportOutput {
        dir: out,
        files,
        summary,
    })
}

fn common_parent(dirs: &[PathBuf]) -> PathBuf {
    let abs: Vec<PathBuf> = dirs
        .iter()
        .map(|d| std::fs::canonicalize(d).unwrap_or_else(|_| d.clone()))
        .collect();
    let mut base = abs[0].parent().map(Path::to_path_buf).unwrap_or_default();
    while !abs.iter().all(|d| d.starts_with(&base)) {
        match base.parent() {
            Some(p) => base = p.to_path_buf(),
            None => break,
        }
    }
    base
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mjcf_units() {
        let xml = r#"<joint axis="1 0 0" name="slider" type="slide"/><joint name="hinge" type="hinge"/>
        <motor joint="slider" name="slide"/><motor joint="hinge" name="m2"/>"#;
        assert_eq!(state_unit(xml, "q_slider"), "m");
        assert_eq!(state_unit(xml, "q_hinge"), "rad");
        assert_eq!(state_unit(xml, "qd_hinge"), "rad/s");
        assert_eq!(input_unit(xml, "slide"), "N");
        assert_eq!(input_unit(xml, "m2"), "N·m");
    }

    fn row(iteration: i32, successes: f64) -> IterRow {
        IterRow {
            iteration,
            episodes: 5.0,
            successes,
            compute_ms_max: f64::from(iteration),
            ..Default::default()
        }
    }

    #[test]
    fn learning_curve_counts_first_full_and_near_full_after_it() {
        let rows: Vec<IterRow> = [(0, 0.0), (1, 2.0), (2, 5.0), (3, 4.0), (4, 3.0), (5, 5.0)]
            .iter()
            .map(|&(i, s)| row(i, s))
            .collect();
        let c = learning_curve(&rows);
        assert_eq!(
            c.successes,
            vec![2.0, 5.0, 4.0, 3.0, 5.0],
            "iteration 0 excluded"
        );
        assert_eq!((c.total, c.episodes), (19.0, 25.0));
        assert_eq!(c.first_full, Some(2));
        assert_eq!(c.near_full_after, (2, 3), "4 and 5 count, 3 does not");
        assert_eq!(c.compute_ms_max, 5.0);

        let never = learning_curve(&[row(1, 4.0), row(2, 3.0)]);
        assert_eq!((never.first_full, never.near_full_after), (None, (0, 0)));
        let mut no_max = row(1, 5.0);
        no_max.compute_ms_max = f64::NAN;
        let last = learning_curve(&[no_max]);
        assert_eq!((last.first_full, last.near_full_after), (Some(1), (0, 0)));
        assert!(last.compute_ms_max.is_nan());
    }

    /// Episodes of a one-point task (the point is the state itself, target 0, radius
    /// 10 mm) given as the distance after each step; rows out of step order.
    #[test]
    fn endings_of_successes_and_failures() {
        let task = crate::task::TaskConfig {
            name: "t".into(),
            steps: 4,
            action_low: vec![-1.0],
            action_high: vec![1.0],
            terminate: vec![],
            success: Success::PointsNear {
                indices: vec![0, 1, 2],
                target: vec![0.0; 3],
                radius: 0.01,
            },
            eval: vec![],
            pd: None,
        };
        let episodes: [(i32, i32, [f64; 4]); 5] = [
            (0, 0, [0.0, 0.0, 0.0, 0.0]),        // initial data: not counted
            (1, 0, [0.05, 0.02, 0.008, 0.005]),  // success, within after 3 steps
            (1, 1, [0.05, 0.009, 0.003, 0.001]), // success, after 2
            (2, 0, [0.05, 0.04, 0.03, 0.015]),   // failure, ends within 2 × radius
            (2, 1, [0.05, 0.005, 0.03, 0.06]),   // failure, was within and left
        ];
        let mut rows = Vec::new();
        for (iteration, episode, ds) in episodes {
            for (k, d) in ds.iter().enumerate().rev() {
                rows.push(dataset::Row {
                    iteration,
                    episode,
                    step: k as i64,
                    x: vec![0.0; 3],
                    u: vec![0.0],
                    x_next: vec![0.0, *d, 0.0],
                });
            }
        }
        let e = endings(&rows, &task).expect("endings");
        assert_eq!((e.successes, e.failures), (2, 2));
        assert_eq!(e.first_within_median, 2.5);
        assert!(
            (e.final_median - 0.0375).abs() < 1e-12,
            "{}",
            e.final_median
        );
        assert!((e.final_p90 - (0.015 + 0.9 * 0.045)).abs() < 1e-12);
        assert!(
            (e.closest_median - 0.01).abs() < 1e-12,
            "{}",
            e.closest_median
        );
        assert_eq!((e.within_twice, e.left), (1, 1));
        // A missing row does not shift the steps to enter: (1, 1) without its step 0.
        let gap: Vec<dataset::Row> = rows
            .iter()
            .filter(|r| !(r.iteration == 1 && r.episode == 1 && r.step == 0))
            .cloned()
            .collect();
        assert_eq!(
            endings(&gap, &task).expect("endings").first_within_median,
            2.5
        );
        // A non-finite distance is no success, and counts as infinitely far.
        rows[4].x_next[1] = f64::NAN; // (1, 0)'s last step
        let e = endings(&rows, &task).expect("endings");
        assert_eq!((e.successes, e.failures), (1, 3));
        assert!((e.final_median - 0.06).abs() < 1e-12, "{}", e.final_median);
        assert_eq!(
            quantile(&mut [f64::INFINITY, f64::INFINITY], 0.5),
            f64::INFINITY
        );
        // No learning episodes, or another success test: none.
        let initial: Vec<dataset::Row> =
            rows.iter().filter(|r| r.iteration == 0).cloned().collect();
        assert_eq!(endings(&initial, &task), None);
        let survive = crate::task::TaskConfig {
            success: Success::Survive,
            ..task
        };
        assert_eq!(endings(&rows, &survive), None);
    }

    /// The endings table states the radius once when every run shares it, else beside
    /// each run's name; runs without endings are left out.
    #[test]
    fn endings_table_radius() {
        let run = |dir: &str, radius: Option<f64>| RunData {
            dir: PathBuf::from(dir),
            label: "cem".into(),
            config: None,
            iterations: Vec::new(),
            endings: radius.map(|radius| Endings {
                radius,
                successes: 3,
                first_within_median: 40.0,
                failures: 2,
                final_median: 0.05,
                final_p90: 0.07,
                closest_median: 0.045,
                within_twice: 0,
                left: 0,
            }),
        };
        let (a, b, c) = (run("a", Some(0.01)), run("b", Some(0.01)), run("c", None));
        let md = endings_markdown(&[("cem".into(), vec![&a, &b, &c])]);
        assert!(md.contains("at most 10.0 mm"), "{md}");
        assert!(
            md.contains("| cem | a | 3 | 40 | 2 | 50.0 / 70.0 | 45.0 | 0 | 0 |"),
            "{md}"
        );
        assert!(!md.contains("| c |") && !md.contains("radius 10.0"), "{md}");
        let wide = run("w", Some(0.02));
        let md = endings_markdown(&[("cem".into(), vec![&a, &wide])]);
        assert!(
            md.contains("| a (radius 10.0 mm) |") && md.contains("| w (radius 20.0 mm) |"),
            "{md}"
        );
        assert!(!md.contains("at most"), "{md}");
        assert_eq!(endings_markdown(&[("cem".into(), vec![&c])]), "");
    }

    #[test]
    fn mean_and_sample_sd() {
        let (m, s) = mean_sd(&[1.0, 2.0, 3.0, f64::NAN]);
        assert!((m - 2.0).abs() < 1e-12 && (s - 1.0).abs() < 1e-12);
        assert_eq!(mean_sd(&[4.0]), (4.0, 0.0));
    }
}
