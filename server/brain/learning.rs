//! The [`Mind`] of training: the burn modules on an autodiff device, one step of eqs. 2–4,
//! Algorithm 1 (or Complete-⟨N⟩), C and G2 over tensors, keeping the class logits, log π of
//! the chosen goals and G2's entropy for the losses ([`TrainTensors`]).

use burn::prelude::*;
use burn::tensor::activation::{log_softmax, softmax};

use super::Brain;
use super::mind::{Listen, Mind, Thoughts, TrainTensors};

pub struct LearningMind<'a> {
    brain: &'a Brain,
    device: &'a Device,
    /// (m̂, w) after the last step.
    memory: Option<(Tensor<2>, Tensor<2>)>,
    /// The messages m of the last step (what a late link delivers).
    sent: Option<Tensor<2>>,
    /// log π of the last step's goals, until they are chosen.
    logp: Option<Tensor<2>>,
    tensors: Option<TrainTensors>,
}

impl<'a> LearningMind<'a> {
    pub fn new(brain: &'a Brain, device: &'a Device) -> Self {
        let tensors = TrainTensors {
            class_logits: Vec::new(),
            log_probs: Vec::new(),
            entropies: Vec::new(),
        };
        LearningMind {
            brain,
            device,
            memory: None,
            sent: None,
            logp: None,
            tensors: Some(tensors),
        }
    }

    fn tensors(&mut self) -> &mut TrainTensors {
        self.tensors.as_mut().expect("tensors are taken only after the batch")
    }
}

/// A rollout's weight nodes never recur after it, so its kept transposes go with it (the
/// backward still holds the ones it needs).
impl Drop for LearningMind<'_> {
    fn drop(&mut self) {
        super::kernels::dense::forget_kept_weights();
    }
}

impl Mind for LearningMind<'_> {
    fn learning(&self) -> bool {
        true
    }

    fn classes(&self) -> usize {
        self.brain.classifier.fc2.weight.dims()[1]
    }

    fn complete_slots(&self) -> Option<usize> {
        self.brain.complete.as_ref().map(|c| c.slots)
    }

    fn think(&mut self, obs: &[f32], view_shape: [usize; 3], listen: Listen, want_beliefs: bool, want_goals: bool) -> Thoughts {
        let brain = self.brain;
        let rows = obs.len() / (view_shape.iter().product::<usize>() + 2);
        let (view_t, loc_t) = observation_tensors(obs, view_shape, rows, self.device);
        let (m_obs, w_obs) = brain.observe(view_t, loc_t, self.memory.take());
        let mut heard = listen(std::slice::from_ref(&(0..rows)));
        let hearing = heard.hearings.pop().expect("one part");
        // late messages: the rows the hearing names past the step's are the step before's
        let m = match heard.late.then(|| self.sent.replace(m_obs.clone())).flatten() {
            Some(before) => Tensor::cat(vec![m_obs, before], 0),
            None => m_obs,
        };
        let m_hat = brain.fuse(m, w_obs.clone(), &hearing, 0..rows);
        let (stars, dropped) = (heard.stars, heard.dropped);
        let class_logits = brain.class_logits(m_hat.clone()); // [rows, classes]
        let beliefs = want_beliefs.then(|| to_vec(softmax(class_logits.clone().detach(), 1)));
        self.tensors().class_logits.push(class_logits);
        self.logp = want_goals.then(|| log_softmax(brain.goal_logits(m_hat.clone()), 1)); // [rows, cells]
        let probs = self.logp.as_ref().map(|l| to_vec(l.clone().detach().exp()));
        self.memory = Some((m_hat, w_obs));
        Thoughts {
            beliefs,
            probs,
            stars,
            dropped,
        }
    }

    /// Keeps log π of the chosen goals and G2's entropy at each step that moves the robots.
    fn chose(&mut self, chosen: &[usize]) {
        let Some(logp) = self.logp.take() else { return };
        let rows = chosen.len();
        let idx: Vec<i64> = chosen.iter().map(|&c| c as i64).collect();
        let idx = Tensor::<2, Int>::from_data(TensorData::new(idx, [rows, 1]), self.device);
        let log_prob = logp.clone().gather(1, idx).reshape([rows]);
        let entropy: Tensor<1> = (logp.clone().exp() * logp).sum_dim(1).neg().reshape([rows]);
        let tensors = self.tensors();
        tensors.log_probs.push(log_prob);
        tensors.entropies.push(entropy);
    }

    fn train_tensors(&mut self) -> Option<TrainTensors> {
        self.tensors.take()
    }
}

fn to_vec(t: Tensor<2>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_to_vec::<f32>().expect("f32 tensor")
}

/// The views `[rows, channels, side, side]` and positions `[rows, 2]` of observation rows.
fn observation_tensors(obs: &[f32], [ch, h, w]: [usize; 3], rows: usize, device: &Device) -> (Tensor<4>, Tensor<2>) {
    let patch = ch * h * w;
    let mut views = Vec::with_capacity(rows * patch);
    let mut locs = Vec::with_capacity(rows * 2);
    for row in obs.chunks_exact(patch + 2).take(rows) {
        views.extend_from_slice(&row[..patch]);
        locs.extend_from_slice(&row[patch..]);
    }
    (
        Tensor::from_data(TensorData::new(views, [rows, ch, h, w]), device),
        Tensor::from_data(TensorData::new(locs, [rows, 2]), device),
    )
}
