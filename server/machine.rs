//! The machine a figure was measured on, as the records name it: a training card's
//! `machines` ([`crate::brain::TrainingRecord`]), `bench.json`'s `machine`. Build machines
//! differ from one session to the next (AVX2 and AVX-512 parts, 2–3× apart), so a training
//! time or a throughput means little without the machine beside it.

/// "AMD EPYC (avx512, 2 threads)": the CPU's model name, its widest FP32 FMA, and the threads
/// this process may use.
pub fn describe() -> String {
    format!("{} ({}, {} threads)", cpu_name(), FmaKernel::detect().name(), threads())
}

/// The threads this process may run at once (its CPU affinity), at least 1.
pub fn threads() -> usize {
    std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)
}

/// The first `model name` of `/proc/cpuinfo`.
fn cpu_name() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())
        })
        .unwrap_or_else(|| "unknown CPU".into())
}

/// The widest FP32 fused multiply-add the CPU has (the bench's peak loop runs on it).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FmaKernel {
    Avx512,
    Avx2,
    /// No vector FMA detected: `f32::mul_add` chains.
    Scalar,
}

impl FmaKernel {
    pub fn detect() -> Self {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f") {
                return FmaKernel::Avx512;
            }
            if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
                return FmaKernel::Avx2;
            }
        }
        FmaKernel::Scalar
    }

    pub fn name(self) -> &'static str {
        match self {
            FmaKernel::Avx512 => "avx512",
            FmaKernel::Avx2 => "avx2",
            FmaKernel::Scalar => "scalar",
        }
    }
}

/// What a resumed run's card names the legs trained before machines were recorded.
pub const UNRECORDED_LEGS: &str = "earlier legs: not recorded";

/// The machines of a run resumed here after legs on `earlier`: those, then this one if it
/// is not among them. Legs from a card that recorded none are named [`UNRECORDED_LEGS`].
pub fn resumed_here(mut earlier: Vec<String>) -> Vec<String> {
    if earlier.is_empty() {
        earlier.push(UNRECORDED_LEGS.into());
    }
    let this = describe();
    if !earlier.contains(&this) {
        earlier.push(this);
    }
    earlier
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_resumed_run_names_each_machine_once_in_order() {
        let older = "Older CPU (avx2, 2 threads)".to_string();
        let twice = resumed_here(resumed_here(vec![older.clone()]));
        assert_eq!(twice, [older, describe()]);
    }

    #[test]
    fn a_run_resumed_from_an_unrecorded_card_does_not_claim_its_earlier_legs() {
        assert_eq!(resumed_here(vec![]), [UNRECORDED_LEGS.to_string(), describe()]);
    }

    #[test]
    fn the_description_names_the_fma_width_and_threads() {
        let d = describe();
        assert!(
            d.contains(FmaKernel::detect().name()) && d.ends_with(&format!("{} threads)", threads())),
            "{d}"
        );
    }
}
