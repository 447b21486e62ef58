//! The CPU backends against each other: the bundled network and one training step on burn-flex
//! (the default) equal burn-ndarray's within stated tolerances; a batch run in parts (both
//! cores, `Compute::parallel_parts`) equals one pass; `OPGP_CPU_BACKEND` names a backend or is
//! refused.
//!
//! Why tolerances and not equality: flex's matrix products (gemm, SIMD and FMA, blocked) and
//! its transcendental functions round differently from ndarray's; every value is compared
//! against the scale of what it is (probabilities, metres, logits, weights).

use std::path::Path;

use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::AdamWConfig;
use burn::tensor::activation::sigmoid;
use burn::tensor::{Device, Tensor};
use opgp::compute::{Compute, CpuBackend};
use opgp::eval::{BUNDLED_MODEL, NetworkStage1, Stage1};
use opgp::features::{FeatureConfig, Sample, build_sample};
use opgp::model::batching::{host_input, training_batch};
use opgp::model::{Opgp, OpgpOutput, opgp_loss};
use opgp::womd::ReaderOptions;
use opgp::womd::tfrecord::read_scenarios;

use crate::common::rng::rng_lock;

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

/// The first `n` samples (anchor step 10) of the bundled smoke shard.
fn bundled_samples(n: usize) -> Vec<Sample> {
    let path = root().join("assets/data/val/synth-00000-of-00001.tfrecord");
    let scenarios = read_scenarios(path, ReaderOptions::default()).expect("bundled shard");
    let cfg = FeatureConfig::opgp();
    let out: Vec<Sample> =
        scenarios.iter().filter_map(|s| build_sample(s, &cfg, 10).ok()).take(n).collect();
    assert_eq!(out.len(), n, "{n} bundled samples");
    out
}

/// The largest |a − b| over two equally long slices.
fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).fold(0.0f32, |m, (x, y)| m.max((x - y).abs()))
}

fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().expect("f32 tensor")
}

/// (occupancy probabilities, flow, plans, scores) of a forward pass, on the host.
fn outputs(out: OpgpOutput) -> [Vec<f32>; 4] {
    let plan = out.plan.expect("a planning head");
    [
        values(sigmoid(out.occupancy)),
        values(out.flow.expect("a flow head")),
        values(plan.plans),
        values(plan.scores),
    ]
}

fn flex() -> Device {
    CpuBackend::Flex.device()
}

fn ndarray() -> Device {
    CpuBackend::Ndarray.device()
}

/// The bundled network on 4 bundled samples: flex's outputs equal ndarray's. Measured
/// differences are ~1e-6 (probabilities), ~1e-5 (flow cells, plan metres, score logits); the
/// bounds leave 10-100x room and are far below anything a metric could see (a probability
/// threshold step is 0.1, a plan is scored in metres).
#[test]
fn bundled_network_on_flex_equals_ndarray() {
    let samples = bundled_samples(4);
    let refs: Vec<&Sample> = samples.iter().collect();
    let run = |device: Device| {
        let (model, cfg) =
            opgp::train::load_run(&root().join(BUNDLED_MODEL), &device).expect("bundled model");
        let input = host_input(&refs, &cfg.input)
            .expect("batch")
            .to_tensors(&cfg, &device)
            .expect("tensors");
        outputs(model.forward(&input))
    };
    let (f, n) = (run(flex()), run(ndarray()));
    let names = ["occupancy", "flow", "plans", "scores"];
    let tol = [1e-4, 1e-3, 1e-3, 1e-3];
    for i in 0..4 {
        let d = max_diff(&f[i], &n[i]);
        eprintln!("{}: max |flex - ndarray| = {d:e}", names[i]);
        assert!(d <= tol[i], "{}: flex and ndarray differ by {d} (> {})", names[i], tol[i]);
    }
    // Not a vacuous comparison: the network says different things about different cells.
    let spread = f[0].iter().fold(0.0f32, |m, &p| m.max(p));
    assert!(spread > 0.5, "the most confident cell has p = {spread}");
}

/// Every parameter value of a module, in visiting order.
fn flat_params(model: &Opgp) -> Vec<f32> {
    struct Flat(Vec<f32>);
    impl ModuleVisitor for Flat {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            self.0.extend(values(param.val()));
        }
    }
    let mut v = Flat(Vec::new());
    model.visit(&mut v);
    v.0
}

/// Every gradient value of `model`'s parameters, in visiting order.
fn flat_grads(model: &Opgp, grads: &burn::optim::GradientsParams) -> Vec<f32> {
    struct Flat<'a>(&'a burn::optim::GradientsParams, Vec<f32>);
    impl ModuleVisitor for Flat<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if let Some(g) = self.0.get::<D>(param.id) {
                self.1.extend(values(g));
            }
        }
    }
    let mut v = Flat(grads, Vec::new());
    model.visit(&mut v);
    v.1
}

