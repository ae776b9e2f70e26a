//! Pictures of one log moment (`sdvsearch render`, report thumbnails): a bird's-eye view
//! in the SDV's frame, heading up, with the HD map, the LiDAR points, the SDV and its
//! regions, ground-truth boxes and tag heat maps, plus a legend panel with the log, the
//! time, a scale bar and the heat maps' colour ramps.
//!
//! Drawing is tiny-skia (anti-aliased paths) and text is ab_glyph with the DejaVu Sans font
//! embedded from `assets/`. Pure: returns pixels or PNG bytes; callers write files.

use ab_glyph::{Font, FontRef, PxScale, ScaleFont};
use tiny_skia::{
    Color, FillRule, Paint, PathBuilder, Pixmap, PremultipliedColorU8, Rect, Stroke, StrokeDash, Transform,
};

use crate::geom::{Point, Pose2};
use crate::labels::TaggedFrame;
use crate::labels::{Attribute, AttributeKind, BevGrid, Grid};
use crate::log::{ActorClass, ActorState, HdMap, Log, Nanos};
use crate::regions::{
    AROUND_RADIUS_M, BEHIND_HALF_WIDTH_M, BEHIND_LENGTH_M, FRONT_HALF_WIDTH_M, FRONT_LENGTH_M,
};

static FONT: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");

/// Heat-map colours, one per `--tag` in order (then repeating).
pub const HEAT_COLOURS: [[u8; 3]; 6] =
    [[235, 40, 40], [30, 110, 250], [20, 190, 70], [220, 40, 220], [250, 150, 0], [0, 200, 210]];

#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    #[error("picture size {0} px is out of range (200 to 4000)")]
    Size(u32),
    #[error("cannot encode the PNG: {0}")]
    Png(String),
    #[error("the embedded font is unreadable")]
    Font,
}

/// Everything one picture shows. Positions are in the map frame unless said otherwise.
pub struct Moment<'a> {
    pub log_id: &'a str,
    /// Seconds from the log's start.
    pub time_s: f64,
    pub sdv: Pose2,
    pub map: Option<&'a HdMap>,
    /// LiDAR points in the SDV (ego) frame: x forward, y left, z up.
    pub points: Vec<[f32; 3]>,
    pub actors: &'a [ActorState],
    /// The grid the heat maps are on.
    pub grid: BevGrid,
    /// Tag values V to overlay, each with its attribute.
    pub heat: Vec<(Attribute, &'a Grid)>,
    /// A line of context under the title (a query, a span).
    pub caption: Option<String>,
    /// Where a search hit holds: outlined, with its label.
    pub highlight: Option<Highlight>,
}

/// A place to outline, in the SDV frame (x forward, y left).
#[derive(Clone, Debug, PartialEq)]
pub struct Highlight {
    pub x_m: f64,
    pub y_m: f64,
    pub length_m: f64,
    pub width_m: f64,
    /// Heading relative to the SDV's, radians.
    pub yaw: f64,
    pub label: String,
}

impl Highlight {
    /// The outline of a hit's place, labelled with its track (or kind) and score.
    pub fn of_place(p: &crate::places::Place, score: f32) -> Highlight {
        let who = p.track_id.clone().unwrap_or_else(|| p.kind.name().to_string());
        Highlight {
            x_m: p.x_m,
            y_m: p.y_m,
            length_m: p.length_m,
            width_m: p.width_m,
            yaw: p.yaw,
            label: format!("{who} {score:.2}"),
        }
    }
}

