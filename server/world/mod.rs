//! The simulated environment, with no learning in it: datasets of maps (MNIST IDX files,
//! procedural campus maps with clouds, a folder of user images), observation crops `O(i,t)`,
//! robot motion toward a goal, the communication graph of robots within range, the paper's
//! δ cap (Remark 1), the star decomposition `G = ∪ S_{d_i}` (eq. 1), and links that fail
//! ([`Links`]).
//!
//! This module must not touch tensors or models: the brain consumes what it produces.

mod campus;
mod dataset;
pub mod folder;
mod graph;
mod image;
mod links;
mod mnist;
mod robots;
pub mod upload;

pub use campus::{CAMPUS_HEIGHT, CAMPUS_WIDTH, CampusDataset, Season, cloud_cover, render_campus};
pub use dataset::{Dataset, DatasetSpec, Sample, Split, WorldError, load_maps_with, open_dataset};
pub use folder::FolderDataset;
pub use graph::{CappedGraph, CommGraph, CompleteHearing, Star, complete_slots, complete_width, decompose};
pub use image::MapImage;
pub use links::Links;
pub use mnist::{MnistDataset, read_idx_images, read_idx_labels};
pub use robots::{SensedMap, ViewSpec, crop_into, move_toward, start_positions, valid_box};
