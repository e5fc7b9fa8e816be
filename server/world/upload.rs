//! An uploaded dataset: a zip of an ImageFolder tree (`<class>/*.png|jpg`, or the same under
//! `train/` and `test/`, optionally inside one top folder). Its directory is read and checked
//! first — entry count, declared sizes, every path inside the root, no links, the layout, at
//! least two classes — before a byte is inflated; then each image is inflated under a hard
//! cap (a zip's declared sizes can lie), its header checked against the pixel limit, decoded,
//! and written into a temporary folder that only becomes the dataset when every image passed.
//! A failed upload leaves nothing behind.

use std::collections::BTreeMap;
use std::io::{Cursor, Read};
use std::path::{Component, Path, PathBuf};

use serde::Serialize;
use utoipa::ToSchema;

/// What one upload may hold (`serve --dataset-…`); a larger set is uploaded in parts.
#[derive(Clone, Debug)]
pub struct UploadLimits {
    /// Bytes of the zip itself.
    pub max_zip_bytes: usize,
    /// Entries in the zip's directory (files and folders).
    pub max_entries: usize,
    /// Inflated bytes of one image.
    pub max_file_bytes: u64,
    /// Inflated bytes of all images together.
    pub max_total_bytes: u64,
    /// Largest width or height of an image.
    pub max_image_side: u32,
}

impl Default for UploadLimits {
    fn default() -> Self {
        Self {
            max_zip_bytes: 64 << 20,
            max_entries: 20_000,
            max_file_bytes: 8 << 20,
            max_total_bytes: 256 << 20,
            max_image_side: 2048,
        }
    }
}

/// Why an upload was refused; each names what to change.
#[derive(Debug, thiserror::Error)]
pub enum UploadError {
    #[error("not a zip archive: {0}")]
    NotAZip(String),
    #[error("{0} entries is more than the {1} an upload may hold")]
    TooManyEntries(usize, usize),
    #[error("'{0}' leaves the dataset's root (absolute, '..' or a link): refused")]
    UnsafePath(String),
    #[error("'{name}' inflates past {limit} bytes (a zip bomb?)")]
    FileTooLarge { name: String, limit: u64 },
    #[error("the images inflate past {0} bytes in all (a zip bomb?)")]
    TotalTooLarge(u64),
    #[error("'{0}' is encrypted")]
    Encrypted(String),
    #[error("'{0}': {1}")]
    Layout(String, String),
    #[error("'{0}' is not a decodable PNG or JPEG: {1}")]
    NotAnImage(String, String),
    #[error("'{name}' is {width}×{height}: images are at most {limit} pixels a side")]
    ImageTooLarge { name: String, width: u32, height: u32, limit: u32 },
    #[error("{0}: a dataset needs at least two classes, each with an image")]
    TooFewClasses(String),
    #[error("the train/ and test/ folders name different classes ({0:?} and {1:?})")]
    SplitClassesDiffer(Vec<String>, Vec<String>),
    #[error("writing the dataset: {0}")]
    Io(#[from] std::io::Error),
}

/// What a checked upload holds: its classes, how many images each split has of each, and
/// the size of its first image (every map is brought to it).
#[derive(Clone, Debug, Serialize, serde::Deserialize, ToSchema)]
pub struct DatasetSummary {
    pub classes: Vec<String>,
    /// Images per class in `train/` (or all of them, when the zip has no splits).
    pub train_counts: Vec<usize>,
    /// Images per class in `test/` (empty when the zip has no splits: the service holds out 20 % of each class).
    pub test_counts: Vec<usize>,
    pub map_size: [usize; 2],
    /// Inflated bytes written.
    pub bytes: u64,
    /// Uploads the dataset was made of (`append=true` adds one).
    #[serde(default = "one_part")]
    pub parts: usize,
}

fn one_part() -> usize {
    1
}

/// Where one image goes: split (`None`: no split folders), class, and its name in the zip.
struct Entry {
    index: usize,
    name: String,
    split: Option<&'static str>,
    class: String,
    ext: &'static str,
}

fn image_ext(file: &str) -> Option<&'static str> {
    let lower = file.to_ascii_lowercase();
    if lower.ends_with(".png") {
        Some("png")
    } else if lower.ends_with(".jpg") || lower.ends_with(".jpeg") {
        Some("jpg")
    } else {
        None
    }
}

