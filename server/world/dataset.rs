//! The one dataset trait every kind of map source implements, and how a dataset is named on
//! the command line and in the API (`mnist`, `campus`, `campus-clear`, `folder:PATH`).

use std::path::{Path, PathBuf};
use std::str::FromStr;

use super::{CampusDataset, FolderDataset, MapImage, MnistDataset};

/// Errors of the world: bad files, bad names, out-of-range indices. Never a panic.
#[derive(Clone, Debug, thiserror::Error)]
pub enum WorldError {
    #[error("{file}: {reason}")]
    Corrupt { file: String, reason: String },
    #[error("{0}")]
    Io(String),
    #[error("unknown dataset '{0}' (expected mnist, campus, campus-clear or folder:PATH)")]
    UnknownDataset(String),
    #[error("unknown split '{0}' (expected train or test)")]
    UnknownSplit(String),
    #[error("index {index} is out of range: the split has {len} maps")]
    IndexOutOfRange { index: usize, len: usize },
    #[error("{0}")]
    Image(String),
}

/// Maps `range` of a dataset, each passed through `keep` as it is made (so that only what
/// is kept stays in memory: a campus map is reduced to what the cameras sample), rendered
/// on all cores. Results are in index order.
pub fn load_maps_with<T: Send>(
    ds: &dyn Dataset,
    range: std::ops::Range<usize>,
    keep: &(dyn Fn(MapImage) -> T + Sync),
) -> Result<Vec<(T, usize)>, WorldError> {
    let indices: Vec<usize> = range.collect();
    let threads = crate::machine::threads().min(indices.len()).max(1);
    let per = indices.len().div_ceil(threads).max(1);
    let parts: Vec<Result<Vec<(T, usize)>, WorldError>> = std::thread::scope(|scope| {
        let handles: Vec<_> = indices
            .chunks(per)
            .map(|part| scope.spawn(move || part.iter().map(|&i| ds.get(i).map(|s| (keep(s.image), s.label))).collect()))
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|_| Err(WorldError::Io("a map-loading thread panicked".into())))
            })
            .collect()
    });
    let mut out = Vec::with_capacity(indices.len());
    for part in parts {
        out.extend(part?);
    }
    Ok(out)
}

/// Train or test.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Split {
    Train,
    Test,
}

impl FromStr for Split {
    type Err = WorldError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "train" => Ok(Split::Train),
            "test" => Ok(Split::Test),
            other => Err(WorldError::UnknownSplit(other.to_string())),
        }
    }
}

impl std::fmt::Display for Split {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Split::Train => "train",
            Split::Test => "test",
        })
    }
}

/// One labelled map.
#[derive(Clone, Debug)]
pub struct Sample {
    pub image: MapImage,
    pub label: usize,
}

/// A deterministic, indexable set of labelled maps of one size.
pub trait Dataset: Send + Sync {
    /// The name it was opened by (`mnist`, `campus`, `folder:/x`).
    fn name(&self) -> String;
    fn len(&self) -> usize;
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
    fn class_names(&self) -> &[String];
    /// (width, height) of every map.
    fn map_size(&self) -> (usize, usize);
    fn channels(&self) -> usize;
    /// The same index always gives the same map.
    fn get(&self, index: usize) -> Result<Sample, WorldError>;
    /// Label only (cheap where the map is generated).
    fn label(&self, index: usize) -> Result<usize, WorldError> {
        Ok(self.get(index)?.label)
    }
}

/// A dataset name as users write it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum DatasetSpec {
    Mnist,
    Campus { clouds: bool },
    Folder(PathBuf),
}

impl FromStr for DatasetSpec {
    type Err = WorldError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "mnist" => Ok(Self::Mnist),
            "campus" => Ok(Self::Campus { clouds: true }),
            "campus-clear" => Ok(Self::Campus { clouds: false }),
            _ => match s.strip_prefix("folder:") {
                Some(path) if !path.is_empty() => Ok(Self::Folder(PathBuf::from(path))),
                _ => Err(WorldError::UnknownDataset(s.to_string())),
            },
        }
    }
}

impl std::fmt::Display for DatasetSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Mnist => f.write_str("mnist"),
            Self::Campus { clouds: true } => f.write_str("campus"),
            Self::Campus { clouds: false } => f.write_str("campus-clear"),
            Self::Folder(p) => write!(f, "folder:{}", p.display()),
        }
    }
}

/// Opens a dataset split. `assets` is the folder holding `mnist/`.
pub fn open_dataset(spec: &DatasetSpec, split: Split, assets: &Path) -> Result<Box<dyn Dataset>, WorldError> {
    Ok(match spec {
        DatasetSpec::Mnist => Box::new(MnistDataset::open(&assets.join("mnist"), split)?),
        DatasetSpec::Campus { clouds } => Box::new(CampusDataset::new(split, *clouds)),
        DatasetSpec::Folder(root) => Box::new(FolderDataset::open(root, split, 0)?),
    })
}
