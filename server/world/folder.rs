//! A folder of user images in the torchvision ImageFolder layout, `root/<class>/*.png|jpg`,
//! either with `train/` and `test/` sub-roots or split 80/20 by a seeded shuffle. Every map
//! is resized to the size of the first image so that one model can fly over all of them.
//! A split's maps are in a seeded shuffled order, so that any run of indexes (training's
//! held-out validation maps are the last ones) mixes the classes. A `classes.json` beside
//! the class folders (what the service writes for an upload) names the classes, and a
//! `channels.json` (1 for a set whose images are all grey, else 3) keeps a grey upload grey;
//! without one, maps are RGB.

use std::path::{Path, PathBuf};

use rand::SeedableRng;
use rand::seq::SliceRandom;

use super::{Dataset, MapImage, Sample, Split, WorldError};

pub struct FolderDataset {
    name: String,
    classes: Vec<String>,
    files: Vec<(PathBuf, usize)>,
    size: (usize, usize),
    channels: usize,
}

/// The file beside the class folders that says how many channels the maps have.
pub const CHANNELS_FILE: &str = "channels.json";

fn list_classes(root: &Path) -> Result<Vec<(String, Vec<PathBuf>)>, WorldError> {
    let io = |e: std::io::Error| WorldError::Io(format!("{}: {e}", root.display()));
    let mut classes = Vec::new();
    for entry in std::fs::read_dir(root).map_err(io)? {
        let entry = entry.map_err(io)?;
        if !entry.path().is_dir() {
            continue;
        }
        let mut files: Vec<PathBuf> = std::fs::read_dir(entry.path())
            .map_err(io)?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                matches!(
                    p.extension().and_then(|e| e.to_str()).map(|e| e.to_ascii_lowercase()).as_deref(),
                    Some("png" | "jpg" | "jpeg")
                )
            })
            .collect();
        files.sort();
        classes.push((entry.file_name().to_string_lossy().to_string(), files));
    }
    classes.sort_by(|a, b| a.0.cmp(&b.0));
    Ok(classes)
}

impl FolderDataset {
    pub fn open(root: &Path, split: Split, seed: u64) -> Result<Self, WorldError> {
        let has_splits = root.join("train").is_dir() && root.join("test").is_dir();
        let classes = if has_splits {
            list_classes(&root.join(split.to_string()))?
        } else {
            list_classes(root)?
        };
        if classes.is_empty() {
            return Err(WorldError::Io(format!("{}: no class folders with images", root.display())));
        }
        let mut files = Vec::new();
        for (label, (_, paths)) in classes.iter().enumerate() {
            let mut paths = paths.clone();
            if !has_splits {
                let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(crate::mix_seed(seed, label as u64));
                paths.shuffle(&mut rng);
                let cut = (paths.len() * 4).div_ceil(5);
                paths = match split {
                    Split::Train => paths[..cut].to_vec(),
                    Split::Test => paths[cut..].to_vec(),
                };
            }
            files.extend(paths.into_iter().map(|p| (p, label)));
        }
        if files.is_empty() {
            return Err(WorldError::Io(format!("{}: no images in the {split} split", root.display())));
        }
        files.shuffle(&mut rand_chacha::ChaCha8Rng::seed_from_u64(crate::mix_seed(seed, 0xF0_1DE5)));
        let mut names: Vec<String> = classes.into_iter().map(|c| c.0).collect();
        if let Some(named) = std::fs::read(root.join("classes.json"))
            .ok()
            .and_then(|b| serde_json::from_slice::<Vec<String>>(&b).ok())
            .filter(|n| n.len() == names.len())
        {
            names = named;
        }
        let channels = match std::fs::read(root.join(CHANNELS_FILE))
            .ok()
            .and_then(|b| serde_json::from_slice::<usize>(&b).ok())
        {
            Some(1) => 1,
            _ => 3,
        };
        let first = load(&files[0].0, channels)?;
        Ok(Self {
            name: format!("folder:{}", root.display()),
            classes: names,
            size: (first.width, first.height),
            files,
            channels,
        })
    }
}

fn load(path: &Path, channels: usize) -> Result<MapImage, WorldError> {
    let bytes = std::fs::read(path).map_err(|e| WorldError::Io(format!("{}: {e}", path.display())))?;
    MapImage::decode(&bytes, channels).map_err(|e| WorldError::Corrupt {
        file: path.display().to_string(),
        reason: e.to_string(),
    })
}

impl Dataset for FolderDataset {
    fn name(&self) -> String {
        self.name.clone()
    }
    fn len(&self) -> usize {
        self.files.len()
    }
    fn class_names(&self) -> &[String] {
        &self.classes
    }
    fn map_size(&self) -> (usize, usize) {
        self.size
    }
    fn channels(&self) -> usize {
        self.channels
    }
    fn get(&self, index: usize) -> Result<Sample, WorldError> {
        let (path, label) = self
            .files
            .get(index)
            .ok_or(WorldError::IndexOutOfRange { index, len: self.len() })?;
        Ok(Sample {
            image: load(path, self.channels)?.resized(self.size.0, self.size.1),
            label: *label,
        })
    }
    fn label(&self, index: usize) -> Result<usize, WorldError> {
        self.files
            .get(index)
            .map(|f| f.1)
            .ok_or(WorldError::IndexOutOfRange { index, len: self.len() })
    }
}
