//! The result figures (PNG, plotters): the paths flown against the reference, the inferred
//! latent and the tracking error over time.

use std::path::Path;

use anyhow::{anyhow, Context};
use plotters::prelude::*;
use skyhook_msgs::PayloadState;

use crate::flight_record::FlightRecord;
use crate::report::{errors_over_time, IMAGE_HEIGHT_PX, IMAGE_WIDTH_PX};
use crate::task::PickupTask;
use crate::trial::{Course, Method};

const FONT: &str = "sans-serif";
/// Where the label font is looked for (Debian/Ubuntu `fonts-dejavu-core`, Fedora, Arch).
const FONT_FILES: &[&str] = &[
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu-sans-fonts/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
];

/// Registers the label font once.
fn font() -> anyhow::Result<()> {
    static REGISTERED: std::sync::OnceLock<Result<(), String>> = std::sync::OnceLock::new();
    REGISTERED
        .get_or_init(|| {
            let (path, bytes) = FONT_FILES
                .iter()
                .find_map(|p| std::fs::read(p).ok().map(|b| (*p, b)))
                .ok_or_else(|| {
                    format!(
                        "no label font: install fonts-dejavu-core (looked for {})",
                        FONT_FILES.join(", ")
                    )
                })?;
            let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
            plotters::style::register_font(FONT, FontStyle::Normal, bytes)
                .map_err(|_| format!("{path} is not a usable font"))
        })
        .clone()
        .map_err(|e| anyhow!(e))
}

fn colour(method: Method) -> RGBColor {
    match method {
        Method::Latent => RGBColor(214, 39, 40),
        Method::LatentPrior => RGBColor(255, 152, 150),
        Method::Known => RGBColor(148, 103, 189),
        Method::Mbrl => RGBColor(23, 190, 207),
        Method::History => RGBColor(31, 119, 180),
        Method::Pid => RGBColor(44, 160, 44),
        Method::Oracle => RGBColor(90, 90, 90),
    }
}

const REFERENCE: RGBColor = RGBColor(0, 0, 0);
const PERIOD_S: f64 = 0.25;

fn draw_err<E: std::fmt::Debug>(e: E) -> anyhow::Error {
    anyhow!("drawing: {e:?}")
}

/// A course whose image height stays put (the figure-8, the obstacle) lies in the lateral-
/// depth plane and is drawn with the blob's side (√area) for depth; others in the image plane.
fn in_depth_plane(waypoints: &[PayloadState]) -> bool {
    let (lo, hi) = waypoints.iter().fold((f64::MAX, f64::MIN), |(lo, hi), w| {
        (lo.min(w.v_frac), hi.max(w.v_frac))
    });
    hi - lo < 0.02
}

fn path_point(depth: bool, u_px: f64, v_px: f64, area_px2: f64) -> (f64, f64) {
    if depth {
        (u_px, area_px2.max(0.0).sqrt())
    } else {
        (u_px, v_px)
    }
}

fn reference_points(waypoints: &[PayloadState], closed: bool) -> Vec<(f64, f64)> {
    let depth = in_depth_plane(waypoints);
    let mut points: Vec<(f64, f64)> = waypoints
        .iter()
        .map(|w| {
            path_point(
                depth,
                w.u_frac * IMAGE_WIDTH_PX,
                w.v_frac * IMAGE_HEIGHT_PX,
                w.area_frac * IMAGE_WIDTH_PX * IMAGE_HEIGHT_PX,
            )
        })
        .collect();
    if closed {
        if let Some(&first) = points.first() {
            points.push(first);
        }
    }
    points
}

/// The payload as flown from the path's start, in the sim's exact projection.
fn flown_points(record: &FlightRecord) -> Vec<(f64, f64)> {
    let depth = in_depth_plane(&record.waypoints);
    let from = record.started_at.unwrap_or(0);
    record
        .truth
        .range(from..)
        .filter(|(_, t)| t.in_view)
        .map(|(_, t)| path_point(depth, t.u_px, t.v_px, t.area_px2))
        .collect()
}

fn panel_ranges(
    waypoints: &[PayloadState],
) -> (std::ops::Range<f64>, std::ops::Range<f64>, &'static str) {
    if in_depth_plane(waypoints) {
        (0.0..IMAGE_WIDTH_PX, 5.0..45.0, "blob side √area (px)")
    } else {
        // Image rows grow downwards: the axis is drawn reversed, as the camera sees it.
        (0.0..IMAGE_WIDTH_PX, IMAGE_HEIGHT_PX..0.0, "v (px)")
    }
}

