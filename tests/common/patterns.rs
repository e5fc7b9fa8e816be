//! Small generated ImageFolder datasets for the training tests: three classes of 28×28
//! grey patterns that a few glimpses tell apart, zipped as a user would upload them.

use std::io::Write;

use rand::{Rng, SeedableRng};

/// A 28×28 grey PNG of class `k`: 0 horizontal stripes, 1 vertical stripes, 2 a checkerboard,
/// each at a random phase, with noise.
pub fn pattern_png(k: usize, rng: &mut rand_chacha::ChaCha8Rng) -> Vec<u8> {
    let phase: u32 = rng.gen_range(0..4);
    let img = image::GrayImage::from_fn(28, 28, |x, y| {
        let on = match k {
            0 => ((y + phase) / 2).is_multiple_of(2),
            1 => ((x + phase) / 2).is_multiple_of(2),
            _ => ((x + phase) / 2 + (y + phase) / 2).is_multiple_of(2),
        };
        let noise: u8 = rng.gen_range(0..40);
        image::Luma([if on { 215 + noise } else { noise }])
    });
    let mut bytes = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut bytes), image::ImageFormat::Png)
        .unwrap();
    bytes
}

/// A zip of `entries` (name, bytes), deflated.
pub fn zip_of(entries: &[(String, Vec<u8>)]) -> Vec<u8> {
    let mut w = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    let opts = zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Deflated);
    for (name, bytes) in entries {
        w.start_file(name.as_str(), opts).unwrap();
        w.write_all(bytes).unwrap();
    }
    w.finish().unwrap().into_inner()
}

/// An ImageFolder tree of three pattern classes, `per_class` images each, inside a top folder.
pub fn pattern_dataset(per_class: usize) -> Vec<(String, Vec<u8>)> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let mut out = Vec::new();
    for (k, class) in ["stripes", "columns", "checks"].iter().enumerate() {
        for i in 0..per_class {
            out.push((format!("patterns/{class}/{i:04}.png"), pattern_png(k, &mut rng)));
        }
    }
    out
}