/// The moment of `log` nearest `at` (ns since the epoch): the tagged frame, the actor frame
/// and the LiDAR sweep (turned into the SDV frame) closest to it. A log without tagged
/// frames (no tracks) gives the moment of its nearest sweep, posed by `/tf`, with no heat.
pub fn moment_at<'a>(
    log: &'a Log,
    tagged: &'a [TaggedFrame],
    at: Nanos,
    heat: &[Attribute],
) -> Option<Moment<'a>> {
    let nearest = |times: &mut dyn Iterator<Item = Nanos>| -> Option<usize> {
        times.enumerate().min_by_key(|(_, t)| t.abs_diff(at)).map(|(i, _)| i)
    };
    let sweep = nearest(&mut log.sweeps.iter().map(|s| s.time));
    let (time, sdv, frame) = match nearest(&mut tagged.iter().map(|f| f.time)) {
        Some(f) => (tagged[f].time, tagged[f].sdv, Some(&tagged[f])),
        None => {
            let t = log.sweeps[sweep?].time;
            (t, log.ego_pose_at(t).map(|p| p.to_pose2()).unwrap_or_default(), None)
        }
    };
    let actors =
        nearest(&mut log.actors.iter().map(|a| a.time)).map_or(&[][..], |i| &log.actors[i].actors[..]);
    let points = match sweep {
        Some(i) => {
            let m = log.ego_from_lidar;
            log.sweeps[i]
                .points
                .iter()
                .map(|p| {
                    let q = m.apply([f64::from(p[0]), f64::from(p[1]), f64::from(p[2])]);
                    [q[0] as f32, q[1] as f32, q[2] as f32]
                })
                .collect()
        }
        None => Vec::new(),
    };
    let start = log.time_range().map_or(log.meta.start_time, |r| r.0);
    Some(Moment {
        log_id: &log.meta.log_id,
        time_s: time.saturating_sub(start) as f64 / 1e9,
        sdv,
        map: log.map.as_ref(),
        points,
        actors,
        grid: crate::labels::BevGrid::paper_output(),
        heat: frame
            .map_or(Vec::new(), |f| heat.iter().filter_map(|&a| f.grids.get(a).map(|g| (a, g))).collect()),
        caption: None,
        highlight: None,
    })
}

/// Geometry of the picture: the map view on the left (the BEV grid's extent, heading up),
/// the legend panel on the right.
struct View {
    scale: f32,
    view_w: f32,
    height: f32,
    grid: BevGrid,
}

impl View {
    /// SDV-frame metres -> pixels.
    fn px(&self, p: Point) -> (f32, f32) {
        let left = self.grid.left_m as f32;
        let ahead = (self.grid.cols as f64 * self.grid.resolution_m - self.grid.behind_m) as f32;
        ((left - p.y as f32) * self.scale, (ahead - p.x as f32) * self.scale)
    }
}

