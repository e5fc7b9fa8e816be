//! The hand-written kernels under both of the brain's paths: the LSTM's vectorized
//! activations and state update (`fastmath`, called by training's ops and by the host
//! engine alike, so both compute the same bits), training's burn backend extensions for
//! the gates (`activations`), the cells over (listener, neighbour) pairs of Complete-⟨N⟩
//! and the star (`pairs`, the kernels behind one of those ops) and the linear layers
//! (`dense`), and the FLOP counter (`flops`, a leaf every product reports to).

pub mod activations;
pub mod dense;
pub mod fastmath;
pub mod flops;
pub mod pairs;
