//! A small drawing layer over tiny-skia for the report's PNGs: shapes, arrows and text in the
//! public-domain 8x8 bitmap font of the `font8x8` crate (MIT), drawn at an integer scale so it
//! stays crisp and readable. Pure function of its inputs: the same calls give the same pixels.

use crate::error::{Error, Result};
use tiny_skia::{Color, FillRule, Paint, PathBuilder, Pixmap, Rect, Stroke, StrokeDash, Transform};

/// An RGBA colour.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Rgba(pub u8, pub u8, pub u8, pub u8);

impl Rgba {
    pub(crate) const BLACK: Rgba = Rgba(0, 0, 0, 255);
    pub(crate) const WHITE: Rgba = Rgba(255, 255, 255, 255);
    pub(crate) const GREY: Rgba = Rgba(120, 120, 120, 255);
    pub(crate) const LIGHT_GREY: Rgba = Rgba(220, 220, 220, 255);

    fn color(self) -> Color {
        Color::from_rgba8(self.0, self.1, self.2, self.3)
    }

    /// The same colour with another alpha.
    pub(crate) fn alpha(self, a: u8) -> Rgba {
        Rgba(self.0, self.1, self.2, a)
    }
}

/// Horizontal anchoring of text.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Align {
    Left,
    Centre,
    Right,
}

/// Glyph side in font pixels.
const GLYPH: u32 = 8;

fn glyph(c: char) -> [u8; 8] {
    let code = c as usize;
    if code < 128 {
        font8x8::legacy::BASIC_LEGACY[code]
    } else {
        font8x8::legacy::BASIC_LEGACY['?' as usize]
    }
}

/// A picture being drawn.
pub(crate) struct Canvas {
    pixmap: Pixmap,
}

fn paint(c: Rgba, anti_alias: bool) -> Paint<'static> {
    let mut p = Paint::default();
    p.set_color(c.color());
    p.anti_alias = anti_alias;
    p
}

impl Canvas {
    /// A `width x height` canvas filled with `background`.
    pub(crate) fn new(width: u32, height: u32, background: Rgba) -> Result<Self> {
        let mut pixmap = Pixmap::new(width, height).ok_or_else(|| Error::Report {
            reason: format!("cannot make a {width}x{height} picture"),
        })?;
        pixmap.fill(background.color());
        Ok(Self { pixmap })
    }

    /// A filled axis-aligned rectangle (no anti-aliasing).
    pub(crate) fn rect(&mut self, x: f32, y: f32, w: f32, h: f32, c: Rgba) {
        if let Some(r) = Rect::from_xywh(x, y, w.max(0.0), h.max(0.0)) {
            self.pixmap
                .fill_rect(r, &paint(c, false), Transform::identity(), None);
        }
    }

    /// A rectangle outline.
    pub(crate) fn rect_outline(&mut self, x: f32, y: f32, w: f32, h: f32, width: f32, c: Rgba) {
        self.polyline(
            &[(x, y), (x + w, y), (x + w, y + h), (x, y + h)],
            true,
            width,
            c,
            None,
        );
    }

    /// A straight line.
    pub(crate) fn line(&mut self, a: (f32, f32), b: (f32, f32), width: f32, c: Rgba) {
        self.polyline(&[a, b], false, width, c, None);
    }

    /// A dashed straight line.
    pub(crate) fn dashed(&mut self, a: (f32, f32), b: (f32, f32), width: f32, c: Rgba) {
        self.polyline(&[a, b], false, width, c, Some((6.0, 4.0)));
    }

    /// A polyline (closed: a polygon outline), optionally dashed (on, off lengths).
    pub(crate) fn polyline(
        &mut self,
        pts: &[(f32, f32)],
        closed: bool,
        width: f32,
        c: Rgba,
        dash: Option<(f32, f32)>,
    ) {
        let Some(path) = path_of(pts, closed) else {
            return;
        };
        let stroke = Stroke {
            width,
            dash: dash.and_then(|(on, off)| StrokeDash::new(vec![on, off], 0.0)),
            ..Stroke::default()
        };
        self.pixmap
            .stroke_path(&path, &paint(c, true), &stroke, Transform::identity(), None);
    }

    /// A filled polygon.
    pub(crate) fn polygon(&mut self, pts: &[(f32, f32)], c: Rgba) {
        if let Some(path) = path_of(pts, true) {
            self.pixmap.fill_path(
                &path,
                &paint(c, true),
                FillRule::Winding,
                Transform::identity(),
                None,
            );
        }
    }