/// Renders a moment into a `size` x `size` picture.
pub fn render(m: &Moment, size: u32) -> Result<Pixmap, RenderError> {
    if !(200..=4000).contains(&size) {
        return Err(RenderError::Size(size));
    }
    let font = FontRef::try_from_slice(FONT).map_err(|_| RenderError::Font)?;
    let mut pm = Pixmap::new(size, size).ok_or(RenderError::Size(size))?;
    pm.fill(Color::from_rgba8(250, 250, 248, 255));
    let g = m.grid;
    let along = g.cols as f64 * g.resolution_m;
    let across = g.rows as f64 * g.resolution_m;
    let scale = size as f32 / along as f32;
    let view = View { scale, view_w: (across as f32 * scale).round(), height: size as f32, grid: g };
    // The map view's background.
    fill_rect(&mut pm, 0.0, 0.0, view.view_w, view.height, [232, 234, 236, 255]);
    let to_px = |p: Point| view.px(m.sdv.inverse_apply(p));

    if let Some(map) = m.map {
        for d in map.drivable_areas.values() {
            fill_poly(&mut pm, d.area_boundary.iter().map(|&p| to_px(p)), [200, 203, 208, 255]);
        }
        for s in map.sidewalks.values() {
            fill_poly(&mut pm, s.polygon.iter().map(|&p| to_px(p)), [214, 204, 186, 255]);
        }
        for i in map.intersections.values() {
            fill_poly(&mut pm, i.polygon.iter().map(|&p| to_px(p)), intersection_colour(i.arm_count));
        }
        for c in map.pedestrian_crossings.values() {
            fill_poly(&mut pm, c.polygon.iter().map(|&p| to_px(p)), [255, 255, 255, 220]);
        }
        for l in map.lane_segments.values() {
            for line in [&l.left_lane_boundary, &l.right_lane_boundary] {
                stroke_line(&mut pm, line.iter().map(|&p| to_px(p)), [150, 154, 160, 255], 1.0, None);
            }
        }
        for b in map.buildings.values() {
            fill_poly(&mut pm, b.polygon.iter().map(|&p| to_px(p)), [120, 120, 128, 255]);
        }
    }

    // Heat maps: one colour per tag, opacity from the value.
    for (k, (attr, values)) in m.heat.iter().enumerate() {
        let colour = HEAT_COLOURS[k % HEAT_COLOURS.len()];
        let vmax = heat_max(*attr, values);
        if vmax <= 0.0 || values.rows != g.rows || values.cols != g.cols {
            continue;
        }
        let half = g.resolution_m / 2.0;
        for r in 0..g.rows {
            for c in 0..g.cols {
                let v = values.get(r, c);
                if v <= 0.0 {
                    continue;
                }
                let centre = g.cell_center(r, c);
                let (x0, y0) = view.px(Point::new(centre.x + half, centre.y + half));
                let a = heat_alpha(v / vmax);
                fill_rect(
                    &mut pm,
                    x0,
                    y0,
                    g.resolution_m as f32 * scale,
                    g.resolution_m as f32 * scale,
                    [colour[0], colour[1], colour[2], a],
                );
            }
        }
    }

    // LiDAR points, coloured by height.
    let (w, h) = (pm.width() as i32, pm.height() as i32);
    for p in &m.points {
        let (x, y) = view.px(Point::new(f64::from(p[0]), f64::from(p[1])));
        let (xi, yi) = (x as i32, y as i32);
        if x < 0.0 || xi >= view.view_w as i32 || y < 0.0 || yi >= h {
            continue;
        }
        let t = ((p[2] + 1.5) / 4.0).clamp(0.0, 1.0);
        let c = [(20.0 + 60.0 * t) as u8, (60.0 + 120.0 * t) as u8, (90.0 + 40.0 * (1.0 - t)) as u8, 255];
        blend(&mut pm, xi, yi, w, c, 0.85);
    }

    // Ground-truth boxes; the SDV in black.
    for a in m.actors {
        let colour = if a.is_sdv {
            [20, 20, 20, 255]
        } else {
            match a.class {
                ActorClass::Vehicle => [250, 120, 20, 255],
                ActorClass::Pedestrian => [170, 30, 200, 255],
                ActorClass::Cyclist => [0, 150, 140, 255],
            }
        };
        let pose = Pose2 { x: a.x, y: a.y, yaw: a.yaw };
        let (hl, hw) = (a.size[0] / 2.0, a.size[1] / 2.0);
        let corners: Vec<(f32, f32)> = [(hl, hw), (hl, -hw), (-hl, -hw), (-hl, hw)]
            .iter()
            .map(|&(x, y)| to_px(pose.apply(Point::new(x, y))))
            .collect();
        let mut fill = colour;
        fill[3] = 90;
        fill_poly(&mut pm, corners.iter().copied(), fill);
        let mut ring = corners.clone();
        ring.push(corners[0]);
        stroke_line(&mut pm, ring.into_iter(), colour, 1.5, None);
        // Heading tick.
        let nose = to_px(pose.apply(Point::new(hl, 0.0)));
        let centre = to_px(pose.apply(Point::new(hl * 0.4, 0.0)));
        stroke_line(&mut pm, [centre, nose].into_iter(), colour, 1.5, None);
    }

    // The hit's place: a thick outline a metre outside it, and its label.
    if let Some(h) = &m.highlight {
        let pose = Pose2 { x: h.x_m, y: h.y_m, yaw: h.yaw };
        let (hl, hw) = (h.length_m / 2.0 + 1.0, h.width_m / 2.0 + 1.0);
        let mut ring: Vec<(f32, f32)> = [(hl, hw), (hl, -hw), (-hl, -hw), (-hl, hw), (hl, hw)]
            .iter()
            .map(|&(x, y)| view.px(pose.apply(Point::new(x, y))))
            .collect();
        let colour = [0, 170, 255, 255];
        stroke_line(&mut pm, ring.iter().copied(), [255, 255, 255, 255], 5.0, None);
        stroke_line(&mut pm, ring.drain(..), colour, 3.0, None);
        let (lx, ly) = view.px(pose.apply(Point::new(hl, hw)));
        let label_size = (size as f32 / 45.0).max(11.0);
        text(&mut pm, &font, lx + 4.0, (ly - label_size - 2.0).max(0.0), label_size, colour, &h.label);
    }

    // The SDV's regions.
    let region_colour = [40, 40, 40, 200];
    let dash = Some(vec![8.0, 5.0]);
    let rect = |x0: f64, x1: f64, hw: f64| {
        vec![
            view.px(Point::new(x0, hw)),
            view.px(Point::new(x1, hw)),
            view.px(Point::new(x1, -hw)),
            view.px(Point::new(x0, -hw)),
            view.px(Point::new(x0, hw)),
        ]
    };
    stroke_line(
        &mut pm,
        rect(0.0, FRONT_LENGTH_M, FRONT_HALF_WIDTH_M).into_iter(),
        region_colour,
        1.5,
        dash.clone(),
    );
    stroke_line(
        &mut pm,
        rect(-BEHIND_LENGTH_M, 0.0, BEHIND_HALF_WIDTH_M).into_iter(),
        region_colour,
        1.5,
        dash.clone(),
    );
    let (cx, cy) = view.px(Point::new(0.0, 0.0));
    if let Some(circle) = PathBuilder::from_circle(cx, cy, AROUND_RADIUS_M as f32 * scale) {
        let mut paint = Paint::default();
        paint.set_color_rgba8(region_colour[0], region_colour[1], region_colour[2], region_colour[3]);
        paint.anti_alias = true;
        let stroke = Stroke { width: 1.5, dash: StrokeDash::new(vec![3.0, 4.0], 0.0), ..Stroke::default() };
        pm.stroke_path(&circle, &paint, &stroke, Transform::identity(), None);
    }
    let label_size = (size as f32 / 70.0).max(10.0);
    let (fx, fy) = view.px(Point::new(FRONT_LENGTH_M, FRONT_HALF_WIDTH_M));
    text(&mut pm, &font, fx + 3.0, fy + label_size + 2.0, label_size, [40, 40, 40, 255], "front");
    let (bx, by) = view.px(Point::new(-BEHIND_LENGTH_M, BEHIND_HALF_WIDTH_M));
    text(&mut pm, &font, bx + 3.0, by - 4.0, label_size, [40, 40, 40, 255], "behind");
    let (ax, ay) = view.px(Point::new(0.0, -AROUND_RADIUS_M));
    text(&mut pm, &font, ax + 3.0, ay, label_size, [40, 40, 40, 255], "around");

    // Scale bar, bottom left of the map view.
    let bar_m = if along > 100.0 { 20.0 } else { 10.0 };
    let (x0, y0) = (12.0, view.height - 18.0);
    fill_rect(
        &mut pm,
        x0 - 4.0,
        y0 - label_size - 10.0,
        bar_m * scale + 40.0,
        label_size + 22.0,
        [255, 255, 255, 200],
    );
    fill_rect(&mut pm, x0, y0, bar_m * scale, 4.0, [20, 20, 20, 255]);
    text(&mut pm, &font, x0, y0 - 5.0, label_size, [20, 20, 20, 255], &format!("{bar_m:.0} m"));

    // The legend panel, over whatever of the map reached past the view.
    fill_rect(&mut pm, view.view_w, 0.0, size as f32 - view.view_w, view.height, [250, 250, 248, 255]);
    stroke_line(
        &mut pm,
        [(view.view_w, 0.0), (view.view_w, view.height)].into_iter(),
        [160, 160, 160, 255],
        1.0,
        None,
    );
    legend(&mut pm, &font, m, view.view_w + 16.0, size as f32);
    Ok(pm)
}

