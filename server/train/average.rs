//! Polyak averaging of the weights: an exponential moving average over optimizer steps,
//! `ā ← d·ā + (1 − d)·w` after every step (`--weight-average d`). Late in a run the steps
//! bounce around a minimum more than they descend into it; their average sits nearer its
//! middle than any one of them. Validation scores the average, and the model folder keeps
//! it; the checkpoint holds both, so `--resume` goes on with the same average.

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::prelude::*;

use crate::brain::Brain;

/// The running average of a team's weights, a plain (gradient-free) copy of the brain.
pub struct WeightAverage {
    decay: f64,
    brain: Brain,
}

impl WeightAverage {
    /// An average that starts at `start` (the live weights, or a checkpointed average).
    pub fn new(decay: f64, start: &Brain) -> WeightAverage {
        WeightAverage {
            decay,
            brain: start.valid(),
        }
    }

    /// After an optimizer step: moves the average towards the live weights `live`.
    pub fn update(&mut self, live: &Brain) {
        let mut values = ParamValues(Vec::new());
        live.valid().visit(&mut values);
        let mut blend = Blend {
            live: values.0.into_iter(),
            decay: self.decay,
        };
        self.brain = self.brain.clone().map(&mut blend);
        debug_assert!(
            blend.live.next().is_none(),
            "the average and the live brain have the same parameters"
        );
    }

    /// The averaged weights.
    pub fn brain(&self) -> &Brain {
        &self.brain
    }
}

/// Every float parameter's value, flattened, in the order the module visits them.
struct ParamValues(Vec<Tensor<1>>);

impl ModuleVisitor for ParamValues {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let value = param.val();
        let n = value.shape().num_elements();
        self.0.push(value.reshape([n]));
    }
}

/// Maps each parameter of the average to `d·ā + (1 − d)·w`, taking `w` in visiting order.
struct Blend {
    live: std::vec::IntoIter<Tensor<1>>,
    decay: f64,
}

impl ModuleMapper for Blend {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let live = self
            .live
            .next()
            .expect("the live brain has a value for every parameter of the average");
        let decay = self.decay;
        param.map(|avg| {
            let shape = avg.shape();
            avg.mul_scalar(decay).add(live.reshape(shape).mul_scalar(1.0 - decay))
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::brain::{BrainConfig, FusionKind};

    fn first_weight(brain: &Brain) -> Vec<f32> {
        let mut values = ParamValues(Vec::new());
        brain.visit(&mut values);
        values.0[0].clone().into_data().try_to_vec::<f32>().unwrap()
    }

    #[test]
    fn average_moves_by_one_minus_decay_towards_the_live_weights() {
        let device = Device::default();
        let cfg = BrainConfig::new(4, 1, 10, 4, [7, 7], FusionKind::Star);
        let (start, live) = (cfg.init(&device), cfg.init(&device));
        let mut average = WeightAverage::new(0.75, &start);
        average.update(&live);
        let (a, s, l) = (first_weight(average.brain()), first_weight(&start), first_weight(&live));
        assert_ne!(s, l, "two initialisations differ");
        for ((a, s), l) in a.iter().zip(&s).zip(&l) {
            assert!((a - (0.75 * s + 0.25 * l)).abs() < 1e-6, "{a} vs 0.75·{s} + 0.25·{l}");
        }
    }
}
