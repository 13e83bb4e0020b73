//! Why an answer: the query's mask with each object in the colour of its match, beside the
//! answered room's database image that holds the most of the matched objects (its objects'
//! keypoints, the file keeps no photos), with a line from each query object to the room object
//! it matched, as the paper's qualitative figure draws them.

use std::path::Path;

use airloc_data::reloc::{ImageObjects, Mask};
use plotters::prelude::*;

use crate::database::RoomDatabase;
use crate::locate::{Located, Match};
use crate::plot::{finish, font, tmp_of};
use crate::{InferError, Result};

/// Object `i`'s colour: hues a golden angle apart, so that neighbours differ.
fn hue(i: usize) -> RGBColor {
    let h = (i as f64 * 137.508).rem_euclid(360.0) / 60.0;
    let x = 1.0 - (h % 2.0 - 1.0).abs();
    let (r, g, b) = match h as u32 {
        0 => (1.0, x, 0.0),
        1 => (x, 1.0, 0.0),
        2 => (0.0, 1.0, x),
        3 => (0.0, x, 1.0),
        4 => (x, 0.0, 1.0),
        _ => (1.0, 0.0, x),
    };
    let c = |v: f64| (40.0 + 200.0 * v) as u8;
    RGBColor(c(r), c(g), c(b))
}

/// The mean keypoint, (row, col) in pixels, of object `id` of `image`.
fn centre(image: &ImageObjects, id: &str) -> Option<(f32, f32)> {
    let o = image.objects.iter().find(|o| o.id == id)?;
    let n = o.points.len().max(1) as f32;
    let (r, c) = o
        .points
        .iter()
        .fold((0.0, 0.0), |(r, c), p| (r + p[0], c + p[1]));
    Some((r / n, c / n))
}

/// The database images of the answered room, and the one holding the most matched objects.
fn room_image<'a>(db: &'a RoomDatabase, answer: &Located) -> Result<&'a ImageObjects> {
    let top = answer
        .ranked
        .first()
        .ok_or_else(|| InferError::Input("the answer ranks no room".into()))?;
    let scene = db.scenes.iter().find(|s| s.scene == top.scene);
    let images = scene.and_then(|s| {
        let p = s.rooms.keys.iter().position(|k| *k == top.room)?;
        Some(s.sources.as_ref()?.get(p)?.as_slice())
    });
    let images = images.filter(|i| !i.is_empty()).ok_or_else(|| {
        InferError::Input(format!(
            "the database keeps no images of {} (rebuild it with this version's `airloc db build`)",
            top.room
        ))
    })?;
    let matches = answer.matches.as_deref().unwrap_or_default();
    let held = |i: &ImageObjects| {
        matches
            .iter()
            .filter(|m| i.objects.iter().any(|o| o.id == m.room_object))
            .count()
    };
    let best = images.iter().max_by_key(|i| held(i)).unwrap_or(&images[0]);
    Ok(best)
}

/// Draw `answer` (asked with matches) for the query image `query` of instance mask `mask`
/// against `db`, as a PNG at `path` (written whole or not at all).
pub fn explain(
    answer: &Located,
    query: &ImageObjects,
    mask: &Mask,
    db: &RoomDatabase,
    path: &Path,
) -> Result<()> {
    let matches = answer.matches.as_deref().ok_or_else(|| {
        InferError::Input("the answer has no matches: ask with matches to draw it".into())
    })?;
    let room = room_image(db, answer)?;
    font()?;
    let scale = (PANEL_WIDTH as f64 / mask.width.max(1) as f64).min(1.0);
    let (w, h) = (
        (mask.width as f64 * scale) as u32,
        (mask.height as f64 * scale) as u32,
    );
    let tmp = tmp_of(path, ".tmp.png")?;
    {
        let root = BitMapBackend::new(&tmp, (2 * w, h + 40)).into_drawing_area();
        let root = Panels {
            root,
            scale,
            w: w as i32,
            h: h as i32,
        };
        draw(&root, answer, matches, (query, mask), room)
            .map_err(|e| InferError::Input(format!("{}: cannot draw: {e}", path.display())))?;
    }
    finish(tmp, path)
}