/// Files a desktop's zip tool adds that are no part of the tree.
fn is_clutter(parts: &[String]) -> bool {
    parts.iter().any(|p| p == "__MACOSX" || p.starts_with('.')) || parts.last().is_some_and(|f| f == "Thumbs.db")
}

/// A path's parts, or `None` if it could leave the root.
/// What a class (folder) name may be: what a portable file name needs, and nothing that
/// could read as markup, a URL or a path wherever it is shown.
pub fn is_file_name_like(class: &str) -> bool {
    let allowed = |c: char| c.is_alphanumeric() || matches!(c, '_' | '-' | '.' | ' ' | '+');
    (1..=64).contains(&class.chars().count()) && !class.starts_with(['.', ' ']) && class.chars().all(allowed)
}

fn safe_parts(name: &str) -> Option<Vec<String>> {
    if name.contains('\\') || name.contains('\0') {
        return None;
    }
    let mut parts = Vec::new();
    for c in Path::new(name).components() {
        match c {
            Component::Normal(p) => parts.push(p.to_str()?.to_string()),
            Component::CurDir => {}
            _ => return None,
        }
    }
    Some(parts)
}

/// Reads the zip's directory (nothing inflated) into the images it holds, refusing an
/// unsafe path, a link, an encrypted entry, a bad layout or too many entries.
fn list_entries(zip: &mut zip::ZipArchive<Cursor<&[u8]>>, limits: &UploadLimits) -> Result<Vec<Entry>, UploadError> {
    if zip.len() > limits.max_entries {
        return Err(UploadError::TooManyEntries(zip.len(), limits.max_entries));
    }
    let mut files: Vec<(usize, String, Vec<String>)> = Vec::new();
    for index in 0..zip.len() {
        let f = zip.by_index_raw(index).map_err(|e| UploadError::NotAZip(e.to_string()))?;
        let name = f.name().to_string();
        let parts = safe_parts(&name).ok_or_else(|| UploadError::UnsafePath(name.clone()))?;
        if f.is_symlink() {
            return Err(UploadError::UnsafePath(name));
        }
        if f.encrypted() {
            return Err(UploadError::Encrypted(name));
        }
        if f.is_dir() || parts.is_empty() || is_clutter(&parts) {
            continue;
        }
        files.push((index, name, parts));
    }
    // One top folder around the whole tree (what zipping a folder makes) is not a class.
    let top = files.first().map(|f| f.2[0].clone());
    let wrapped =
        files.iter().all(|f| f.2.len() >= 3 && Some(&f.2[0]) == top.as_ref()) && !matches!(top.as_deref(), Some("train" | "test"));
    let mut out = Vec::new();
    for (index, name, mut parts) in files {
        if wrapped {
            parts.remove(0);
        }
        let ext = image_ext(parts.last().map(String::as_str).unwrap_or(""))
            .ok_or_else(|| UploadError::Layout(name.clone(), "only .png, .jpg and .jpeg images belong in a dataset".into()))?;
        let (split, class) = match parts.as_slice() {
            [class, _file] => (None, class.clone()),
            [split, class, _file] if split == "train" || split == "test" => {
                (Some(if split == "train" { "train" } else { "test" }), class.clone())
            }
            _ => {
                return Err(UploadError::Layout(
                    name,
                    "expected <class>/<image> or train|test/<class>/<image>".into(),
                ));
            }
        };
        if !is_file_name_like(&class) {
            return Err(UploadError::Layout(
                name,
                "a class name is 1–64 letters, digits, spaces and `_ - . +`, not starting with `.` or a space".into(),
            ));
        }
        out.push(Entry {
            index,
            name,
            split,
            class,
            ext,
        });
    }
    Ok(out)
}

/// The classes, sorted, and their image counts in train/ (or all) and test/ (empty without splits).
struct ClassCounts {
    classes: Vec<String>,
    train: Vec<usize>,
    test: Vec<usize>,
}