/// One training step of the tiny network from the same weights on 3 bundled samples: the
/// loss terms, the gradients and the AdamW update on flex equal ndarray's. Tolerances: loss
/// terms 1e-4 relative; gradients 1e-3 of the largest and their norm 1e-3 relative (measured
/// 2e-4 both: the focal loss sums ~10^5 cells in f32, in another order). The
/// first AdamW step moves every weight by about ±lr whatever its gradient's size, so a
/// gradient that rounds across zero flips its weight's step: the updated weights are bounded
/// by one step (lr) each, and 95 % of them by 1e-6 (measured 98 %).
#[test]
fn one_training_step_on_flex_equals_ndarray() {
    let _rng = rng_lock();
    let cfg = crate::train::tiny();
    let samples = bundled_samples(3);
    let refs: Vec<&Sample> = samples.iter().collect();
    let batch = training_batch(&refs, &cfg.input).expect("batch");
    let nd = ndarray().autodiff();
    nd.seed(11);
    let start = Opgp::new(&cfg, &nd).expect("tiny network");
    let weights = flat_params(&start);
    let lr = 1e-3;
    let step = |device: Device| {
        let ad = device.autodiff();
        // `fork` moves the weights and keeps them trainable on the new device.
        let model = start.clone().fork(&ad);
        assert_eq!(flat_params(&model), weights, "both start from the same weights");
        let (g, _) =
            opgp::train::batch_gradients(&model, &cfg, &batch, std::slice::from_ref(&ad), 0)
                .expect("gradients");
        let grads = flat_grads(&model, &g);
        let mut opt = AdamWConfig::new().with_weight_decay(cfg.train.weight_decay as f32).init();
        let s = opgp::train::train_step(model, &mut opt, &cfg, &batch, &[ad], 0, lr)
            .expect("a training step");
        (s.terms, s.grad_norm, grads, flat_params(&s.model))
    };
    let (tf, nf, gf, wf) = step(flex());
    let (tn, nn, gn, wn) = step(ndarray());
    for (a, b) in tf.iter().zip(&tn) {
        assert!((a - b).abs() <= 1e-4 * b.abs().max(1.0), "loss terms {tf:?} vs {tn:?}");
    }
    assert!((nf - nn).abs() <= 1e-3 * nn.max(1.0), "gradient norm {nf} vs {nn}");
    let scale = gn.iter().fold(0.0f32, |m, g| m.max(g.abs()));
    let dg = max_diff(&gf, &gn);
    assert!(scale > 0.0 && dg <= 1e-3 * scale, "gradients differ by {dg} (largest {scale})");
    let moved = max_diff(&wn, &weights);
    let dw = max_diff(&wf, &wn);
    let close = wf.iter().zip(&wn).filter(|(a, b)| (*a - *b).abs() <= 1e-6).count();
    eprintln!(
        "gradients: max diff {dg:e} of {scale:e}; weights moved up to {moved:e}, differ up to \
         {dw:e}, {close} of {} within 1e-6",
        wf.len()
    );
    assert!(moved > 0.5 * lr as f32, "the step moved the weights ({moved})");
    assert!(dw <= 1.01 * lr as f32, "updated weights differ by {dw} (more than a step)");
    assert!(close * 100 >= 95 * wf.len(), "{close} of {} weights within 1e-6", wf.len());
}

/// `NetworkStage1::in_parts`: the bundled network on 5 samples cut into 2 parts (3 + 2, as
/// `opgp eval` runs it on two cores) gives one pass's outputs, in order. Each sample's outputs
/// do not depend on the others; only gemm's blocking may round differently (measured: equal
/// bit for bit here; the bound allows float rounding).
#[test]
fn a_batch_in_parts_equals_one_pass() {
    let samples = bundled_samples(5);
    let load = || NetworkStage1::load(&root().join(BUNDLED_MODEL), flex()).expect("model");
    let one = load().predict(&samples).expect("one pass");
    let parts = load().in_parts(2).predict(&samples).expect("two parts");
    assert_eq!((one.modes, one.height, one.width), (parts.modes, parts.height, parts.width));
    assert!(max_diff(&one.occupancy, &parts.occupancy) <= 1e-6);
    assert!(max_diff(&one.flow, &parts.flow) <= 1e-5);
    assert!(max_diff(&one.scores, &parts.scores) <= 1e-5);
    let flat =
        |p: &[opgp::eval::stage1::Plan]| p.iter().flatten().flatten().copied().collect::<Vec<_>>();
    assert!(max_diff(&flat(&one.plans), &flat(&parts.plans)) <= 1e-5);
    // In order: sample 3's occupancy (the second part's first) is its own, not sample 0's.
    let n = one.occupancy_len();
    assert!(max_diff(&one.occupancy[3 * n..4 * n], &one.occupancy[..n]) > 0.01);
    let occ = load().in_parts(2).predict_occupancy(&samples).expect("occupancy in parts");
    assert!(max_diff(&occ, &one.occupancy) <= 1e-6);
}

