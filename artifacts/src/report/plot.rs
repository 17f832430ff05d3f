//! Table I as grouped bar charts: one group of bars per size (training sizes, the training
//! "all" group, then the novel sizes and their "all" group), one bar per policy. Success rates
//! carry their 95% Wilson interval as whiskers; travel is the mean over successful trials.

use super::draw::{Align, Canvas, Rgba};
use super::{Table1, size_text};
use crate::error::Result;
use crate::eval::Split;

/// Bar colours per column (baseline, expert, learned, then others).
const PALETTE: [Rgba; 6] = [
    Rgba(76, 114, 176, 255),
    Rgba(221, 132, 82, 255),
    Rgba(85, 168, 104, 255),
    Rgba(196, 78, 82, 255),
    Rgba(129, 114, 179, 255),
    Rgba(147, 120, 96, 255),
];

const TEXT: u32 = 2;
const SMALL: u32 = 1;
const BAR_W: f32 = 20.0;
const GROUP_GAP: f32 = 22.0;
const LEFT: f32 = 96.0;
const RIGHT: f32 = 24.0;
const TOP: f32 = 96.0;
const PLOT_H: f32 = 380.0;
const BOTTOM: f32 = 110.0;

/// One bar: value with an optional whisker.
#[derive(Clone, Copy)]
struct Bar {
    value: f64,
    whisker: Option<(f64, f64)>,
}

struct Group {
    label: String,
    split: Split,
    bars: Vec<Option<Bar>>,
}

struct Chart<'a> {
    title: &'a str,
    y_label: &'a str,
    y_max: f64,
    y_step: f64,
    y_decimals: usize,
    series: Vec<String>,
    groups: Vec<Group>,
    note: &'a str,
}

fn groups_of(
    table: &Table1,
    series: &[String],
    bar: impl Fn(&super::Table1Row) -> Option<Bar>,
) -> Vec<Group> {
    let mut groups = vec![];
    for split in [Split::Training, Split::Novel] {
        let sizes = table.sizes(split);
        if sizes.is_empty() {
            continue;
        }
        let labelled = sizes
            .iter()
            .map(|s| (size_text(*s), Some(*s)))
            .chain(std::iter::once(("all".to_string(), None)));
        for (label, size) in labelled {
            let bars = series
                .iter()
                .map(|p| table.cell(split, size, p).and_then(&bar))
                .collect();
            groups.push(Group { label, split, bars });
        }
    }
    groups
}

/// A tick step of 1, 2, 2.5 or 5 times a power of ten giving about five ticks up to `max`.
fn nice_step(max: f64) -> f64 {
    let raw = (max / 5.0).max(1e-9);
    let mag = 10f64.powf(raw.log10().floor());
    [1.0, 2.0, 2.5, 5.0, 10.0]
        .iter()
        .map(|m| m * mag)
        .find(|s| *s >= raw)
        .unwrap_or(10.0 * mag)
}

/// Success rate per size and policy, with 95% Wilson intervals as whiskers.
pub fn plot_success_png(table: &Table1) -> Result<Vec<u8>> {
    let series = present_series(table);
    let groups = groups_of(table, &series, |r| {
        Some(Bar {
            value: r.success_rate,
            whisker: Some(r.success_ci95),
        })
    });
    Chart {
        title: "Success rate per cuboid size",
        y_label: "success rate",
        y_max: 1.0,
        y_step: 0.2,
        y_decimals: 1,
        series,
        groups,
        note: "whiskers: 95% Wilson interval",
    }
    .draw()
}

/// Mean fingertip travel over successful trials per size and policy.
pub fn plot_travel_png(table: &Table1) -> Result<Vec<u8>> {
    let series = present_series(table);
    let groups = groups_of(table, &series, |r| {
        r.mean_travel_m.map(|v| Bar {
            value: v,
            whisker: None,
        })
    });
    let max = groups
        .iter()
        .flat_map(|g| g.bars.iter().flatten().map(|b| b.value))
        .fold(0.0f64, f64::max);
    let step = nice_step(if max > 0.0 { max * 1.1 } else { 1.0 });
    let y_max = (max * 1.1 / step).ceil().max(1.0) * step;
    Chart {
        title: "Mean fingertip travel per cuboid size",
        y_label: "mean travel (m)",
        y_max,
        y_step: step,
        y_decimals: if step < 0.1 { 2 } else { 1 },
        series,
        groups,
        note: "mean over successful trials",
    }
    .draw()
}

/// The policies that have at least one row, in column order.
fn present_series(table: &Table1) -> Vec<String> {
    table
        .policies()
        .into_iter()
        .filter(|p| table.rows.iter().any(|r| &r.policy == p))
        .collect()
}

