//! Top-down strips of a rollout: one tile per scene state, all at the same scale, showing the
//! table (5 cm grid), the goal orientations as a green double wedge at the cuboid's centre, the
//! cuboid's footprint (green once its orientation is in the goal region), its previous footprint
//! dashed, the fingertip, and an arrow for the fingertip's move since the previous frame. For
//! policies that push from where the fingertip is (the expert and the learned policy) that
//! arrow is exactly the push.

use super::draw::{Align, Canvas, Rgba};
use crate::error::{Error, Result};
use crate::eval::{EvalRecord, Split};
use crate::keys::size_label;
use pushgen_sim::Vec2;
use pushgen_sim::evaluation::TrialFrames;
use pushgen_sim::geometry::{Body, GOAL_MAX_DEG, GOAL_MIN_DEG, in_goal_region};
use pushgen_sim::world::{FINGERTIP_RADIUS, SceneState};

/// The most frames one strip draws.
pub const MAX_STRIP_FRAMES: usize = 64;

/// The report's rollout strips, `(name, png)` with names `{policy}-{size}`: the example trial
/// (see `EvalSummary::example`) of the learned policy, or of the expert where no learned
/// record has one (a data-only campaign), on the two smallest training sizes and the smallest
/// novel size. Records without an example (or with an empty one) are passed over; a trial
/// longer than [`MAX_STRIP_FRAMES`] frames shows its start.
pub fn example_strips(records: &[EvalRecord]) -> Result<Vec<(String, Vec<u8>)>> {
    let with_example = |policy: &str| -> Vec<(&EvalRecord, &TrialFrames)> {
        records
            .iter()
            .filter(|r| r.summary.policy == policy)
            .filter_map(|r| Some((r, r.summary.example.as_ref()?)))
            .filter(|(_, e)| !e.frames.is_empty())
            .collect()
    };
    let (policy, mut chosen) = match with_example("learned") {
        learned if !learned.is_empty() => ("learned", learned),
        _ => ("expert", with_example("expert")),
    };
    chosen.sort_by(|(a, _), (b, _)| {
        let (sa, sb) = (a.summary.size_cm, b.summary.size_cm);
        a.split
            .cmp(&b.split)
            .then(sa.0.total_cmp(&sb.0))
            .then(sa.1.total_cmp(&sb.1))
    });
    let training = chosen
        .iter()
        .filter(|(r, _)| r.split == Split::Training)
        .take(2);
    let novel = chosen
        .iter()
        .filter(|(r, _)| r.split == Split::Novel)
        .take(1);
    let mut strips = vec![];
    for (record, example) in training.chain(novel) {
        let size = record.size()?;
        let body = Body::new(record.summary.shape, size);
        let frames = &example.frames[..example.frames.len().min(MAX_STRIP_FRAMES)];
        let outcome = if example.success {
            "success"
        } else {
            "failure"
        };
        let title = format!(
            "{policy}, {} size, trial {} ({outcome})",
            record.split, example.index
        );
        let png = render_rollout_strip(&title, body, frames)?;
        let name = if body.shape.is_cuboid() {
            format!("{policy}-{}", size_label(size))
        } else {
            format!("{policy}-{}-{}", body.shape, size_label(size))
        };
        strips.push((name, png));
    }
    Ok(strips)
}

const TILE: f32 = 260.0;
const CAPTION: f32 = 44.0;
const PAD: f32 = 8.0;
const HEADER: f32 = 48.0;
const PER_ROW: usize = 8;
const GRID_M: f64 = 0.05;

const TABLE: Rgba = Rgba(245, 240, 228, 255);
const GRID: Rgba = Rgba(222, 214, 196, 255);
const GOAL: Rgba = Rgba(85, 168, 104, 70);
const CUBOID: Rgba = Rgba(76, 114, 176, 220);
const CUBOID_AT_GOAL: Rgba = Rgba(85, 168, 104, 230);
const FINGER: Rgba = Rgba(196, 78, 82, 255);
const ARROW: Rgba = Rgba(221, 132, 82, 255);