/// The widest a panel is drawn, pixels (a larger mask is scaled down).
const PANEL_WIDTH: usize = 800;

/// The two panels side by side: the query's at the left, the room's at the right, each `w`
/// by `h` below a title band, the images scaled by `scale`.
struct Panels<'a> {
    root: DrawingArea<BitMapBackend<'a>, plotters::coord::Shift>,
    scale: f64,
    w: i32,
    h: i32,
}

/// Where a keypoint (row, col) of an image lies in the panel `right` or not.
fn at(p: &Panels<'_>, (row, col): (f32, f32), right: bool) -> (i32, i32) {
    let x = (col as f64 * p.scale) as i32 + if right { p.w } else { 0 };
    (x, TITLE + (row as f64 * p.scale) as i32)
}

/// The title band's height, pixels.
const TITLE: i32 = 40;

fn draw(
    p: &Panels<'_>,
    answer: &Located,
    matches: &[Match],
    (query, mask): (&ImageObjects, &Mask),
    room: &ImageObjects,
) -> std::result::Result<(), String> {
    let e = |e: DrawingAreaErrorKind<_>| e.to_string();
    let root = &p.root;
    root.fill(&WHITE).map_err(e)?;
    let (w, top) = (p.w, TITLE);
    // The query: each matched object's pixels in its colour, the rest in greys.
    let colours: std::collections::HashMap<u16, RGBColor> = matches
        .iter()
        .enumerate()
        .filter_map(|(i, m)| Some((m.object.parse().ok()?, hue(i))))
        .collect();
    for y in 0..p.h {
        for x in 0..p.w {
            let (my, mx) = ((y as f64 / p.scale) as usize, (x as f64 / p.scale) as usize);
            let id = mask.ids[my.min(mask.height - 1) * mask.width + mx.min(mask.width - 1)];
            let grey = if id == 0 { 235 } else { 190 };
            let c = colours.get(&id).copied();
            root.draw_pixel((x, y + top), &c.unwrap_or(RGBColor(grey, grey, grey)))
                .map_err(e)?;
        }
    }
    // The room's image: its objects' keypoints, matched ones in their query object's colour.
    for o in &room.objects {
        let c = matches
            .iter()
            .position(|m| m.room_object == o.id)
            .map_or(RGBColor(150, 150, 150), hue);
        for k in &o.points {
            let xy = at(p, (k[0], k[1]), true);
            root.draw(&Circle::new(xy, 2, c.filled())).map_err(e)?;
        }
    }
    // One line per match whose room object is in that image.
    for (i, m) in matches.iter().enumerate() {
        if let (Some(a), Some(b)) = (centre(query, &m.object), centre(room, &m.room_object)) {
            let (a, b) = (at(p, a, false), at(p, b, true));
            let style = hue(i).stroke_width(2);
            root.draw(&PathElement::new(vec![a, b], style)).map_err(e)?;
            root.draw(&Circle::new(a, 4, hue(i).filled())).map_err(e)?;
        }
    }
    let title = match (answer.verdict, answer.confidence) {
        (crate::Verdict::Unknown, Some(c)) => format!("unknown (confidence {:.0} %)", 100.0 * c),
        (_, Some(c)) => format!("confidence {:.0} %", 100.0 * c),
        _ => "not calibrated".to_string(),
    };
    let top_room = answer.ranked.first().map_or("", |r| r.room.as_str());
    let font = ("sans-serif", 18).into_font();
    root.draw_text(
        &format!("query: {}", query.name),
        &font.color(&BLACK),
        (6, 10),
    )
    .map_err(e)?;
    let right = format!("{top_room}: {} ({title})", room.name);
    root.draw_text(&right, &font.color(&BLACK), (w + 6, 10))
        .map_err(e)?;
    root.draw(&PathElement::new(
        vec![(w, top), (w, top + p.h)],
        BLACK.stroke_width(1),
    ))
    .map_err(e)?;
    root.present().map_err(e)
}