impl Chart<'_> {
    fn draw(&self) -> Result<Vec<u8>> {
        let nb = self.series.len().max(1) as f32;
        let split_gap = 24.0;
        let n_groups = self.groups.len().max(1) as f32;
        let legend_w: f32 = self
            .series
            .iter()
            .map(|n| Canvas::text_width(n, TEXT) + 46.0)
            .sum();
        let x_label = "cuboid size (cm, short x long side)";
        // Wide enough for the bars, the title, the note, the legend and the x label; extra
        // width spreads the groups.
        let plot_w = (n_groups * (nb * BAR_W + GROUP_GAP) + split_gap)
            .max(Canvas::text_width(self.title, TEXT))
            .max(Canvas::text_width(self.note, TEXT))
            .max(legend_w)
            .max(Canvas::text_width(x_label, TEXT))
            .max(420.0);
        let group_w = (plot_w - split_gap) / n_groups;
        let width = (LEFT + plot_w + RIGHT).ceil() as u32;
        let height = (TOP + PLOT_H + BOTTOM).ceil() as u32;
        let mut c = Canvas::new(width, height, Rgba::WHITE)?;
        let (x0, y0, y1) = (LEFT, TOP + PLOT_H, TOP);
        let y_of = |v: f64| y0 - (v / self.y_max).clamp(0.0, 1.05) as f32 * PLOT_H;

        c.text(LEFT, 10.0, self.title, TEXT, Align::Left, Rgba::BLACK);
        c.text(LEFT, 34.0, self.note, TEXT, Align::Left, Rgba::GREY);

        // Legend, on its own line, right-aligned.
        let mut lx = width as f32 - RIGHT;
        for (i, name) in self.series.iter().enumerate().rev() {
            lx -= Canvas::text_width(name, TEXT);
            c.text(lx, 60.0, name, TEXT, Align::Left, Rgba::BLACK);
            lx -= 22.0;
            c.rect(lx, 60.0, 16.0, 16.0, PALETTE[i % PALETTE.len()]);
            lx -= 24.0;
        }

        // Grid and y ticks.
        let ticks = (self.y_max / self.y_step).round() as usize;
        for t in 0..=ticks {
            let v = t as f64 * self.y_step;
            let y = y_of(v);
            c.line((x0, y), (x0 + plot_w, y), 1.0, Rgba::LIGHT_GREY);
            let label = format!("{v:.*}", self.y_decimals);
            c.text(
                x0 - 8.0,
                y - Canvas::text_height(TEXT) / 2.0,
                &label,
                TEXT,
                Align::Right,
                Rgba::BLACK,
            );
        }
        c.text_up(14.0, TOP + PLOT_H / 2.0, self.y_label, TEXT, Rgba::BLACK);

        // Bars.
        let mut x = x0 + (group_w - nb * BAR_W) / 2.0;
        let mut split_ranges: Vec<(Split, f32, f32)> = vec![];
        for (gi, g) in self.groups.iter().enumerate() {
            if gi > 0 && self.groups[gi - 1].split != g.split {
                let sep = x + split_gap / 2.0 - (group_w - nb * BAR_W) / 2.0;
                c.dashed((sep, y1 - 6.0), (sep, y0 + 44.0), 1.5, Rgba::GREY);
                x += split_gap;
            }
            for (bi, bar) in g.bars.iter().enumerate() {
                let Some(b) = bar else { continue };
                let bx = x + bi as f32 * BAR_W;
                let top = y_of(b.value);
                let colour = PALETTE[bi % PALETTE.len()];
                c.rect(bx + 1.0, top, BAR_W - 2.0, (y0 - top).max(1.0), colour);
                if let Some((lo, hi)) = b.whisker {
                    let cx = bx + BAR_W / 2.0;
                    let (ylo, yhi) = (y_of(lo), y_of(hi));
                    c.line((cx, ylo), (cx, yhi), 1.5, Rgba::BLACK);
                    c.line((cx - 5.0, ylo), (cx + 5.0, ylo), 1.5, Rgba::BLACK);
                    c.line((cx - 5.0, yhi), (cx + 5.0, yhi), 1.5, Rgba::BLACK);
                }
            }
            let centre = x + nb * BAR_W / 2.0;
            let scale = if Canvas::text_width(&g.label, TEXT) <= group_w - 4.0 {
                TEXT
            } else {
                SMALL
            };
            c.text(
                centre,
                y0 + 8.0,
                &g.label,
                scale,
                Align::Centre,
                Rgba::BLACK,
            );
            match split_ranges.last_mut() {
                Some((s, _, end)) if *s == g.split => *end = x + nb * BAR_W,
                _ => split_ranges.push((g.split, x, x + nb * BAR_W)),
            }
            x += group_w;
        }
        // Axes.
        c.line((x0, y0), (x0 + plot_w, y0), 2.0, Rgba::BLACK);
        c.line((x0, y0), (x0, y1 - 6.0), 2.0, Rgba::BLACK);

        // Split brackets and the x label.
        for (split, a, b) in split_ranges {
            let y = y0 + 34.0;
            c.line((a, y), (b, y), 1.5, Rgba::GREY);
            c.line((a, y - 5.0), (a, y), 1.5, Rgba::GREY);
            c.line((b, y - 5.0), (b, y), 1.5, Rgba::GREY);
            let label = format!("{split} sizes");
            c.text(
                (a + b) / 2.0,
                y + 6.0,
                &label,
                TEXT,
                Align::Centre,
                Rgba::GREY,
            );
        }
        c.text(
            x0 + plot_w / 2.0,
            y0 + 74.0,
            x_label,
            TEXT,
            Align::Centre,
            Rgba::BLACK,
        );
        if self.groups.is_empty() {
            c.text(
                x0 + plot_w / 2.0,
                TOP + PLOT_H / 2.0,
                "no evaluation results",
                TEXT,
                Align::Centre,
                Rgba::GREY,
            );
        }
        c.png()
    }
}

#[cfg(test)]
mod tests {
    use super::nice_step;

    #[test]
    fn tick_steps_are_round() {
        for (max, step) in [
            (1.0, 0.2),
            (0.33, 0.1),
            (0.6, 0.2),
            (1.2, 0.25),
            (12.0, 2.5),
        ] {
            assert!(
                (nice_step(max) - step).abs() < 1e-12,
                "{max}: {}",
                nice_step(max)
            );
        }
    }
}
