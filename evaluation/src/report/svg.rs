//! The report's plots, written as SVG by hand (see ARCHITECTURE.md for why not a plotting
//! crate): a few kinds of marks (points with error bars, bars, polylines, step lines, shaded
//! intervals, event rules), each with a `<title>` tooltip carrying the exact values.

use super::timeline::Timeline;
use super::{Condition, SuccessRow};
use robot::rig::Authority;
use std::fmt::Write as _;

/// Colours of methods and reference trajectories, in order (Okabe and Ito's palette, which
/// stays distinguishable for colour-blind readers).
pub(crate) const PALETTE: [&str; 8] = [
    "#0072b2", "#d55e00", "#009e73", "#cc79a7", "#e69f00", "#56b4e9", "#8c564b", "#000000",
];
/// Shading of policy-executed intervals.
pub(crate) const POLICY_FILL: &str = "#dcebf7";
/// Shading of operator-executed intervals.
pub(crate) const OPERATOR_FILL: &str = "#fbd9b4";
const S_COLOUR: &str = "#0072b2";
const R_COLOUR: &str = "#d55e00";

/// `s` with `&`, `<`, `>`, `"` and `'` escaped for HTML text and attributes.
pub(crate) fn esc(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#39;"),
            c => out.push(c),
        }
    }
    out
}

/// About `n` round tick values covering `[lo, hi]` (steps of 1, 2 or 5 times a power of ten).
pub(crate) fn ticks(lo: f64, hi: f64, n: usize) -> Vec<f64> {
    if !(lo.is_finite() && hi.is_finite()) || hi <= lo {
        return vec![lo];
    }
    let raw = (hi - lo) / n.max(1) as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 5.0, 10.0]
        .iter()
        .map(|m| m * mag)
        .find(|s| *s >= raw)
        .unwrap_or(10.0 * mag);
    let first = (lo / step).ceil() as i64;
    let last = (hi / step + 1e-9).floor() as i64;
    (first..=last).map(|k| k as f64 * step).collect()
}

/// The smallest multiple of the tick step of `[0, hi]` that is at least `hi`.
pub(crate) fn nice_max(hi: f64) -> f64 {
    let t = ticks(0.0, hi, 5);
    match t.as_slice() {
        [a, b, ..] => ((hi / (b - a)) - 1e-9).ceil() * (b - a),
        _ => hi,
    }
}

/// A tick label without trailing noise (`0.2`, not `0.20000000000000001`).
fn tick_label(v: f64) -> String {
    let s = format!("{v:.4}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    if s == "-0" {
        "0".into()
    } else {
        s.into()
    }
}

