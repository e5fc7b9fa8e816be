//! Procedural satellite-like campus maps, standing in for the paper's Google Earth set.
//!
//! Each of the 10 classes ("campuses") is a fixed layout grown from its own seed: a road
//! grid, blocks of buildings with shadows, lawns and sports fields, trees, parking lots with
//! cars, ponds and footpaths, in the campus's own style (roof materials, paving, lawn and
//! tree colours, building sizes: without it a 64 px view said almost nothing about the
//! campus, and a team stayed at chance). Every element has the years it exists in, so a sample's *year*
//! (0..40) adds and removes buildings and paths; its *season* repaints grass, trees and
//! ground (spring, summer, autumn, snow); then, unless disabled, 80 random clouds cover about
//! 40 % of the map. Nothing is stored: map `index` of a split is rendered from
//! (class = index mod 10, split, index).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::{Dataset, MapImage, Sample, Split, WorldError};

pub const CAMPUS_WIDTH: usize = 1024;
pub const CAMPUS_HEIGHT: usize = 768;
pub const CAMPUS_CLASSES: usize = 10;
pub const CAMPUS_TRAIN: usize = 20_000;
pub const CAMPUS_TEST: usize = 2_000;
pub const CLOUDS_PER_MAP: usize = 80;
const YEARS: u32 = 40;

#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
pub enum Season {
    Spring,
    Summer,
    Autumn,
    Snow,
}

type Rgb = [f32; 3];

#[derive(Clone, Copy)]
struct Span {
    from: u32,
    until: u32,
}

impl Span {
    fn random(rng: &mut ChaCha8Rng, p_always: f64) -> Self {
        if rng.gen_bool(p_always) {
            return Span { from: 0, until: YEARS };
        }
        let from = rng.gen_range(0..YEARS - 8);
        let until = if rng.gen_bool(0.5) {
            YEARS
        } else {
            rng.gen_range(from + 6..=YEARS)
        };
        Span { from, until }
    }
    fn alive(&self, year: u32) -> bool {
        self.from <= year && year < self.until
    }
}

#[derive(Clone, Copy)]
struct Rect {
    x0: f32,
    y0: f32,
    x1: f32,
    y1: f32,
}

impl Rect {
    fn w(&self) -> f32 {
        self.x1 - self.x0
    }
    fn h(&self) -> f32 {
        self.y1 - self.y0
    }
    fn shrink(&self, m: f32) -> Rect {
        Rect {
            x0: self.x0 + m,
            y0: self.y0 + m,
            x1: self.x1 - m,
            y1: self.y1 - m,
        }
    }
}

enum Block {
    Buildings,
    Lawn,
    Parking,
    Field,
    Pond,
}

struct Building {
    rect: Rect,
    roof: Rgb,
    height: f32,
    span: Span,
}

struct Tree {
    x: f32,
    y: f32,
    r: f32,
    span: Span,
}

struct Layout {
    ground: Rgb,
    asphalt: Rgb,
    lawn: Rgb,
    tree: Rgb,
    roads: Vec<(bool, f32, f32)>, // (vertical, position, width)
    lawns: Vec<Rect>,
    fields: Vec<Rect>,
    lots: Vec<(Rect, Span)>,
    ponds: Vec<(f32, f32, f32, f32)>,
    buildings: Vec<Building>,
    trees: Vec<Tree>,
    paths: Vec<([f32; 2], [f32; 2], Span)>,
}