/// The points inside a panel's ranges (either way round): plotters does not clip series.
fn inside(
    points: Vec<(f64, f64)>,
    x: &std::ops::Range<f64>,
    y: &std::ops::Range<f64>,
) -> Vec<(f64, f64)> {
    let within =
        |v: f64, r: &std::ops::Range<f64>| v >= r.start.min(r.end) && v <= r.start.max(r.end);
    points
        .into_iter()
        .filter(|&(px, py)| within(px, x) && within(py, y))
        .collect()
}

type Chart<'a, 'b> = ChartContext<
    'a,
    BitMapBackend<'b>,
    Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>,
>;

/// A panel with its caption, ranges and labelled axes.
#[allow(clippy::too_many_arguments)]
fn panel_chart<'a, 'b>(
    area: &'a DrawingArea<BitMapBackend<'b>, plotters::coord::Shift>,
    caption: &str,
    caption_size: u32,
    x: std::ops::Range<f64>,
    y: std::ops::Range<f64>,
    x_desc: &str,
    y_desc: &str,
) -> anyhow::Result<Chart<'a, 'b>> {
    let mut chart = ChartBuilder::on(area)
        .caption(caption, (FONT, caption_size))
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(48)
        .build_cartesian_2d(x, y)
        .map_err(draw_err)?;
    chart
        .configure_mesh()
        .x_desc(x_desc)
        .y_desc(y_desc)
        .label_style((FONT, 14))
        .draw()
        .map_err(draw_err)?;
    Ok(chart)
}

fn legend<'a, 'b: 'a>(chart: &mut Chart<'a, 'b>) -> anyhow::Result<()> {
    chart
        .configure_series_labels()
        .label_font((FONT, 14))
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(draw_err)
}

/// Closed courses (the paper's paths) are drawn as loops.
fn closed(course: &Course) -> bool {
    course.shape().is_some()
}

/// The paper's figure of paths: for each path and cable, the reference and each method's
/// first trial.
pub fn paths(
    out: &Path,
    flights: &[FlightRecord],
    courses: &[Course],
    cables_cm: &[u32],
) -> anyhow::Result<()> {
    font()?;
    let size = (500 * courses.len() as u32, 500 * cables_cm.len() as u32);
    let root = BitMapBackend::new(out, size).into_drawing_area();
    root.fill(&WHITE).map_err(draw_err)?;
    let panels = root.split_evenly((cables_cm.len(), courses.len()));
    for (i, panel) in panels.iter().enumerate() {
        let cable_cm = cables_cm[i / courses.len()];
        let course = &courses[i % courses.len()];
        let waypoints = course.waypoints();
        let (x, y, y_label) = panel_ranges(&waypoints);
        let (x_range, y_range) = (x.clone(), y.clone());
        let caption = format!("{} — {cable_cm} cm cable", course.name());
        let mut chart = panel_chart(panel, &caption, 22, x, y, "u (px)", y_label)?;
        chart
            .draw_series(LineSeries::new(
                reference_points(&waypoints, closed(course)),
                REFERENCE.stroke_width(3),
            ))
            .map_err(draw_err)?
            .label("reference")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], REFERENCE));
        let mut drawn = std::collections::BTreeSet::new();
        for f in flights {
            if f.path != course.name()
                || crate::report::cm(f.cable_length_m) != cable_cm
                || !drawn.insert(f.method)
            {
                continue;
            }
            let c = colour(f.method);
            chart
                .draw_series(LineSeries::new(
                    inside(flown_points(f), &x_range, &y_range),
                    c.stroke_width(2),
                ))
                .map_err(draw_err)?
                .label(f.method.name())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], c));
        }
        legend(&mut chart)?;
    }
    root.present()
        .map_err(draw_err)
        .with_context(|| format!("writing {}", out.display()))
}

/// Black vertical lines at a task's phase boundaries (pick-up, release), as the paper draws them.
fn phase_lines<'a, 'b: 'a>(
    chart: &mut Chart<'a, 'b>,
    flight: &FlightRecord,
    lo: f64,
    hi: f64,
) -> anyhow::Result<()> {
    for mark in &flight.detected_phases {
        let x = mark.tick as f64 * PERIOD_S;
        chart
            .draw_series(LineSeries::new([(x, lo), (x, hi)], BLACK.stroke_width(2)))
            .map_err(draw_err)?;
    }
    Ok(())
}

