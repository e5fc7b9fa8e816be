//! Imperfect radio links, a property of the world: each message a robot would hear is lost
//! independently with probability `drop`; with `late`, what arrives is the neighbour's
//! message of the step before (nothing arrives at t = 0); with `jitter` > 0 each robot's
//! range is scaled each step by a factor drawn uniformly from [1 − jitter, 1 + jitter], and
//! two robots are linked when their distance is within the mean of their two ranges (a
//! symmetric graph, as the δ cap and the stars of eq. 1 expect).
//!
//! The paper assumes perfect links: `Links::default()`. Every draw comes from a stream of its
//! own a map ([`Links::stream`]), so perfect links draw nothing and leave the mission's own
//! stream — the δ cap, the goals, the removals — exactly as it was.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// How a mission's links fail.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct Links {
    /// Probability in [0, 1] that a message is lost, each message independently.
    #[serde(default)]
    #[schema(minimum = 0, maximum = 1)]
    pub drop: f64,
    /// Messages arrive one step late: a robot hears its neighbours' states of the step before.
    #[serde(default)]
    pub late: bool,
    /// Relative range jitter in [0, 1): each robot's range is scaled by U[1 − jitter, 1 + jitter]
    /// each step.
    #[serde(default)]
    #[schema(minimum = 0, exclusive_maximum = 1)]
    pub jitter: f64,
}

/// Salt of the links' stream, so it never coincides with the mission's own.
const LINKS_STREAM: u64 = 0x6C69_6E6B_735F_7631;

impl Links {
    /// The paper's links: every message within range arrives at once.
    pub fn is_perfect(&self) -> bool {
        *self == Links::default()
    }

    /// The links' random stream of the map whose own stream is seeded by `map_seed`.
    pub fn stream(map_seed: u64) -> ChaCha8Rng {
        ChaCha8Rng::seed_from_u64(crate::mix_seed(map_seed, LINKS_STREAM))
    }

    /// Each robot's range this step (`range` for all when there is no jitter: nothing drawn).
    pub fn ranges(&self, range: f32, active: &[bool], rng: &mut ChaCha8Rng) -> Option<Vec<f32>> {
        (self.jitter > 0.0).then(|| {
            active
                .iter()
                .map(|&a| {
                    if a {
                        (range as f64 * (1.0 + self.jitter * (2.0 * rng.r#gen::<f64>() - 1.0))) as f32
                    } else {
                        0.0
                    }
                })
                .collect()
        })
    }

    /// Whether one message arrives at step `t`: never at t = 0 when late (it needs a step
    /// before), else unless lost, one draw when `drop` > 0.
    pub fn arrives(&self, t: usize, rng: &mut ChaCha8Rng) -> bool {
        !(self.late && t == 0) && (self.drop <= 0.0 || rng.r#gen::<f64>() >= self.drop)
    }

    /// Splits `leaves` (whom a robot listens to) into the messages that arrive at step `t`
    /// and those lost ([`Links::arrives`], in leaf order).
    pub fn deliver(&self, t: usize, leaves: Vec<usize>, rng: &mut ChaCha8Rng) -> (Vec<usize>, Vec<usize>) {
        leaves.into_iter().partition(|_| self.arrives(t, rng))
    }

    /// Checks the numbers: the error says which is out of range.
    pub fn check(&self) -> Result<(), String> {
        if !(0.0..=1.0).contains(&self.drop) {
            return Err(format!("links.drop must be in [0, 1], got {}", self.drop));
        }
        if !(0.0..1.0).contains(&self.jitter) {
            return Err(format!("links.jitter must be in [0, 1), got {}", self.jitter));
        }
        Ok(())
    }
}
