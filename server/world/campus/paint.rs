//! Painting a layout on a canvas: ground, lawns, ponds, fields, lots and their cars, roads,
//! paths, buildings with their shadows, trees, in the season's palette, and the clouds.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::layout::{Layout, Rect};
use super::{Rgb, Season};

pub(super) struct Canvas {
    pub(super) w: usize,
    pub(super) h: usize,
    pub(super) px: Vec<Rgb>,
}

impl Canvas {
    pub(super) fn blend(&mut self, x: usize, y: usize, c: Rgb, a: f32) {
        let p = &mut self.px[y * self.w + x];
        for k in 0..3 {
            p[k] = p[k] * (1.0 - a) + c[k] * a;
        }
    }
    pub(super) fn bounds(&self, x0: f32, y0: f32, x1: f32, y1: f32) -> (usize, usize, usize, usize) {
        let cl = |v: f32, m: usize| v.max(0.0).min(m as f32) as usize;
        (cl(x0, self.w), cl(y0, self.h), cl(x1, self.w), cl(y1, self.h))
    }
    pub(super) fn rect(&mut self, r: Rect, c: Rgb, a: f32) {
        let (x0, y0, x1, y1) = self.bounds(r.x0, r.y0, r.x1, r.y1);
        for y in y0..y1 {
            for x in x0..x1 {
                self.blend(x, y, c, a);
            }
        }
    }
    pub(super) fn ellipse(&mut self, cx: f32, cy: f32, rx: f32, ry: f32, c: Rgb, a: f32) {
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
    pub(super) fn line(&mut self, a: [f32; 2], b: [f32; 2], width: f32, c: Rgb, alpha: f32) {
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
pub(super) fn mix(a: Rgb, b: Rgb, t: f32) -> Rgb {
    [
        a[0] * (1.0 - t) + b[0] * t,
        a[1] * (1.0 - t) + b[1] * t,
        a[2] * (1.0 - t) + b[2] * t,
    ]
}

pub(super) fn hash2(x: i64, y: i64, seed: u64) -> f32 {
    let h = crate::mix_seed(seed, (x as u64).wrapping_mul(0x1_0000_0001) ^ (y as u64).wrapping_mul(0x9E37_79B9));
    (h >> 40) as f32 / (1u64 << 24) as f32
}

pub(super) fn value_noise(x: f32, y: f32, cell: f32, seed: u64) -> f32 {
    let (gx, gy) = (x / cell, y / cell);
    let (ix, iy) = (gx.floor() as i64, gy.floor() as i64);
    let (fx, fy) = (gx - ix as f32, gy - iy as f32);
    let (sx, sy) = (fx * fx * (3.0 - 2.0 * fx), fy * fy * (3.0 - 2.0 * fy));
    let a = hash2(ix, iy, seed) * (1.0 - sx) + hash2(ix + 1, iy, seed) * sx;
    let b = hash2(ix, iy + 1, seed) * (1.0 - sx) + hash2(ix + 1, iy + 1, seed) * sx;
    a * (1.0 - sy) + b * sy
}

pub(super) struct Palette {
    pub(super) grass: Rgb,
    pub(super) tree: Rgb,
    pub(super) ground_mix: f32,
    pub(super) snow: bool,
}

pub(super) fn palette(season: Season) -> Palette {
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

/// The ground: soil mixed with the season's grass, textured by two octaves of noise.
pub(super) fn paint_ground(cv: &mut Canvas, layout: &Layout, pal: &Palette, tex_seed: u64) {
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
pub(super) fn paint_lots(cv: &mut Canvas, layout: &Layout, year: u32, seed: u64) {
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
pub(super) fn paint_roads(cv: &mut Canvas, layout: &Layout, pal: &Palette) {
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
pub(super) fn paint_buildings(cv: &mut Canvas, layout: &Layout, pal: &Palette, year: u32) {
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
pub(super) fn add_clouds(cv: &mut Canvas, clouds: usize, seed: u64) {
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
