//! `MapImage`: a map as 8-bit pixels, HWC order, 1 (grey) or 3 (RGB) channels.

use super::WorldError;

/// A map (or any image) the robots fly over.
#[derive(Clone, Debug, PartialEq)]
pub struct MapImage {
    pub width: usize,
    pub height: usize,
    /// 1 (grey) or 3 (RGB).
    pub channels: usize,
    /// `height * width * channels` bytes, row-major, channels interleaved.
    pub pixels: Vec<u8>,
}

impl MapImage {
    pub fn new(width: usize, height: usize, channels: usize, pixels: Vec<u8>) -> Self {
        assert_eq!(pixels.len(), width * height * channels, "pixel buffer size");
        Self {
            width,
            height,
            channels,
            pixels,
        }
    }

    /// Pixel value in [0, 1] at (x, y), channel c.
    #[inline]
    pub fn at(&self, x: usize, y: usize, c: usize) -> f32 {
        self.pixels[(y * self.width + x) * self.channels + c] as f32 / 255.0
    }

    /// An RGB copy (grey maps are replicated), for previews and recordings.
    pub fn to_rgb(&self) -> image::RgbImage {
        let mut out = image::RgbImage::new(self.width as u32, self.height as u32);
        for (i, px) in out.pixels_mut().enumerate() {
            let base = i * self.channels;
            px.0 = if self.channels == 1 {
                let v = self.pixels[base];
                [v, v, v]
            } else {
                [self.pixels[base], self.pixels[base + 1], self.pixels[base + 2]]
            };
        }
        out
    }

    /// PNG bytes of the map.
    pub fn to_png(&self) -> Vec<u8> {
        let mut buf = std::io::Cursor::new(Vec::new());
        let img = image::DynamicImage::ImageRgb8(self.to_rgb());
        img.write_to(&mut buf, image::ImageFormat::Png)
            .expect("encoding a PNG into memory cannot fail");
        buf.into_inner()
    }

    /// Decodes a PNG or JPEG. `channels` forces grey (1) or RGB (3).
    pub fn decode(bytes: &[u8], channels: usize) -> Result<Self, WorldError> {
        let img = image::load_from_memory(bytes).map_err(|e| WorldError::Image(format!("cannot decode image: {e}")))?;
        Ok(Self::from_dynamic(&img, channels))
    }

    pub fn from_dynamic(img: &image::DynamicImage, channels: usize) -> Self {
        let (w, h) = (img.width() as usize, img.height() as usize);
        if channels == 1 {
            Self::new(w, h, 1, img.to_luma8().into_raw())
        } else {
            Self::new(w, h, 3, img.to_rgb8().into_raw())
        }
    }

    /// Resized copy (triangle filter), used to bring user maps to a model's map size.
    pub fn resized(&self, width: usize, height: usize) -> Self {
        if width == self.width && height == self.height {
            return self.clone();
        }
        let dynamic = if self.channels == 1 {
            image::DynamicImage::ImageLuma8(
                image::GrayImage::from_raw(self.width as u32, self.height as u32, self.pixels.clone())
                    .expect("buffer size checked at construction"),
            )
        } else {
            image::DynamicImage::ImageRgb8(self.to_rgb())
        };
        let out = dynamic.resize_exact(width as u32, height as u32, image::imageops::FilterType::Triangle);
        Self::from_dynamic(&out, self.channels)
    }

    /// The mean of each `factor × factor` block, rounded to 8 bits (`width / factor` ×
    /// `height / factor`; a copy at factor 1).
    pub fn box_downsampled(&self, factor: usize) -> Self {
        if factor <= 1 {
            return self.clone();
        }
        let (w, h, c) = (self.width / factor, self.height / factor, self.channels);
        let n = (factor * factor) as u32;
        let mut sums = vec![0u32; w * c];
        let mut out = Vec::with_capacity(w * h * c);
        for oy in 0..h {
            sums.iter_mut().for_each(|s| *s = 0);
            for y in oy * factor..(oy + 1) * factor {
                let row = &self.pixels[y * self.width * c..(y * self.width + w * factor) * c];
                for (x, px) in row.chunks_exact(c).enumerate() {
                    let o = (x / factor) * c;
                    for ch in 0..c {
                        sums[o + ch] += px[ch] as u32;
                    }
                }
            }
            out.extend(sums.iter().map(|s| ((s + n / 2) / n) as u8));
        }
        Self::new(w, h, c, out)
    }

    /// Area-averaged downsample to `width x height` as f32 in [0,1], channels-first (CHW):
    /// the input layout of the centralized full-image model.
    pub fn to_chw(&self, width: usize, height: usize) -> Vec<f32> {
        let mut out = vec![0.0; self.channels * width * height];
        super::robots::area_resize(self, 0, 0, self.width, self.height, width, height, &mut out);
        out
    }
}