/// Renders and encodes as PNG.
pub fn render_png(m: &Moment, size: u32) -> Result<Vec<u8>, RenderError> {
    render(m, size)?.encode_png().map_err(|e| RenderError::Png(e.to_string()))
}

/// Opacity of a heat-map cell at `f` of the layer's maximum: at most 70 %, so that
/// overlapping layers (a tag on the vehicles of a 4-way intersection) both stay visible.
fn heat_alpha(f: f32) -> u8 {
    (30.0 + 150.0 * f.clamp(0.0, 1.0)) as u8
}

fn heat_max(attr: Attribute, g: &Grid) -> f32 {
    match attr.kind() {
        AttributeKind::Discrete => 1.0,
        _ => g.max(),
    }
}

fn intersection_colour(arms: u32) -> [u8; 4] {
    match arms {
        3 => [255, 190, 90, 170],
        4 => [170, 130, 230, 170],
        _ => [120, 200, 200, 170],
    }
}

fn legend(pm: &mut Pixmap, font: &FontRef, m: &Moment, x: f32, size: f32) {
    let s = (size / 55.0).max(10.0);
    let ink = [25, 25, 30, 255];
    let mut y = s * 1.8;
    text(pm, font, x, y, s * 1.25, ink, "sdvsearch");
    y += s * 1.7;
    text(pm, font, x, y, s, ink, m.log_id);
    y += s * 1.5;
    text(pm, font, x, y, s, ink, &format!("t = {:.1} s", m.time_s));
    if let Some(c) = &m.caption {
        for line in wrap(c, ((size - x) / (s * 0.55)) as usize) {
            y += s * 1.4;
            text(pm, font, x, y, s * 0.9, [70, 70, 80, 255], &line);
        }
    }
    if !m.heat.is_empty() {
        y += s * 2.2;
        text(pm, font, x, y, s, ink, "tag values V");
        for (k, (attr, values)) in m.heat.iter().enumerate() {
            let colour = HEAT_COLOURS[k % HEAT_COLOURS.len()];
            let vmax = heat_max(*attr, values);
            y += s * 1.6;
            text(pm, font, x, y, s * 0.95, ink, attr.name());
            y += s * 0.5;
            let bar_w = (size - x - 20.0).min(s * 14.0);
            let steps = 24;
            for i in 0..steps {
                let a = heat_alpha(i as f32 / (steps - 1) as f32);
                fill_rect(
                    pm,
                    x + bar_w * i as f32 / steps as f32,
                    y,
                    bar_w / steps as f32 + 0.5,
                    s * 0.9,
                    [colour[0], colour[1], colour[2], a],
                );
            }
            y += s * 2.0;
            let unit = attr.unit();
            text(pm, font, x, y, s * 0.8, ink, "0");
            let max_label = if vmax > 0.0 { format!("{vmax:.2} {unit}") } else { "all 0".to_string() };
            text(pm, font, x + bar_w - s * 0.5 * max_label.len() as f32, y, s * 0.8, ink, max_label.trim());
        }
    }
    y += s * 2.4;
    text(pm, font, x, y, s, ink, "map and actors");
    let swatches: [(&str, [u8; 4]); 11] = [
        ("drivable area", [200, 203, 208, 255]),
        ("3-way intersection", intersection_colour(3)),
        ("4-way intersection", intersection_colour(4)),
        ("other intersection", intersection_colour(5)),
        ("crosswalk", [255, 255, 255, 255]),
        ("sidewalk", [214, 204, 186, 255]),
        ("building", [120, 120, 128, 255]),
        ("vehicle", [250, 120, 20, 255]),
        ("pedestrian", [170, 30, 200, 255]),
        ("cyclist", [0, 150, 140, 255]),
        ("SDV", [20, 20, 20, 255]),
    ];
    for (name, c) in swatches {
        y += s * 1.35;
        fill_rect(pm, x, y - s * 0.85, s, s, c);
        stroke_line(
            pm,
            [
                (x, y - s * 0.85),
                (x + s, y - s * 0.85),
                (x + s, y + s * 0.15),
                (x, y + s * 0.15),
                (x, y - s * 0.85),
            ]
            .into_iter(),
            [90, 90, 90, 255],
            0.8,
            None,
        );
        text(pm, font, x + s * 1.5, y, s * 0.9, ink, name);
    }
    y += s * 1.35;
    fill_rect(pm, x + s * 0.3, y - s * 0.5, s * 0.35, s * 0.35, [50, 140, 110, 255]);
    text(pm, font, x + s * 1.5, y, s * 0.9, ink, "LiDAR point");
    y += s * 1.35;
    stroke_line(
        pm,
        [(x, y - s * 0.35), (x + s, y - s * 0.35)].into_iter(),
        [40, 40, 40, 200],
        1.5,
        Some(vec![4.0, 3.0]),
    );
    text(pm, font, x + s * 1.5, y, s * 0.9, ink, "regions: front, behind, around");
}

