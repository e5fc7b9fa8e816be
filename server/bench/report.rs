//! What `mapswarm bench` writes to `bench.json`: every figure of every section that ran,
//! and each executed figure as a share of the two ceilings measured in the same run.

use std::collections::BTreeMap;

use serde::Serialize;

#[derive(Serialize, Default)]
pub struct BenchReport {
    pub machine: String,
    pub model: String,
    pub backend: String,
    pub eval_robot_steps_per_s: BTreeMap<String, f64>,
    pub eval_rows_per_batch: BTreeMap<String, usize>,
    pub eval_full_test_n10_t12_s: f64,
    pub eval_full_test_n10_t12_accuracy: f64,
    pub mission_n80_t15_ms: f64,
    pub train_steps_per_s: f64,
    /// FLOPs one training step executes: every product of its forward and backward passes
    /// (`brain::kernels::flops`, dense layers; a convolution's backward is not counted).
    pub train_executed_flops_per_step: f64,
    /// Executed FLOPs per second of training at the default shards, GFLOP/s.
    pub train_executed_gflops: f64,
    pub matmul_gflops: f64,
    pub matmul_gflops_model_shape: f64,
    /// The 1024³ product on one core (how the binary runs every product, see
    /// [`crate::one_core_matmuls`]).
    pub matmul_gflops_one_core: f64,
    /// FLOPs the evaluation executes per robot-step, by N: its products and convolutions
    /// counted as they run (`brain::kernels::flops`), not a formula.
    pub executed_flops_per_robot_step: BTreeMap<String, f64>,
    /// Executed FLOPs per second of the evaluation, GFLOP/s, by N.
    pub eval_executed_gflops: BTreeMap<String, f64>,
    /// Mean star degree seen at N = 80 (to read the N = 80 figure against FLOPs).
    pub mean_degree_n80: f64,
    /// N = 80: executed GFLOP/s over a product of the model's own shape (1024 × hidden ×
    /// 4·hidden) on all cores.
    pub eval_n80_fraction_of_model_shape_matmul: f64,
    /// The model-shape product as the evaluation runs its products: one gemm call a core
    /// on host buffers (`HostLinear`), every core at once.
    pub matmul_gflops_model_shape_host: f64,
    /// N = 80: executed GFLOP/s over [`Self::matmul_gflops_model_shape_host`] (burn's
    /// tensor matmul above also pays an allocation and a copy of its output).
    pub eval_n80_fraction_of_model_shape_host_matmul: f64,
    pub peak_rss_mb: BTreeMap<String, f64>,
    pub threads: usize,
    /// Evaluation N = 10 robot-steps/s by robot rows per batch (all cores).
    pub eval_n10_by_rows_per_batch: BTreeMap<String, f64>,
    /// Evaluation N = 10 robot-steps/s by evaluation threads (the default rows a batch).
    pub eval_n10_by_threads: BTreeMap<String, f64>,
    /// Training steps/s by `train --shards` (the default is 2).
    pub train_steps_per_s_by_shards: BTreeMap<String, f64>,
    /// The sections run (`--only`); empty = all.
    pub only: Vec<String>,
    /// The FMA loop that measured the ceiling: avx512, avx2 or scalar.
    pub fma_kernel: String,
    /// FP32 fused multiply-adds on registers on every core at once, GFLOP/s: the ceiling
    /// (measured in every run, whatever `--only` says).
    pub fma_peak_gflops: f64,
    pub fma_peak_gflops_one_core: f64,
    /// Each evaluation's executed GFLOP/s over the FMA peak, by N.
    pub eval_share_of_fma_peak: BTreeMap<String, f64>,
    /// Each evaluation's executed GFLOP/s over the 1024³ matmul on all cores, by N (when
    /// the matmul section ran).
    pub eval_share_of_matmul: BTreeMap<String, f64>,
    pub train_share_of_fma_peak: f64,
    pub train_share_of_matmul: f64,
    /// Training robot-steps per second (2 shards, T = 12, ~320 robot rows a step: 64 maps at
    /// N = 5, 16 at 20, 4 at 80), by fusion ("star", "complete") and N.
    pub train_robot_steps_per_s: BTreeMap<String, BTreeMap<String, f64>>,
    /// The FLOPs those steps execute a second, GFLOP/s, by fusion and N.
    pub train_executed_gflops_by_team: BTreeMap<String, BTreeMap<String, f64>>,
    /// Those GFLOP/s over the FMA peak, by fusion and N.
    pub train_share_of_fma_peak_by_team: BTreeMap<String, BTreeMap<String, f64>>,
    /// What a robot-step of each fusion costs at inference (the four models trained alike on
    /// 5 robots), by model and N: evaluation robot-steps per second on all cores.
    pub fusion_robot_steps_per_s: BTreeMap<String, BTreeMap<String, f64>>,
    /// The FLOPs those robot-steps execute, each, by model and N.
    pub fusion_flops_per_robot_step: BTreeMap<String, BTreeMap<String, f64>>,
}

impl BenchReport {
    /// The executed figures as shares of the two ceilings measured in this run.
    pub(super) fn shares(&mut self) {
        let share = |x: f64, of: f64| if of > 0.0 { x / of } else { 0.0 };
        for (n, g) in &self.eval_executed_gflops {
            self.eval_share_of_fma_peak.insert(n.clone(), share(*g, self.fma_peak_gflops));
            self.eval_share_of_matmul.insert(n.clone(), share(*g, self.matmul_gflops));
        }
        self.train_share_of_fma_peak = share(self.train_executed_gflops, self.fma_peak_gflops);
        for (fusion, by_n) in &self.train_executed_gflops_by_team {
            let shares = by_n.iter().map(|(n, g)| (n.clone(), share(*g, self.fma_peak_gflops))).collect();
            self.train_share_of_fma_peak_by_team.insert(fusion.clone(), shares);
        }
        self.train_share_of_matmul = share(self.train_executed_gflops, self.matmul_gflops);
    }
}