/// μ ± σ of the first latent dimension over time (s), and the tracking error over time.
fn latent_and_error_panels(
    top: &DrawingArea<BitMapBackend, plotters::coord::Shift>,
    bottom: &DrawingArea<BitMapBackend, plotters::coord::Shift>,
    title: &str,
    flights: &[&FlightRecord],
) -> anyhow::Result<()> {
    let mut lo: f64 = -1.0;
    let mut hi: f64 = 1.0;
    let mut t_max: f64 = 1.0;
    for f in flights {
        for (tick, mean, var) in &f.posteriors {
            let (m, s) = (mean[0], var[0].max(0.0).sqrt());
            lo = lo.min(m - s);
            hi = hi.max(m + s);
            t_max = t_max.max(*tick as f64 * PERIOD_S);
        }
        if let Some((&last, _)) = f.states.last_key_value() {
            t_max = t_max.max(last as f64 * PERIOD_S);
        }
    }
    let caption = format!("{title}: inferred z (μ ± σ)");
    let mut chart = panel_chart(top, &caption, 20, 0.0..t_max, lo..hi, "time (s)", "z")?;
    for f in flights {
        let c = colour(f.method);
        let band: Vec<(f64, f64)> = f
            .posteriors
            .iter()
            .map(|(t, m, v)| (*t as f64 * PERIOD_S, m[0] + v[0].max(0.0).sqrt()))
            .chain(
                f.posteriors
                    .iter()
                    .rev()
                    .map(|(t, m, v)| (*t as f64 * PERIOD_S, m[0] - v[0].max(0.0).sqrt())),
            )
            .collect();
        chart
            .draw_series(std::iter::once(Polygon::new(band, c.mix(0.2).filled())))
            .map_err(draw_err)?;
        chart
            .draw_series(LineSeries::new(
                f.posteriors
                    .iter()
                    .map(|(t, m, _)| (*t as f64 * PERIOD_S, m[0])),
                c.stroke_width(2),
            ))
            .map_err(draw_err)?
            .label(f.method.name())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], c));
        if let Some(start) = f.started_at {
            let x = start as f64 * PERIOD_S;
            chart
                .draw_series(LineSeries::new([(x, lo), (x, hi)], c.mix(0.5)))
                .map_err(draw_err)?;
        }
        phase_lines(&mut chart, f, lo, hi)?;
    }
    legend(&mut chart)?;

    let errors: Vec<(Method, Vec<(u64, f64)>)> = flights
        .iter()
        .map(|f| (f.method, errors_over_time(f)))
        .collect();
    let e_max = errors
        .iter()
        .flat_map(|(_, e)| e.iter().map(|x| x.1))
        .fold(10.0, f64::max);
    let caption = format!("{title}: tracking error");
    let y = 0.0..e_max * 1.05;
    let mut chart = panel_chart(
        bottom,
        &caption,
        20,
        0.0..t_max,
        y,
        "time (s)",
        "error (px)",
    )?;
    for f in flights {
        phase_lines(&mut chart, f, 0.0, e_max * 1.05)?;
    }
    for (method, e) in errors {
        let c = colour(method);
        chart
            .draw_series(LineSeries::new(
                e.iter().map(|(t, v)| (*t as f64 * PERIOD_S, *v)),
                c.stroke_width(2),
            ))
            .map_err(draw_err)?
            .label(method.name())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], c));
    }
    legend(&mut chart)?;
    Ok(())
}

/// The paper's test-time figure: for each cable, the latent and known methods' inferred z and
/// tracking error over one flight of `path`.
pub fn test_time(
    out: &Path,
    flights: &[FlightRecord],
    course: &str,
    cables_cm: &[u32],
) -> anyhow::Result<()> {
    font()?;
    let root = BitMapBackend::new(out, (800 * cables_cm.len() as u32, 900)).into_drawing_area();
    root.fill(&WHITE).map_err(draw_err)?;
    let columns = root.split_evenly((1, cables_cm.len()));
    for (column, &cable_cm) in columns.iter().zip(cables_cm) {
        let (top, bottom) = column.split_vertically(450);
        let mut chosen = Vec::new();
        for method in [Method::Latent, Method::Known] {
            if let Some(f) = flights.iter().find(|f| {
                f.method == method
                    && f.path == course
                    && crate::report::cm(f.cable_length_m) == cable_cm
            }) {
                chosen.push(f);
            }
        }
        latent_and_error_panels(&top, &bottom, &format!("{course} {cable_cm} cm"), &chosen)?;
    }
    root.present()
        .map_err(draw_err)
        .with_context(|| format!("writing {}", out.display()))
}

