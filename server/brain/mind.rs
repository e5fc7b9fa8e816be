//! The one interface the mission loop (Algorithm 2) calls for a step of the networks,
//! whatever runs them: [`Mind::think`] takes the step's observations and who hears whom and
//! returns q(i, t) (C) and G2's goal distribution. Two minds implement it: the burn modules
//! on an autodiff device, which keep the tensors the losses need ([`super::Exec::Train`],
//! `learning.rs`), and the host engine ([`super::Exec::Infer`], [`super::host`]), bit-identical to
//! the modules' forward and 2–4× faster, which serves missions, evaluations and the server.
//! The loop never knows which one it holds.

use burn::prelude::*;
use std::ops::Range;

use super::DegreeGroup;

/// Who each robot of a part of the rows hears this step.
pub enum Hearing {
    Off,
    /// The rows of each star degree and their leaves (Algorithm 1).
    Star(Vec<DegreeGroup>),
    /// A whole number of folds of the slots a row, neighbour rows, `-1` empty.
    Complete(Vec<i64>),
}

/// Who hears whom at a step.
pub struct Heard {
    /// One a part of the rows.
    pub hearings: Vec<Hearing>,
    /// Each robot's star, the messages that arrived, `[maps][robots]` (left empty when
    /// nobody watches).
    pub stars: Vec<Vec<Vec<usize>>>,
    /// Each robot's links whose message was lost, `[maps][robots]` (left empty when nobody
    /// watches or the links are perfect).
    pub dropped: Vec<Vec<Vec<usize>>>,
    /// Messages are a step late: a neighbour row `rows + j` is row j's state of the step
    /// before (`rows` the step's rows).
    pub late: bool,
}

/// Builds who hears whom for the given parts of the rows (it needs the positions only, so
/// a mind may run it beside the observation).
pub type Listen<'l> = &'l mut (dyn FnMut(&[Range<usize>]) -> Heard + Send);

/// What the networks made of one step, host rows end to end: q(i,t) `[rows, classes]`
/// and G2's goal distribution `[rows, cells]`, each when asked for.
pub struct Thoughts {
    pub beliefs: Option<Vec<f32>>,
    pub probs: Option<Vec<f32>>,
    /// Each robot's star, `[maps][robots]`.
    pub stars: Vec<Vec<Vec<usize>>>,
    /// Each robot's lost links, `[maps][robots]` (empty when none were lost or none watched).
    pub dropped: Vec<Vec<Vec<usize>>>,
}

/// The tensors training needs, one entry per step.
pub struct TrainTensors {
    /// `[rows, classes]` class logits at each step.
    pub class_logits: Vec<Tensor<2>>,
    /// `[rows]` log π(goal) of the chosen goal at each step that moved the robots.
    pub log_probs: Vec<Tensor<1>>,
    /// `[rows]` entropy of G2's distribution at those steps.
    pub entropies: Vec<Tensor<1>>,
}

/// The networks of a batch and the state they carry between steps (m̂, w).
pub trait Mind {
    /// True when the loop keeps what the losses need (beliefs at every step).
    fn learning(&self) -> bool;
    fn classes(&self) -> usize;
    /// Complete-⟨N⟩'s N−1, `None` for a star model.
    fn complete_slots(&self) -> Option<usize>;
    /// One step: observe (eqs. 2–4) while `listen` builds who hears whom, fuse
    /// (Algorithm 1), then C and G2 as asked.
    fn think(&mut self, obs: &[f32], view_shape: [usize; 3], listen: Listen, want_beliefs: bool, want_goals: bool) -> Thoughts;
    /// The goal cells chosen from the last step's distribution.
    fn chose(&mut self, _chosen: &[usize]) {}
    /// A step's thoughts are done with: their buffers may serve the next step.
    fn recycle(&mut self, _thoughts: Thoughts) {}
    /// What training keeps, taken once the batch is over.
    fn train_tensors(&mut self) -> Option<TrainTensors> {
        None
    }
}
