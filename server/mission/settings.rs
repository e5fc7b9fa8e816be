//! What a mission is asked to be: team size, horizon T, δ, range and speed, the view, how
//! goals are chosen ([`Policy`]), who hears whom ([`Comm`]) and how links fail, robot
//! removals, the seed; and
//! the maps of a batch with the keys of their random streams.

use serde::{Deserialize, Serialize};

use crate::brain::{FusionKind, LoadedModel};
use crate::world::{CompleteHearing, Links, SensedMap, ViewSpec};

/// How robots choose their goals.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Policy {
    /// G2's most likely goal cell.
    Greedy,
    /// A uniformly random goal cell each step (the paper's "random actions" baseline).
    Random,
    /// A goal cell sampled from G2's distribution with the map's seeded stream, as in training.
    Sample,
    /// The policy missions and evaluations use by default (see [`Policy::LEARNED`]).
    Learned,
}

impl Policy {
    /// What `learned` means: sampling, as trained. Chosen on the 5,000 held-out validation
    /// maps of the training split (docs/reports/validation-policy-*.json): sampled goals gave
    /// 90.6 / 97.8 / 98.2 % for 1 / 5 / 10 robots, greedy ones 74.0 / 78.3 / 78.6 % — a greedy
    /// robot keeps choosing the same cell and re-observes one patch.
    pub const LEARNED: Policy = Policy::Sample;

    pub(super) fn resolved(self) -> Policy {
        if self == Policy::Learned { Self::LEARNED } else { self }
    }
}

impl std::str::FromStr for Policy {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "learned" => Ok(Policy::Learned),
            "greedy" => Ok(Policy::Greedy),
            "sample" => Ok(Policy::Sample),
            "random" => Ok(Policy::Random),
            other => Err(format!("'{other}' is not learned, greedy, sample or random")),
        }
    }
}

/// Who hears whom.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Comm {
    /// No communication (training phase 1, or a lone robot).
    Off,
    /// In-range neighbours, δ cap, star processors (the paper's method).
    Star,
    /// Every in-range neighbour, no δ cap (gnn-mean, attention).
    #[serde(rename = "in_range")]
    InRange,
    /// Complete-⟨N⟩ baseline: every other robot heard, any range, folded onto the N−1
    /// slots (the paper's complete graph).
    Complete,
    /// Complete-⟨N⟩ baseline hearing only the first N−1 other robots, any range.
    #[serde(rename = "complete_first")]
    CompleteFirst,
}

impl Comm {
    /// How a model with this fusion communicates once communication is on.
    pub fn fused(fusion: FusionKind) -> Comm {
        match fusion {
            FusionKind::Star => Comm::Star,
            FusionKind::Complete => Comm::Complete,
            FusionKind::GnnMean | FusionKind::Attention => Comm::InRange,
        }
    }

    /// How a team model communicates in missions and evaluations (star for a card
    /// without a team brain).
    pub fn of_model(model: &LoadedModel) -> Comm {
        model.card.brain.as_ref().map_or(Comm::Star, |b| Comm::fused(b.fusion))
    }

    /// Whom a Complete-⟨N⟩ robot hears; `None` for the other kinds.
    pub fn complete_hearing(self) -> Option<CompleteHearing> {
        match self {
            Comm::Complete => Some(CompleteHearing::AllOthers),
            Comm::CompleteFirst => Some(CompleteHearing::FirstSlots),
            Comm::Off | Comm::Star | Comm::InRange => None,
        }
    }
}

/// `count` robots, chosen at random, leave the mission at the start of step `step`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Removal {
    pub step: usize,
    pub count: usize,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MissionSettings {
    pub robots: usize,
    pub horizon: usize,
    pub delta: usize,
    pub range: f32,
    pub speed: f32,
    pub view: ViewSpec,
    pub policy: Policy,
    pub comm: Comm,
    pub removals: Vec<Removal>,
    /// How links fail (perfect by default, the paper's assumption).
    #[serde(default, skip_serializing_if = "Links::is_perfect")]
    pub links: Links,
    pub seed: u64,
}

/// One map of a batch: the map as the cameras sample it, its true label, and the key of its
/// random stream.
#[derive(Clone, Copy)]
pub struct MissionMap<'a> {
    pub sensed: &'a SensedMap,
    pub label: usize,
    pub key: u64,
}

impl<'a> MissionMap<'a> {
    /// A batch of `(sensed map, label)` pairs, each keyed by its position in `maps` (its
    /// dataset index when `maps` starts at the split's first map).
    pub fn keyed_by_index(maps: &'a [(SensedMap, usize)]) -> Vec<MissionMap<'a>> {
        maps.iter()
            .enumerate()
            .map(|(k, (sensed, label))| MissionMap {
                sensed,
                label: *label,
                key: k as u64,
            })
            .collect()
    }
}