fn class_layout(class: usize) -> Layout {
    let mut rng = ChaCha8Rng::seed_from_u64(0xCA4F_0000 + class as u64 * 7919);
    let (w, h) = (CAMPUS_WIDTH as f32, CAMPUS_HEIGHT as f32);
    let mut roads = Vec::new();
    let cuts = |rng: &mut ChaCha8Rng, len: f32, n: usize| -> Vec<f32> {
        let mut v: Vec<f32> = (0..n)
            .map(|k| len * (k as f32 + 1.0) / (n as f32 + 1.0) + rng.gen_range(-60.0..60.0))
            .collect();
        v.sort_by(|a, b| a.partial_cmp(b).unwrap());
        v
    };
    let (nx, ny) = (rng.gen_range(2..=4), rng.gen_range(1..=3));
    let xs = cuts(&mut rng, w, nx);
    let ys = cuts(&mut rng, h, ny);
    for &x in &xs {
        roads.push((true, x, rng.gen_range(14.0..24.0)));
    }
    for &y in &ys {
        roads.push((false, y, rng.gen_range(14.0..24.0)));
    }
    // Each campus has its own style, as real ones do: roof materials, paving, ground and
    // how large its buildings are. A single view can then hint at the campus, but views
    // overlap between campuses and clouds hide them; the layout (where roads, fields and
    // ponds are) tells the rest.
    let hue = rng.gen_range(0.0..1.0f32);
    let roof_palette: Vec<Rgb> = (0..2)
        .map(|k| hsv(hue + 0.08 * k as f32, rng.gen_range(0.30..0.65), rng.gen_range(0.45..0.85)))
        .collect();
    let building_scale = rng.gen_range(0.6..1.4f32);
    let asphalt = hsv(rng.gen_range(0.0..1.0), rng.gen_range(0.0..0.25), rng.gen_range(0.22..0.45));
    let ground = hsv(rng.gen_range(0.05..0.30), rng.gen_range(0.25..0.55), rng.gen_range(0.45..0.70));
    // what grows there: the lawn's grass mix and the tree species, blended with the season
    let lawn = hsv(rng.gen_range(0.12..0.45), rng.gen_range(0.25..0.75), rng.gen_range(0.35..0.75));
    let tree = hsv(rng.gen_range(0.0..0.45), rng.gen_range(0.3..0.8), rng.gen_range(0.15..0.55));
    let mut layout = Layout {
        ground,
        asphalt,
        lawn,
        tree,
        roads,
        lawns: Vec::new(),
        fields: Vec::new(),
        lots: Vec::new(),
        ponds: Vec::new(),
        buildings: Vec::new(),
        trees: Vec::new(),
        paths: Vec::new(),
    };
    let mut bx = vec![0.0];
    bx.extend(xs.iter().copied());
    bx.push(w);
    let mut by = vec![0.0];
    by.extend(ys.iter().copied());
    by.push(h);
    for j in 0..by.len() - 1 {
        for i in 0..bx.len() - 1 {
            let block = Rect {
                x0: bx[i],
                y0: by[j],
                x1: bx[i + 1],
                y1: by[j + 1],
            }
            .shrink(18.0);
            if block.w() < 40.0 || block.h() < 40.0 {
                continue;
            }
            let kind = match rng.gen_range(0..10) {
                0..=3 => Block::Buildings,
                4 | 5 => Block::Lawn,
                6 => Block::Parking,
                7 | 8 => Block::Field,
                _ => Block::Pond,
            };
            layout.fill_block(block, kind, &mut rng, &roof_palette, building_scale);
        }
    }
    layout.plant_road_trees(&mut rng, w, h);
    layout
}

