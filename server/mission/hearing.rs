//! Who hears whom at a step: the range graph capped at δ and its stars (Remark 1,
//! Algorithm 1), or the Complete-⟨N⟩ slots, laid out for the parts of the rows a mind runs.

use rand_chacha::ChaCha8Rng;
use std::ops::Range;

use super::{Comm, MissionSettings};
use crate::brain::{DegreeGroup, Heard, Hearing};
use crate::world::{CommGraph, complete_slots, complete_width};

/// Who hears whom this step (Algorithm 1's capped graph and stars, or the Complete-⟨N⟩
/// slots), for each part of the rows; also the degree tally, and each robot's star when
/// `watched` (only an observer reads them; else they are left empty).
#[allow(clippy::too_many_arguments)]
pub(super) fn listen(
    complete_fold: Option<usize>,
    s: &MissionSettings,
    pos: &[Vec<[f32; 2]>],
    active: &[Vec<bool>],
    rngs: &mut [ChaCha8Rng],
    hist: &mut [u64],
    parts: &[Range<usize>],
    watched: bool,
) -> Heard {
    let (b, n) = (pos.len(), s.robots);
    let mut stars: Vec<Vec<Vec<usize>>> = if watched { vec![vec![Vec::new(); n]; b] } else { Vec::new() };
    // a lone robot's star has no leaves and draws nothing from its random stream: it hears
    // nobody, and no graph need be built
    let comm = if n == 1 && s.comm == Comm::Star { Comm::Off } else { s.comm };
    let hearings = match comm {
        Comm::Off => {
            hist[0] += active.iter().flatten().filter(|a| **a).count() as u64;
            parts.iter().map(|_| Hearing::Off).collect()
        }
        Comm::Star => star_hearings(s, pos, active, rngs, hist, parts, &mut stars),
        Comm::Complete | Comm::CompleteFirst => {
            let slots_a_fold = complete_fold.expect("Comm::Complete needs a Complete-⟨N⟩ model");
            complete_hearings(slots_a_fold, s, active, hist, parts, &mut stars)
        }
    };
    (hearings, stars)
}

/// The stars of the range graph after the δ cap, grouped by degree in each part; each star's
/// leaves into `stars` when it is watched (non-empty).
fn star_hearings(
    s: &MissionSettings,
    pos: &[Vec<[f32; 2]>],
    active: &[Vec<bool>],
    rngs: &mut [ChaCha8Rng],
    hist: &mut [u64],
    parts: &[Range<usize>],
    stars: &mut [Vec<Vec<usize>>],
) -> Vec<Hearing> {
    let n = s.robots;
    let part_of = |row: usize| parts.iter().position(|p| p.contains(&row)).unwrap_or(0);
    let mut groups: Vec<Vec<DegreeGroup>> = parts
        .iter()
        .map(|_| {
            (1..=s.delta)
                .map(|degree| DegreeGroup {
                    degree,
                    rows: Vec::new(),
                    neighbours: Vec::new(),
                })
                .collect()
        })
        .collect();
    for bi in 0..pos.len() {
        let graph = CommGraph::within_range(&pos[bi], &active[bi], s.range);
        for star in graph.stars(s.delta, &mut rngs[bi]) {
            if active[bi][star.center] {
                hist[star.degree().min(s.delta)] += 1;
            }
            let k = star.degree();
            if k > 0 {
                let row = bi * n + star.center;
                let g = &mut groups[part_of(row)][k - 1];
                g.rows.push(row as i64);
                g.neighbours.extend(star.leaves.iter().map(|&j| (bi * n + j) as i64));
            }
            if !stars.is_empty() {
                stars[bi][star.center] = star.leaves;
            }
        }
    }
    groups
        .into_iter()
        .map(|mut g| {
            g.retain(|g| !g.rows.is_empty());
            Hearing::Star(g)
        })
        .collect()
}

/// Complete-⟨N⟩'s slots of every row (`slots_a_fold` = N−1), cut into the parts.
fn complete_hearings(
    slots_a_fold: usize,
    s: &MissionSettings,
    active: &[Vec<bool>],
    hist: &mut [u64],
    parts: &[Range<usize>],
    stars: &mut [Vec<Vec<usize>>],
) -> Vec<Hearing> {
    let n = s.robots;
    let hearing = s.comm.complete_hearing().expect("a complete kind");
    let per_row = complete_width(n, slots_a_fold, hearing);
    let mut slots = Vec::with_capacity(active.len() * n * per_row);
    for (bi, active) in active.iter().enumerate() {
        for (i, list) in complete_slots(active, slots_a_fold, per_row, hearing).into_iter().enumerate() {
            hist[list.iter().flatten().count().min(s.delta)] += 1;
            if !stars.is_empty() {
                stars[bi][i] = list.iter().flatten().copied().collect();
            }
            slots.extend(list.iter().map(|j| j.map(|j| (bi * n + j) as i64).unwrap_or(-1)));
        }
    }
    parts
        .iter()
        .map(|p| Hearing::Complete(slots[p.start * per_row..p.end * per_row].to_vec()))
        .collect()
}
