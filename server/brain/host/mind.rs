//! The [`Mind`] of inference on the host engine: each step's rows split into parts, one a
//! thread of a [`Crew`]; observe (eqs. 2–4) on the parts' threads and who hears whom beside
//! it, then each part's fusion and heads on its thread. Which rows a thread computes never
//! changes a bit of the result.

use std::ops::Range;

use super::{Crew, HostBrain, Scratch};
use crate::brain::mind::{Heard, Hearing, Listen, Mind, Thoughts};

/// The host networks, (m̂, w) after the last step, and where a step's parts of rows run.
pub struct HostMind<'a> {
    brain: &'a HostBrain,
    /// Each step's parts of rows, one a thread.
    parts: Vec<Range<usize>>,
    /// The threads a step's parts of rows run on.
    crew: &'a Crew,
    /// (m̂, w) after the last step, `None` before the first (the zero memory).
    memory: Option<(Vec<f32>, Vec<f32>)>,
    /// The messages m of the last step, kept when links deliver them late.
    sent: Option<Vec<f32>>,
    /// The buffers of each part's steps (the part's thread takes and gives back).
    scratch: Vec<Scratch>,
}

/// One part's (m̂, q, π).
type PartThought = (Vec<f32>, Option<Vec<f32>>, Option<Vec<f32>>);

impl<'a> HostMind<'a> {
    pub fn new(brain: &'a HostBrain, parts: Vec<Range<usize>>, crew: &'a Crew) -> Self {
        HostMind {
            brain,
            scratch: (0..parts.len().max(2)).map(|_| Scratch::default()).collect(),
            parts,
            crew,
            memory: None,
            sent: None,
        }
    }
}

impl Mind for HostMind<'_> {
    fn learning(&self) -> bool {
        false
    }

    fn classes(&self) -> usize {
        self.brain.classes
    }

    fn complete_slots(&self) -> Option<usize> {
        self.brain.complete.as_ref().map(|c| c.slots)
    }

    fn think(&mut self, obs: &[f32], view_shape: [usize; 3], listen: Listen, want_beliefs: bool, want_goals: bool) -> Thoughts {
        let HostMind {
            brain,
            parts,
            crew,
            memory,
            sent,
            scratch,
        } = self;
        let brain: &HostBrain = brain;
        let rows = parts.last().map_or(0, |part| part.end); // the parts cover 0..rows
        let stride = obs.len() / rows.max(1);
        let hidden = brain.hidden;
        let observe = |part: Range<usize>, scratch: &mut Scratch| {
            let (o, n) = (&obs[part.start * stride..part.end * stride], part.len());
            let state = part.start * hidden..part.end * hidden;
            let memory = memory.as_ref().map(|(m, w)| (&m[state.clone()], &w[state]));
            brain.observe(o, view_shape, n, memory, scratch)
        };
        // Eqs. 2–4 are row by row: two thirds of the rows are observed here, the rest on a
        // crew member, which then builds who hears whom (it needs the positions only), so
        // that both end together (an 80-robot mission, three interleaved runs: 6.7–6.8 ms
        // against 7.2 with half here; building the graph first and then splitting observe
        // was slower still)
        let ((m_obs, w_obs), heard) = if parts.len() > 1 {
            let here = rows * 2 / 3;
            let [first, second, ..] = &mut scratch[..] else {
                unreachable!("two scratches a split step")
            };
            let ((m0, w0), ((m1, w1), heard)) = crew.alongside(|| observe(0..here, first), || (observe(here..rows, second), listen(parts)));
            let joined = (joined(first, &m0, &m1), joined(first, &w0, &w1));
            first.give_all([m0, w0]);
            second.give_all([m1, w1]);
            (joined, heard)
        } else {
            (observe(0..rows, &mut scratch[0]), listen(parts))
        };
        let Heard {
            hearings,
            stars,
            dropped,
            late,
        } = heard;
        // late messages: the rows the hearing names past the step's are the step before's
        let m_heard = match late.then(|| sent.take()).flatten() {
            Some(before) => {
                let both = joined(&mut scratch[0], &m_obs, &before);
                scratch[0].give(before);
                Some(both)
            }
            None => None,
        };
        let m_all = m_heard.as_deref().unwrap_or(&m_obs);
        let think = |((part, hearing), scratch): ((Range<usize>, Hearing), &mut Scratch)| {
            let m_hat = brain.fuse_rows(m_all, &w_obs, &hearing, part.clone(), scratch);
            let q = want_beliefs.then(|| brain.beliefs(&m_hat, part.len(), scratch));
            let p = want_goals.then(|| brain.goal_probs(&m_hat, part.len(), scratch));
            (m_hat, q, p)
        };
        let items = parts.iter().cloned().zip(hearings).zip(scratch.iter_mut()).collect();
        let thought: Vec<_> = crew.each(items, think);
        let (m_hat, beliefs, probs) = gathered(thought, scratch, rows * hidden, want_beliefs, want_goals);
        let main = &mut scratch[0];
        if let Some((m, w)) = memory.replace((m_hat, w_obs)) {
            main.give_all([m, w]);
        }
        main.give_all(m_heard);
        if late {
            *sent = Some(m_obs);
        } else {
            main.give(m_obs);
        }
        Thoughts {
            beliefs,
            probs,
            stars,
            dropped,
        }
    }

    fn recycle(&mut self, thoughts: Thoughts) {
        self.scratch[0].give_all(thoughts.beliefs.into_iter().chain(thoughts.probs));
    }
}

/// `a` then `b` in one buffer taken from `scratch`.
fn joined(scratch: &mut Scratch, a: &[f32], b: &[f32]) -> Vec<f32> {
    let mut out = scratch.empty(a.len() + b.len());
    out.extend_from_slice(a);
    out.extend_from_slice(b);
    out
}

/// The parts' (m̂, q, π) of a step, each concatenated in row order into a buffer of the first
/// scratch (one part's are the step's as they are); the parts' own buffers go back to the
/// scratch of their part.
fn gathered(mut thought: Vec<PartThought>, scratch: &mut [Scratch], len: usize, want_beliefs: bool, want_goals: bool) -> PartThought {
    if thought.len() == 1 {
        return thought.pop().expect("one part");
    }
    let total = |of: fn(&PartThought) -> usize| thought.iter().map(of).sum::<usize>();
    let (q_len, p_len) = (
        total(|t| t.1.as_ref().map_or(0, Vec::len)),
        total(|t| t.2.as_ref().map_or(0, Vec::len)),
    );
    let main = &mut scratch[0];
    let (mut m_hat, mut beliefs, mut probs) = (
        main.empty(len),
        want_beliefs.then(|| main.empty(q_len)),
        want_goals.then(|| main.empty(p_len)),
    );
    for ((m_part, q, p), part_scratch) in thought.into_iter().zip(scratch.iter_mut()) {
        m_hat.extend_from_slice(&m_part);
        for (all, part) in [(&mut beliefs, &q), (&mut probs, &p)] {
            if let (Some(all), Some(part)) = (all.as_mut(), part) {
                all.extend_from_slice(part);
            }
        }
        part_scratch.give_all([m_part].into_iter().chain(q).chain(p));
    }
    (m_hat, beliefs, probs)
}