impl Layout {
    /// What stands on one block of the street grid: the block is lawn underneath, then its
    /// kind's buildings, lot, field, pond or path, then its trees.
    fn fill_block(&mut self, block: Rect, kind: Block, rng: &mut ChaCha8Rng, roof_palette: &[Rgb], building_scale: f32) {
        self.lawns.push(block);
        match kind {
            Block::Buildings => {
                let roof = roof_palette[rng.gen_range(0..roof_palette.len())];
                let n = rng.gen_range(2..=6);
                for _ in 0..n {
                    let bw = rng.gen_range(30.0..(block.w() * 0.6).max(31.0)) * building_scale;
                    let bh = rng.gen_range(30.0..(block.h() * 0.6).max(31.0)) * building_scale;
                    let x0 = rng.gen_range(block.x0..(block.x1 - bw).max(block.x0 + 1.0));
                    let y0 = rng.gen_range(block.y0..(block.y1 - bh).max(block.y0 + 1.0));
                    let tint = rng.gen_range(0.85..1.15);
                    self.buildings.push(Building {
                        rect: Rect {
                            x0,
                            y0,
                            x1: x0 + bw,
                            y1: y0 + bh,
                        },
                        roof: [roof[0] * tint, roof[1] * tint, roof[2] * tint],
                        height: rng.gen_range(4.0..14.0),
                        span: Span::random(rng, 0.6),
                    });
                }
            }
            Block::Parking => {
                let lot = block.shrink(rng.gen_range(4.0..20.0));
                self.lots.push((lot, Span::random(rng, 0.8)));
            }
            Block::Field => self.fields.push(block.shrink(rng.gen_range(6.0..24.0))),
            Block::Pond => {
                let (cx, cy) = ((block.x0 + block.x1) / 2.0, (block.y0 + block.y1) / 2.0);
                self.ponds
                    .push((cx, cy, block.w() * rng.gen_range(0.25..0.45), block.h() * rng.gen_range(0.25..0.45)));
            }
            Block::Lawn => {
                let a = [rng.gen_range(block.x0..block.x1), block.y0];
                let b = [rng.gen_range(block.x0..block.x1), block.y1];
                self.paths.push((a, b, Span::random(rng, 0.5)));
            }
        }
        let trees = rng.gen_range(4..22);
        for _ in 0..trees {
            self.trees.push(Tree {
                x: rng.gen_range(block.x0..block.x1),
                y: rng.gen_range(block.y0..block.y1),
                r: rng.gen_range(5.0..13.0),
                span: Span::random(rng, 0.85),
            });
        }
    }

    /// Rows of trees along some roads.
    fn plant_road_trees(&mut self, rng: &mut ChaCha8Rng, w: f32, h: f32) {
        for &(vertical, pos, width) in &self.roads.clone() {
            if rng.gen_bool(0.5) {
                let len = if vertical { h } else { w };
                let mut t = rng.gen_range(10.0..30.0);
                while t < len {
                    let off = width / 2.0 + 10.0;
                    let (x, y) = if vertical { (pos + off, t) } else { (t, pos + off) };
                    self.trees.push(Tree {
                        x,
                        y,
                        r: rng.gen_range(6.0..9.0),
                        span: Span::random(rng, 0.9),
                    });
                    t += rng.gen_range(22.0..34.0);
                }
            }
        }
    }
}

struct Canvas {
    w: usize,
    h: usize,
    px: Vec<Rgb>,
}

impl Canvas {
    fn blend(&mut self, x: usize, y: usize, c: Rgb, a: f32) {
        let p = &mut self.px[y * self.w + x];
        for k in 0..3 {
            p[k] = p[k] * (1.0 - a) + c[k] * a;
        }
    }
    fn bounds(&self, x0: f32, y0: f32, x1: f32, y1: f32) -> (usize, usize, usize, usize) {
        let cl = |v: f32, m: usize| v.max(0.0).min(m as f32) as usize;
        (cl(x0, self.w), cl(y0, self.h), cl(x1, self.w), cl(y1, self.h))
    }
    fn rect(&mut self, r: Rect, c: Rgb, a: f32) {
        let (x0, y0, x1, y1) = self.bounds(r.x0, r.y0, r.x1, r.y1);
        for y in y0..y1 {
            for x in x0..x1 {
                self.blend(x, y, c, a);
            }
        }
    }
    fn ellipse(&mut self, cx: f32, cy: f32, rx: f32, ry: f32, c: Rgb, a: f32) {
        let (x0, y0, x1, y1) = self.bounds(cx - rx, cy - ry, cx + rx + 1.0, cy + ry + 1.0);
        for y in y0..y1 {
            for x in x0..x1 {
                let (dx, dy) = ((x as f32 - cx) / rx, (y as f32 - cy) / ry);
                let d = dx * dx + dy * dy;
                if d <= 1.0 {
                    // soft edge over the outer 15 %
                    let edge = ((1.0 - d) / 0.15).min(1.0);
                    self.blend(x, y, c, a * edge);
                }
            }
        }
    }
    fn line(&mut self, a: [f32; 2], b: [f32; 2], width: f32, c: Rgb, alpha: f32) {
        let (x0, y0, x1, y1) = self.bounds(
            a[0].min(b[0]) - width,
            a[1].min(b[1]) - width,
            a[0].max(b[0]) + width,
            a[1].max(b[1]) + width,
        );
        let (vx, vy) = (b[0] - a[0], b[1] - a[1]);
        let len2 = (vx * vx + vy * vy).max(1e-6);
        for y in y0..y1 {
            for x in x0..x1 {
                let (px, py) = (x as f32 - a[0], y as f32 - a[1]);
                let t = ((px * vx + py * vy) / len2).clamp(0.0, 1.0);
                let (dx, dy) = (px - t * vx, py - t * vy);
                if dx * dx + dy * dy <= width * width / 4.0 {
                    self.blend(x, y, c, alpha);
                }
            }
        }
    }
}

