//! A campus's layout, grown from its class's seed: the road grid, what each block holds
//! (buildings, lawn, parking, a sports field, a pond), trees and paths, each element with
//! the years it exists in, and the campus's own style (roofs, paving, lawn, trees).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::{CAMPUS_HEIGHT, CAMPUS_WIDTH, Rgb, YEARS};

#[derive(Clone, Copy)]
pub(super) struct Span {
    pub(super) from: u32,
    pub(super) until: u32,
}

impl Span {
    pub(super) fn random(rng: &mut ChaCha8Rng, p_always: f64) -> Self {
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
    pub(super) fn alive(&self, year: u32) -> bool {
        self.from <= year && year < self.until
    }
}

#[derive(Clone, Copy)]
pub(super) struct Rect {
    pub(super) x0: f32,
    pub(super) y0: f32,
    pub(super) x1: f32,
    pub(super) y1: f32,
}

impl Rect {
    pub(super) fn w(&self) -> f32 {
        self.x1 - self.x0
    }
    pub(super) fn h(&self) -> f32 {
        self.y1 - self.y0
    }
    pub(super) fn shrink(&self, m: f32) -> Rect {
        Rect {
            x0: self.x0 + m,
            y0: self.y0 + m,
            x1: self.x1 - m,
            y1: self.y1 - m,
        }
    }
}

pub(super) enum Block {
    Buildings,
    Lawn,
    Parking,
    Field,
    Pond,
}

pub(super) struct Building {
    pub(super) rect: Rect,
    pub(super) roof: Rgb,
    pub(super) height: f32,
    pub(super) span: Span,
}

pub(super) struct Tree {
    pub(super) x: f32,
    pub(super) y: f32,
    pub(super) r: f32,
    pub(super) span: Span,
}

pub(super) struct Layout {
    pub(super) ground: Rgb,
    pub(super) asphalt: Rgb,
    pub(super) lawn: Rgb,
    pub(super) tree: Rgb,
    pub(super) roads: Vec<(bool, f32, f32)>, // (vertical, position, width)
    pub(super) lawns: Vec<Rect>,
    pub(super) fields: Vec<Rect>,
    pub(super) lots: Vec<(Rect, Span)>,
    pub(super) ponds: Vec<(f32, f32, f32, f32)>,
    pub(super) buildings: Vec<Building>,
    pub(super) trees: Vec<Tree>,
    pub(super) paths: Vec<([f32; 2], [f32; 2], Span)>,
}

pub(super) fn class_layout(class: usize) -> Layout {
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
    pub(super) fn fill_block(&mut self, block: Rect, kind: Block, rng: &mut ChaCha8Rng, roof_palette: &[Rgb], building_scale: f32) {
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
    pub(super) fn plant_road_trees(&mut self, rng: &mut ChaCha8Rng, w: f32, h: f32) {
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

/// A colour from hue (turns, wrapping), saturation and value in [0, 1].
pub(super) fn hsv(h: f32, s: f32, v: f32) -> Rgb {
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
