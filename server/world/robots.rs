//! Robots in the map: where they may stand, what they see (`O(i,t)`, a p×p crop around the
//! robot), and how they move toward a goal at a bounded speed without leaving the map.

use rand::Rng;

use super::MapImage;

/// The observation a robot takes: a `size × size` pixel square of the map, area-averaged
/// down to `encoder_size × encoder_size` for the encoders (the paper's "resized for VGG").
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ViewSpec {
    pub size: usize,
    pub encoder_size: usize,
}

impl ViewSpec {
    /// The observation's share of the map, in percent (MNIST 4×4 of 28×28: 2.04 %).
    pub fn percent_of(&self, map_w: usize, map_h: usize) -> f64 {
        100.0 * (self.size * self.size) as f64 / (map_w * map_h) as f64
    }

    /// Map pixels per encoder pixel when the view shrinks by a whole factor (campus 64 → 16:
    /// 4), else 1 (the view is area-resized from the full map).
    pub fn scale(&self) -> usize {
        if self.size > self.encoder_size && self.size.is_multiple_of(self.encoder_size) {
            self.size / self.encoder_size
        } else {
            1
        }
    }
}

/// A map as the robots' cameras sample it: box-filtered once by the view's
/// [`ViewSpec::scale`], so that a view is an `e × e` copy whose corner is snapped to that
/// grid. Positions, range and speed stay in map pixels (`width × height`). Why: a campus
/// map is 2.4 MB and its 64 → 16 views are all the robots ever see of it; at scale 4 it is
/// 147 KB, so the 20,000 training maps fit in memory and a crop is a copy.
#[derive(Clone, Debug, PartialEq)]
pub struct SensedMap {
    /// The map downsampled by `scale` (the map itself at scale 1).
    pub image: MapImage,
    pub scale: usize,
    /// Size of the full map, pixels.
    pub width: usize,
    pub height: usize,
}

impl SensedMap {
    pub fn new(map: &MapImage, view: ViewSpec) -> Self {
        Self::at_scale(map, view.scale())
    }

    pub fn at_scale(map: &MapImage, scale: usize) -> Self {
        let scale = scale.max(1);
        Self {
            image: map.box_downsampled(scale),
            scale,
            width: map.width,
            height: map.height,
        }
    }
}

/// The box a robot's centre may occupy so that its view stays inside the map:
/// `(min_x, min_y, max_x, max_y)`.
pub fn valid_box(map_w: usize, map_h: usize, view: usize) -> (f32, f32, f32, f32) {
    let half = view as f32 / 2.0;
    (half, half, (map_w as f32 - half).max(half), (map_h as f32 - half).max(half))
}

/// Uniform random start positions inside the valid box.
pub fn start_positions(n: usize, map_w: usize, map_h: usize, view: usize, rng: &mut impl Rng) -> Vec<[f32; 2]> {
    let (x0, y0, x1, y1) = valid_box(map_w, map_h, view);
    (0..n).map(|_| [rng.gen_range(x0..=x1), rng.gen_range(y0..=y1)]).collect()
}

/// One step from `pos` toward `goal`, at most `speed` pixels, clamped to the valid box.
pub fn move_toward(pos: [f32; 2], goal: [f32; 2], speed: f32, bounds: (f32, f32, f32, f32)) -> [f32; 2] {
    let (dx, dy) = (goal[0] - pos[0], goal[1] - pos[1]);
    let dist = (dx * dx + dy * dy).sqrt();
    let scale = if dist > speed && dist > 0.0 { speed / dist } else { 1.0 };
    [
        (pos[0] + dx * scale).clamp(bounds.0, bounds.2),
        (pos[1] + dy * scale).clamp(bounds.1, bounds.3),
    ]
}

/// Writes the robot's observation at `center` into `out` as `channels × e × e` floats in
/// [0,1] (channels-first), e = `view.encoder_size`: the `p × p` window around `center`,
/// its corner snapped down to the map's sensing grid.
pub fn crop_into(map: &SensedMap, center: [f32; 2], view: ViewSpec, out: &mut [f32]) {
    let p = view.size.min(map.width).min(map.height);
    let x0 = ((center[0] - p as f32 / 2.0).round().max(0.0) as usize).min(map.width - p);
    let y0 = ((center[1] - p as f32 / 2.0).round().max(0.0) as usize).min(map.height - p);
    let s = map.scale;
    let side = (p / s).max(1);
    let (x0, y0) = ((x0 / s).min(map.image.width - side), (y0 / s).min(map.image.height - side));
    area_resize(&map.image, x0, y0, side, side, view.encoder_size, view.encoder_size, out);
}

/// `b as f32 / 255.0` for every byte `b`: the same division, done once (a copy of the
/// window is a lookup a pixel; the one-robot evaluation spent 4 % of its time dividing).
const UNIT_OF_BYTE: [f32; 256] = {
    let mut table = [0.0f32; 256];
    let mut b = 0;
    while b < 256 {
        table[b] = b as f32 / 255.0;
        b += 1;
    }
    table
};

/// Area-average of the `w × h` window at (x0, y0) into `ow × oh` (CHW floats).
#[allow(clippy::too_many_arguments)]
pub(crate) fn area_resize(map: &MapImage, x0: usize, y0: usize, w: usize, h: usize, ow: usize, oh: usize, out: &mut [f32]) {
    let c = map.channels;
    debug_assert_eq!(out.len(), c * ow * oh);
    if ow == w && oh == h {
        for y in 0..h {
            let row = ((y0 + y) * map.width + x0) * c;
            let pixels = &map.pixels[row..row + w * c];
            for ch in 0..c {
                let out_row = &mut out[(ch * oh + y) * ow..][..w];
                for (o, p) in out_row.iter_mut().zip(pixels[ch..].iter().step_by(c)) {
                    *o = UNIT_OF_BYTE[*p as usize];
                }
            }
        }
        return;
    }
    for oy in 0..oh {
        let sy0 = oy * h / oh;
        let sy1 = ((oy + 1) * h / oh).max(sy0 + 1);
        for ox in 0..ow {
            let sx0 = ox * w / ow;
            let sx1 = ((ox + 1) * w / ow).max(sx0 + 1);
            let n = ((sy1 - sy0) * (sx1 - sx0)) as f32 * 255.0;
            for ch in 0..c {
                let mut sum = 0u32;
                for sy in sy0..sy1 {
                    let row = ((y0 + sy) * map.width + x0) * c + ch;
                    for sx in sx0..sx1 {
                        sum += map.pixels[row + sx * c] as u32;
                    }
                }
                out[(ch * oh + oy) * ow + ox] = sum as f32 / n;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::UNIT_OF_BYTE;

    #[test]
    fn the_byte_table_holds_the_division_the_pixels_had() {
        for b in 0..=255u8 {
            let divided = std::hint::black_box(b) as f32 / std::hint::black_box(255.0f32);
            assert_eq!(UNIT_OF_BYTE[b as usize].to_bits(), divided.to_bits(), "byte {b}");
        }
    }
}