/// `a·(1 − t) + b·t`.
fn mix(a: Rgb, b: Rgb, t: f32) -> Rgb {
    [
        a[0] * (1.0 - t) + b[0] * t,
        a[1] * (1.0 - t) + b[1] * t,
        a[2] * (1.0 - t) + b[2] * t,
    ]
}

/// A colour from hue (turns, wrapping), saturation and value in [0, 1].
fn hsv(h: f32, s: f32, v: f32) -> Rgb {
    let h = h.rem_euclid(1.0) * 6.0;
    let f = h - h.floor();
    let (p, q, t) = (v * (1.0 - s), v * (1.0 - s * f), v * (1.0 - s * (1.0 - f)));
    match h as usize % 6 {
        0 => [v, t, p],
        1 => [q, v, p],
        2 => [p, v, t],
        3 => [p, q, v],
        4 => [t, p, v],
        _ => [v, p, q],
    }
}

fn hash2(x: i64, y: i64, seed: u64) -> f32 {
    let h = crate::mix_seed(seed, (x as u64).wrapping_mul(0x1_0000_0001) ^ (y as u64).wrapping_mul(0x9E37_79B9));
    (h >> 40) as f32 / (1u64 << 24) as f32
}

fn value_noise(x: f32, y: f32, cell: f32, seed: u64) -> f32 {
    let (gx, gy) = (x / cell, y / cell);
    let (ix, iy) = (gx.floor() as i64, gy.floor() as i64);
    let (fx, fy) = (gx - ix as f32, gy - iy as f32);
    let (sx, sy) = (fx * fx * (3.0 - 2.0 * fx), fy * fy * (3.0 - 2.0 * fy));
    let a = hash2(ix, iy, seed) * (1.0 - sx) + hash2(ix + 1, iy, seed) * sx;
    let b = hash2(ix, iy + 1, seed) * (1.0 - sx) + hash2(ix + 1, iy + 1, seed) * sx;
    a * (1.0 - sy) + b * sy
}

struct Palette {
    grass: Rgb,
    tree: Rgb,
    ground_mix: f32,
    snow: bool,
}

fn palette(season: Season) -> Palette {
    match season {
        Season::Spring => Palette {
            grass: [0.42, 0.60, 0.30],
            tree: [0.25, 0.45, 0.20],
            ground_mix: 0.5,
            snow: false,
        },
        Season::Summer => Palette {
            grass: [0.33, 0.50, 0.22],
            tree: [0.14, 0.32, 0.12],
            ground_mix: 0.45,
            snow: false,
        },
        Season::Autumn => Palette {
            grass: [0.55, 0.52, 0.28],
            tree: [0.62, 0.36, 0.12],
            ground_mix: 0.65,
            snow: false,
        },
        Season::Snow => Palette {
            grass: [0.90, 0.91, 0.94],
            tree: [0.30, 0.28, 0.24],
            ground_mix: 0.0,
            snow: true,
        },
    }
}