/// Classes per split, checked: splits are all-or-none, the same classes in both, ≥ 2 classes.
fn class_counts(entries: &[Entry]) -> Result<ClassCounts, UploadError> {
    let split_of = |e: &Entry| e.split.is_some();
    if entries.iter().any(split_of) && !entries.iter().all(split_of) {
        let stray = entries
            .iter()
            .find(|e| e.split.is_none())
            .map(|e| e.name.clone())
            .unwrap_or_default();
        return Err(UploadError::Layout(
            stray,
            "with train/ and test/ folders every image must be in one".into(),
        ));
    }
    let mut train: BTreeMap<&str, usize> = BTreeMap::new();
    let mut test: BTreeMap<&str, usize> = BTreeMap::new();
    for e in entries {
        let counts = if e.split == Some("test") { &mut test } else { &mut train };
        *counts.entry(&e.class).or_default() += 1;
    }
    let classes: Vec<String> = train.keys().map(|c| c.to_string()).collect();
    if classes.len() < 2 {
        return Err(UploadError::TooFewClasses(format!(
            "found {} class(es) {:?}",
            classes.len(),
            classes
        )));
    }
    let has_splits = entries.iter().any(split_of);
    if has_splits {
        let test_classes: Vec<String> = test.keys().map(|c| c.to_string()).collect();
        if test_classes != classes {
            return Err(UploadError::SplitClassesDiffer(classes, test_classes));
        }
    }
    Ok(ClassCounts {
        classes,
        train: train.values().copied().collect(),
        test: if has_splits { test.values().copied().collect() } else { vec![] },
    })
}

/// Inflates one entry, never more than `cap` bytes.
fn inflate(zip: &mut zip::ZipArchive<Cursor<&[u8]>>, e: &Entry, cap: u64) -> Result<Vec<u8>, UploadError> {
    let f = zip.by_index(e.index).map_err(|err| UploadError::NotAZip(err.to_string()))?;
    let mut bytes = Vec::new();
    f.take(cap + 1)
        .read_to_end(&mut bytes)
        .map_err(|err| UploadError::NotAnImage(e.name.clone(), err.to_string()))?;
    if bytes.len() as u64 > cap {
        return Err(UploadError::FileTooLarge {
            name: e.name.clone(),
            limit: cap,
        });
    }
    Ok(bytes)
}

/// Checks the header's size, then decodes the whole image; returns (width, height) and
/// whether it has colour.
fn check_image(e: &Entry, bytes: &[u8], limits: &UploadLimits) -> Result<(u32, u32, bool), UploadError> {
    let bad = |err: image::ImageError| UploadError::NotAnImage(e.name.clone(), err.to_string());
    let reader = image::ImageReader::new(Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|err| UploadError::NotAnImage(e.name.clone(), err.to_string()))?;
    let (width, height) = reader.into_dimensions().map_err(bad)?;
    if width.max(height) > limits.max_image_side {
        return Err(UploadError::ImageTooLarge {
            name: e.name.clone(),
            width,
            height,
            limit: limits.max_image_side,
        });
    }
    let img = image::load_from_memory(bytes).map_err(bad)?;
    Ok((width, height, img.color().has_color()))
}

/// Checks `zip` and unpacks it as `dest` (which must not exist); on any error nothing is left.
pub fn unpack_dataset(zip_bytes: &[u8], dest: &Path, limits: &UploadLimits) -> Result<DatasetSummary, UploadError> {
    let mut zip = zip::ZipArchive::new(Cursor::new(zip_bytes)).map_err(|e| UploadError::NotAZip(e.to_string()))?;
    let entries = list_entries(&mut zip, limits)?;
    let ClassCounts {
        classes,
        train: train_counts,
        test: test_counts,
    } = class_counts(&entries)?;
    let tmp = dest.with_file_name(format!(
        ".partial-{}",
        dest.file_name().and_then(|n| n.to_str()).unwrap_or("upload")
    ));
    let _ = std::fs::remove_dir_all(&tmp);
    let written = write_images(&mut zip, &entries, &classes, &tmp, limits);
    match written {
        Ok((map_size, bytes)) => {
            std::fs::rename(&tmp, dest)?;
            Ok(DatasetSummary {
                classes,
                train_counts,
                test_counts,
                map_size,
                bytes,
                parts: 1,
            })
        }
        Err(e) => {
            let _ = std::fs::remove_dir_all(&tmp);
            Err(e)
        }
    }
}

