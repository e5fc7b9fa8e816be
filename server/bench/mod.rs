//! `mapswarm bench`: the figures of docs/PERFORMANCE.md, measured in this process on the
//! default MNIST model — evaluation throughput (robot-steps/s) at N = 1, 10, 80; the full
//! MNIST test evaluation at N = 10, T = 12; one server-style mission N = 80, T = 15; training
//! steps/s (N = 5, B = 64, T = 12); peak RSS of each; and a matmul microbenchmark giving
//! the backend's attainable FLOP/s, beside the FLOPs the evaluation executes per
//! robot-step (counted as its products run, per N).

use std::path::Path;
use std::time::Instant;

use anyhow::Context;
use burn::prelude::*;

mod peak;
mod report;

pub use report::BenchReport;

use crate::brain::{BrainConfig, FusionKind, HostBrain, HostLinear, LoadedModel, Scratch, load_model};
use crate::eval::{Parallelism, team_accuracy, team_accuracy_with};
use crate::mission::{Comm, Exec, MissionMap, MissionSettings, Policy, run_batch, run_one};
use crate::train::{TrainOptions, TrainingConfig, TrainingDevice, TrainingSettings, train_step};
use crate::world::{Dataset, DatasetSpec, MapImage, MnistDataset, SensedMap, Split};

/// Resets the kernel's peak-RSS mark for this process (Linux ≥ 4.0), after handing the heap
/// that earlier sections freed back to the kernel (the binary keeps freed memory, see
/// [`crate::keep_freed_memory`]), so each section's peak is its own.
fn reset_peak() {
    crate::release_freed_memory();
    let _ = std::fs::write("/proc/self/clear_refs", "5");
}

/// Peak resident set size since the last reset, MB.
pub fn peak_rss_mb() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok())
        })
        .map(|kb| kb / 1024.0)
        .unwrap_or(0.0)
}

/// FLOPs the evaluation path executes per robot-step with `robots` robots: the products
/// and convolutions counted as they run ([`crate::brain::kernels::flops`]) over `maps`, divided by
/// the robot-steps.
pub fn executed_flops_per_robot_step(
    brain: &crate::brain::HostBrain,
    grid: [usize; 2],
    maps: &[(SensedMap, usize)],
    s: &MissionSettings,
    device: &Device,
) -> f64 {
    let (_, flops) = crate::brain::kernels::flops::counted(|| team_accuracy(brain, grid, maps, s, device));
    flops as f64 / (maps.len() * s.robots * s.horizon) as f64
}

/// The sections of `mapswarm bench` (`--only`), in the order they run.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Section {
    Matmul,
    Eval,
    Sweeps,
    Full,
    Mission,
    Train,
    /// Training at N = 5, 20 and 80, star and Complete-⟨N⟩.
    TrainScale,
    /// A robot-step's cost for each fusion (Star, Complete, gnn-mean, attention) at N = 5, 20, 80.
    Fusions,
}

/// The four fusions trained alike on 5 robots (RESULTS.md, "Beyond the paper").
const FUSION_MODELS: [&str; 4] = ["mnist-star4-short", "mnist-complete5-short", "mnist-gnn-mean", "mnist-attention"];

/// Best of 5 products `[n, k] × [k, m]` on `device`, read back, GFLOP/s.
fn matmul_gflops(n: usize, k: usize, m: usize, device: &Device, backend: TrainingDevice) -> f64 {
    let a = Tensor::<2>::random([n, k], burn::tensor::Distribution::Normal(0.0, 1.0), device);
    let b = Tensor::<2>::random([k, m], burn::tensor::Distribution::Normal(0.0, 1.0), device);
    let product = || match backend {
        // cubecl answered a repeated product's `into_data` in 0.3 ms (1024³ on lavapipe,
        // whose product takes ~190 ms), so on its devices the timed value is the product's
        // sum: a read that waits for the product itself.
        TrainingDevice::Wgpu => drop(a.clone().matmul(b.clone()).sum().into_scalar::<f32>()),
        TrainingDevice::Flex | TrainingDevice::Ndarray => drop(a.clone().matmul(b.clone()).into_data()),
    };
    product(); // warm-up
    let mut best = f64::MAX;
    for _ in 0..5 {
        let t = Instant::now();
        product();
        best = best.min(t.elapsed().as_secs_f64());
    }
    2.0 * (n * k * m) as f64 / best / 1e9
}