/// Renders campus `class` in `year` and `season`, with `clouds` random clouds from `seed`.
pub fn render_campus(class: usize, year: u32, season: Season, clouds: usize, seed: u64) -> MapImage {
    let layout = class_layout(class % CAMPUS_CLASSES);
    let pal = palette(season);
    let (w, h) = (CAMPUS_WIDTH, CAMPUS_HEIGHT);
    let mut cv = Canvas {
        w,
        h,
        px: vec![[0.0; 3]; w * h],
    };
    let tex_seed = 77 + class as u64;
    paint_ground(&mut cv, &layout, &pal, tex_seed);
    for lawn in &layout.lawns {
        let c = if pal.snow {
            [0.95, 0.96, 0.98]
        } else {
            mix(pal.grass, layout.lawn, 0.5)
        };
        cv.rect(*lawn, c, 0.55);
    }
    for &(cx, cy, rx, ry) in &layout.ponds {
        let water = if pal.snow { [0.78, 0.84, 0.90] } else { [0.16, 0.30, 0.42] };
        cv.ellipse(cx, cy, rx + 3.0, ry + 3.0, [0.35, 0.32, 0.25], 0.8);
        cv.ellipse(cx, cy, rx, ry, water, 1.0);
    }
    for f in &layout.fields {
        let turf = if pal.snow { [0.92, 0.93, 0.95] } else { [0.25, 0.55, 0.25] };
        cv.rect(*f, [0.62, 0.28, 0.22], 1.0); // running track
        let inner = f.shrink((f.w().min(f.h()) * 0.12).max(5.0));
        cv.rect(inner, turf, 1.0);
        let mid = (inner.x0 + inner.x1) / 2.0;
        cv.line([mid, inner.y0], [mid, inner.y1], 2.0, [0.95, 0.95, 0.95], 0.9);
    }
    paint_lots(&mut cv, &layout, year, seed);
    paint_roads(&mut cv, &layout, &pal);
    for (a, b, span) in &layout.paths {
        if span.alive(year) {
            cv.line(*a, *b, 5.0, [0.78, 0.72, 0.60], 0.95);
        }
    }
    paint_buildings(&mut cv, &layout, &pal, year);
    for t in layout.trees.iter().filter(|t| t.span.alive(year)) {
        cv.ellipse(t.x + t.r * 0.5, t.y + t.r * 0.5, t.r, t.r, [0.05, 0.06, 0.04], 0.35);
        let tree = mix(pal.tree, layout.tree, 0.4);
        cv.ellipse(t.x, t.y, t.r, t.r, tree, 1.0);
        let hi = [tree[0] * 1.35, tree[1] * 1.35, tree[2] * 1.35];
        cv.ellipse(t.x - t.r * 0.3, t.y - t.r * 0.3, t.r * 0.45, t.r * 0.45, hi, 0.5);
    }
    if clouds > 0 {
        add_clouds(&mut cv, clouds, seed);
    }
    let pixels = cv
        .px
        .iter()
        .flat_map(|c| c.map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8))
        .collect();
    MapImage::new(w, h, 3, pixels)
}

/// The ground: soil mixed with the season's grass, textured by two octaves of noise.
fn paint_ground(cv: &mut Canvas, layout: &Layout, pal: &Palette, tex_seed: u64) {
    let (w, h) = (cv.w, cv.h);
    for y in 0..h {
        for x in 0..w {
            let n = 0.6 * value_noise(x as f32, y as f32, 48.0, tex_seed) + 0.4 * value_noise(x as f32, y as f32, 9.0, tex_seed + 1);
            let m = pal.ground_mix;
            let base = if pal.snow { [0.93, 0.94, 0.96] } else { layout.ground };
            let mut c = [0.0; 3];
            for k in 0..3 {
                c[k] = (base[k] * m + pal.grass[k] * (1.0 - m)) * (0.85 + 0.3 * n);
            }
            cv.px[y * w + x] = c;
        }
    }
}