    /// A filled circle with an outline.
    pub(crate) fn circle(&mut self, centre: (f32, f32), r: f32, fill: Rgba, outline: Rgba) {
        if let Some(path) = PathBuilder::from_circle(centre.0, centre.1, r) {
            self.pixmap.fill_path(
                &path,
                &paint(fill, true),
                FillRule::Winding,
                Transform::identity(),
                None,
            );
            let stroke = Stroke {
                width: 1.5,
                ..Stroke::default()
            };
            self.pixmap.stroke_path(
                &path,
                &paint(outline, true),
                &stroke,
                Transform::identity(),
                None,
            );
        }
    }

    /// An arrow from `a` to `b` with a filled head.
    pub(crate) fn arrow(&mut self, a: (f32, f32), b: (f32, f32), width: f32, c: Rgba) {
        let (dx, dy) = (b.0 - a.0, b.1 - a.1);
        let len = (dx * dx + dy * dy).sqrt();
        if len < 1e-3 {
            return;
        }
        let (ux, uy) = (dx / len, dy / len);
        // At least 6 px, but never more than 60% of a short arrow.
        let head = (4.0 * width).max(6.0).min(len * 0.6);
        let base = (b.0 - ux * head, b.1 - uy * head);
        self.line(a, base, width, c);
        let (px, py) = (-uy * head * 0.5, ux * head * 0.5);
        self.polygon(
            &[b, (base.0 + px, base.1 + py), (base.0 - px, base.1 - py)],
            c,
        );
    }

    /// Width of `text` in pixels at `scale`.
    pub(crate) fn text_width(text: &str, scale: u32) -> f32 {
        (text.chars().count() as u32 * GLYPH * scale) as f32
    }

    /// Height of a line of text at `scale`.
    pub(crate) fn text_height(scale: u32) -> f32 {
        (GLYPH * scale) as f32
    }

    /// Horizontal text with its top at `y`, anchored at `x` by `align`.
    pub(crate) fn text(&mut self, x: f32, y: f32, text: &str, scale: u32, align: Align, c: Rgba) {
        let w = Self::text_width(text, scale);
        let x0 = match align {
            Align::Left => x,
            Align::Centre => x - w / 2.0,
            Align::Right => x - w,
        }
        .round();
        let s = scale as f32;
        for (i, ch) in text.chars().enumerate() {
            let g = glyph(ch);
            let gx = x0 + (i as u32 * GLYPH * scale) as f32;
            for (row, bits) in g.iter().enumerate() {
                for col in 0..GLYPH as usize {
                    if bits & (1 << col) != 0 {
                        self.rect(gx + col as f32 * s, y.round() + row as f32 * s, s, s, c);
                    }
                }
            }
        }
    }

    /// Text turned 90 degrees counter-clockwise (reading upward), centred vertically on `y`,
    /// its left edge (the tops of the glyphs) at `x`.
    pub(crate) fn text_up(&mut self, x: f32, y: f32, text: &str, scale: u32, c: Rgba) {
        let w = Self::text_width(text, scale);
        let y0 = (y + w / 2.0).round();
        let s = scale as f32;
        for (i, ch) in text.chars().enumerate() {
            let g = glyph(ch);
            let gy = y0 - (i as u32 * GLYPH * scale) as f32;
            for (row, bits) in g.iter().enumerate() {
                for col in 0..GLYPH as usize {
                    if bits & (1 << col) != 0 {
                        // Glyph (col, row) -> picture (x + row, gy - col - 1).
                        self.rect(
                            x.round() + row as f32 * s,
                            gy - (col as f32 + 1.0) * s,
                            s,
                            s,
                            c,
                        );
                    }
                }
            }
        }
    }

    /// Draws `other` with its top-left corner at (x, y).
    pub(crate) fn blit(&mut self, other: &Canvas, x: i32, y: i32) {
        self.pixmap.draw_pixmap(
            x,
            y,
            other.pixmap.as_ref(),
            &tiny_skia::PixmapPaint::default(),
            Transform::identity(),
            None,
        );
    }

    /// The picture as PNG bytes.
    pub(crate) fn png(&self) -> Result<Vec<u8>> {
        self.pixmap.encode_png().map_err(|e| Error::Report {
            reason: format!("cannot encode PNG: {e}"),
        })
    }
}

fn path_of(pts: &[(f32, f32)], closed: bool) -> Option<tiny_skia::Path> {
    let (first, rest) = pts.split_first()?;
    let mut pb = PathBuilder::new();
    pb.move_to(first.0, first.1);
    for p in rest {
        pb.line_to(p.0, p.1);
    }
    if closed {
        pb.close();
    }
    pb.finish()
}