/// Every flight's posterior over time, one panel per cable: each trial of `method` on every
/// path its mean (first dimension) as a line, coloured by path, with a faint ±σ band: where
/// the posteriors overshoot, how far they scatter across episodes, when they settle.
pub fn posterior_trajectories(
    out: &Path,
    flights: &[FlightRecord],
    method: Method,
    cables_cm: &[u32],
) -> anyhow::Result<()> {
    font()?;
    let root = BitMapBackend::new(out, (800 * cables_cm.len() as u32, 500)).into_drawing_area();
    root.fill(&WHITE).map_err(draw_err)?;
    let path_colours = [
        RGBColor(214, 39, 40),
        RGBColor(31, 119, 180),
        RGBColor(44, 160, 44),
        RGBColor(148, 103, 189),
    ];
    let mut paths: Vec<&str> = Vec::new();
    for f in flights.iter().filter(|f| f.method == method) {
        if !paths.contains(&f.path.as_str()) {
            paths.push(&f.path);
        }
    }
    for (panel, &cable_cm) in root
        .split_evenly((1, cables_cm.len()))
        .iter()
        .zip(cables_cm)
    {
        let chosen: Vec<&FlightRecord> = flights
            .iter()
            .filter(|f| {
                f.method == method
                    && crate::report::cm(f.cable_length_m) == cable_cm
                    && !f.posteriors.is_empty()
            })
            .collect();
        let (mut lo, mut hi, mut t_max) = (-1.0f64, 1.0f64, 1.0f64);
        for f in &chosen {
            for (tick, mean, var) in &f.posteriors {
                let (m, sd) = (mean[0], var[0].max(0.0).sqrt());
                (lo, hi) = (lo.min(m - sd), hi.max(m + sd));
                t_max = t_max.max(*tick as f64 * PERIOD_S);
            }
        }
        let caption = format!(
            "{} {cable_cm} cm: z over time, {} flights (μ, ±σ faint)",
            method.name(),
            chosen.len()
        );
        let mut chart = panel_chart(panel, &caption, 20, 0.0..t_max, lo..hi, "time (s)", "z")?;
        for (i, path) in paths.iter().enumerate() {
            let c = path_colours[i % path_colours.len()];
            let mut labelled = false;
            for f in chosen.iter().filter(|f| f.path == *path) {
                let at = |t: &u64| *t as f64 * PERIOD_S;
                let band: Vec<(f64, f64)> = f
                    .posteriors
                    .iter()
                    .map(|(t, m, v)| (at(t), m[0] + v[0].max(0.0).sqrt()))
                    .chain(
                        f.posteriors
                            .iter()
                            .rev()
                            .map(|(t, m, v)| (at(t), m[0] - v[0].max(0.0).sqrt())),
                    )
                    .collect();
                chart
                    .draw_series(std::iter::once(Polygon::new(band, c.mix(0.06).filled())))
                    .map_err(draw_err)?;
                let line = chart
                    .draw_series(LineSeries::new(
                        f.posteriors.iter().map(|(t, m, _)| (at(t), m[0])),
                        c.mix(0.8).stroke_width(1),
                    ))
                    .map_err(draw_err)?;
                if !labelled {
                    labelled = true;
                    line.label(*path)
                        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], c));
                }
            }
        }
        legend(&mut chart)?;
    }
    root.present()
        .map_err(draw_err)
        .with_context(|| format!("writing {}", out.display()))
}

