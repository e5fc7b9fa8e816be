//! MNIST from the IDX files (gzip or raw), checked byte for byte: magic number, counts and
//! sizes. A truncated or wrong file is an error that names the file, never a panic.

use std::io::Read;
use std::path::{Path, PathBuf};

use super::{Dataset, MapImage, Sample, Split, WorldError};

const IMAGES_MAGIC: u32 = 2051;
const LABELS_MAGIC: u32 = 2049;

/// The MNIST train (60,000) or test (10,000) split, held in memory (47 MB for train).
pub struct MnistDataset {
    split: Split,
    rows: usize,
    cols: usize,
    images: Vec<u8>,
    labels: Vec<u8>,
    classes: Vec<String>,
}

fn read_maybe_gz(path: &Path) -> Result<Vec<u8>, WorldError> {
    let name = path.display().to_string();
    let raw = std::fs::read(path).map_err(|e| WorldError::Io(format!("{name}: {e}")))?;
    if raw.starts_with(&[0x1f, 0x8b]) {
        let mut out = Vec::new();
        flate2::read::GzDecoder::new(&raw[..])
            .read_to_end(&mut out)
            .map_err(|e| WorldError::Corrupt {
                file: name,
                reason: format!("bad gzip stream: {e}"),
            })?;
        Ok(out)
    } else {
        Ok(raw)
    }
}

fn be_u32(bytes: &[u8], at: usize) -> u32 {
    u32::from_be_bytes([bytes[at], bytes[at + 1], bytes[at + 2], bytes[at + 3]])
}

/// Parses an IDX3 image file: returns (count, rows, cols, pixels).
pub fn read_idx_images(bytes: &[u8], file: &str) -> Result<(usize, usize, usize, Vec<u8>), WorldError> {
    let corrupt = |reason: String| WorldError::Corrupt {
        file: file.to_string(),
        reason,
    };
    if bytes.len() < 16 {
        return Err(corrupt(format!("{} bytes is shorter than the 16-byte IDX3 header", bytes.len())));
    }
    let magic = be_u32(bytes, 0);
    if magic != IMAGES_MAGIC {
        return Err(corrupt(format!("magic number {magic}, expected {IMAGES_MAGIC} (IDX3 images)")));
    }
    let (n, rows, cols) = (be_u32(bytes, 4) as usize, be_u32(bytes, 8) as usize, be_u32(bytes, 12) as usize);
    let expected = n
        .checked_mul(rows)
        .and_then(|v| v.checked_mul(cols))
        .and_then(|v| v.checked_add(16));
    if expected != Some(bytes.len()) {
        return Err(corrupt(format!(
            "header says {n} images of {rows}x{cols} but the file has {} bytes (truncated or padded)",
            bytes.len()
        )));
    }
    Ok((n, rows, cols, bytes[16..].to_vec()))
}

/// Parses an IDX1 label file.
pub fn read_idx_labels(bytes: &[u8], file: &str) -> Result<Vec<u8>, WorldError> {
    let corrupt = |reason: String| WorldError::Corrupt {
        file: file.to_string(),
        reason,
    };
    if bytes.len() < 8 {
        return Err(corrupt(format!("{} bytes is shorter than the 8-byte IDX1 header", bytes.len())));
    }
    let magic = be_u32(bytes, 0);
    if magic != LABELS_MAGIC {
        return Err(corrupt(format!("magic number {magic}, expected {LABELS_MAGIC} (IDX1 labels)")));
    }
    let n = be_u32(bytes, 4) as usize;
    if bytes.len() != 8 + n {
        return Err(corrupt(format!("header says {n} labels but the file has {} bytes", bytes.len())));
    }
    let labels = bytes[8..].to_vec();
    if let Some(bad) = labels.iter().find(|&&l| l > 9) {
        return Err(corrupt(format!("label {bad} is not a digit")));
    }
    Ok(labels)
}

fn find(dir: &Path, stem: &str) -> Result<PathBuf, WorldError> {
    for candidate in [dir.join(format!("{stem}.gz")), dir.join(stem)] {
        if candidate.is_file() {
            return Ok(candidate);
        }
    }
    Err(WorldError::Io(format!("{}: not found (nor {stem}.gz)", dir.join(stem).display())))
}

impl MnistDataset {
    /// Opens `dir/{train,t10k}-{images-idx3,labels-idx1}-ubyte[.gz]`.
    pub fn open(dir: &Path, split: Split) -> Result<Self, WorldError> {
        let prefix = match split {
            Split::Train => "train",
            Split::Test => "t10k",
        };
        let img_path = find(dir, &format!("{prefix}-images-idx3-ubyte"))?;
        let lbl_path = find(dir, &format!("{prefix}-labels-idx1-ubyte"))?;
        let img_name = img_path.display().to_string();
        let (n, rows, cols, images) = read_idx_images(&read_maybe_gz(&img_path)?, &img_name)?;
        let lbl_name = lbl_path.display().to_string();
        let labels = read_idx_labels(&read_maybe_gz(&lbl_path)?, &lbl_name)?;
        if labels.len() != n {
            return Err(WorldError::Corrupt {
                file: lbl_name,
                reason: format!("{} labels for {n} images in {img_name}", labels.len()),
            });
        }
        Ok(Self {
            split,
            rows,
            cols,
            images,
            labels,
            classes: (0..10).map(|d| d.to_string()).collect(),
        })
    }

    pub fn split(&self) -> Split {
        self.split
    }
}

impl Dataset for MnistDataset {
    fn name(&self) -> String {
        "mnist".into()
    }
    fn len(&self) -> usize {
        self.labels.len()
    }
    fn class_names(&self) -> &[String] {
        &self.classes
    }
    fn map_size(&self) -> (usize, usize) {
        (self.cols, self.rows)
    }
    fn channels(&self) -> usize {
        1
    }
    fn get(&self, index: usize) -> Result<Sample, WorldError> {
        let label = self.label(index)?;
        let size = self.rows * self.cols;
        let pixels = self.images[index * size..(index + 1) * size].to_vec();
        Ok(Sample {
            image: MapImage::new(self.cols, self.rows, 1, pixels),
            label,
        })
    }
    fn label(&self, index: usize) -> Result<usize, WorldError> {
        self.labels
            .get(index)
            .map(|&l| l as usize)
            .ok_or(WorldError::IndexOutOfRange { index, len: self.len() })
    }
}