/// The world window every tile shows: centre and side, m.
struct View {
    cx: f64,
    cy: f64,
    scale: f64,
}

impl View {
    fn fit(body: Body, frames: &[SceneState]) -> Self {
        let (mut lo, mut hi) = ((f64::MAX, f64::MAX), (f64::MIN, f64::MIN));
        let mut take = |x: f64, y: f64, r: f64| {
            lo = (lo.0.min(x - r), lo.1.min(y - r));
            hi = (hi.0.max(x + r), hi.1.max(y + r));
        };
        for f in frames {
            for c in body.at(f.cuboid).corners() {
                take(c.x, c.y, 0.0);
            }
            take(f.fingertip.x, f.fingertip.y, FINGERTIP_RADIUS);
        }
        let span = ((hi.0 - lo.0).max(hi.1 - lo.1) + 0.06).max(0.25);
        Self {
            cx: (lo.0 + hi.0) / 2.0,
            cy: (lo.1 + hi.1) / 2.0,
            scale: TILE as f64 / span,
        }
    }

    /// Tile pixel of a world point (+x right, +y up the picture).
    fn px(&self, x: f64, y: f64) -> (f32, f32) {
        (
            (TILE as f64 / 2.0 + (x - self.cx) * self.scale) as f32,
            (TILE as f64 / 2.0 - (y - self.cy) * self.scale) as f32,
        )
    }
}

/// A PNG strip of `frames` (the scene before the first push, then after each push) of a
/// rollout of `body` (a bare size is the cuboid), headed by `title` (e.g. `learned policy, trial 3`): up to 8
/// tiles a row, at most [`MAX_STRIP_FRAMES`] frames.
pub fn render_rollout_strip(
    title: &str,
    body: impl Into<Body>,
    frames: &[SceneState],
) -> Result<Vec<u8>> {
    let body = body.into();
    if frames.is_empty() || frames.len() > MAX_STRIP_FRAMES {
        return Err(Error::Report {
            reason: format!(
                "a rollout strip draws 1..={MAX_STRIP_FRAMES} frames, got {}",
                frames.len()
            ),
        });
    }
    let finite = frames.iter().all(|f| {
        [
            f.cuboid.x,
            f.cuboid.y,
            f.cuboid.theta,
            f.fingertip.x,
            f.fingertip.y,
        ]
        .iter()
        .all(|v| v.is_finite())
    });
    if !finite {
        return Err(Error::Report {
            reason: "a rollout frame holds a non-finite pose".into(),
        });
    }
    let view = View::fit(body, frames);
    let cols = frames.len().min(PER_ROW);
    let rows = frames.len().div_ceil(PER_ROW);
    let pushes = frames.len() - 1;
    let plural = if pushes == 1 { "" } else { "es" };
    let heading = format!(
        "{title}: {} cm {}, {pushes} push{plural}",
        size_label(body.size),
        body.shape
    );
    let legend = format!(
        "top view, +y away from the robot, 5 cm grid; green wedge: goal orientations {GOAL_MIN_DEG:.0}-{GOAL_MAX_DEG:.0} deg; arrow: fingertip move"
    );
    // Wide enough for the tiles and for the heading and legend of a short rollout.
    let text_width = Canvas::text_width(&heading, 2).max(Canvas::text_width(&legend, 1));
    let width = (PAD + cols as f32 * (TILE + PAD))
        .max(2.0 * PAD + text_width)
        .ceil() as u32;
    let height = (HEADER + rows as f32 * (TILE + CAPTION + PAD)).ceil() as u32;
    let mut canvas = Canvas::new(width, height, Rgba::WHITE)?;
    canvas.text(PAD, 10.0, &heading, 2, Align::Left, Rgba::BLACK);
    canvas.text(PAD, 32.0, &legend, 1, Align::Left, Rgba::GREY);
    for (i, f) in frames.iter().enumerate() {
        let tile = draw_tile(body, &view, f, i.checked_sub(1).map(|p| &frames[p]))?;
        let (col, row) = (i % PER_ROW, i / PER_ROW);
        let x = PAD + col as f32 * (TILE + PAD);
        let y = HEADER + row as f32 * (TILE + CAPTION + PAD);
        let ori = f.cuboid.ori_deg();
        let title = if i == 0 {
            "start".to_string()
        } else {
            format!("push {i}")
        };
        canvas.text(x, y + 4.0, &title, 2, Align::Left, Rgba::BLACK);
        let goal = if in_goal_region(ori) { " goal" } else { "" };
        canvas.text(
            x,
            y + 24.0,
            &format!("ori {ori:.0} deg{goal}"),
            2,
            Align::Left,
            Rgba::GREY,
        );
        canvas.blit(&tile, x as i32, (y + CAPTION) as i32);
    }
    canvas.png()
}