fn wrap(s: &str, width: usize) -> Vec<String> {
    let mut out = vec![String::new()];
    for word in s.split_whitespace() {
        let last = out.last_mut().expect("non-empty");
        if !last.is_empty() && last.len() + 1 + word.len() > width.max(10) {
            out.push(word.to_string());
        } else {
            if !last.is_empty() {
                last.push(' ');
            }
            last.push_str(word);
        }
    }
    out.truncate(4);
    out
}

fn paint(c: [u8; 4]) -> Paint<'static> {
    let mut p = Paint::default();
    p.set_color_rgba8(c[0], c[1], c[2], c[3]);
    p.anti_alias = true;
    p
}

fn fill_rect(pm: &mut Pixmap, x: f32, y: f32, w: f32, h: f32, c: [u8; 4]) {
    if let Some(r) = Rect::from_xywh(x, y, w, h) {
        pm.fill_rect(r, &paint(c), Transform::identity(), None);
    }
}

/// A path through `points`, closed if asked.
fn polyline(points: impl Iterator<Item = (f32, f32)>, close: bool) -> Option<tiny_skia::Path> {
    let mut pb = PathBuilder::new();
    for (i, (x, y)) in points.enumerate() {
        if i == 0 {
            pb.move_to(x, y);
        } else {
            pb.line_to(x, y);
        }
    }
    if close {
        pb.close();
    }
    pb.finish()
}

