//! Buffers an inference step reuses instead of allocating. Why: each step of an evaluation
//! batch allocated and freed some thirty buffers of up to a megabyte (the gates of 512
//! robot rows), and glibc's bookkeeping for them (`_int_malloc`, `unlink_chunk`, `free`),
//! the zero-filling of fresh ones and the page faults of memory handed back to the kernel
//! were 7–8 % of a one-robot evaluation and of an 80-robot mission (docs/PERFORMANCE.md).
//! A [`Scratch`] belongs to one batch (one a thread of its rows) and is dropped with it, so
//! a finished mission or evaluation holds none of it.

/// Free `f32` buffers, at most [`Scratch::KEPT`] of them. A buffer taken from it is an
/// ordinary `Vec`; giving it back (when done) lets a later take reuse its memory.
#[derive(Debug, Default)]
pub struct Scratch {
    free: Vec<Vec<f32>>,
}

impl Scratch {
    /// Buffers kept for reuse: about as many as a step of the star library has free at
    /// once (it uses some fifteen); more would only hold memory (a Complete-⟨N⟩ step's
    /// neighbour rows can be tens of megabytes).
    pub const KEPT: usize = 16;

    /// The free buffer that fits `len` most tightly, if any does.
    fn best_fit(&mut self, len: usize) -> Option<Vec<f32>> {
        let (index, _) = self
            .free
            .iter()
            .enumerate()
            .filter(|(_, v)| v.capacity() >= len)
            .min_by_key(|(_, v)| v.capacity())?;
        Some(self.free.swap_remove(index))
    }

    /// An empty buffer with room for `len` values without reallocating.
    pub fn empty(&mut self, len: usize) -> Vec<f32> {
        match self.best_fit(len) {
            Some(mut v) => {
                v.clear();
                v
            }
            None => Vec::with_capacity(len),
        }
    }

    /// `len` zeros.
    pub fn zeros(&mut self, len: usize) -> Vec<f32> {
        let mut v = self.empty(len);
        v.resize(len, 0.0);
        v
    }

    /// `len` values that the caller overwrites, every one, before reading any: whatever an
    /// earlier user left there (zeros where the buffer grew).
    pub fn to_overwrite(&mut self, len: usize) -> Vec<f32> {
        let mut v = self.best_fit(len).unwrap_or_default();
        if v.len() >= len {
            v.truncate(len);
        } else {
            v.resize(len, 0.0);
        }
        v
    }

    /// Keeps `v` for a later take; when [`Self::KEPT`] are kept already, the smallest goes.
    pub fn give(&mut self, v: Vec<f32>) {
        if v.capacity() == 0 {
            return;
        }
        self.free.push(v);
        if self.free.len() > Self::KEPT {
            let smallest = (0..self.free.len()).min_by_key(|&i| self.free[i].capacity()).expect("not empty");
            self.free.swap_remove(smallest);
        }
    }

    /// Gives back every buffer of `vs`.
    pub fn give_all(&mut self, vs: impl IntoIterator<Item = Vec<f32>>) {
        vs.into_iter().for_each(|v| self.give(v));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_buffer_given_back_is_reused_by_the_next_take_it_fits() {
        let mut s = Scratch::default();
        let mut v = s.empty(1000);
        v.extend((0..1000).map(|i| i as f32));
        let at = v.as_ptr();
        s.give(v);
        let again = s.empty(800);
        assert_eq!(again.as_ptr(), at, "the free buffer was not reused");
        assert!(again.is_empty());
        assert!(s.empty(2000).capacity() >= 2000);
    }

    #[test]
    fn the_tightest_free_buffer_is_taken() {
        let mut s = Scratch::default();
        let (big, small) = (s.empty(4096), s.empty(512));
        let small_at = small.as_ptr();
        s.give_all([big, small]);
        let taken = s.empty(500);
        assert_eq!(taken.as_ptr(), small_at);
    }

    #[test]
    fn zeros_are_zero_and_overwritten_buffers_have_their_length() {
        let mut s = Scratch::default();
        let mut v = s.empty(64);
        v.extend([7.0f32; 64]);
        s.give(v);
        assert_eq!(s.zeros(64), vec![0.0f32; 64]);
        let mut v = s.empty(64);
        v.extend([7.0f32; 64]);
        s.give(v);
        assert_eq!(s.to_overwrite(32).len(), 32);
        assert_eq!(s.to_overwrite(100).len(), 100);
    }

    #[test]
    fn at_most_kept_buffers_are_held_the_smallest_dropped_first() {
        let mut s = Scratch::default();
        for len in 1..=Scratch::KEPT + 10 {
            s.give(Vec::with_capacity(len * 16));
        }
        assert_eq!(s.free.len(), Scratch::KEPT);
        assert!(
            s.free.iter().all(|v| v.capacity() > 10 * 16),
            "a small buffer was kept over a larger one"
        );
    }
}