fn draw_tile(
    body: Body,
    view: &View,
    frame: &SceneState,
    previous: Option<&SceneState>,
) -> Result<Canvas> {
    let size = body.size;
    let mut c = Canvas::new(TILE as u32, TILE as u32, TABLE)?;
    // Grid lines on world multiples of 5 cm.
    let half = TILE as f64 / 2.0 / view.scale;
    let mut g = ((view.cx - half) / GRID_M).floor() * GRID_M;
    while g <= view.cx + half {
        let (x, _) = view.px(g, 0.0);
        c.line((x, 0.0), (x, TILE), 1.0, GRID);
        g += GRID_M;
    }
    let mut g = ((view.cy - half) / GRID_M).floor() * GRID_M;
    while g <= view.cy + half {
        let (_, y) = view.px(0.0, g);
        c.line((0.0, y), (TILE, y), 1.0, GRID);
        g += GRID_M;
    }
    // Goal wedge: long-axis orientations in (75, 105) and (255, 285) degrees.
    let centre = frame.cuboid.centre();
    let radius = size.long / 2.0 + 0.025;
    for base in [0.0, 180.0] {
        let mut pts = vec![view.px(centre.x, centre.y)];
        for k in 0..=12 {
            let a = (base + GOAL_MIN_DEG + (GOAL_MAX_DEG - GOAL_MIN_DEG) * k as f64 / 12.0)
                .to_radians();
            pts.push(view.px(centre.x + radius * a.cos(), centre.y + radius * a.sin()));
        }
        c.polygon(&pts, GOAL);
    }
    let outline = |pose| -> Vec<(f32, f32)> {
        body.at(pose)
            .outline()
            .iter()
            .map(|p| view.px(p.x, p.y))
            .collect()
    };
    if let Some(p) = previous {
        c.polyline(&outline(p.cuboid), true, 1.5, Rgba::GREY, Some((5.0, 4.0)));
    }
    let body = outline(frame.cuboid);
    let fill = if in_goal_region(frame.cuboid.ori_deg()) {
        CUBOID_AT_GOAL
    } else {
        CUBOID
    };
    c.polygon(&body, fill);
    c.polyline(&body, true, 2.0, Rgba::BLACK, None);
    // The long axis, so the orientation reads against the wedge.
    let axis = frame.cuboid.to_world(Vec2::new(size.long / 2.0, 0.0));
    let axis_b = frame.cuboid.to_world(Vec2::new(-size.long / 2.0, 0.0));
    c.line(
        view.px(axis.x, axis.y),
        view.px(axis_b.x, axis_b.y),
        1.0,
        Rgba::WHITE.alpha(200),
    );
    let tip = view.px(frame.fingertip.x, frame.fingertip.y);
    if let Some(p) = previous {
        let from = view.px(p.fingertip.x, p.fingertip.y);
        c.circle(
            from,
            (FINGERTIP_RADIUS * view.scale) as f32 * 0.5,
            FINGER.alpha(90),
            FINGER.alpha(120),
        );
        c.arrow(from, tip, 2.5, ARROW);
    }
    c.circle(
        tip,
        ((FINGERTIP_RADIUS * view.scale) as f32).max(3.0),
        FINGER,
        Rgba::BLACK,
    );
    c.rect_outline(0.5, 0.5, TILE - 1.0, TILE - 1.0, 1.0, Rgba::GREY);
    Ok(c)
}
