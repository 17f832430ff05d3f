//! The training loss curve: [`LossPoint`] (one point, as the trainer records it in every
//! checkpoint's metadata), [`losses_of_checkpoint_meta`] (the curve of a checkpoint's JSON)
//! and [`plot_loss_png`] (`report/loss.png`: training and validation loss against the step).

use super::draw::{Align, Canvas, Rgba};
use crate::error::{Error, Result};
use serde::{Deserialize, Serialize};

/// One point of the loss curve.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LossPoint {
    /// Step after which it was measured.
    pub step: u64,
    /// Mean training loss (normalised MSE) since the previous point.
    pub train: f64,
    /// Validation loss (normalised MSE over the kept validation records), if measured.
    pub validation: Option<f64>,
}

/// The loss curve held by a checkpoint's JSON metadata (its `losses`), points in step order.
/// `key` names the object in the error.
pub fn losses_of_checkpoint_meta(key: &str, json: &[u8]) -> Result<Vec<LossPoint>> {
    #[derive(Deserialize)]
    struct Meta {
        losses: Vec<LossPoint>,
    }
    let meta: Meta = serde_json::from_slice(json).map_err(|e| Error::InvalidJson {
        key: key.to_string(),
        reason: format!("not checkpoint metadata with losses: {e}"),
    })?;
    let mut losses = meta.losses;
    losses.sort_by_key(|p| p.step);
    Ok(losses)
}

const TRAIN: Rgba = Rgba(76, 114, 176, 255);
const VALIDATION: Rgba = Rgba(221, 132, 82, 255);
const TEXT: u32 = 2;
const LEFT: f32 = 120.0;
const RIGHT: f32 = 50.0;
const TOP: f32 = 90.0;
const PLOT_W: f32 = 640.0;
const PLOT_H: f32 = 340.0;
const BOTTOM: f32 = 70.0;

/// Training and validation loss against the optimiser step; `batch_size` goes into the note
/// (images seen = step x batch size).
pub fn plot_loss_png(points: &[LossPoint], batch_size: u64) -> Result<Vec<u8>> {
    let width = (LEFT + PLOT_W + RIGHT) as u32;
    let height = (TOP + PLOT_H + BOTTOM) as u32;
    let mut c = Canvas::new(width, height, Rgba::WHITE)?;
    c.text(LEFT, 10.0, "Training loss", TEXT, Align::Left, Rgba::BLACK);
    c.text(
        LEFT,
        34.0,
        &format!("normalised MSE; images seen = step x {batch_size}"),
        TEXT,
        Align::Left,
        Rgba::GREY,
    );
    let mut lx = width as f32 - RIGHT;
    for (name, colour) in [("training", TRAIN), ("validation", VALIDATION)]
        .into_iter()
        .rev()
    {
        lx -= Canvas::text_width(name, TEXT);
        c.text(lx, 58.0, name, TEXT, Align::Left, Rgba::BLACK);
        lx -= 22.0;
        c.rect(lx, 58.0, 16.0, 16.0, colour);
        lx -= 24.0;
    }
    let finite = |v: f64| v.is_finite().then_some(v);
    let values: Vec<f64> = points
        .iter()
        .flat_map(|p| [finite(p.train), p.validation.and_then(finite)])
        .flatten()
        .collect();
    let y_max = nice_ceiling(values.iter().copied().fold(0.0, f64::max));
    let x_max = points.iter().map(|p| p.step).max().unwrap_or(0).max(1) as f64;
    let (x0, y0) = (LEFT, TOP + PLOT_H);
    let x_of = |s: u64| x0 + (s as f64 / x_max) as f32 * PLOT_W;
    let y_of = |v: f64| y0 - (v / y_max).clamp(0.0, 1.0) as f32 * PLOT_H;
    for t in 0..=5 {
        let v = y_max * t as f64 / 5.0;
        let y = y_of(v);
        c.line((x0, y), (x0 + PLOT_W, y), 1.0, Rgba::LIGHT_GREY);
        let h = Canvas::text_height(TEXT);
        c.text(
            x0 - 8.0,
            y - h / 2.0,
            &format!("{v:.2}"),
            TEXT,
            Align::Right,
            Rgba::BLACK,
        );
        let s = (x_max * t as f64 / 5.0).round() as u64;
        c.text(
            x_of(s),
            y0 + 8.0,
            &s.to_string(),
            TEXT,
            Align::Centre,
            Rgba::BLACK,
        );
    }
    c.text(
        x0 + PLOT_W / 2.0,
        y0 + 36.0,
        "step",
        TEXT,
        Align::Centre,
        Rgba::BLACK,
    );
    c.text_up(14.0, TOP + PLOT_H / 2.0, "loss", TEXT, Rgba::BLACK);
    let curve = |pick: &dyn Fn(&LossPoint) -> Option<f64>| -> Vec<(f32, f32)> {
        points
            .iter()
            .filter_map(|p| pick(p).and_then(finite).map(|v| (x_of(p.step), y_of(v))))
            .collect()
    };
    for (pts, colour) in [
        (curve(&|p| Some(p.train)), TRAIN),
        (curve(&|p| p.validation), VALIDATION),
    ] {
        c.polyline(&pts, false, 2.0, colour, None);
        for p in pts {
            c.circle(p, 2.5, colour, colour);
        }
    }
    c.line((x0, y0), (x0 + PLOT_W, y0), 2.0, Rgba::BLACK);
    c.line((x0, y0), (x0, TOP - 6.0), 2.0, Rgba::BLACK);
    c.png()
}

/// The smallest of 1, 2, 2.5 or 5 times a power of ten at or above `v` (1 for none).
fn nice_ceiling(v: f64) -> f64 {
    if !(v > 0.0 && v.is_finite()) {
        return 1.0;
    }
    let mag = 10f64.powf(v.log10().floor());
    [1.0, 2.0, 2.5, 5.0, 10.0]
        .iter()
        .map(|m| m * mag)
        .find(|c| *c >= v)
        .unwrap_or(10.0 * mag)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_checkpoint_s_curve_is_read_in_step_order() {
        let json = br#"{"step": 500, "losses": [
            {"step": 500, "train": 0.2, "validation": 0.25},
            {"step": 250, "train": 0.4, "validation": null}], "other": 1}"#;
        let l = losses_of_checkpoint_meta("k.json", json).unwrap();
        assert_eq!(l.iter().map(|p| p.step).collect::<Vec<_>>(), [250, 500]);
        assert_eq!(l[0].validation, None);
        let e = losses_of_checkpoint_meta("k.json", b"{}").unwrap_err();
        assert!(e.to_string().contains("k.json"), "{e}");
    }

    #[test]
    fn the_plot_is_a_png_even_without_points() {
        let pts = [
            LossPoint {
                step: 250,
                train: 0.5,
                validation: Some(0.6),
            },
            LossPoint {
                step: 500,
                train: 0.3,
                validation: None,
            },
        ];
        for p in [&pts[..], &[]] {
            let png = plot_loss_png(p, 64).unwrap();
            assert_eq!(&png[1..4], b"PNG");
        }
        assert_eq!(nice_ceiling(0.61), 1.0);
        assert_eq!(nice_ceiling(0.23), 0.25);
    }
}