/// The parking lots still there in `year`, their bays and the cars parked in them (a
/// stream of the map's seed each).
fn paint_lots(cv: &mut Canvas, layout: &Layout, year: u32, seed: u64) {
    for (i, (lot, span)) in layout.lots.iter().enumerate() {
        if !span.alive(year) {
            continue;
        }
        cv.rect(*lot, [0.36, 0.36, 0.37], 1.0);
        let mut car_rng = ChaCha8Rng::seed_from_u64(seed ^ (i as u64 * 31));
        let mut y = lot.y0 + 4.0;
        while y + 18.0 < lot.y1 {
            let mut x = lot.x0 + 4.0;
            while x + 9.0 < lot.x1 {
                cv.line([x, y], [x, y + 16.0], 1.0, [0.85, 0.85, 0.85], 0.8);
                if car_rng.gen_bool(0.55) {
                    let c = [car_rng.r#gen::<f32>(), car_rng.r#gen::<f32>(), car_rng.r#gen::<f32>()];
                    cv.rect(
                        Rect {
                            x0: x + 2.0,
                            y0: y + 2.0,
                            x1: x + 8.0,
                            y1: y + 14.0,
                        },
                        c,
                        1.0,
                    );
                }
                x += 10.0;
            }
            y += 22.0;
        }
    }
}

/// The roads with their kerbs and centre lines.
fn paint_roads(cv: &mut Canvas, layout: &Layout, pal: &Palette) {
    let (w, h) = (cv.w, cv.h);
    let road_c = if pal.snow { [0.55, 0.55, 0.57] } else { layout.asphalt };
    for &(vertical, pos, width) in &layout.roads {
        let (a, b) = if vertical {
            ([pos, 0.0], [pos, h as f32])
        } else {
            ([0.0, pos], [w as f32, pos])
        };
        cv.line(a, b, width + 4.0, [0.62, 0.60, 0.56], 1.0); // kerb
        cv.line(a, b, width, road_c, 1.0);
        let len = if vertical { h } else { w };
        let mut t = 0.0;
        while t < len as f32 {
            let (p, q) = if vertical {
                ([pos, t], [pos, t + 10.0])
            } else {
                ([t, pos], [t + 10.0, pos])
            };
            cv.line(p, q, 1.5, [0.92, 0.88, 0.55], 0.9);
            t += 24.0;
        }
    }
}

/// The buildings still there in `year`: their shadows first, then pitched roofs.
fn paint_buildings(cv: &mut Canvas, layout: &Layout, pal: &Palette, year: u32) {
    for b in layout.buildings.iter().filter(|b| b.span.alive(year)) {
        let s = b.height;
        cv.rect(
            Rect {
                x0: b.rect.x0 + s,
                y0: b.rect.y0 + s,
                x1: b.rect.x1 + s,
                y1: b.rect.y1 + s,
            },
            [0.05, 0.05, 0.07],
            0.45,
        );
    }
    for b in layout.buildings.iter().filter(|b| b.span.alive(year)) {
        let roof = if pal.snow { [0.90, 0.91, 0.93] } else { b.roof };
        cv.rect(b.rect, roof, 1.0);
        let r = b.rect;
        // a ridge line and a darker half, as a pitched roof seen from above
        if r.w() > r.h() {
            let mid = (r.y0 + r.y1) / 2.0;
            cv.rect(Rect { y0: mid, ..r }, [0.0, 0.0, 0.0], 0.12);
            cv.line([r.x0, mid], [r.x1, mid], 1.5, [0.1, 0.1, 0.1], 0.4);
        } else {
            let mid = (r.x0 + r.x1) / 2.0;
            cv.rect(Rect { x0: mid, ..r }, [0.0, 0.0, 0.0], 0.12);
            cv.line([mid, r.y0], [mid, r.y1], 1.5, [0.1, 0.1, 0.1], 0.4);
        }
    }
}

/// 80 soft clouds, each a cluster of puffs; the mean radius is set so that together they
/// cover about 40 % of the map (the paper's clouded set).
fn add_clouds(cv: &mut Canvas, clouds: usize, seed: u64) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xC10D);
    let mut alpha = vec![0.0f32; cv.w * cv.h];
    for _ in 0..clouds {
        let (cx, cy) = (rng.gen_range(0.0..cv.w as f32), rng.gen_range(0.0..cv.h as f32));
        let base = rng.gen_range(22.0..52.0);
        for _ in 0..5 {
            let (px, py) = (cx + rng.gen_range(-base..base), cy + rng.gen_range(-base * 0.6..base * 0.6));
            let r = base * rng.gen_range(0.5..0.9);
            let (x0, y0, x1, y1) = cv.bounds(px - r, py - r, px + r + 1.0, py + r + 1.0);
            for y in y0..y1 {
                for x in x0..x1 {
                    let d2 = ((x as f32 - px).powi(2) + (y as f32 - py).powi(2)) / (r * r);
                    if d2 < 1.0 {
                        let a = (1.0 - d2).powf(0.6);
                        let slot = &mut alpha[y * cv.w + x];
                        *slot = 1.0 - (1.0 - *slot) * (1.0 - a);
                    }
                }
            }
        }
    }
    for y in 0..cv.h {
        for x in 0..cv.w {
            let a = alpha[y * cv.w + x];
            if a > 0.0 {
                let shade = 0.88 + 0.1 * value_noise(x as f32, y as f32, 14.0, seed);
                cv.blend(x, y, [shade, shade, shade * 1.02], a.min(1.0));
            }
        }
    }
}

