//! Renders recorded frames to PNG with plotters: a side view (x–z) and a top view
//! (x–y) per frame, `frame_peak.png` (the frame with the most material in the air) and
//! `pour.png`, a strip of side views: flow start, peak, end.

use crate::episode::STAGE_LABELS;
use crate::record::{Frame, RecordMeta, read_recording};
use anyhow::Context;
use plotters::coord::Shift;
use plotters::prelude::*;
use rapier3d::prelude::{Pose, Vec3};
use std::path::{Path, PathBuf};

const SRC_COLOR: RGBColor = RGBColor(40, 90, 200);
const RCV_COLOR: RGBColor = RGBColor(30, 140, 60);
const FINGER_COLOR: RGBColor = RGBColor(120, 120, 120);
const PART_COLOR: RGBColor = RGBColor(220, 120, 20);

/// Which frames to show: the end of the move, `n − 2` spread over the flow control,
/// and the last frame.
pub fn pick_frames(frames: &[Frame], n: usize) -> Vec<usize> {
    if frames.is_empty() || n == 0 {
        return vec![];
    }
    let last = frames.len() - 1;
    let flow: Vec<usize> = (0..frames.len())
        .filter(|&i| frames[i].stage == 3)
        .collect();
    let mut out = Vec::new();
    match (flow.first(), flow.last()) {
        (Some(&a), Some(&b)) if n >= 3 => {
            out.push(a.saturating_sub(1));
            let k = n - 2;
            for j in 0..k {
                out.push(a + (b - a) * (j + 1) / (k + 1));
            }
            out.push(last);
        }
        _ => {
            for j in 0..n {
                out.push(last * j / (n - 1).max(1));
            }
        }
    }
    out.dedup();
    out
}

/// Renders `n` frames of the recording in `record` into `out`; returns the files.
pub fn render_recording(record: &Path, out: &Path, n: usize) -> anyhow::Result<Vec<PathBuf>> {
    let (meta, frames) =
        read_recording(record).with_context(|| format!("reading {}", record.display()))?;
    anyhow::ensure!(!frames.is_empty(), "{} has no frames", record.display());
    std::fs::create_dir_all(out)?;
    let picks = pick_frames(&frames, n);
    let mut files = Vec::new();
    for (k, &i) in picks.iter().enumerate() {
        let path = out.join(format!("frame_{k:02}.png"));
        {
            let root = BitMapBackend::new(&path, (900, 360)).into_drawing_area();
            root.fill(&WHITE)?;
            let (left, right) = root.split_horizontally(540);
            draw_view(&left, &meta, &frames[i], View::Side, true)?;
            draw_view(&right, &meta, &frames[i], View::Top, true)?;
            root.present()?;
        }
        files.push(path);
    }
    // The frame with the most material in the air, and a strip: start of the flow,
    // that frame, the end.
    let peak = (0..frames.len())
        .max_by_key(|&i| (airborne(&meta, &frames[i]), usize::MAX - i))
        .unwrap_or(0);
    let path = out.join("frame_peak.png");
    {
        let root = BitMapBackend::new(&path, (900, 360)).into_drawing_area();
        root.fill(&WHITE)?;
        let (left, right) = root.split_horizontally(540);
        draw_view(&left, &meta, &frames[peak], View::Side, true)?;
        draw_view(&right, &meta, &frames[peak], View::Top, true)?;
        root.present()?;
    }
    files.push(path);
    let first_flow = picks.get(1).copied().unwrap_or(0).min(peak);
    let strip_picks = vec![first_flow, peak, frames.len() - 1];
    let path = out.join("pour.png");
    {
        let w = 300 * strip_picks.len() as u32;
        let root = BitMapBackend::new(&path, (w.max(300), 240)).into_drawing_area();
        root.fill(&WHITE)?;
        let areas = root.split_evenly((1, strip_picks.len().max(1)));
        for (a, &i) in areas.iter().zip(&strip_picks) {
            draw_view(a, &meta, &frames[i], View::Side, false)?;
        }
        root.present()?;
    }
    files.push(path);
    Ok(files)
}

/// Spheres outside both cups and above the table: the stream.
pub fn airborne(meta: &RecordMeta, f: &Frame) -> usize {
    let g = &meta.geometry;
    let inside = |pose: &Pose, half: f64, height: f64, p: Vec3| {
        let l = pose.inverse_transform_point(p);
        l.x.abs() as f64 <= half && l.y.abs() as f64 <= half && (l.z as f64) <= height
    };
    let (src, rcv) = (f.bodies[0].pose(), f.bodies[1].pose());
    f.particles
        .iter()
        .map(|p| Vec3::from_array(*p))
        .filter(|&p| {
            p.z as f64 > 2.0 * meta.radius
                && !inside(&src, g.src_half, g.src_height + meta.radius, p)
                && !inside(&rcv, g.rcv_half, g.rcv_height + meta.radius, p)
        })
        .count()
}

#[derive(Clone, Copy, PartialEq)]
enum View {
    Side,
    Top,
}

fn project(v: View, p: Vec3) -> (f64, f64) {
    match v {
        View::Side => (p.x as f64, p.z as f64),
        View::Top => (p.x as f64, p.y as f64),
    }
}

