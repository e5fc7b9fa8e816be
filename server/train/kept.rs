//! Which epoch a run leaves in its model folder ([`KeptEpoch`]): the last, or the best on
//! the validation maps. The choice is made on validation maps only, epoch by epoch as the
//! run goes, so what a run ships needs no one watching it; the checkpoint beside it always
//! holds the last epoch, which `--resume` goes on from.

use std::path::Path;

use super::EpochStats;
use crate::brain::{KeptEpoch, ModelCard, ModelError, Net, TrainingRecord, WEIGHTS_FILE, read_card, save_card, save_model};

/// An epoch's validation: what decides whether it replaces the kept one.
#[derive(Clone, Debug, PartialEq)]
pub struct Scored {
    /// 1-based, as in training.csv.
    pub epoch: usize,
    pub phase: usize,
    pub accuracy: f64,
    pub by_robots: Vec<(usize, f64)>,
}

impl Scored {
    pub fn of(stats: &EpochStats) -> Scored {
        Scored {
            epoch: stats.epoch,
            phase: stats.phase,
            accuracy: stats.validation_accuracy,
            by_robots: stats.validation_by_robots.clone(),
        }
    }

    /// The epoch a model folder holds, read off its card; `None` when the folder has no
    /// weights yet (a run resumed from a checkpoint alone keeps its next epoch whatever it is).
    pub fn kept_in(out: &Path) -> Option<Scored> {
        if !out.join(WEIGHTS_FILE).is_file() {
            return None;
        }
        let r = read_card(out).ok()?.training;
        let epoch = r.kept_epoch.unwrap_or(r.epochs_done);
        Some(Scored {
            epoch,
            phase: if epoch <= r.phase1_epochs { 1 } else { 2 },
            accuracy: r.validation_accuracy?,
            by_robots: r.validation_by_robots,
        })
    }

    /// Whether this epoch replaces `kept` in the model folder. Under [`KeptEpoch::Best`] a
    /// tie keeps the earlier epoch, and a later phase beats any accuracy of an earlier one.
    pub fn replaces(&self, kept: Option<&Scored>, keep: KeptEpoch) -> bool {
        match (keep, kept) {
            (KeptEpoch::Last, _) | (KeptEpoch::Best, None) => true,
            (KeptEpoch::Best, Some(k)) => (self.phase, self.accuracy) > (k.phase, k.accuracy),
        }
    }
}

/// The model folder's card: the run so far (`run`: its epochs, seconds and settings) with
/// the validation of the epoch whose weights the folder holds (`run`'s own before any epoch).
pub fn kept_card(run: &ModelCard, kept: Option<&Scored>) -> ModelCard {
    let mut card = run.clone();
    let Some(kept) = kept else { return card };
    let r: &mut TrainingRecord = &mut card.training;
    r.kept_epoch = Some(kept.epoch);
    r.validation_accuracy = Some(kept.accuracy);
    r.validation_by_robots = kept.by_robots.clone();
    card
}

/// After an epoch scored `scored`: writes its weights into `out` when it replaces the kept
/// epoch, and the card (the run's totals) either way. `net` is asked for only when needed.
pub fn keep_epoch(
    out: &Path,
    run: &ModelCard,
    scored: Scored,
    kept: &mut Option<Scored>,
    keep: KeptEpoch,
    net: impl FnOnce() -> Net,
) -> Result<(), ModelError> {
    let replaces = scored.replaces(kept.as_ref(), keep);
    if replaces {
        *kept = Some(scored);
    }
    let card = kept_card(run, kept.as_ref());
    if replaces {
        save_model(out, &card, &net())
    } else {
        save_card(out, &card)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scored(epoch: usize, phase: usize, accuracy: f64) -> Scored {
        Scored {
            epoch,
            phase,
            accuracy,
            by_robots: vec![],
        }
    }

    #[test]
    fn best_keeps_the_higher_validation_and_the_earlier_of_a_tie() {
        let kept = scored(4, 2, 97.0);
        assert!(scored(5, 2, 97.5).replaces(Some(&kept), KeptEpoch::Best));
        assert!(!scored(5, 2, 96.0).replaces(Some(&kept), KeptEpoch::Best));
        assert!(!scored(5, 2, 97.0).replaces(Some(&kept), KeptEpoch::Best));
        assert!(!scored(5, 2, f64::NAN).replaces(Some(&kept), KeptEpoch::Best));
        assert!(scored(5, 2, 10.0).replaces(None, KeptEpoch::Best));
    }

    #[test]
    fn a_phase_one_score_scored_without_communication_never_beats_phase_two() {
        let phase1 = scored(3, 1, 99.0);
        assert!(scored(4, 2, 80.0).replaces(Some(&phase1), KeptEpoch::Best));
        assert!(!scored(5, 1, 99.5).replaces(Some(&scored(4, 2, 80.0)), KeptEpoch::Best));
    }

    #[test]
    fn last_always_replaces() {
        assert!(scored(5, 2, 1.0).replaces(Some(&scored(4, 2, 99.0)), KeptEpoch::Last));
    }
}