/// The thumbnail: one flight of the circle with its latent and error over time.
pub fn thumbnail(out: &Path, flight: &FlightRecord) -> anyhow::Result<()> {
    font()?;
    let root = BitMapBackend::new(out, (1500, 500)).into_drawing_area();
    root.fill(&WHITE).map_err(draw_err)?;
    let (left, right) = root.split_horizontally(520);
    let (x, y, y_label) = panel_ranges(&flight.waypoints);
    let (x_range, y_range) = (x.clone(), y.clone());
    let cable_cm = (flight.cable_length_m * 100.0).round();
    let caption = format!("{} on the circle, {cable_cm} cm", flight.method.label());
    let mut chart = panel_chart(&left, &caption, 20, x, y, "u (px)", y_label)?;
    chart
        .draw_series(LineSeries::new(
            reference_points(&flight.waypoints, true),
            REFERENCE.stroke_width(3),
        ))
        .map_err(draw_err)?;
    chart
        .draw_series(LineSeries::new(
            inside(flown_points(flight), &x_range, &y_range),
            colour(flight.method).stroke_width(2),
        ))
        .map_err(draw_err)?;
    let (top, bottom) = right.split_vertically(250);
    latent_and_error_panels(&top, &bottom, "flight", &[flight])?;
    root.present()
        .map_err(draw_err)
        .with_context(|| format!("writing {}", out.display()))
}

/// The pick-up task in the image (the paper's magnetic figure): the legs' reference, each
/// method's first flight of the magnet, the payload on its stand (green) and where it was picked
/// up (circle) and released (cross).
pub fn task(out: &Path, flights: &[FlightRecord], task: &PickupTask) -> anyhow::Result<()> {
    font()?;
    let root = BitMapBackend::new(out, (900, 700)).into_drawing_area();
    root.fill(&WHITE).map_err(draw_err)?;
    let (x, y) = (0.0..IMAGE_WIDTH_PX, IMAGE_HEIGHT_PX..0.0);
    let (x_range, y_range) = (x.clone(), y.clone());
    let mut chart = panel_chart(
        &root,
        "pick-up, carry, release, return: the magnet in the image",
        22,
        x,
        y,
        "u (px)",
        "v (px)",
    )?;
    let px = |w: &PayloadState| (w.u_frac * IMAGE_WIDTH_PX, w.v_frac * IMAGE_HEIGHT_PX);
    chart
        .draw_series(LineSeries::new(
            task.waypoints().iter().map(px),
            REFERENCE.stroke_width(3),
        ))
        .map_err(draw_err)?
        .label("reference")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], REFERENCE));
    let payload = px(&task.payload_image);
    let green = RGBColor(40, 170, 60);
    chart
        .draw_series(std::iter::once(Circle::new(payload, 9, green.filled())))
        .map_err(draw_err)?
        .label("payload on its stand")
        .legend(move |(x, y)| Circle::new((x + 9, y), 5, green.filled()));
    let mut drawn = std::collections::BTreeSet::new();
    for f in flights.iter().filter(|f| drawn.insert(f.method)) {
        let c = colour(f.method);
        let points: Vec<(f64, f64)> = f
            .truth
            .values()
            .filter(|t| t.in_view)
            .map(|t| (t.u_px, t.v_px))
            .collect();
        // One pixel wide: plotters draws wide lines with spikes at the sharp turns of a
        // swinging magnet's track.
        chart
            .draw_series(LineSeries::new(
                inside(points, &x_range, &y_range),
                c.stroke_width(1),
            ))
            .map_err(draw_err)?
            .label(f.method.name())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], c));
        for mark in &f.detected_phases {
            let Some(t) = f.truth.get(&mark.tick) else {
                continue;
            };
            let at = (t.u_px, t.v_px);
            if mark.phase == "attached" {
                chart
                    .draw_series(std::iter::once(Circle::new(at, 7, c.stroke_width(3))))
                    .map_err(draw_err)?;
            } else {
                chart
                    .draw_series(std::iter::once(Cross::new(at, 8, c.stroke_width(3))))
                    .map_err(draw_err)?;
            }
        }
    }
    legend(&mut chart)?;
    root.present()
        .map_err(draw_err)
        .with_context(|| format!("writing {}", out.display()))
}

/// The paper's magnetic thumbnail: one task's inferred latent and tracking error over time,
/// the phase boundaries (pick-up, release) as black lines.
pub fn task_timeline(out: &Path, flight: &FlightRecord) -> anyhow::Result<()> {
    font()?;
    let root = BitMapBackend::new(out, (1100, 800)).into_drawing_area();
    root.fill(&WHITE).map_err(draw_err)?;
    let (top, bottom) = root.split_vertically(400);
    let title = format!("{} pick-up task", flight.method.name());
    latent_and_error_panels(&top, &bottom, &title, &[flight])?;
    root.present()
        .map_err(draw_err)
        .with_context(|| format!("writing {}", out.display()))
}