/// Outline of a box cup (or a finger) in the view: the side view shows the U profile in
/// the y = 0 plane, the top view the rim square.
fn cup_outline(v: View, pose: &Pose, half: f64, height: f64) -> Vec<(f64, f64)> {
    let (a, h) = (half as f32, height as f32);
    let pts = match v {
        View::Side => vec![
            Vec3::new(-a, 0.0, h),
            Vec3::new(-a, 0.0, 0.0),
            Vec3::new(a, 0.0, 0.0),
            Vec3::new(a, 0.0, h),
        ],
        View::Top => vec![
            Vec3::new(-a, -a, h),
            Vec3::new(a, -a, h),
            Vec3::new(a, a, h),
            Vec3::new(-a, a, h),
            Vec3::new(-a, -a, h),
        ],
    };
    pts.into_iter()
        .map(|p| project(v, pose.transform_point(p)))
        .collect()
}

/// Drops consecutive (near-)duplicate points: plotters' thick lines break on
/// zero-length segments.
fn dedup(mut pts: Vec<(f64, f64)>) -> Vec<(f64, f64)> {
    pts.dedup_by(|a, b| (a.0 - b.0).abs() < 1e-6 && (a.1 - b.1).abs() < 1e-6);
    pts
}

fn box_outline(v: View, pose: &Pose, hx: f64, hy: f64, hz: f64) -> Vec<(f64, f64)> {
    let (x, y, z) = (hx as f32, hy as f32, hz as f32);
    let pts = match v {
        View::Side => [
            Vec3::new(-x, 0.0, -z),
            Vec3::new(x, 0.0, -z),
            Vec3::new(x, 0.0, z),
            Vec3::new(-x, 0.0, z),
        ],
        View::Top => [
            Vec3::new(-x, -y, z),
            Vec3::new(x, -y, z),
            Vec3::new(x, y, z),
            Vec3::new(-x, y, z),
        ],
    };
    pts.into_iter()
        .map(|p| project(v, pose.transform_point(p)))
        .collect()
}

fn draw_view(
    area: &DrawingArea<BitMapBackend<'_>, Shift>,
    meta: &RecordMeta,
    f: &Frame,
    v: View,
    caption: bool,
) -> anyhow::Result<()> {
    let g = &meta.geometry;
    let rcv = f.bodies[1].pose();
    let rx = rcv.translation.x as f64;
    let xr = (-0.1, rx + 0.14);
    let (w, h) = area.dim_in_pixel();
    // Keep the aspect ratio: the y span follows from the x span and the area's shape.
    let top = if caption { 30.0 } else { 12.0 };
    let span = (xr.1 - xr.0) * (h as f64 - top).max(1.0) / (w as f64 - 12.0).max(1.0);
    let yr = match v {
        View::Side => (-0.01, -0.01 + span),
        View::Top => (-0.5 * span, 0.5 * span),
    };
    let title = format!(
        "{} t={:.2}s tilt={:.0}° [{}]",
        if v == View::Side { "side" } else { "top" },
        f.time,
        (f.tilt as f64).to_degrees(),
        STAGE_LABELS.get(f.stage as usize).copied().unwrap_or("?")
    );
    let mut b = ChartBuilder::on(area);
    b.margin(6);
    if caption {
        b.caption(title, ("sans-serif", 14));
    }
    let mut chart = b.build_cartesian_2d(xr.0..xr.1, yr.0..yr.1)?;
    let px_per_m = w as f64 / (xr.1 - xr.0);
    if v == View::Side {
        chart.draw_series(std::iter::once(PathElement::new(
            vec![(xr.0, 0.0), (xr.1, 0.0)],
            BLACK.stroke_width(2),
        )))?;
    }
    // Spheres first (translucent in the top view), outlines on top.
    let rpx = ((meta.radius * px_per_m).round() as i32).max(1);
    let alpha = if v == View::Top { 0.5 } else { 1.0 };
    chart.draw_series(f.particles.iter().map(|p| {
        let (x, y) = project(v, Vec3::from_array(*p));
        Circle::new((x, y), rpx, PART_COLOR.mix(alpha).filled())
    }))?;
    let src = f.bodies[0].pose();
    chart.draw_series(std::iter::once(PathElement::new(
        dedup(cup_outline(v, &rcv, g.rcv_half, g.rcv_height)),
        RCV_COLOR.stroke_width(3),
    )))?;
    if v == View::Top {
        // The source's bottom square too: a tipped cup shows its extent.
        chart.draw_series(std::iter::once(PathElement::new(
            dedup(cup_outline(v, &src, g.src_half, 0.0)),
            SRC_COLOR.stroke_width(1),
        )))?;
    }
    chart.draw_series(std::iter::once(PathElement::new(
        dedup(cup_outline(v, &src, g.src_half, g.src_height)),
        SRC_COLOR.stroke_width(3),
    )))?;
    for k in [3, 4] {
        let p = f.bodies[k].pose();
        let o = box_outline(
            v,
            &p,
            g.finger_thick / 2.0,
            g.finger_half_width,
            g.finger_half_height,
        );
        chart.draw_series(std::iter::once(Polygon::new(
            o,
            FINGER_COLOR.mix(0.8).filled(),
        )))?;
    }
    Ok(())
}