/// A training step's loss on a batch in parts (the CPU's data-parallel replicas) is the
/// whole batch's: with each part normalised by the whole batch's denominators the parts' loss
/// terms add up to the one-pass terms for every term, the flow and plan terms included, on
/// samples with different numbers of positive cells.
#[test]
fn parts_normalised_by_the_whole_batch_add_up_to_its_loss() {
    let _rng = rng_lock();
    let mut cfg = crate::train::tiny();
    cfg.loss.occupancy_normalisation = opgp::model::OccupancyNormalisation::Positives;
    let samples = bundled_samples(3);
    let refs: Vec<&Sample> = samples.iter().collect();
    let batch = training_batch(&refs, &cfg.input).expect("batch");
    let device = flex();
    device.seed(5);
    let model = Opgp::new(&cfg, &device).expect("tiny network");
    let loss_of = |b: &opgp::model::HostBatch, den: Option<&opgp::model::LossDenominators>| {
        let out = model.forward(&b.input.to_tensors(&cfg, &device).expect("inputs"));
        let t = b.targets.to_tensors(&cfg, &device).expect("targets");
        match den {
            Some(d) => opgp::model::opgp_loss_with(&out, &t, &cfg.loss, d).values(),
            None => opgp_loss(&out, &t, &cfg.loss).values(),
        }
    };
    let whole = loss_of(&batch, None);
    let den = opgp::model::LossDenominators::of(
        &batch.targets.to_tensors(&cfg, &device).expect("targets"),
        &cfg.loss,
    );
    let (a, b) = (batch.slice(0..2), batch.slice(2..3));
    let (la, lb) = (loss_of(&a, Some(&den)), loss_of(&b, Some(&den)));
    for i in 0..5 {
        let sum = la[i] + lb[i];
        assert!(
            (sum - whole[i]).abs() <= 1e-5 * whole[i].abs().max(1.0),
            "term {i}: {la:?} + {lb:?} vs {whole:?}"
        );
    }
    // Each part on its own denominators is not the whole (what the old share scaling missed).
    let (oa, ob) = (loss_of(&a, None), loss_of(&b, None));
    let scaled = oa[1] * 2.0 / 3.0 + ob[1] / 3.0;
    assert!(
        (scaled - whole[1]).abs() > 1e-4 * whole[1].abs(),
        "occupancy {scaled} vs {}",
        whole[1]
    );
}

/// `OPGP_CPU_BACKEND` values: either backend in any case, anything else refused naming the
/// valid ones; flex is the default and what `Compute::cpu` uses.
#[test]
fn cpu_backend_names() {
    assert_eq!("flex".parse::<CpuBackend>(), Ok(CpuBackend::Flex));
    assert_eq!(" NdArray ".parse::<CpuBackend>(), Ok(CpuBackend::Ndarray));
    let e = "cuda".parse::<CpuBackend>().expect_err("not a CPU backend");
    assert!(e.contains("flex") && e.contains("ndarray") && e.contains("cuda"), "{e}");
    assert_eq!(CpuBackend::default(), CpuBackend::Flex);
    assert!(matches!(Compute::cpu(), Compute::Cpu(CpuBackend::Flex)));
    assert!(Compute::cpu().describe().contains("burn-flex"));
    assert_eq!(Compute::Cpu(CpuBackend::Ndarray).parallel_parts(), 1);
    assert!(Compute::cpu().parallel_parts() >= 1);
}

/// `model::part_ranges`, against its definition for every small case: contiguous, in order,
/// covering `0..n` exactly, at most `parts` (and at most `n`) parts, all of one length
/// `⌈n / parts⌉` but the last, none for an empty batch.
#[test]
fn part_ranges_cover_the_batch_in_order() {
    use opgp::model::part_ranges;
    assert_eq!(part_ranges(5, 2), vec![0..3, 3..5]);
    assert_eq!(part_ranges(1, 4), vec![0..1]);
    assert!(part_ranges(0, 2).is_empty());
    for n in 0..24 {
        for parts in 0..7 {
            let r = part_ranges(n, parts);
            let flat: Vec<usize> = r.iter().cloned().flatten().collect();
            assert_eq!(flat, (0..n).collect::<Vec<_>>(), "n {n}, parts {parts}");
            assert!(r.len() <= parts.max(1) && r.len() <= n, "n {n}, parts {parts}: {r:?}");
            let per = n.div_ceil(parts.clamp(1, n.max(1)));
            assert!(r.iter().rev().skip(1).all(|x| x.len() == per), "n {n}, parts {parts}: {r:?}");
        }
    }
}