/// The share of pixels a cloud layer hides (alpha over 1/2), for tests and stats.
pub fn cloud_cover(clear: &MapImage, clouded: &MapImage) -> f64 {
    let hidden = clear
        .pixels
        .chunks(3)
        .zip(clouded.pixels.chunks(3))
        .filter(|(a, b)| {
            let (la, lb) = (a.iter().map(|&v| v as f32).sum::<f32>(), b.iter().map(|&v| v as f32).sum::<f32>());
            let white = 3.0 * 0.9 * 255.0;
            // more than halfway from the clear pixel to cloud white
            (white - la).abs() > 1.0 && (lb - la) / (white - la) > 0.5
        })
        .count();
    hidden as f64 / (clear.width * clear.height) as f64
}

/// The campus dataset: 20,000 training and 2,000 test maps, rendered on demand.
pub struct CampusDataset {
    split: Split,
    clouds: bool,
    classes: Vec<String>,
}

impl CampusDataset {
    pub fn new(split: Split, clouds: bool) -> Self {
        Self {
            split,
            clouds,
            classes: (0..CAMPUS_CLASSES).map(|c| format!("campus-{c}")).collect(),
        }
    }

    /// The (year, season, seed) that map `index` of this split is rendered with.
    pub fn variation(&self, index: usize) -> (u32, Season, u64) {
        let seed = crate::mix_seed(if self.split == Split::Train { 0x7A1 } else { 0x7E5 }, index as u64);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let year = rng.gen_range(0..YEARS);
        let season = [Season::Spring, Season::Summer, Season::Autumn, Season::Snow][rng.gen_range(0..4)];
        (year, season, seed)
    }
}

impl Dataset for CampusDataset {
    fn name(&self) -> String {
        if self.clouds { "campus".into() } else { "campus-clear".into() }
    }
    fn len(&self) -> usize {
        match self.split {
            Split::Train => CAMPUS_TRAIN,
            Split::Test => CAMPUS_TEST,
        }
    }
    fn class_names(&self) -> &[String] {
        &self.classes
    }
    fn map_size(&self) -> (usize, usize) {
        (CAMPUS_WIDTH, CAMPUS_HEIGHT)
    }
    fn channels(&self) -> usize {
        3
    }
    fn get(&self, index: usize) -> Result<Sample, WorldError> {
        let label = self.label(index)?;
        let (year, season, seed) = self.variation(index);
        let clouds = if self.clouds { CLOUDS_PER_MAP } else { 0 };
        Ok(Sample {
            image: render_campus(label, year, season, clouds, seed),
            label,
        })
    }
    fn label(&self, index: usize) -> Result<usize, WorldError> {
        if index >= self.len() {
            return Err(WorldError::IndexOutOfRange { index, len: self.len() });
        }
        Ok(index % CAMPUS_CLASSES)
    }
}