/// A data range padded by 5 % (and opened around a single value).
fn padded(values: impl Iterator<Item = f64>) -> (f64, f64) {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for v in values.filter(|v| v.is_finite()) {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if !lo.is_finite() {
        return (0.0, 1.0);
    }
    if hi - lo < 1e-12 {
        return (lo - 0.5, hi + 0.5);
    }
    let pad = 0.05 * (hi - lo);
    (lo - pad, hi + pad)
}

/// A rectangle of the page mapped onto a data range.
#[derive(Debug, Clone, Copy)]
struct Frame {
    left: f64,
    top: f64,
    width: f64,
    height: f64,
    x0: f64,
    x1: f64,
    y0: f64,
    y1: f64,
}

impl Frame {
    fn x(&self, v: f64) -> f64 {
        self.left + (v - self.x0) / (self.x1 - self.x0) * self.width
    }
    fn y(&self, v: f64) -> f64 {
        self.top + self.height - (v - self.y0) / (self.y1 - self.y0) * self.height
    }
    fn bottom(&self) -> f64 {
        self.top + self.height
    }
    fn right(&self) -> f64 {
        self.left + self.width
    }
    /// Horizontal grid lines and y tick labels, the box, and the y axis label.
    fn y_axis(&self, out: &mut String, label: &str) {
        for t in ticks(self.y0, self.y1, 5) {
            let y = self.y(t);
            let _ = write!(
                out,
                r##"<line x1="{:.1}" y1="{y:.1}" x2="{:.1}" y2="{y:.1}" stroke="#e0e0e0"/><text x="{:.1}" y="{:.1}" text-anchor="end" font-size="10">{}</text>"##,
                self.left,
                self.right(),
                self.left - 4.0,
                y + 3.5,
                tick_label(t)
            );
        }
        let _ = write!(
            out,
            r##"<rect x="{:.1}" y="{:.1}" width="{:.1}" height="{:.1}" fill="none" stroke="#888"/><text transform="translate({:.1},{:.1}) rotate(-90)" text-anchor="middle" font-size="11">{}</text>"##,
            self.left,
            self.top,
            self.width,
            self.height,
            self.left - 40.0,
            self.top + self.height / 2.0,
            esc(label)
        );
    }
    /// Numeric x ticks and label under the frame.
    fn x_axis(&self, out: &mut String, label: &str) {
        for t in ticks(self.x0, self.x1, 8) {
            let x = self.x(t);
            let _ = write!(
                out,
                r##"<line x1="{x:.1}" y1="{b:.1}" x2="{x:.1}" y2="{:.1}" stroke="#888"/><text x="{x:.1}" y="{:.1}" text-anchor="middle" font-size="10">{}</text>"##,
                self.bottom() + 4.0,
                self.bottom() + 15.0,
                tick_label(t),
                b = self.bottom()
            );
        }
        let _ = write!(
            out,
            r##"<text x="{:.1}" y="{:.1}" text-anchor="middle" font-size="11">{}</text>"##,
            self.left + self.width / 2.0,
            self.bottom() + 30.0,
            esc(label)
        );
    }
}

fn open_svg(out: &mut String, id: &str, width: f64, height: f64, title: &str) {
    let _ = write!(
        out,
        r##"<svg id="{}" class="plot" width="{width:.0}" height="{height:.0}" viewBox="0 0 {width:.0} {height:.0}" role="img" font-family="sans-serif"><title>{}</title><rect width="100%" height="100%" fill="#fff"/><text x="{:.1}" y="16" text-anchor="middle" font-size="13" font-weight="bold">{}</text>"##,
        esc(id),
        esc(title),
        width / 2.0,
        esc(title)
    );
}

fn legend(out: &mut String, x: f64, y: f64, entries: &[(String, String, &str)]) {
    for (i, (label, colour, kind)) in entries.iter().enumerate() {
        let yy = y + i as f64 * 16.0;
        match *kind {
            "dash" => {
                let _ = write!(
                    out,
                    r##"<line x1="{x:.1}" y1="{yy:.1}" x2="{:.1}" y2="{yy:.1}" stroke="{colour}" stroke-width="1.5" stroke-dasharray="4 3"/>"##,
                    x + 18.0
                );
            }
            "line" => {
                let _ = write!(
                    out,
                    r##"<line x1="{x:.1}" y1="{yy:.1}" x2="{:.1}" y2="{yy:.1}" stroke="{colour}" stroke-width="1.5"/>"##,
                    x + 18.0
                );
            }
            "rect" => {
                let _ = write!(
                    out,
                    r##"<rect x="{x:.1}" y="{:.1}" width="18" height="10" fill="{colour}" stroke="#999"/>"##,
                    yy - 5.0
                );
            }
            _ => {
                let _ = write!(
                    out,
                    r##"<line x1="{x:.1}" y1="{yy:.1}" x2="{:.1}" y2="{yy:.1}" stroke="{colour}" stroke-width="2"/><circle cx="{:.1}" cy="{yy:.1}" r="3" fill="{colour}"/>"##,
                    x + 18.0,
                    x + 9.0
                );
            }
        }
        let _ = write!(
            out,
            r##"<text x="{:.1}" y="{:.1}" font-size="10">{}</text>"##,
            x + 24.0,
            yy + 3.5,
            esc(label)
        );
    }
}

/// The position of method `m` (of `n`) within round band `r`.
fn band_x(f: &Frame, rounds: usize, r: usize, methods: usize, m: usize) -> (f64, f64) {
    let band = f.width / rounds.max(1) as f64;
    let slot = band * 0.7 / methods.max(1) as f64;
    (
        f.left + band * (r as f64 + 0.15) + slot * (m as f64 + 0.5),
        slot,
    )
}

fn round_labels(out: &mut String, f: &Frame, rounds: &[String]) {
    let band = f.width / rounds.len().max(1) as f64;
    for (r, label) in rounds.iter().enumerate() {
        let _ = write!(
            out,
            r##"<text x="{:.1}" y="{:.1}" text-anchor="middle" font-size="11">{}</text>"##,
            f.left + band * (r as f64 + 0.5),
            f.bottom() + 16.0,
            esc(label)
        );
    }
}

/// Width of the per-group plots (two fit side by side on a 1100-pixel page).
const GROUP_SVG_WIDTH: f64 = 500.0;

/// The plot area of the per-group plots.
fn group_frame() -> Frame {
    Frame {
        left: 60.0,
        top: 30.0,
        width: 290.0,
        height: 220.0,
        x0: 0.0,
        x1: 1.0,
        y0: 0.0,
        y1: 1.0,
    }
}

/// Success rate per round with 95 % Wilson error bars, one colour per method (`methods` fixes
/// the colours across plots, `rounds` the order of the x axis).
pub(crate) fn success_plot(
    id: &str,
    title: &str,
    rows: &[&SuccessRow],
    methods: &[String],
    rounds: &[String],
) -> String {
    let mut out = String::new();
    let f = group_frame();
    open_svg(&mut out, id, GROUP_SVG_WIDTH, 300.0, title);
    f.y_axis(&mut out, "success rate (95 % Wilson)");
    round_labels(&mut out, &f, rounds);
    let mut entries = Vec::new();
    for (m, method) in methods.iter().enumerate() {
        let colour = PALETTE[m % PALETTE.len()];
        let mut mine: Vec<(usize, &SuccessRow)> = rows
            .iter()
            .filter(|row| &row.method == method)
            .filter_map(|row| {
                rounds
                    .iter()
                    .position(|r| r == &row.round)
                    .map(|r| (r, *row))
            })
            .collect();
        if mine.is_empty() {
            continue;
        }
        mine.sort_by_key(|(r, _)| *r);
        entries.push((method.clone(), colour.to_string(), "point"));
        let _ = write!(out, r#"<g class="series" data-method="{}">"#, esc(method));
        if mine.len() > 1 {
            let pts: Vec<String> = mine
                .iter()
                .map(|(r, row)| {
                    let (x, _) = band_x(&f, rounds.len(), *r, methods.len(), m);
                    format!("{x:.1},{:.1}", f.y(row.success.rate))
                })
                .collect();
            let _ = write!(
                out,
                r#"<polyline points="{}" fill="none" stroke="{colour}" stroke-width="1" stroke-opacity="0.5"/>"#,
                pts.join(" ")
            );
        }
        for (r, row) in &mine {
            let (x, slot) = band_x(&f, rounds.len(), *r, methods.len(), m);
            let cap = (slot * 0.3).min(6.0);
            let (yl, yh, y) = (
                f.y(row.success.low),
                f.y(row.success.high),
                f.y(row.success.rate),
            );
            let _ = write!(
                out,
                r#"<g class="point"><title>{} {}: {}</title><line x1="{x:.1}" y1="{yl:.1}" x2="{x:.1}" y2="{yh:.1}" stroke="{colour}" stroke-width="1.5"/><line x1="{:.1}" y1="{yl:.1}" x2="{:.1}" y2="{yl:.1}" stroke="{colour}" stroke-width="1.5"/><line x1="{:.1}" y1="{yh:.1}" x2="{:.1}" y2="{yh:.1}" stroke="{colour}" stroke-width="1.5"/><circle cx="{x:.1}" cy="{y:.1}" r="4" fill="{colour}"/></g>"#,
                esc(method),
                esc(&row.round),
                row.success,
                x - cap,
                x + cap,
                x - cap,
                x + cap,
            );
        }
        out.push_str("</g>");
    }
    legend(&mut out, f.right() + 16.0, f.top + 10.0, &entries);
    out.push_str("</svg>");
    out
}

/// Mean operator-control time fraction per round and method, as bars labelled with the mean
/// seconds.
pub(crate) fn operator_plot(
    id: &str,
    title: &str,
    rows: &[&SuccessRow],
    methods: &[String],
    rounds: &[String],
) -> String {
    bar_plot(
        BarPlot {
            id,
            title,
            y_label: "operator-control time fraction",
            y1: 1.0,
        },
        (rows, methods, rounds),
        |row| Some(row.operator_time_fraction.clamp(0.0, 1.0)),
        |row| format!("{:.1}s", row.operator_time_s),
        |row| {
            format!(
                "operator {:.1} % of the time, {:.2} s per episode",
                row.operator_time_fraction * 100.0,
                row.operator_time_s
            )
        },
    )
}

/// Recorded control-data seconds per round and method (rows without them are left out).
pub(crate) fn control_plot(
    id: &str,
    title: &str,
    rows: &[&SuccessRow],
    methods: &[String],
    rounds: &[String],
) -> String {
    let top = rows
        .iter()
        .filter_map(|r| r.control_data_s)
        .fold(0.0, f64::max);
    let y1 = nice_max(top.max(1.0) * 1.05);
    bar_plot(
        BarPlot {
            id,
            title,
            y_label: "control data (s)",
            y1,
        },
        (rows, methods, rounds),
        |row| row.control_data_s,
        |row| format!("{:.0}s", row.control_data_s.unwrap_or(0.0)),
        |row| format!("{:.1} s of control data", row.control_data_s.unwrap_or(0.0)),
    )
}

/// What a bar plot is called and its y range (from 0).
struct BarPlot<'a> {
    id: &'a str,
    title: &'a str,
    y_label: &'a str,
    y1: f64,
}

/// Bars per round and method of `value` (rows where it is `None` are left out), labelled
/// above with `label`, with `tooltip` after the method and round.
fn bar_plot(
    plot: BarPlot<'_>,
    (rows, methods, rounds): (&[&SuccessRow], &[String], &[String]),
    value: impl Fn(&SuccessRow) -> Option<f64>,
    label: impl Fn(&SuccessRow) -> String,
    tooltip: impl Fn(&SuccessRow) -> String,
) -> String {
    let mut out = String::new();
    let f = Frame {
        y1: plot.y1,
        ..group_frame()
    };
    open_svg(&mut out, plot.id, GROUP_SVG_WIDTH, 300.0, plot.title);
    f.y_axis(&mut out, plot.y_label);
    round_labels(&mut out, &f, rounds);
    let mut entries = Vec::new();
    for (m, method) in methods.iter().enumerate() {
        let colour = PALETTE[m % PALETTE.len()];
        let mine: Vec<(usize, &SuccessRow, f64)> = rows
            .iter()
            .filter(|row| &row.method == method)
            .filter_map(|row| {
                let r = rounds.iter().position(|r| r == &row.round)?;
                value(row).map(|v| (r, *row, v))
            })
            .collect();
        if mine.is_empty() {
            continue;
        }
        entries.push((method.clone(), colour.to_string(), "rect"));
        let _ = write!(out, r#"<g class="series" data-method="{}">"#, esc(method));
        for (r, row, v) in &mine {
            let (x, slot) = band_x(&f, rounds.len(), *r, methods.len(), m);
            let w = slot * 0.8;
            let y = f.y(v.clamp(0.0, plot.y1));
            let _ = write!(
                out,
                r#"<g class="bar"><title>{} {}: {}</title><rect x="{:.1}" y="{y:.1}" width="{w:.1}" height="{:.1}" fill="{colour}"/><text x="{x:.1}" y="{:.1}" text-anchor="middle" font-size="9">{}</text></g>"#,
                esc(method),
                esc(&row.round),
                esc(&tooltip(row)),
                x - w / 2.0,
                (f.bottom() - y).max(0.0),
                y - 3.0,
                esc(&label(row)),
            );
        }
        out.push_str("</g>");
    }
    legend(&mut out, f.right() + 16.0, f.top + 10.0, &entries);
    out.push_str("</svg>");
    out
}

/// A group title: `task · head · condition`.
pub(crate) fn group_title(task: &str, head: &str, condition: Condition) -> String {
    format!("{task} · {head} · {}", condition.as_str())
}

/// Polylines through `(x, Some(y))`, broken at `None`.
fn broken_line(out: &mut String, f: &Frame, pts: &[(f64, Option<f64>)], colour: &str, class: &str) {
    let mut run: Vec<String> = Vec::new();
    let flush = |run: &mut Vec<String>, out: &mut String| {
        if !run.is_empty() {
            let _ = write!(
                out,
                r#"<polyline class="{class}" points="{}" fill="none" stroke="{colour}" stroke-width="1.5"/>"#,
                run.join(" ")
            );
            run.clear();
        }
    };
    for (x, y) in pts {
        match y {
            Some(y) => run.push(format!("{:.1},{:.1}", f.x(*x), f.y(*y))),
            None => flush(&mut run, out),
        }
    }
    flush(&mut run, out);
}

/// A step line: value `pts[i].1` from `pts[i].0` to `pts[i + 1].0` (the last to `x_end`),
/// dashed; gaps where the value is `None`.
fn step_line(out: &mut String, f: &Frame, pts: &[(f64, Option<f64>)], x_end: f64, class: &str) {
    let mut d = String::new();
    let mut last: Option<f64> = None;
    for (i, (x, y)) in pts.iter().enumerate() {
        let next = pts.get(i + 1).map_or(x_end, |p| p.0).max(*x);
        if let Some(y) = y {
            if last.is_some() {
                let _ = write!(d, "L{:.1},{:.1}", f.x(*x), f.y(*y));
            } else {
                let _ = write!(d, "M{:.1},{:.1}", f.x(*x), f.y(*y));
            }
            let _ = write!(d, "L{:.1},{:.1}", f.x(next), f.y(*y));
        }
        last = *y;
    }
    if !d.is_empty() {
        let _ = write!(
            out,
            r##"<path class="{class}" d="{d}" fill="none" stroke="#333" stroke-width="1.2" stroke-dasharray="5 3"/>"##
        );
    }
}

fn event_colour(kind: &str) -> &'static str {
    match kind {
        "perturbation" => "#7b3294",
        "failure_visible" => "#c00000",
        "recovered" => "#1b7837",
        _ => "#999999",
    }
}

fn x_range(tl: &Timeline) -> (f64, f64) {
    let last = tl
        .evaluations
        .iter()
        .map(|e| e.time)
        .chain(tl.intervals.iter().map(|i| i.end))
        .chain(tl.events.iter().map(|e| e.time))
        .fold(tl.duration, f64::max);
    (0.0, last.max(1e-3))
}

fn shading(out: &mut String, f: &Frame, tl: &Timeline, top: f64, bottom: f64, opacity: f64) {
    for i in &tl.intervals {
        let (fill, class) = match i.authority {
            Authority::Policy => (POLICY_FILL, "authority-policy"),
            Authority::Operator => (OPERATOR_FILL, "authority-operator"),
        };
        let (x0, x1) = (f.x(i.start), f.x(i.end));
        let _ = write!(
            out,
            r#"<rect class="{class}" x="{x0:.1}" y="{top:.1}" width="{:.1}" height="{:.1}" fill="{fill}" fill-opacity="{opacity}"><title>{} steps {}..{} ({:.2}-{:.2} s)</title></rect>"#,
            (x1 - x0).max(0.5),
            bottom - top,
            match i.authority {
                Authority::Policy => "policy",
                Authority::Operator => "operator",
            },
            i.first_step,
            i.end_step,
            i.start,
            i.end
        );
    }
}

/// The layout of the timeline and reference plots (shared so that their x axes line up).
const TL_LEFT: f64 = 70.0;
const TL_WIDTH: f64 = 760.0;
const TL_SVG_WIDTH: f64 = 1000.0;

/// `s` against `theta_s` and `r_bar` against `theta_r` over the episode, on two stacked panels
/// shaded by who executed each interval, with the authority switches as solid rules and the
/// ground-truth world events as dashed ones.
pub(crate) fn timeline_plot(id: &str, title: &str, tl: &Timeline) -> String {
    let mut out = String::new();
    let (x0, x1) = x_range(tl);
    let s_range = padded(
        tl.evaluations
            .iter()
            .flat_map(|e| [e.visual_support, e.threshold_support])
            .flatten(),
    );
    let r_range = padded(
        tl.evaluations
            .iter()
            .flat_map(|e| [e.action_risk_smoothed, e.threshold_risk])
            .flatten(),
    );
    let top = Frame {
        left: TL_LEFT,
        top: 64.0,
        width: TL_WIDTH,
        height: 150.0,
        x0,
        x1,
        y0: s_range.0,
        y1: s_range.1,
    };
    let bottom = Frame {
        top: top.bottom() + 20.0,
        y0: r_range.0,
        y1: r_range.1,
        ..top
    };
    let height = bottom.bottom() + 44.0;
    open_svg(&mut out, id, TL_SVG_WIDTH, height, title);
    out.push_str(r#"<g class="shading">"#);
    shading(&mut out, &top, tl, top.top, top.bottom(), 1.0);
    shading(&mut out, &bottom, tl, bottom.top, bottom.bottom(), 1.0);
    out.push_str("</g>");
    top.y_axis(&mut out, "visual support s");
    bottom.y_axis(&mut out, "smoothed risk r_bar");
    bottom.x_axis(&mut out, "time since episode start (s)");
    if tl.evaluations.is_empty() {
        let _ = write!(
            out,
            r##"<text x="{:.1}" y="{:.1}" text-anchor="middle" font-size="12" fill="#666">no evaluations recorded</text>"##,
            top.left + top.width / 2.0,
            top.top + top.height / 2.0
        );
    }
    let s: Vec<(f64, Option<f64>)> = tl
        .evaluations
        .iter()
        .map(|e| (e.time, e.visual_support))
        .collect();
    let ts: Vec<(f64, Option<f64>)> = tl
        .evaluations
        .iter()
        .map(|e| (e.time, e.threshold_support))
        .collect();
    let r: Vec<(f64, Option<f64>)> = tl
        .evaluations
        .iter()
        .map(|e| (e.time, e.action_risk_smoothed))
        .collect();
    let tr: Vec<(f64, Option<f64>)> = tl
        .evaluations
        .iter()
        .map(|e| (e.time, e.threshold_risk))
        .collect();
    step_line(&mut out, &top, &ts, x1, "threshold-support");
    step_line(&mut out, &bottom, &tr, x1, "threshold-risk");
    broken_line(&mut out, &top, &s, S_COLOUR, "visual-support");
    broken_line(&mut out, &bottom, &r, R_COLOUR, "risk-smoothed");
    for (f, values, colour) in [(&top, 0usize, S_COLOUR), (&bottom, 1, R_COLOUR)] {
        for e in &tl.evaluations {
            let v = if values == 0 {
                e.visual_support
            } else {
                e.action_risk_smoothed
            };
            let Some(v) = v else { continue };
            let fill = if e.accepted { colour } else { "#fff" };
            let _ = write!(
                out,
                r#"<circle class="evaluation" cx="{:.1}" cy="{:.1}" r="2.5" fill="{fill}" stroke="{colour}"><title>step {} ({} mode, {:.2} s): s {} / theta_s {}, r_bar {} / theta_r {}, {}{}{}</title></circle>"#,
                f.x(e.time),
                f.y(v),
                e.frame,
                e.mode.as_str(),
                e.time,
                opt(e.visual_support),
                opt(e.threshold_support),
                opt(e.action_risk_smoothed),
                opt(e.threshold_risk),
                if e.accepted { "accepted" } else { "rejected" },
                if e.switched { ", switched" } else { "" },
                if e.applied { "" } else { " (not applied)" }
            );
        }
    }
    out.push_str(r#"<g class="world-events">"#);
    for (k, ev) in tl.events.iter().enumerate() {
        let x = top.x(ev.time);
        let colour = event_colour(&ev.kind);
        let label_y = 30.0 + (k % 3) as f64 * 10.0;
        let _ = write!(
            out,
            r#"<g class="world-event" data-kind="{}"><title>{} at {:.2} s: {}</title><line x1="{x:.1}" y1="{:.1}" x2="{x:.1}" y2="{:.1}" stroke="{colour}" stroke-width="1.5" stroke-dasharray="2 2"/><path d="M{:.1},{:.1}l4,-7h-8z" fill="{colour}"/><text x="{:.1}" y="{label_y:.1}" font-size="9" fill="{colour}">{}</text></g>"#,
            esc(&ev.kind),
            esc(&ev.kind),
            ev.time,
            esc(&ev.detail),
            top.top,
            bottom.bottom(),
            x,
            top.top,
            x + 2.0,
            esc(&ev.kind)
        );
    }
    out.push_str("</g><g class=\"switches\">");
    // Labels only where they do not run into the previous one (every rule keeps its tooltip).
    let mut last_label = f64::NEG_INFINITY;
    for sw in &tl.switches {
        let x = top.x(sw.time);
        let label = match sw.to {
            Authority::Operator => "cut-in",
            Authority::Policy => "cut-out",
        };
        let text = if x - last_label >= 40.0 {
            last_label = x;
            format!(
                r#"<text x="{:.1}" y="{:.1}" font-size="9">{label}</text>"#,
                x + 2.0,
                top.top - 4.0
            )
        } else {
            String::new()
        };
        let _ = write!(
            out,
            r##"<g class="switch"><title>{label} ({}) at {:.2} s, step {}</title><line x1="{x:.1}" y1="{:.1}" x2="{x:.1}" y2="{:.1}" stroke="#000" stroke-width="1.5"/>{text}</g>"##,
            esc(&sw.cause),
            sw.time,
            sw.step,
            top.top - 2.0,
            bottom.bottom(),
        );
    }
    out.push_str("</g>");
    let mut entries = vec![
        (
            "s (filled: accepted)".to_string(),
            S_COLOUR.to_string(),
            "point",
        ),
        ("theta_s".to_string(), "#333".to_string(), "dash"),
        ("r_bar".to_string(), R_COLOUR.to_string(), "point"),
        ("theta_r".to_string(), "#333".to_string(), "dash"),
        (
            "policy executes".to_string(),
            POLICY_FILL.to_string(),
            "rect",
        ),
        (
            "operator executes".to_string(),
            OPERATOR_FILL.to_string(),
            "rect",
        ),
        ("switch".to_string(), "#000".to_string(), "line"),
    ];
    let mut kinds: Vec<&str> = tl.events.iter().map(|e| e.kind.as_str()).collect();
    kinds.sort_unstable();
    kinds.dedup();
    for k in kinds {
        entries.push((k.to_string(), event_colour(k).to_string(), "dash"));
    }
    legend(&mut out, top.right() + 20.0, top.top + 6.0, &entries);
    out.push_str("</svg>");
    out
}

fn opt(v: Option<f64>) -> String {
    v.map_or_else(|| "n/a".into(), |v| format!("{v:.4}"))
}

/// The top reference of each evaluation over time: `u` (its step in the reference trajectory)
/// on the y axis, one colour per reference trajectory.
pub(crate) fn references_plot(id: &str, title: &str, tl: &Timeline) -> String {
    let mut out = String::new();
    let (x0, x1) = x_range(tl);
    let refs: Vec<(f64, &str, u64)> = tl
        .evaluations
        .iter()
        .filter_map(|e| e.reference.as_ref().map(|(t, u)| (e.time, t.as_str(), *u)))
        .collect();
    let max_u = refs.iter().map(|r| r.2).max().unwrap_or(1).max(1) as f64;
    let f = Frame {
        left: TL_LEFT,
        top: 30.0,
        width: TL_WIDTH,
        height: 90.0,
        x0,
        x1,
        y0: 0.0,
        y1: max_u * 1.05,
    };
    open_svg(&mut out, id, TL_SVG_WIDTH, f.bottom() + 44.0, title);
    shading(&mut out, &f, tl, f.top, f.bottom(), 0.6);
    f.y_axis(&mut out, "u");
    f.x_axis(&mut out, "time since episode start (s)");
    let mut names: Vec<&str> = Vec::new();
    for (_, t, _) in &refs {
        if !names.contains(t) {
            names.push(t);
        }
    }
    for (time, t, u) in &refs {
        let k = names.iter().position(|n| n == t).unwrap_or(0);
        let _ = write!(
            out,
            r#"<circle class="reference" cx="{:.1}" cy="{:.1}" r="2.5" fill="{}"><title>{:.2} s: {} u = {u}</title></circle>"#,
            f.x(*time),
            f.y(*u as f64),
            PALETTE[k % PALETTE.len()],
            time,
            esc(t)
        );
    }
    let mut entries: Vec<(String, String, &str)> = names
        .iter()
        .take(5)
        .enumerate()
        .map(|(k, n)| {
            (
                n.to_string(),
                PALETTE[k % PALETTE.len()].to_string(),
                "point",
            )
        })
        .collect();
    if names.len() > 5 {
        entries.push((format!("... {} in all", names.len()), "#fff".into(), "rect"));
    }
    if refs.is_empty() {
        let _ = write!(
            out,
            r##"<text x="{:.1}" y="{:.1}" text-anchor="middle" font-size="12" fill="#666">no references recorded</text>"##,
            f.left + f.width / 2.0,
            f.top + f.height / 2.0
        );
    }
    legend(&mut out, f.right() + 20.0, f.top + 6.0, &entries);
    out.push_str("</svg>");
    out
}
