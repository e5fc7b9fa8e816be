//! The learned parts of a robot (section V of the paper), as burn modules: encoders V and G1
//! (eqs. 2–3), memory F (eq. 4, one LSTM step), the star message-processor library
//! {H_k, H̄_k} (Algorithm 1), the Complete-⟨N⟩ baseline, or one of two fusions beyond the
//! paper (gnn-mean, attention; [`FusionKind`]), goal head G2 and classifier
//! C; the centralized full-image CNN baseline; and model directories (config.json with the
//! [`TrainingConfig`] that made them, weights, training.csv). Every robot of a team runs the same [`Brain`].
//!
//! This module owns no robots, maps or randomness: the mission loop feeds it tensors.

mod central;
mod device;
mod encoders;
mod exec;
mod fusion;
pub mod host;
pub mod kernels;
mod learning;
mod lstm;
mod mind;
mod model_dir;
mod training_config;

pub use central::{CentralCnn, CentralCnnConfig, central_input, central_pixels, central_predict, central_scale};
pub use device::TrainingDevice;
pub use encoders::{PatchEncoder, PatchEncoderConfig};
pub use exec::Exec;
pub use fusion::{
    AttentionFusion, AttentionFusionConfig, CompleteFusion, CompleteFusionConfig, DegreeGroup, StarLibrary, StarLibraryConfig,
    StarProcessor,
};
pub use host::{HostBrain, HostLinear, Scratch};
pub use lstm::{LstmCell, LstmCellConfig, gate_ops, shared_gate_ops};
pub use mind::{Heard, Hearing, Listen, Mind, Thoughts, TrainTensors};
pub use model_dir::{
    CONFIG_FILE, LoadedModel, ModelCard, ModelError, ModelKind, Net, TeamSettings, TrainingRecord, WEIGHTS_FILE, load_model, read_card,
    save_card, save_model,
};
pub use training_config::{AdvantageScaling, KeptEpoch, TrainingConfig};

use burn::nn::{Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::activation::relu;

use kernels::dense;
use std::ops::Range;

/// How a robot fuses its neighbours' messages.
#[derive(Config, Debug, PartialEq, Eq, Copy, clap::ValueEnum)]
pub enum FusionKind {
    /// The star library {H_k, H̄_k}, k = 1..δ (the paper's method).
    Star,
    /// Complete-⟨N⟩: fixed slots for the N−1 other robots (the paper's baseline).
    Complete,
    /// Every neighbour in range (no δ cap), one processor shared across degrees, the mean of
    /// its outputs then a linear map: a plain graph network.
    GnnMean,
    /// Every neighbour in range, weighed by a learned query·key softmax (one head).
    Attention,
}

impl FusionKind {
    /// Whether robots hear every neighbour in range, with no δ cap.
    pub fn hears_all_in_range(self) -> bool {
        matches!(self, FusionKind::GnnMean | FusionKind::Attention)
    }
}

#[derive(Config, Debug)]
pub struct BrainConfig {
    /// Side of the view as the encoders see it (after resizing).
    pub view: usize,
    pub channels: usize,
    pub classes: usize,
    /// δ: star degrees 1..=δ get a processor.
    pub delta: usize,
    /// Goal grid (columns, rows) over the map: G2 picks one cell.
    pub goal_grid: [usize; 2],
    pub fusion: FusionKind,
    /// Complete-⟨N⟩: N−1.
    #[config(default = 4)]
    pub complete_slots: usize,
    /// |v|, the classification features.
    #[config(default = 64)]
    pub visual_features: usize,
    /// |u|, the goal features.
    #[config(default = 32)]
    pub goal_features: usize,
    /// |m| = |w|, the LSTM state exchanged between robots.
    #[config(default = 128)]
    pub hidden: usize,
    /// |û|: the tail of m̂ that G2 reads; C reads the head v̂.
    #[config(default = 32)]
    pub goal_hidden: usize,
}

/// Two linear layers with a ReLU between.
#[derive(Module, Debug)]
pub struct Mlp {
    pub fc1: Linear,
    pub fc2: Linear,
}

impl Mlp {
    fn new(d_in: usize, hidden: usize, d_out: usize, device: &Device) -> Self {
        Self {
            fc1: LinearConfig::new(d_in, hidden).init(device),
            fc2: LinearConfig::new(hidden, d_out).init(device),
        }
    }

    /// # Shapes
    /// `[rows, d_in]` → `[rows, d_out]`
    pub fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        dense::linear(&self.fc2, relu(dense::linear(&self.fc1, x)))
    }
}