/// Inflates, checks and writes every image under `root` as `[split/]c<k>/<n>.<ext>` (class
/// folders by index, so a class name never becomes a path); returns the first image's size
/// and the bytes written. The class names are kept in `classes.json`.
fn write_images(
    zip: &mut zip::ZipArchive<Cursor<&[u8]>>,
    entries: &[Entry],
    classes: &[String],
    root: &Path,
    limits: &UploadLimits,
) -> Result<([usize; 2], u64), UploadError> {
    std::fs::create_dir_all(root)?;
    let mut total = 0u64;
    let mut first: Option<[usize; 2]> = None;
    let mut coloured = false;
    for (n, e) in entries.iter().enumerate() {
        let bytes = inflate(zip, e, limits.max_file_bytes)?;
        total += bytes.len() as u64;
        if total > limits.max_total_bytes {
            return Err(UploadError::TotalTooLarge(limits.max_total_bytes));
        }
        let (w, h, colour) = check_image(e, &bytes, limits)?;
        coloured |= colour;
        first.get_or_insert([w as usize, h as usize]);
        let k = classes.iter().position(|c| *c == e.class).unwrap_or(0);
        let mut dir = PathBuf::from(root);
        if let Some(split) = e.split {
            dir.push(split);
        }
        dir.push(class_folder(k, classes));
        std::fs::create_dir_all(&dir)?;
        std::fs::write(dir.join(format!("{n:06}.{}", e.ext)), &bytes)?;
    }
    std::fs::write(root.join("classes.json"), serde_json::to_vec(classes).unwrap_or_default())?;
    let channels: usize = if coloured { 3 } else { 1 };
    std::fs::write(root.join(crate::world::folder::CHANNELS_FILE), channels.to_string())?;
    Ok((first.unwrap_or([0, 0]), total))
}

/// The folder of class `k`: sorted like the class names, so the dataset's label order is theirs.
pub fn class_folder(k: usize, classes: &[String]) -> String {
    let digits = classes.len().to_string().len();
    format!("c{k:0digits$}")
}

/// Unpacks part `part` of a dataset into `dest`: the first as [`unpack_dataset`] does; a
/// later one (the dataset grows) is checked whole the same way, must name the same classes
/// in the same layout, and its images join `dest` beside the ones already there (under
/// names of their own part). On an error `dest` is as it was.
pub fn unpack_part(zip_bytes: &[u8], dest: &Path, part: usize, limits: &UploadLimits) -> Result<DatasetSummary, UploadError> {
    if part == 0 {
        return unpack_dataset(zip_bytes, dest, limits);
    }
    let name = dest.file_name().and_then(|n| n.to_str()).unwrap_or("upload");
    let tmp = dest.with_file_name(format!(".part{part}-{name}"));
    let _ = std::fs::remove_dir_all(&tmp);
    let summary = unpack_dataset(zip_bytes, &tmp, limits)?;
    let joined = join_part(&tmp, dest, part, &summary);
    let _ = std::fs::remove_dir_all(&tmp);
    joined.map(|()| summary)
}

fn join_part(tmp: &Path, dest: &Path, part: usize, summary: &DatasetSummary) -> Result<(), UploadError> {
    let classes: Vec<String> = std::fs::read(dest.join("classes.json"))
        .ok()
        .and_then(|b| serde_json::from_slice(&b).ok())
        .unwrap_or_default();
    if classes != summary.classes {
        return Err(UploadError::Layout(
            "classes".into(),
            format!("this part names {:?}; the dataset has {classes:?}", summary.classes),
        ));
    }
    let splits = |root: &Path| root.join("train").is_dir();
    if splits(tmp) != splits(dest) {
        return Err(UploadError::Layout(
            "train/".into(),
            "a part must have train/ and test/ folders exactly when the dataset has".into(),
        ));
    }
    let mut moves = Vec::new();
    for split in if splits(tmp) { vec!["train", "test"] } else { vec![""] } {
        for k in 0..classes.len() {
            let folder = class_folder(k, &classes);
            let (from, to) = (tmp.join(split).join(&folder), dest.join(split).join(&folder));
            for entry in std::fs::read_dir(&from).into_iter().flatten() {
                let file = entry?.file_name();
                let renamed = format!("p{part:04}-{}", file.to_string_lossy());
                moves.push((from.join(&file), to.join(renamed)));
            }
        }
    }
    for (from, to) in &moves {
        if let Some(parent) = to.parent() {
            std::fs::create_dir_all(parent)?;
        }
        std::fs::rename(from, to)?;
    }
    let channels = |root: &Path| -> usize {
        std::fs::read_to_string(root.join(crate::world::folder::CHANNELS_FILE))
            .ok()
            .and_then(|s| s.trim().parse().ok())
            .unwrap_or(1)
    };
    let both = channels(tmp).max(channels(dest));
    std::fs::write(dest.join(crate::world::folder::CHANNELS_FILE), both.to_string())?;
    Ok(())
}