/// `threads` products of `n × k × m` at once, one a core, each one gemm call into a fresh
/// unzeroed buffer ([`HostLinear::forward`]); GFLOP/s of all
/// of them, best of 5.
fn host_matmul_gflops(n: usize, k: usize, m: usize, threads: usize, device: &Device) -> f64 {
    let layer = HostLinear::new(&burn::nn::LinearConfig::new(k, m).with_bias(false).init(device));
    let x: Vec<f32> = (0..n * k).map(|i| ((i * 7919) % 1000) as f32 / 500.0 - 1.0).collect();
    let round = || {
        let started = Instant::now();
        crate::on_threads((0..threads).collect(), |_| {
            std::hint::black_box(layer.forward(&x, k, n, &mut Scratch::default())[0])
        });
        started.elapsed().as_secs_f64()
    };
    round(); // warm-up
    let best = (0..5).map(|_| round()).fold(f64::MAX, f64::min);
    2.0 * (n * k * m * threads) as f64 / best / 1e9
}

fn settings(model: &LoadedModel, robots: usize, horizon: usize) -> MissionSettings {
    let t = &model.card.team;
    MissionSettings {
        links: Default::default(),
        robots,
        horizon,
        delta: t.delta,
        range: t.range,
        speed: t.speed,
        view: t.view,
        policy: Policy::Learned,
        comm: Comm::of_model(model),
        removals: vec![],
        seed: 0,
    }
}

/// `backend`: where the burn tensors live — the matmul microbenchmark and training (the
/// evaluation and the mission run on host buffers whatever it is).
pub fn run_bench(model_dir: Option<&Path>, quick: bool, backend: TrainingDevice, only: &[Section], out: &Path) -> anyhow::Result<()> {
    let want = |section: Section| only.is_empty() || only.contains(&section);
    let device = backend.device()?;
    let dir = model_dir
        .map(Path::to_path_buf)
        .unwrap_or_else(|| crate::assets::models_dir().join("mnist-star4"));
    let model = load_model(&dir, &device).with_context(|| format!("loading {}", dir.display()))?;
    let brain = model.host().context("bench needs a team model")?;
    let cfg = model.card.brain.clone().expect("team");
    let ds = MnistDataset::open(&crate::assets::assets_dir().join("mnist"), Split::Test)?;
    let maps: Vec<(MapImage, usize)> = (0..ds.len())
        .map(|i| ds.get(i).map(|s| (s.image, s.label)))
        .collect::<Result<_, _>>()?;
    let sensed: Vec<(SensedMap, usize)> = maps.iter().map(|(m, l)| (SensedMap::new(m, model.card.team.view), *l)).collect();
    let bench = Bench {
        model: &model,
        brain,
        cfg: &cfg,
        sensed: &sensed,
        maps: &maps,
        device: &device,
        quick,
        backend,
    };
    let mut r = BenchReport {
        machine: crate::machine::describe(),
        model: model.name.clone(),
        backend: backend.to_string(),
        threads: crate::machine::threads(),
        // the names `--only` takes (clap's, so they cannot drift)
        only: only
            .iter()
            .filter_map(clap::ValueEnum::to_possible_value)
            .map(|v| v.get_name().to_string())
            .collect(),
        ..Default::default()
    };
    let kernel = crate::machine::FmaKernel::detect();
    let iters = if quick { 5_000_000 } else { 50_000_000 };
    r.fma_kernel = kernel.name().into();
    r.fma_peak_gflops = peak::fma_peak_gflops(kernel, r.threads, iters);
    r.fma_peak_gflops_one_core = peak::fma_peak_gflops(kernel, 1, iters);
    eprintln!(
        "FMA peak ({}): {:.1} GFLOP/s on {} threads, {:.1} on one",
        r.fma_kernel, r.fma_peak_gflops, r.threads, r.fma_peak_gflops_one_core
    );
    if want(Section::Matmul) {
        bench.matmul(&mut r)?;
    }
    if want(Section::Eval) {
        bench.eval(&mut r)?;
    }
    if want(Section::Sweeps) {
        bench.sweeps(&mut r)?;
    }
    if want(Section::Full) {
        bench.full(&mut r)?;
    }
    if want(Section::Mission) {
        bench.mission(&mut r)?;
    }
    if want(Section::Train) {
        bench.train(&mut r)?;
    }
    if want(Section::TrainScale) {
        bench.train_scale(&mut r)?;
    }
    if want(Section::Fusions) {
        bench.fusions(&mut r)?;
    }
    r.shares();
    let json = serde_json::to_string_pretty(&r)? + "\n";
    std::fs::write(out, &json).with_context(|| format!("writing {}", out.display()))?;
    println!("{json}");
    Ok(())
}

