//! mapswarm — a team of simulated robots that classifies a map together, each robot seeing
//! only a small patch of it and talking only to its neighbours (Liu et al., "Distributed Map
//! Classification using Local Observations").
//!
//! Data flows one way (see `ARCHITECTURE.md`): a [`world::Dataset`] gives maps, the
//! [`mission`] loop (Algorithm 2 of the paper) moves robots in a [`world`] and asks the
//! [`brain`] for beliefs and goals, and yields one [`mission::Step`] per time step. Training,
//! evaluation, recording, the REST API and the dashboard are consumers of that one loop.

pub mod api;
pub mod assets;
pub mod bench;
pub mod brain;
pub mod eval;
pub mod jobs;
pub mod machine;
pub mod mission;
pub mod record;
pub mod store;
pub mod train;
pub mod world;

/// Keeps freed buffers in the process heap. burn allocates a fresh buffer for most tensor
/// ops; glibc hands large ones back to the kernel when they are freed (and trims the heap),
/// so every step of a mission paid the page faults again: ~15 % of an evaluation
/// (docs/PERFORMANCE.md). Called first thing by the `mapswarm` binary; results do not
/// depend on it.
pub fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only sets allocator parameters; it is called before any thread starts.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 256 << 20);
        // One heap arena a core, not glibc's eight: a server's many short-lived threads
        // (the blocking pool, job workers) each took an arena of their own, and the free
        // pages scattered over them stayed resident after the jobs ended (30 missions at
        // a time: 125 → 139 MiB from 30 to 120 finished; with a core's arena, 81 → 83).
        let cores = std::thread::available_parallelism().map_or(2, |n| n.get());
        libc::mallopt(libc::M_ARENA_MAX, cores.clamp(1, 64) as i32);
    }
}

/// Hands the heap's free pages back to the kernel: what [`keep_freed_memory`] keeps during
/// a run, released once it is over (a finished job, a bench section), so resident memory is
/// what is still in use.
pub fn release_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: malloc_trim only returns free heap pages to the kernel.
    unsafe {
        libc::malloc_trim(0);
    }
}

/// Keeps each matrix multiply on the thread that calls it. gemm (burn-flex's matmul) splits
/// a product over rayon's threads from 48·48·256 multiply-adds, with a barrier per depth
/// block; at our sizes (≤ ~1,300 rows × 512) that costs more than it gains, and it competes
/// with mapswarm's own parallelism (evaluation threads, training shards). Measured on the
/// 2-core machine (docs/PERFORMANCE.md): a mission N = 80 41 → 35 ms, training 2.7 → 5.0
/// steps/s on one shard, evaluation +20 %. Results do not depend on it (a product's rows are
/// computed the same way on one thread or several). Called first thing by the binary; the
/// bench's matmul microbenchmark lifts it to measure gemm's own multi-core peak.
pub fn one_core_matmuls() {
    gemm_common::gemm::set_threading_threshold(usize::MAX);
}

/// Runs `f` on each item — the first on this thread, each other on a scoped thread of its
/// own — and returns the results in order. Training's shards (tens of milliseconds each)
/// run through it; a thread's start (~20 µs) is lost in them. This and
/// [`brain::host::Crew`] are the two ways mapswarm runs in parallel: whole pieces of work
/// here (and in the evaluation's per-core batches, `std::thread::scope` too), and in a crew
/// the parts of one mission step, a few hundred microseconds each, which only threads that
/// stay awake can take without a wake-up's cost.
pub fn on_threads<I: Send, R: Send>(items: Vec<I>, f: impl Fn(I) -> R + Sync + Send) -> Vec<R> {
    let mut items = items.into_iter();
    let Some(first) = items.next() else { return Vec::new() };
    let f = &f;
    std::thread::scope(|scope| {
        let rest: Vec<_> = items.map(|item| scope.spawn(move || f(item))).collect();
        let mut out = vec![f(first)];
        out.extend(
            rest.into_iter()
                .map(|h| h.join().unwrap_or_else(|panic| std::panic::resume_unwind(panic))),
        );
        out
    })
}

/// Mixes a seed with a stream key (SplitMix64), so that every map of every mission gets its
/// own independent random stream whatever batch it runs in.
pub fn mix_seed(seed: u64, key: u64) -> u64 {
    let mut z = seed ^ key.wrapping_mul(0x9E37_79B9_7F4A_7C15).wrapping_add(0x632B_E59B_D9B4_E019);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}