/// One robot's networks; the whole team shares them.
#[derive(Module, Debug)]
pub struct Brain {
    /// V: view → classification features v.
    pub v: PatchEncoder,
    /// G1: (view, position) → goal features u.
    pub g1: PatchEncoder,
    /// F: x = [v; u] → (m, w).
    pub memory: LstmCell,
    /// {H_k, H̄_k} (one shared processor for gnn-mean), empty for the other fusions.
    pub stars: StarLibrary,
    pub complete: Option<CompleteFusion>,
    pub attention: Option<AttentionFusion>,
    /// G2: û → goal-cell logits.
    pub g2: Mlp,
    /// C: v̂ → class logits.
    pub classifier: Mlp,
    pub hidden: usize,
    pub goal_hidden: usize,
}

impl BrainConfig {
    pub fn init(&self, device: &Device) -> Brain {
        let enc = |extra: usize, features: usize| {
            PatchEncoderConfig::new(self.view, self.channels, features)
                .with_extra(extra)
                .init(device)
        };
        let (star_delta, complete, attention) = match self.fusion {
            FusionKind::Star => (self.delta, None, None),
            FusionKind::GnnMean => (1, None, None),
            FusionKind::Complete => (
                0,
                Some(CompleteFusionConfig::new(self.hidden, self.complete_slots).init(device)),
                None,
            ),
            FusionKind::Attention => (0, None, Some(AttentionFusionConfig::new(self.hidden).init(device))),
        };
        Brain {
            v: enc(0, self.visual_features),
            g1: enc(2, self.goal_features),
            memory: LstmCellConfig::new(self.visual_features + self.goal_features, self.hidden).init(device),
            stars: StarLibraryConfig::new(self.hidden, star_delta).init(device),
            complete,
            attention,
            g2: Mlp::new(self.goal_hidden, 64, self.goal_grid[0] * self.goal_grid[1], device),
            classifier: Mlp::new(self.hidden - self.goal_hidden, 128, self.classes, device),
            hidden: self.hidden,
            goal_hidden: self.goal_hidden,
        }
    }
}

impl Brain {
    /// Eqs. 2–4: encode the views and advance every robot's memory by one step.
    ///
    /// # Shapes
    /// - views: `[rows, channels, view, view]`, positions: `[rows, 2]` in [-1, 1]
    /// - memory: `(m, w)`, each `[rows, hidden]`, or `None` for the zero memory of a
    ///   mission's first step ([`LstmCell::step_from_zero`]: the same bits, one product less)
    /// - returns `(m, w)`
    pub fn observe(&self, views: Tensor<4>, positions: Tensor<2>, memory: Option<(Tensor<2>, Tensor<2>)>) -> (Tensor<2>, Tensor<2>) {
        let v = self.v.forward(views.clone(), None); // [rows, a]
        let u = self.g1.forward(views, Some(positions)); // [rows, b]
        let x = Tensor::cat(vec![v, u], 1);
        match memory {
            Some((m, w)) => self.memory.step(x, m, w),
            None => self.memory.step_from_zero(x),
        }
    }

    /// Algorithm 1 (or the model's other fusion) for the rows `part`: `m` holds every row
    /// the hearing names (the step's, then the step before's when messages are late), `w`
    /// the step's.
    ///
    /// # Shapes
    /// - m: `[rows or 2·rows, hidden]`, w: `[rows, hidden]`; returns m̂ `[part.len(), hidden]`
    pub fn fuse(&self, m: Tensor<2>, w: Tensor<2>, hearing: &Hearing, part: Range<usize>) -> Tensor<2> {
        match (hearing, &self.complete, &self.attention) {
            (Hearing::Off, ..) => m.narrow(0, part.start, part.len()),
            (Hearing::Complete(slots), Some(fusion), _) => fusion.fuse_rows(m, w, slots, part),
            (Hearing::Star(groups), _, Some(attention)) => attention.fuse_rows(m, groups, part),
            (Hearing::Star(groups), None, None) => self.stars.fuse_rows(m, w, groups, part),
            _ => panic!("this hearing does not fit the model's fusion"),
        }
    }

    /// C(v̂): class logits from the head of the fused state.
    ///
    /// # Shapes
    /// `[rows, hidden]` → `[rows, classes]`
    pub fn class_logits(&self, m_hat: Tensor<2>) -> Tensor<2> {
        let split = self.hidden - self.goal_hidden;
        self.classifier.forward(m_hat.narrow(1, 0, split))
    }

    /// G2(û): goal-cell logits from the tail of the fused state.
    ///
    /// # Shapes
    /// `[rows, hidden]` → `[rows, cells]`
    pub fn goal_logits(&self, m_hat: Tensor<2>) -> Tensor<2> {
        let split = self.hidden - self.goal_hidden;
        self.g2.forward(m_hat.narrow(1, split, self.goal_hidden))
    }
}

/// argmax of a belief vector.
pub fn argmax(q: &[f32]) -> usize {
    q.iter().enumerate().fold(0, |best, (k, v)| if *v > q[best] { k } else { best })
}