/// What every section of the bench measures with: the model, its host networks, the MNIST
/// test maps (as images and as the cameras see them), the device.
#[derive(Clone, Copy)]
struct Bench<'a> {
    model: &'a LoadedModel,
    brain: &'a HostBrain,
    cfg: &'a BrainConfig,
    sensed: &'a [(SensedMap, usize)],
    maps: &'a [(MapImage, usize)],
    device: &'a Device,
    quick: bool,
    backend: TrainingDevice,
}

impl Bench<'_> {
    /// gemm's own multi-core peak (its default threading), one core as the binary runs it, and the host engine's product of the model's shape.
    fn matmul(&self, r: &mut BenchReport) -> anyhow::Result<()> {
        let Bench { cfg, device, backend, .. } = *self;
        reset_peak();
        // gemm's own multi-core peak (its default threading), then one core as the binary runs it
        let kept = gemm_common::gemm::get_threading_threshold();
        gemm_common::gemm::set_threading_threshold(gemm_common::gemm::DEFAULT_THREADING_THRESHOLD);
        r.matmul_gflops = matmul_gflops(1024, 1024, 1024, device, backend);
        r.matmul_gflops_model_shape = matmul_gflops(1024, cfg.hidden, 4 * cfg.hidden, device, backend);
        gemm_common::gemm::set_threading_threshold(usize::MAX);
        r.matmul_gflops_one_core = matmul_gflops(1024, 1024, 1024, device, backend);
        gemm_common::gemm::set_threading_threshold(kept);
        r.matmul_gflops_model_shape_host = host_matmul_gflops(1024, cfg.hidden, 4 * cfg.hidden, r.threads, device);
        r.peak_rss_mb.insert("matmul".into(), peak_rss_mb());
        eprintln!(
            "matmul: {:.1} GFLOP/s (1024³, all cores), {:.1} GFLOP/s (1024×{}×{}; {:.1} as the evaluation runs it, one a core), {:.1} GFLOP/s (1024³, one core)",
            r.matmul_gflops,
            r.matmul_gflops_model_shape,
            cfg.hidden,
            4 * cfg.hidden,
            r.matmul_gflops_model_shape_host,
            r.matmul_gflops_one_core
        );
        Ok(())
    }

    /// The evaluation's robot-steps per second at N = 1, 10 and 80, with the FLOPs they execute.
    fn eval(&self, r: &mut BenchReport) -> anyhow::Result<()> {
        let Bench {
            model,
            brain,
            cfg,
            sensed,
            maps,
            device,
            quick,
            ..
        } = *self;
        let grid = cfg.goal_grid;
        for n in [1usize, 10, 80] {
            reset_peak();
            let s = settings(model, n, 12);
            // full batches of the default ~512 robot rows, through the evaluation's own path (all cores)
            let count = ((if quick { 100_000 } else { 600_000 }) / (n * 12)).clamp(1, maps.len());
            let started = Instant::now();
            team_accuracy(brain, grid, &sensed[..count], &s, device);
            let rate = (count * n * 12) as f64 / started.elapsed().as_secs_f64();
            r.eval_robot_steps_per_s.insert(n.to_string(), rate);
            let rows = Parallelism::default().rows_per_batch;
            r.eval_rows_per_batch.insert(n.to_string(), (rows / n).max(1) * n);
            r.peak_rss_mb.insert(format!("eval_n{n}"), peak_rss_mb());
            // The work of the same path, counted on a slice of the same maps (not timed).
            let flops = executed_flops_per_robot_step(brain, grid, &sensed[..count.min(200)], &s, device);
            let gflops = rate * flops / 1e9;
            r.executed_flops_per_robot_step.insert(n.to_string(), flops);
            r.eval_executed_gflops.insert(n.to_string(), gflops);
            if n == 80 {
                let batch = MissionMap::keyed_by_index(&sensed[..12]);
                let hist = run_batch(Exec::infer(brain), grid, &batch, &s, device, None).degree_histogram;
                let total: u64 = hist.iter().sum();
                r.mean_degree_n80 = hist.iter().enumerate().map(|(d, c)| d as f64 * *c as f64).sum::<f64>() / total.max(1) as f64;
                if r.matmul_gflops_model_shape > 0.0 {
                    r.eval_n80_fraction_of_model_shape_matmul = gflops / r.matmul_gflops_model_shape;
                }
                if r.matmul_gflops_model_shape_host > 0.0 {
                    r.eval_n80_fraction_of_model_shape_host_matmul = gflops / r.matmul_gflops_model_shape_host;
                }
            }
            eprintln!(
                "eval N={n}: {rate:.0} robot-steps/s ({count} maps), {:.3} MFLOP executed a robot-step, {gflops:.1} GFLOP/s",
                flops / 1e6
            );
        }
        Ok(())
    }

    /// Each fusion's evaluation robot-steps per second and executed FLOPs a robot-step, at
    /// N = 5, 20 and 80, on the evaluation's own path (all cores).
    fn fusions(&self, r: &mut BenchReport) -> anyhow::Result<()> {
        let (sensed, device) = (self.sensed, self.device);
        for name in FUSION_MODELS {
            let model = load_model(&crate::assets::models_dir().join(name), device)?;
            let brain = model.host().context("a team model")?;
            let grid = model.card.brain.as_ref().expect("team").goal_grid;
            for n in [5usize, 20, 80] {
                let s = settings(&model, n, 12);
                let count = ((if self.quick { 50_000 } else { 300_000 }) / (n * 12)).clamp(1, sensed.len());
                let started = Instant::now();
                team_accuracy(brain, grid, &sensed[..count], &s, device);
                let rate = (count * n * 12) as f64 / started.elapsed().as_secs_f64();
                let flops = executed_flops_per_robot_step(brain, grid, &sensed[..count.min(100)], &s, device);
                eprintln!(
                    "fusion {name} N={n}: {rate:.0} robot-steps/s ({count} maps), {:.3} MFLOP a robot-step",
                    flops / 1e6
                );
                r.fusion_robot_steps_per_s
                    .entry(name.into())
                    .or_default()
                    .insert(n.to_string(), rate);
                r.fusion_flops_per_robot_step
                    .entry(name.into())
                    .or_default()
                    .insert(n.to_string(), flops);
            }
        }
        Ok(())
    }

    /// The alternatives: batch size and thread count, on the evaluation's own path.
    fn sweeps(&self, r: &mut BenchReport) -> anyhow::Result<()> {
        let Bench {
            model,
            brain,
            cfg,
            sensed,
            device,
            quick,
            ..
        } = *self;
        let grid = cfg.goal_grid;
        let sweep_maps = &sensed[..if quick { 500 } else { 3000 }];
        let s10 = settings(model, 10, 12);
        let rate_of = |par: Parallelism| {
            let started = Instant::now();
            team_accuracy_with(brain, grid, sweep_maps, &s10, device, par);
            (sweep_maps.len() * 10 * 12) as f64 / started.elapsed().as_secs_f64()
        };
        for rows in [128usize, 256, 512, 1024, 4096] {
            let rate = rate_of(Parallelism {
                rows_per_batch: rows,
                ..Parallelism::default()
            });
            eprintln!("eval N=10, {rows} rows a batch: {rate:.0} robot-steps/s");
            r.eval_n10_by_rows_per_batch.insert(rows.to_string(), rate);
        }
        for threads in 1..=r.threads.max(2) {
            let rate = rate_of(Parallelism {
                threads,
                ..Parallelism::default()
            });
            eprintln!("eval N=10, {threads} thread(s): {rate:.0} robot-steps/s");
            r.eval_n10_by_threads.insert(threads.to_string(), rate);
        }
        Ok(())
    }

    /// The whole test split at N = 10, T = 12.
    fn full(&self, r: &mut BenchReport) -> anyhow::Result<()> {
        let Bench {
            model,
            brain,
            cfg,
            sensed,
            device,
            quick,
            ..
        } = *self;
        let grid = cfg.goal_grid;
        reset_peak();
        let full = if quick { &sensed[..2000] } else { sensed };
        let started = Instant::now();
        r.eval_full_test_n10_t12_accuracy = team_accuracy(brain, grid, full, &settings(model, 10, 12), device);
        r.eval_full_test_n10_t12_s = started.elapsed().as_secs_f64();
        r.peak_rss_mb.insert("eval_full_test_n10".into(), peak_rss_mb());
        eprintln!(
            "full test N=10 T=12 ({} maps): {:.2} s, accuracy {:.2}%",
            full.len(),
            r.eval_full_test_n10_t12_s,
            r.eval_full_test_n10_t12_accuracy
        );
        Ok(())
    }

    /// One mission of 80 robots, T = 15, as the server runs it (the median of 21).
    fn mission(&self, r: &mut BenchReport) -> anyhow::Result<()> {
        let Bench {
            model,
            brain,
            cfg,
            maps,
            device,
            quick,
            ..
        } = *self;
        let grid = cfg.goal_grid;
        reset_peak();
        let s = settings(model, 80, 15);
        let mut times = Vec::new();
        for (k, (img, label)) in maps.iter().enumerate().take(if quick { 5 } else { 21 }) {
            let started = Instant::now();
            let mut steps_json = 0usize;
            run_one(brain, grid, img, Some(*label), k as u64, &s, device, &mut |step| {
                steps_json += serde_json::to_string(step).map(|j| j.len()).unwrap_or(0);
                true
            });
            times.push(started.elapsed().as_secs_f64() * 1000.0);
        }
        times.sort_by(|a, b| a.partial_cmp(b).unwrap());
        r.mission_n80_t15_ms = times[times.len() / 2];
        r.peak_rss_mb.insert("mission_n80_t15".into(), peak_rss_mb());
        eprintln!("mission N=80 T=15 (median of {}): {:.1} ms", times.len(), r.mission_n80_t15_ms);
        Ok(())
    }

    /// Training robot-steps per second at N = 5, 20 and 80 for both fusions (a fresh network
    /// of the model's widths, Complete-⟨N⟩ with N−1 slots), ~320 robot rows a step.
    fn train_scale(&self, r: &mut BenchReport) -> anyhow::Result<()> {
        let Bench {
            model,
            cfg,
            sensed,
            device,
            ..
        } = *self;
        let ad = device.clone().autodiff();
        let steps = if self.quick { 1 } else { 3 };
        for fusion in [FusionKind::Star, FusionKind::Complete] {
            let name = if fusion == FusionKind::Star { "star" } else { "complete" };
            for n in [5usize, 20, 80] {
                let team = BrainConfig {
                    fusion,
                    complete_slots: n - 1,
                    ..cfg.clone()
                };
                let mut brain = team.init(&ad);
                let mut optim = TrainingConfig::default_optimizer().init();
                let opts = self.train_options(fusion, n, 2);
                let mut ts = settings(model, n, 12);
                ts.policy = Policy::Sample;
                ts.comm = Comm::fused(fusion);
                let batch = MissionMap::keyed_by_index(&sensed[..(320 / n).max(1)]);
                // two warm-ups: the first training of a process also grows its heap
                for _ in 0..2 {
                    train_step(&mut brain, &mut optim, &opts, &batch, &ts, &ad);
                }
                let started = Instant::now();
                for _ in 0..steps {
                    train_step(&mut brain, &mut optim, &opts, &batch, &ts, &ad);
                }
                let seconds = started.elapsed().as_secs_f64() / steps as f64;
                let (_, flops) = crate::brain::kernels::flops::counted(|| train_step(&mut brain, &mut optim, &opts, &batch, &ts, &ad));
                let rate = (batch.len() * n * 12) as f64 / seconds;
                let gflops = flops as f64 / seconds / 1e9;
                eprintln!(
                    "training {name} N={n} ({} maps): {rate:.0} robot-steps/s, {gflops:.1} GFLOP/s",
                    batch.len()
                );
                r.train_robot_steps_per_s
                    .entry(name.into())
                    .or_default()
                    .insert(n.to_string(), rate);
                r.train_executed_gflops_by_team
                    .entry(name.into())
                    .or_default()
                    .insert(n.to_string(), gflops);
            }
        }
        Ok(())
    }

    /// A bench training's options: `n` robots, the model's δ, one epoch of phase 2.
    fn train_options(&self, fusion: FusionKind, n: usize, shards: usize) -> TrainOptions {
        let mut train = TrainingSettings::new(&DatasetSpec::Mnist, n);
        train.delta = self.cfg.delta;
        train.fusion = fusion;
        train.training = TrainingConfig::new().with_epochs(1).with_phase1_epochs(0);
        train.validation = 0;
        TrainOptions {
            dataset: DatasetSpec::Mnist,
            out: std::env::temp_dir(),
            settings: train,
            resume: false,
            until_epoch: None,
            time_limit_s: None,
            stop_at_validation: None,
            shards,
            device: self.backend,
            command: String::new(),
        }
    }

    /// Training steps per second (N = 5, B = 64, T = 12) on 1 and 2 shards, and the FLOPs of a step.
    fn train(&self, r: &mut BenchReport) -> anyhow::Result<()> {
        let Bench {
            model,
            cfg,
            sensed,
            device,
            quick,
            ..
        } = *self;
        reset_peak();
        let ad = device.clone().autodiff();
        let mut train_brain = cfg.init(&ad);
        let mut optim = TrainingConfig::default_optimizer().init();
        let opts = self.train_options(cfg.fusion, 5, 2);
        let mut ts = settings(model, 5, 12);
        ts.policy = Policy::Sample;
        let batch = MissionMap::keyed_by_index(&sensed[..64]);
        let n_steps = if quick { 3 } else { 10 };
        // the default (2 shards) last, so the peak memory is its own
        for shards in [1usize, 2] {
            reset_peak();
            let opts = TrainOptions { shards, ..opts.clone() };
            train_step(&mut train_brain, &mut optim, &opts, &batch, &ts, &ad); // warm-up
            let started = Instant::now();
            for _ in 0..n_steps {
                train_step(&mut train_brain, &mut optim, &opts, &batch, &ts, &ad);
            }
            let rate = n_steps as f64 / started.elapsed().as_secs_f64();
            eprintln!("training (N=5, B=64, T=12), {shards} shard(s): {rate:.2} steps/s");
            r.train_steps_per_s_by_shards.insert(shards.to_string(), rate);
            r.train_steps_per_s = rate;
        }
        // The work of one more step (the same for any shard count), counted, not timed.
        let (_, flops) = crate::brain::kernels::flops::counted(|| train_step(&mut train_brain, &mut optim, &opts, &batch, &ts, &ad));
        r.train_executed_flops_per_step = flops as f64;
        r.train_executed_gflops = flops as f64 * r.train_steps_per_s / 1e9;
        eprintln!(
            "training: {:.3} GFLOP executed a step, {:.1} GFLOP/s",
            flops as f64 / 1e9,
            r.train_executed_gflops
        );
        r.peak_rss_mb.insert("train".into(), peak_rss_mb());
        Ok(())
    }
}
