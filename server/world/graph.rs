//! Who talks to whom. [`CommGraph`] is the undirected graph of active robots within range
//! `r`; [`CommGraph::cap_degree`] applies the paper's Remark 1 (each robot listens to at most
//! δ in-range neighbours, chosen uniformly at random with a seeded RNG), giving a
//! [`CappedGraph`] of directed links `j → i`; [`decompose`] splits it into one directed star
//! per robot (eq. 1, `G = ∪ S_{d_i}`), whose degree picks the message processor `H_{d_i}`.

use std::collections::BTreeSet;

use rand::Rng;
use rand::seq::SliceRandom;
use serde::{Deserialize, Serialize};

/// Undirected communication graph among the active robots.
#[derive(Clone, Debug, PartialEq)]
pub struct CommGraph {
    /// `neighbours[i]`: robots within range of `i`, ascending.
    pub neighbours: Vec<Vec<usize>>,
}

/// Directed links after the δ cap: `(from, to)` means `to` listens to `from`.
#[derive(Clone, Debug, PartialEq, Eq, Default)]
pub struct CappedGraph {
    pub n: usize,
    pub links: BTreeSet<(usize, usize)>,
}

/// The star of robot `center`: the neighbours it listens to, each edge pointing at it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Star {
    pub center: usize,
    pub leaves: Vec<usize>,
}

impl Star {
    pub fn degree(&self) -> usize {
        self.leaves.len()
    }
}

impl CommGraph {
    /// Robots within `range` of each other (Euclidean, centre to centre); inactive robots
    /// (removed from the mission) have no links.
    pub fn within_range(positions: &[[f32; 2]], active: &[bool], range: f32) -> Self {
        Self::linked_when(positions, active, |_, _| range * range)
    }

    /// Robots `i`, `j` within the mean of their own ranges `ranges[i]`, `ranges[j]` (ranges
    /// jittered per robot, [`super::Links`]).
    pub fn within_ranges(positions: &[[f32; 2]], active: &[bool], ranges: &[f32]) -> Self {
        Self::linked_when(positions, active, |i, j| {
            let r = 0.5 * (ranges[i] + ranges[j]);
            r * r
        })
    }

    /// The graph of active pairs whose squared distance is at most `reach2(i, j)`.
    fn linked_when(positions: &[[f32; 2]], active: &[bool], reach2: impl Fn(usize, usize) -> f32) -> Self {
        let n = positions.len();
        // each pair measured once into a symmetric matrix, then every list sized once and
        // filled in ascending order (a step builds one graph a map)
        let mut near = vec![false; n * n];
        for i in (0..n).filter(|&i| active[i]) {
            for j in (i + 1..n).filter(|&j| active[j]) {
                let (dx, dy) = (positions[i][0] - positions[j][0], positions[i][1] - positions[j][1]);
                let linked = dx * dx + dy * dy <= reach2(i, j);
                near[i * n + j] = linked;
                near[j * n + i] = linked;
            }
        }
        let neighbours = near
            .chunks_exact(n.max(1))
            .take(n)
            .map(|row| {
                let mut list = Vec::with_capacity(row.iter().filter(|&&x| x).count());
                list.extend(row.iter().enumerate().filter(|(_, x)| **x).map(|(j, _)| j));
                list
            })
            .collect();
        Self { neighbours }
    }

    /// Remark 1 and eq. 1 at once: each robot's star, the at most `delta` of its neighbours
    /// it listens to, chosen uniformly at random and kept in ascending order (the fusion is
    /// order-invariant anyway). Robots draw in index order, one draw a robot with more than
    /// `delta` neighbours.
    pub fn stars(&self, delta: usize, rng: &mut impl Rng) -> Vec<Star> {
        let chosen = |list: &Vec<usize>, rng: &mut _| {
            if list.len() > delta {
                let mut pick: Vec<usize> = list.choose_multiple(rng, delta).copied().collect();
                pick.sort_unstable();
                pick
            } else {
                list.clone()
            }
        };
        self.neighbours
            .iter()
            .enumerate()
            .map(|(center, list)| Star {
                center,
                leaves: chosen(list, rng),
            })
            .collect()
    }

    /// [`CommGraph::stars`] as directed links `j → i`.
    pub fn cap_degree(&self, delta: usize, rng: &mut impl Rng) -> CappedGraph {
        let links = self
            .stars(delta, rng)
            .into_iter()
            .flat_map(|star| star.leaves.into_iter().map(move |j| (j, star.center)))
            .collect();
        CappedGraph {
            n: self.neighbours.len(),
            links,
        }
    }

    pub fn degree_histogram(&self, max: usize) -> Vec<usize> {
        let mut h = vec![0; max + 1];
        for list in &self.neighbours {
            h[list.len().min(max)] += 1;
        }
        h
    }
}

impl CappedGraph {
    /// The graph with no links (robots alone, training phase 1).
    pub fn empty(n: usize) -> Self {
        Self { n, links: BTreeSet::new() }
    }
}

/// Eq. 1: one star per robot, its in-neighbours as leaves.
pub fn decompose(graph: &CappedGraph) -> Vec<Star> {
    let mut stars: Vec<Star> = (0..graph.n)
        .map(|center| Star {
            center,
            leaves: Vec::new(),
        })
        .collect();
    for &(from, to) in &graph.links {
        stars[to].leaves.push(from);
    }
    stars
}

/// Whom a Complete-⟨N⟩ robot hears when the team is not the N it was trained with.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CompleteHearing {
    /// Every other active robot, the paper's complete graph: neighbour number r (in robot
    /// order) takes slot `r mod (N−1)`, a slot summing what it holds.
    AllOthers,
    /// Only the first N−1 other active robots in robot order; the rest are not heard.
    FirstSlots,
}

/// The Complete-⟨N⟩ baseline's slots, `width` a robot (a multiple of `slots`): robot `i`
/// lists the other active robots in index order, all of them ([`CompleteHearing::AllOthers`],
/// up to `width`) or the first `slots`, `None` padding the rest.
pub fn complete_slots(active: &[bool], slots: usize, width: usize, hearing: CompleteHearing) -> Vec<Vec<Option<usize>>> {
    let heard = match hearing {
        CompleteHearing::AllOthers => width,
        CompleteHearing::FirstSlots => slots.min(width),
    };
    (0..active.len())
        .map(|i| {
            let mut others: Vec<Option<usize>> = if active[i] {
                (0..active.len()).filter(|&j| j != i && active[j]).take(heard).map(Some).collect()
            } else {
                Vec::new()
            };
            others.resize(width, None);
            others
        })
        .collect()
}

/// Slots a robot lists among `robots` under `hearing` ([`complete_slots`]'s `width`): all
/// `robots − 1` others rounded up to whole folds of `slots`, or just the `slots`.
pub fn complete_width(robots: usize, slots: usize, hearing: CompleteHearing) -> usize {
    match hearing {
        CompleteHearing::AllOthers => robots.saturating_sub(1).div_ceil(slots).max(1) * slots,
        CompleteHearing::FirstSlots => slots,
    }
}
