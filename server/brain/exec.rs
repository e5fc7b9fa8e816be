//! Which [`Mind`] a batch runs on: training's burn modules or the host engine, and over how
//! many threads a step's rows are split.

use burn::prelude::*;
use std::ops::Range;

use super::Brain;
use super::host::{HostBrain, HostMind, with_crew};
use super::learning::LearningMind;
use super::mind::Mind;

/// Which networks a batch runs on.
#[derive(Clone, Copy)]
pub enum Exec<'a> {
    /// Keep the tensors the losses need (the brain must be on an autodiff device).
    Train(&'a Brain),
    /// Inference on host buffers ([`HostBrain`]), each step's rows split over up to
    /// `threads` threads (never fewer than [`Exec::MIN_ROWS_PER_THREAD`] rows each). Every
    /// row's arithmetic is the same whatever the split, so the results are too.
    Infer { brain: &'a HostBrain, threads: usize },
}

impl<'a> Exec<'a> {
    /// Below this a thread costs more than its rows.
    pub const MIN_ROWS_PER_THREAD: usize = 32;

    /// Inference on the calling thread: the evaluation runs one batch per core itself.
    pub fn infer(brain: &'a HostBrain) -> Exec<'a> {
        Exec::Infer { brain, threads: 1 }
    }

    /// One mission on all cores (the server, the CLI).
    pub fn all_cores(brain: &'a HostBrain) -> Exec<'a> {
        Exec::Infer {
            brain,
            threads: crate::machine::threads(),
        }
    }

    /// Consecutive row ranges, one a thread.
    fn parts(self, rows: usize) -> Vec<Range<usize>> {
        let threads = match self {
            Exec::Train(_) => 1,
            Exec::Infer { threads, .. } => threads.min(rows / Self::MIN_ROWS_PER_THREAD).max(1),
        };
        let per = rows.div_ceil(threads).max(1);
        (0..threads).map(|k| (k * per).min(rows)..((k + 1) * per).min(rows)).collect()
    }

    /// Runs `f` with the mind of a batch of `rows` robots (the host engine's threads awake
    /// for as long as it runs).
    pub fn with_mind<R>(self, rows: usize, device: &Device, f: impl FnOnce(&mut dyn Mind) -> R) -> R {
        match self {
            Exec::Train(brain) => f(&mut LearningMind::new(brain, device)),
            Exec::Infer { brain, .. } => {
                let parts = self.parts(rows);
                with_crew(parts.len() - 1, |crew| f(&mut HostMind::new(brain, parts, crew)))
            }
        }
    }
}