fn fill_poly(pm: &mut Pixmap, points: impl Iterator<Item = (f32, f32)>, c: [u8; 4]) {
    if let Some(path) = polyline(points, true) {
        pm.fill_path(&path, &paint(c), FillRule::EvenOdd, Transform::identity(), None);
    }
}

fn stroke_line(
    pm: &mut Pixmap,
    points: impl Iterator<Item = (f32, f32)>,
    c: [u8; 4],
    width: f32,
    dash: Option<Vec<f32>>,
) {
    if let Some(path) = polyline(points, false) {
        let stroke = Stroke { width, dash: dash.and_then(|d| StrokeDash::new(d, 0.0)), ..Stroke::default() };
        pm.stroke_path(&path, &paint(c), &stroke, Transform::identity(), None);
    }
}

/// Blends colour `c` with opacity `alpha` onto pixel (x, y).
fn blend(pm: &mut Pixmap, x: i32, y: i32, w: i32, c: [u8; 4], alpha: f32) {
    if x < 0 || y < 0 || x >= w || y >= pm.height() as i32 {
        return;
    }
    let i = (y * w + x) as usize;
    let px = pm.pixels_mut()[i];
    let a = alpha.clamp(0.0, 1.0) * f32::from(c[3]) / 255.0;
    let mix = |dst: u8, src: u8| (f32::from(src) * a + f32::from(dst) * (1.0 - a)).round() as u8;
    let out_a = (a * 255.0 + f32::from(px.alpha()) * (1.0 - a)).round() as u8;
    let (r, g, b) = (mix(px.red(), c[0]), mix(px.green(), c[1]), mix(px.blue(), c[2]));
    if let Some(p) = PremultipliedColorU8::from_rgba(r.min(out_a), g.min(out_a), b.min(out_a), out_a) {
        pm.pixels_mut()[i] = p;
    }
}

