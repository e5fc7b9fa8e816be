//! Who hears whom at a step: the range graph capped at δ and its stars (Remark 1,
//! Algorithm 1), every neighbour in range (gnn-mean, attention), or the Complete-⟨N⟩ slots,
//! laid out for the parts of the rows a mind runs; then the links' failures ([`Links`]):
//! messages lost, late, ranges jittered.

use rand_chacha::ChaCha8Rng;
use std::ops::Range;

use super::{Comm, MissionSettings};
use crate::brain::{DegreeGroup, Heard, Hearing};
use crate::world::{CommGraph, Links, complete_slots, complete_width};

/// The world as the links see it at step `t`: where the robots are, which are still in, and
/// each map's two random streams (the mission's, for the δ cap; the links').
pub(super) struct Radio<'a> {
    pub t: usize,
    pub pos: &'a [Vec<[f32; 2]>],
    pub active: &'a [Vec<bool>],
    pub rngs: &'a mut [ChaCha8Rng],
    pub link_rngs: &'a mut [ChaCha8Rng],
    /// Star degrees heard, counted 0..=δ.
    pub hist: &'a mut [u64],
}

/// Who hears whom this step for each part of the rows; also the degree tally, and each
/// robot's star and lost links when `watched` (only an observer reads them; else they are
/// left empty).
pub(super) fn listen(complete_fold: Option<usize>, s: &MissionSettings, radio: Radio, parts: &[Range<usize>], watched: bool) -> Heard {
    let (b, n) = (radio.pos.len(), s.robots);
    let mut stars: Vec<Vec<Vec<usize>>> = if watched { vec![vec![Vec::new(); n]; b] } else { Vec::new() };
    let mut dropped = if watched && !s.links.is_perfect() {
        stars.clone()
    } else {
        Vec::new()
    };
    // a lone robot's star has no leaves and draws nothing from its random stream: it hears
    // nobody, and no graph need be built
    let comm = if n == 1 && matches!(s.comm, Comm::Star | Comm::InRange) {
        Comm::Off
    } else {
        s.comm
    };
    let hearings = match comm {
        Comm::Off => {
            radio.hist[0] += radio.active.iter().flatten().filter(|a| **a).count() as u64;
            parts.iter().map(|_| Hearing::Off).collect()
        }
        Comm::Star | Comm::InRange => {
            let cap = (comm == Comm::Star).then_some(s.delta);
            star_hearings(s, cap, radio, parts, &mut stars, &mut dropped)
        }
        Comm::Complete | Comm::CompleteFirst => {
            let slots_a_fold = complete_fold.expect("Comm::Complete needs a Complete-⟨N⟩ model");
            complete_hearings(slots_a_fold, s, radio, parts, &mut stars, &mut dropped)
        }
    };
    Heard {
        hearings,
        stars,
        dropped,
        late: s.links.late,
    }
}

/// The row a message from robot `j` of map `bi` is read from: this step's, or the step
/// before's past the step's `rows` when links are late.
fn sender_row(links: &Links, rows: usize, bi: usize, n: usize, j: usize) -> i64 {
    (bi * n + j + if links.late { rows } else { 0 }) as i64
}

/// The stars of the range graph (after the δ cap `cap`, or all in range), less the lost
/// messages, grouped by degree in each part; each star's leaves and lost links into `stars`
/// and `dropped` when they are watched (non-empty).
fn star_hearings(
    s: &MissionSettings,
    cap: Option<usize>,
    radio: Radio,
    parts: &[Range<usize>],
    stars: &mut [Vec<Vec<usize>>],
    dropped: &mut [Vec<Vec<usize>>],
) -> Vec<Hearing> {
    let n = s.robots;
    let rows = radio.pos.len() * n;
    let part_of = |row: usize| parts.iter().position(|p| p.contains(&row)).unwrap_or(0);
    let mut groups: Vec<Vec<DegreeGroup>> = parts.iter().map(|_| Vec::new()).collect();
    for bi in 0..radio.pos.len() {
        let (pos, active) = (&radio.pos[bi], &radio.active[bi]);
        let graph = match s.links.ranges(s.range, active, &mut radio.link_rngs[bi]) {
            Some(ranges) => CommGraph::within_ranges(pos, active, &ranges),
            None => CommGraph::within_range(pos, active, s.range),
        };
        let heard = match cap {
            Some(delta) => graph
                .stars(delta, &mut radio.rngs[bi])
                .into_iter()
                .map(|star| star.leaves)
                .collect(),
            None => graph.neighbours,
        };
        for (center, leaves) in heard.into_iter().enumerate() {
            let (leaves, lost) = s.links.deliver(radio.t, leaves, &mut radio.link_rngs[bi]);
            let k = leaves.len();
            if active[center] {
                radio.hist[k.min(s.delta)] += 1;
            }
            if k > 0 {
                let row = bi * n + center;
                let part = &mut groups[part_of(row)];
                let g = group_of_degree(part, k);
                g.rows.push(row as i64);
                g.neighbours.extend(leaves.iter().map(|&j| sender_row(&s.links, rows, bi, n, j)));
            }
            if !stars.is_empty() {
                stars[bi][center] = leaves;
            }
            if !dropped.is_empty() {
                dropped[bi][center] = lost;
            }
        }
    }
    groups
        .into_iter()
        .map(|mut g| {
            g.sort_by_key(|g| g.degree);
            Hearing::Star(g)
        })
        .collect()
}

/// The group of degree `k` in `part`, added when it is new.
fn group_of_degree(part: &mut Vec<DegreeGroup>, k: usize) -> &mut DegreeGroup {
    match part.iter().position(|g| g.degree == k) {
        Some(at) => &mut part[at],
        None => {
            part.push(DegreeGroup {
                degree: k,
                rows: Vec::new(),
                neighbours: Vec::new(),
            });
            part.last_mut().expect("just pushed")
        }
    }
}

/// Complete-⟨N⟩'s slots of every row (`slots_a_fold` = N−1), a lost message leaving its slot
/// empty, cut into the parts.
fn complete_hearings(
    slots_a_fold: usize,
    s: &MissionSettings,
    radio: Radio,
    parts: &[Range<usize>],
    stars: &mut [Vec<Vec<usize>>],
    dropped: &mut [Vec<Vec<usize>>],
) -> Vec<Hearing> {
    let n = s.robots;
    let rows = radio.active.len() * n;
    let hearing = s.comm.complete_hearing().expect("a complete kind");
    let per_row = complete_width(n, slots_a_fold, hearing);
    let mut slots = Vec::with_capacity(rows * per_row);
    for (bi, active) in radio.active.iter().enumerate() {
        for (i, mut list) in complete_slots(active, slots_a_fold, per_row, hearing).into_iter().enumerate() {
            let mut lost = Vec::new();
            for slot in list.iter_mut() {
                if let Some(j) = *slot
                    && !s.links.arrives(radio.t, &mut radio.link_rngs[bi])
                {
                    lost.push(j);
                    *slot = None;
                }
            }
            radio.hist[list.iter().flatten().count().min(s.delta)] += 1;
            if !stars.is_empty() {
                stars[bi][i] = list.iter().flatten().copied().collect();
            }
            if !dropped.is_empty() {
                dropped[bi][i] = lost;
            }
            slots.extend(list.iter().map(|j| j.map(|j| sender_row(&s.links, rows, bi, n, j)).unwrap_or(-1)));
        }
    }
    parts
        .iter()
        .map(|p| Hearing::Complete(slots[p.start * per_row..p.end * per_row].to_vec()))
        .collect()
}
