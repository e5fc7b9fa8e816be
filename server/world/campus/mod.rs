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

mod layout;
mod paint;

use layout::class_layout;
use paint::{Canvas, add_clouds, mix, paint_buildings, paint_ground, paint_lots, paint_roads, palette};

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