/// Draws `s` with its baseline at `y`, starting at `x`.
fn text(pm: &mut Pixmap, font: &FontRef, x: f32, y: f32, size: f32, c: [u8; 4], s: &str) {
    let scale = PxScale::from(size);
    let scaled = font.as_scaled(scale);
    let w = pm.width() as i32;
    let mut caret = x;
    let mut prev = None;
    for ch in s.chars() {
        let id = scaled.glyph_id(ch);
        if let Some(p) = prev {
            caret += scaled.kern(p, id);
        }
        let glyph = id.with_scale_and_position(scale, ab_glyph::point(caret, y));
        caret += scaled.h_advance(id);
        prev = Some(id);
        if let Some(outlined) = font.outline_glyph(glyph) {
            let bounds = outlined.px_bounds();
            outlined.draw(|gx, gy, coverage| {
                blend(pm, bounds.min.x as i32 + gx as i32, bounds.min.y as i32 + gy as i32, w, c, coverage);
            });
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn text_and_shapes_land_on_the_canvas() {
        let grid = BevGrid::paper_output();
        let mut heat = grid.zeros();
        // A hot cell 10 m ahead of the SDV, on its axis.
        let (r, c) = grid.cell_at(Point::new(10.0, 0.0)).unwrap();
        heat.set(r, c, 1.0);
        let m = Moment {
            log_id: "test-log",
            time_s: 1.5,
            sdv: Pose2 { x: 100.0, y: 50.0, yaw: 0.7 },
            map: None,
            points: vec![[5.0, 0.0, 0.0]],
            actors: &[],
            grid,
            heat: vec![(Attribute::Braking, &heat)],
            caption: Some("braking IN front".into()),
            highlight: Some(Highlight {
                x_m: -30.0,
                y_m: 0.0,
                length_m: 4.5,
                width_m: 1.8,
                yaw: 0.0,
                label: "veh7 0.93".into(),
            }),
        };
        let pm = render(&m, 700).unwrap();
        let view = View { scale: 700.0 / 140.0, view_w: 400.0, height: 700.0, grid };
        let (x, y) = view.px(grid.cell_center(r, c));
        let px = pm.pixel(x as u32, y as u32).unwrap();
        assert!(px.red() > 200 && px.green() < 120, "heat map cell not red: {px:?}");
        // The legend panel has dark text pixels.
        let dark = (420..700)
            .flat_map(|x| (0..80).map(move |y| (x, y)))
            .filter(|&(x, y)| pm.pixel(x, y).unwrap().red() < 80)
            .count();
        assert!(dark > 50, "no title text ({dark} dark pixels)");
        // The highlight's outline: its edge a metre ahead of the place's front, in blue.
        let (x, y) = view.px(Point::new(-30.0 + 2.25 + 1.0, 0.0));
        let px = pm.pixel(x as u32, y as u32).unwrap();
        assert!(px.blue() > 200 && px.red() < 80, "no outline: {px:?}");
        assert!(render(&m, 10).is_err());
    }
}
