//! Tests of the whole network: Table 1 shapes and parameter count, the fused kernels against a
//! stock-candle reference, finite-difference gradients in f64, the training step and target
//! updates; and the fixtures (frames, tiny networks, batches) the other files' tests share.
//! All nets but the 128x128 shape check are tiny.

use super::forward::dueling_q;
use super::loss::{advantage_learning, td_targets};
use super::*;
use crate::agent::AdamConfig;
use crate::pipeline::config::LossKind;
use candle_core::{DType, Device, Tensor};
use rand::Rng;

/// `n` random frames as `cfg` reads them; with the previous action as an input, frame `i`'s
/// previous action is `i % (actions + 1)`, the last value standing for none.
pub(super) fn frames(cfg: &NetConfig, n: usize, seed: u64) -> Vec<Vec<u8>> {
    let mut rng = crate::rng::episode_rng(seed, "agent-test-frames", 0);
    (0..n)
        .map(|i| {
            let rgb = (0..cfg.pixel_len())
                .map(|_| (rng.next_u32() >> 24) as u8)
                .collect();
            let k = i % (cfg.actions + 1);
            let previous = (k < cfg.actions).then_some(k);
            crate::agent::observation::observation(rgb, previous, cfg.previous_action)
        })
        .collect()
}

pub(super) fn refs(f: &[Vec<u8>]) -> Vec<&[u8]> {
    f.iter().map(Vec::as_slice).collect()
}

pub(super) fn tiny(resolution: usize) -> NetConfig {
    NetConfig {
        resolution,
        channels: [2, 3, 4],
        dense: [5, 4],
        actions: 3,
        dropout: 0.5,
        precision: Default::default(),
        dueling: false,
        previous_action: false,
    }
}

pub(super) fn values(t: &Tensor) -> Vec<f64> {
    t.to_dtype(DType::F64)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f64>()
        .unwrap()
}

/// The same network written with stock candle ops (NCHW `conv2d`, broadcast bias, `relu`,
/// pooling as trim + reshape + max, `matmul`), recording every layer's per-sample output shape.
fn reference_forward(
    net: &QNet,
    frames: &Tensor,
    masks: &[Tensor],
    shapes: &mut Vec<(String, Vec<usize>)>,
) -> Tensor {
    let p = |i: usize| net.parameters()[i].as_tensor().clone();
    let dtype = p(0).dtype();
    let n = frames.dim(0).unwrap();
    let hwc = |t: &Tensor| {
        let d = t.dims();
        vec![d[2], d[3], d[1]]
    };
    shapes.push(("input".into(), frames.dims()[1..].to_vec()));
    let mut h = (frames.to_dtype(dtype).unwrap() / 255.0)
        .unwrap()
        .permute((0, 3, 1, 2))
        .unwrap()
        .contiguous()
        .unwrap();
    for l in 0..3 {
        let w = p(2 * l)
            .permute((3, 2, 0, 1))
            .unwrap()
            .contiguous()
            .unwrap();
        let c = w.dim(0).unwrap();
        h = h
            .conv2d(&w, 1, 1, 1, 1)
            .unwrap()
            .broadcast_add(&p(2 * l + 1).reshape((1, c, 1, 1)).unwrap())
            .unwrap();
        shapes.push((format!("conv{}", l + 1), hwc(&h)));
        h = h.relu().unwrap();
        let (hh, ww) = (h.dim(2).unwrap() / 2, h.dim(3).unwrap() / 2);
        h = h
            .narrow(2, 0, 2 * hh)
            .unwrap()
            .narrow(3, 0, 2 * ww)
            .unwrap();
        h = h
            .reshape((n, c, hh, 2, ww, 2))
            .unwrap()
            .max(5)
            .unwrap()
            .max(3)
            .unwrap();
        shapes.push((format!("pool{}", l + 1), hwc(&h)));
    }
    h = h.permute((0, 2, 3, 1)).unwrap().flatten_from(1).unwrap();
    shapes.push(("flatten".into(), h.dims()[1..].to_vec()));
    for l in 0..3 {
        h = h
            .matmul(&p(6 + 2 * l))
            .unwrap()
            .broadcast_add(&p(7 + 2 * l))
            .unwrap();
        if l < 2 {
            h = h.relu().unwrap();
            shapes.push((format!("dense{}", l + 1), h.dims()[1..].to_vec()));
            if let Some(m) = masks.get(l) {
                h = h.mul(m).unwrap();
            }
            shapes.push((format!("dropout{}", l + 1), h.dims()[1..].to_vec()));
        }
    }
    shapes.push(("output".into(), h.dims()[1..].to_vec()));
    h
}

#[test]
fn paper_network_matches_table_1() {
    let cfg = NetConfig::paper(4);
    assert_eq!(cfg.param_count(), 8_515_524);
    let want: Vec<(&str, Vec<usize>, usize)> = vec![
        ("input", vec![128, 128, 3], 0),
        ("conv1", vec![128, 128, 32], 896),
        ("pool1", vec![64, 64, 32], 0),
        ("conv2", vec![64, 64, 64], 18_496),
        ("pool2", vec![32, 32, 64], 0),
        ("conv3", vec![32, 32, 128], 73_856),
        ("pool3", vec![16, 16, 128], 0),
        ("flatten", vec![32_768], 0),
        ("dense1", vec![256], 8_388_864),
        ("dropout1", vec![256], 0),
        ("dense2", vec![128], 32_896),
        ("dropout2", vec![128], 0),
        ("output", vec![4], 516),
    ];
    let layers = cfg.layers();
    let got: Vec<(&str, Vec<usize>, usize)> = layers
        .iter()
        .map(|l| (l.name.as_str(), l.output.clone(), l.params))
        .collect();
    assert_eq!(got, want);

    // The built network has those parameters, and a real forward (stock candle ops, batch 1)
    // produces exactly those shapes, with the fused network giving the same Q-values.
    let net = QNet::new(cfg.clone(), 7).unwrap();
    assert_eq!(net.param_count(), 8_515_524);
    let f = frames(&cfg, 1, 1);
    let x = net.frames_tensor(&refs(&f)).unwrap();
    let mut shapes = Vec::new();
    let q_ref = values(&reference_forward(&net, &x, &[], &mut shapes));
    let traced: Vec<(&str, Vec<usize>)> = shapes
        .iter()
        .map(|(n, s)| (n.as_str(), s.clone()))
        .collect();
    let table: Vec<(&str, Vec<usize>)> = want.iter().map(|(n, s, _)| (*n, s.clone())).collect();
    assert_eq!(traced, table);
    let q = net.q_values(&refs(&f)).unwrap();
    assert_eq!(q.len(), 1);
    assert_eq!(q[0].len(), 4);
    for (a, b) in q[0].iter().zip(&q_ref) {
        assert!((*a as f64 - b).abs() < 1e-4 * (1.0 + b.abs()), "{a} vs {b}");
    }
}

#[test]
fn a_dueling_head_adds_the_state_value_output_and_centres_the_advantages() {
    let cfg = NetConfig {
        dueling: true,
        previous_action: false,
        ..NetConfig::paper(4)
    };
    // One more output (the state value) on the 128-wide last hidden layer.
    assert_eq!(cfg.param_count(), 8_515_524 + 128 + 1);
    assert_eq!(cfg.layers().last().unwrap().params, 516 + 129);
    let head = Tensor::from_vec(
        vec![
            1.0f32, 2.0, 3.0, 6.0, 10.0, /* */ 0.0, 0.0, 0.0, 4.0, -1.0,
        ],
        (2, 5),
        &Device::Cpu,
    )
    .unwrap();
    let q = values(&dueling_q(&head, 4).unwrap());
    // Row 1: mean advantage 3, value 10; row 2: mean 1, value -1.
    assert_eq!(q, vec![8.0, 9.0, 10.0, 13.0, -2.0, -2.0, -2.0, 2.0]);
    let tiny_dueling = NetConfig {
        dueling: true,
        previous_action: false,
        ..tiny(8)
    };
    let net = QNet::new(tiny_dueling.clone(), 1).unwrap();
    let q = net.q_values(&refs(&frames(&tiny_dueling, 2, 3))).unwrap();
    assert_eq!(q.len(), 2);
    assert_eq!(q[0].len(), 3);
}

#[test]
fn presets_keep_the_shape() {
    let p64 = NetConfig::preset64(4);
    assert_eq!(p64.param_count(), 2_224_068); // bench/torch_net.py --resolution 64
    assert_eq!(p64.flat_features(), 8 * 8 * 128);
    // Odd sizes floor at each pooling, as PyTorch: 84 -> 42 -> 21 -> 10.
    let p84 = NetConfig {
        resolution: 84,
        ..NetConfig::paper(4)
    };
    assert_eq!(p84.flat_features(), 10 * 10 * 128);
    assert!(NetConfig {
        resolution: 4,
        ..tiny(8)
    }
    .validate()
    .is_err());
    assert!(NetConfig {
        dropout: 1.0,
        ..tiny(8)
    }
    .validate()
    .is_err());
    assert!(NetConfig {
        channels: [2, 0, 4],
        ..tiny(8)
    }
    .validate()
    .is_err());
}

/// Runs the fused network and the stock-candle reference on the same batch and dropout masks
/// and checks the Q-values and every parameter's gradient of the Huber TD loss agree to `tol`
/// (relative to the largest reference value of each tensor).
fn check_against_reference(cfg: &NetConfig, dtype: DType, n: usize, tol: f64) {
    let net = QNet::with_dtype(cfg.clone(), 3, dtype).unwrap();
    let f = frames(cfg, n, 2);
    let x = net.frames_tensor(&refs(&f)).unwrap();
    let mut rng = crate::rng::episode_rng(5, "agent-test-dropout", 0);
    let masks = net.dropout_masks(n, &mut rng).unwrap();
    let a = cfg.actions;
    let actions: Vec<usize> = (0..n).map(|i| i % a).collect();
    let y: Vec<f64> = (0..n).map(|i| [2.0, -0.3, 0.05][i % 3]).collect();

    let (loss, q) = net
        .loss_graph(&x, None, &actions, &y, &masks, LossKind::Huber)
        .unwrap();
    let q_ref = reference_forward(&net, &x, &masks, &mut Vec::new());
    let (qv, qr) = (values(&q), values(&q_ref));
    let qscale = qr.iter().map(|v| v.abs()).fold(1e-12, f64::max);
    for (u, v) in qv.iter().zip(&qr) {
        assert!(
            (u - v).abs() <= tol * qscale,
            "forward {u} vs {v} ({cfg:?})"
        );
    }
    let grads = loss.backward().unwrap();
    let onehot: Vec<f64> = (0..n * a)
        .map(|k| if k % a == actions[k / a] { 1.0 } else { 0.0 })
        .collect();
    let onehot = Tensor::from_vec(onehot, (n, a), &Device::Cpu)
        .unwrap()
        .to_dtype(dtype)
        .unwrap();
    let yt = Tensor::from_vec(y.clone(), n, &Device::Cpu)
        .unwrap()
        .to_dtype(dtype)
        .unwrap();
    let d = q_ref
        .mul(&onehot)
        .unwrap()
        .sum(1)
        .unwrap()
        .sub(&yt)
        .unwrap();
    let ad = d.abs().unwrap();
    let c = ad.minimum(1.0).unwrap();
    let ref_loss = (c.sqr().unwrap().affine(0.5, 0.0).unwrap() + ad.sub(&c).unwrap())
        .unwrap()
        .mean_all()
        .unwrap();
    let ref_grads = ref_loss.backward().unwrap();
    for (name, p) in net.param_names().iter().zip(net.parameters()) {
        let g = values(grads.get(p.as_tensor()).unwrap());
        let r = values(ref_grads.get(p.as_tensor()).unwrap());
        let scale = r.iter().map(|v| v.abs()).fold(1e-12, f64::max);
        assert!(
            scale > 1e-9,
            "{name}: zero reference gradient, the check would be vacuous"
        );
        for (u, v) in g.iter().zip(&r) {
            assert!(
                (u - v).abs() <= tol * scale,
                "{name} ({cfg:?}, {dtype:?}): {u} vs {v}"
            );
        }
    }
}

/// Fused forward and backward against the stock-candle reference, in f64 (the portable
/// im2col + gemm kernels), on sizes that exercise odd pooling (10 -> 5 -> 2 -> 1 and
/// 12 -> 6 -> 3 -> 1), multi-image gradient groups (batch 9) and dropout.
#[test]
fn fused_ops_match_the_candle_reference_forward_and_backward() {
    check_against_reference(&tiny(10), DType::F64, 9, 1e-10);
    check_against_reference(&tiny(12), DType::F64, 3, 1e-10);
}

/// The same in f32 with widths that take the AVX-512 paths where the CPU has them (direct
/// first layer for 3 -> 32 channels, vector pooling for multiples of 16), including a batch
/// smaller than the pool (band-split forward) and the latency path of the dense layers.
#[test]
fn f32_kernels_match_the_candle_reference() {
    let cfg = NetConfig {
        resolution: 10,
        channels: [32, 32, 32],
        dense: [64, 16],
        actions: 3,
        dropout: 0.5,
        precision: Default::default(),
        dueling: false,
        previous_action: false,
    };
    check_against_reference(&cfg, DType::F32, 9, 2e-4);
    check_against_reference(&cfg, DType::F32, 1, 2e-4);
    let wide = NetConfig {
        resolution: 16,
        channels: [32, 16, 48],
        ..cfg
    };
    check_against_reference(&wide, DType::F32, 4, 2e-4);
}

/// Central finite differences of the whole network's TD loss (Huber and MSE, with dropout) with
/// respect to every parameter, in f64, against the analytic gradient.
#[test]
fn whole_network_gradient_matches_finite_differences() {
    gradient_matches_finite_differences(tiny(10));
}

#[test]
fn dueling_network_gradient_matches_finite_differences() {
    gradient_matches_finite_differences(NetConfig {
        dueling: true,
        previous_action: false,
        ..tiny(10)
    });
}

#[test]
fn previous_action_network_gradient_matches_finite_differences() {
    gradient_matches_finite_differences(NetConfig {
        previous_action: true,
        ..tiny(10)
    });
}

#[test]
fn the_previous_action_is_an_input_of_one_byte_after_the_pixels() {
    let cfg = NetConfig {
        previous_action: true,
        ..tiny(16)
    };
    // Table 1's network gains one weight per action and first dense unit.
    let paper = NetConfig {
        previous_action: true,
        ..NetConfig::paper(4)
    };
    assert_eq!(paper.param_count(), 8_515_524 + 4 * 256);
    assert_eq!(
        QNet::new(paper, 1).unwrap().param_count(),
        8_515_524 + 4 * 256
    );
    let net = QNet::new(cfg.clone(), 4).unwrap();
    let pixels = frames(&tiny(16), 1, 5).remove(0);
    let with = |b: u8| {
        let mut f = pixels.clone();
        f.push(b);
        f
    };
    let q = |f: &[u8]| net.q_values(&[f]).unwrap().remove(0);
    // The byte changes the values: each action differs from none and from the others.
    let none = q(&with(NO_PREVIOUS_ACTION));
    let by_action: Vec<Vec<f32>> = (0..3u8).map(|a| q(&with(a))).collect();
    for (a, v) in by_action.iter().enumerate() {
        assert_ne!(v, &none, "{a}");
    }
    assert_ne!(by_action[0], by_action[1]);
    // A frame without the byte, or with an action the network does not have, is refused.
    assert!(net.q_values(&[&pixels]).is_err());
    assert!(net.q_values(&[&with(3)]).is_err());
    // A pixels-only network refuses the byte.
    assert!(QNet::new(tiny(16), 4)
        .unwrap()
        .q_values(&[&with(0)])
        .is_err());
}

fn gradient_matches_finite_differences(cfg: NetConfig) {
    let net = QNet::with_dtype(cfg.clone(), 3, DType::F64).unwrap();
    let f = frames(&cfg, 3, 2);
    let (x, prev) = net.inputs(&refs(&f)).unwrap();
    let prev = prev.as_ref();
    let mut rng = crate::rng::episode_rng(9, "agent-test-dropout", 0);
    let masks = net.dropout_masks(3, &mut rng).unwrap();
    let actions = [0usize, 2, 1];
    let y = [2.0, -0.3, 0.05];
    let eps = 1e-6;
    let mut worst: f64 = 0.0;
    for kind in [LossKind::Huber, LossKind::Mse] {
        let loss_of = |net: &QNet| -> f64 {
            net.loss_graph(&x, prev, &actions, &y, &masks, kind)
                .unwrap()
                .0
                .to_scalar::<f64>()
                .unwrap()
        };
        let (loss, _) = net
            .loss_graph(&x, prev, &actions, &y, &masks, kind)
            .unwrap();
        let grads = loss.backward().unwrap();
        for (name, p) in net.param_names().iter().zip(net.parameters()) {
            let analytic = values(grads.get(p.as_tensor()).unwrap());
            let base = values(p.as_tensor());
            let mut numeric = vec![0.0; base.len()];
            for j in 0..base.len() {
                let mut v = base.clone();
                v[j] = base[j] + eps;
                p.set(&Tensor::from_vec(v.clone(), p.shape(), &Device::Cpu).unwrap())
                    .unwrap();
                let up = loss_of(&net);
                v[j] = base[j] - eps;
                p.set(&Tensor::from_vec(v, p.shape(), &Device::Cpu).unwrap())
                    .unwrap();
                let down = loss_of(&net);
                numeric[j] = (up - down) / (2.0 * eps);
            }
            p.set(&Tensor::from_vec(base, p.shape(), &Device::Cpu).unwrap())
                .unwrap();
            let diff: f64 = analytic
                .iter()
                .zip(&numeric)
                .map(|(a, b)| (a - b).powi(2))
                .sum::<f64>()
                .sqrt();
            let norm = analytic
                .iter()
                .map(|a| a * a)
                .sum::<f64>()
                .sqrt()
                .max(numeric.iter().map(|a| a * a).sum::<f64>().sqrt());
            assert!(
                norm > 0.0,
                "{name}: zero gradient, the check would be vacuous"
            );
            let rel = diff / norm;
            worst = worst.max(rel);
            assert!(rel < 1e-6, "{name} ({kind:?}): relative error {rel:e}");
        }
    }
    eprintln!("finite-difference check: worst relative error {worst:e}");
}

pub(super) fn batch<'a>(states: &'a [Vec<u8>], next: &'a [Vec<u8>], actions: usize) -> Batch<'a> {
    let n = states.len();
    Batch {
        states: refs(states),
        actions: (0..n).map(|i| (i * 7 + 1) % actions).collect(),
        rewards: (0..n)
            .map(|i| if i % 3 == 0 { 1.0 } else { -0.1 })
            .collect(),
        next_states: refs(next),
        dones: (0..n).map(|i| i % 4 == 3).collect(),
        steps: Vec::new(),
        gamma: 0.9,
        loss: LossKind::Huber,
        double_dqn: false,
        advantage_learning: 0.0,
        max_grad_norm: None,
        expert: Vec::new(),
        margin: None,
    }
}

pub(super) fn flat_params(net: &QNet) -> Vec<f64> {
    net.parameters()
        .iter()
        .flat_map(|p| values(p.as_tensor()))
        .collect()
}

#[test]
fn training_step_is_deterministic_and_learns() {
    let cfg = NetConfig {
        dropout: 0.0,
        ..tiny(16)
    };
    let s = frames(&cfg, 8, 20);
    let ns = frames(&cfg, 8, 21);
    let b = batch(&s, &ns, cfg.actions);
    let run = |steps: usize| {
        let mut online = QNet::new(cfg.clone(), 4).unwrap();
        let mut target = QNet::new(cfg.clone(), 99).unwrap();
        target.copy_from(&online).unwrap();
        let mut opt = online
            .adam(AdamConfig {
                lr: 1e-2,
                ..AdamConfig::default()
            })
            .unwrap();
        let mut rng = crate::rng::episode_rng(1, "agent-test-train", 0);
        let stats: Vec<crate::agent::net::StepStats> = (0..steps)
            .map(|_| online.train_step(&target, &b, &mut opt, &mut rng).unwrap())
            .collect();
        (stats, flat_params(&online), flat_params(&target))
    };
    let (s1, p1, t1) = run(60);
    let (s2, p2, _) = run(60);
    assert_eq!(s1, s2);
    assert_eq!(p1, p2);
    // The target network was not touched by the online updates (copy_from is a deep copy).
    assert_eq!(t1, flat_params(&QNet::new(cfg.clone(), 4).unwrap()));
    assert!(
        s1[59].loss < 0.2 * s1[0].loss,
        "loss {} -> {}",
        s1[0].loss,
        s1[59].loss
    );
    assert!(s1
        .iter()
        .all(|s| s.loss.is_finite() && s.mean_max_q.is_finite()));
}

#[test]
fn gradient_clipping_rescales_the_first_moment_to_the_limit() {
    let cfg = NetConfig {
        dropout: 0.0,
        ..tiny(8)
    };
    let s = frames(&cfg, 4, 40);
    let ns = frames(&cfg, 4, 41);
    let step = |clip: Option<f64>| {
        let mut b = batch(&s, &ns, cfg.actions);
        b.max_grad_norm = clip;
        let mut online = QNet::new(cfg.clone(), 5).unwrap();
        let target = QNet::new(cfg.clone(), 5).unwrap();
        let mut opt = online.adam(AdamConfig::default()).unwrap();
        let mut rng = crate::rng::episode_rng(1, "agent-test-clip", 0);
        let st = online.train_step(&target, &b, &mut opt, &mut rng).unwrap();
        // After one step m = (1 - beta1) g: the moments hold the (clipped) gradient.
        let g: Vec<f64> = opt
            .moments()
            .0
            .iter()
            .flatten()
            .map(|&m| m as f64 / 0.1)
            .collect();
        (st.grad_norm as f64, g)
    };
    let (norm, g) = step(None);
    let l2 = |v: &[f64]| v.iter().map(|x| x * x).sum::<f64>().sqrt();
    assert!(norm > 0.0);
    assert!((l2(&g) - norm).abs() < 1e-3 * norm, "{} vs {norm}", l2(&g));
    // A generous limit changes nothing; a tight one brings the norm down to it.
    let (_, loose) = step(Some(norm * 2.0));
    assert_eq!(loose, g);
    let limit = norm / 4.0;
    let (before, tight) = step(Some(limit));
    assert_eq!(before, norm, "the reported norm is the one before clipping");
    assert!((l2(&tight) - limit).abs() < 1e-3 * limit, "{}", l2(&tight));
    // Invalid limits are refused.
    let mut b = batch(&s, &ns, cfg.actions);
    b.max_grad_norm = Some(0.0);
    let mut online = QNet::new(cfg.clone(), 5).unwrap();
    let target = QNet::new(cfg.clone(), 5).unwrap();
    let mut opt = online.adam(AdamConfig::default()).unwrap();
    let mut rng = crate::rng::episode_rng(1, "agent-test-clip", 0);
    assert!(online.train_step(&target, &b, &mut opt, &mut rng).is_err());
}

#[test]
fn double_dqn_mse_and_dropout_steps_run() {
    let cfg = tiny(8);
    let s = frames(&cfg, 4, 30);
    let ns = frames(&cfg, 4, 31);
    let mut b = batch(&s, &ns, cfg.actions);
    b.double_dqn = true;
    b.loss = LossKind::Mse;
    let mut online = QNet::new(cfg.clone(), 1).unwrap();
    let target = QNet::new(cfg.clone(), 2).unwrap();
    let mut opt = online.adam(AdamConfig::default()).unwrap();
    let mut rng = crate::rng::episode_rng(1, "agent-test-train", 0);
    let before = flat_params(&online);
    let st = online.train_step(&target, &b, &mut opt, &mut rng).unwrap();
    assert!(st.loss.is_finite() && st.loss > 0.0);
    assert_eq!(opt.steps(), 1);
    assert_ne!(before, flat_params(&online));
    // Bad batches are refused before anything runs.
    let mut bad = b.clone();
    bad.actions[0] = 3;
    assert!(matches!(
        online.train_step(&target, &bad, &mut opt, &mut rng),
        Err(AgentError::Batch(_))
    ));
    let mut short = b.clone();
    short.rewards.pop();
    assert!(matches!(
        online.train_step(&target, &short, &mut opt, &mut rng),
        Err(AgentError::Batch(_))
    ));
    let other = QNet::new(NetConfig { actions: 4, ..cfg }, 2).unwrap();
    assert!(online.train_step(&other, &b, &mut opt, &mut rng).is_err());
}

#[test]
fn advantage_learning_reaches_the_trained_and_the_logged_loss() {
    let cfg = tiny(8);
    let s = frames(&cfg, 6, 40);
    let ns = frames(&cfg, 6, 41);
    let plain = batch(&s, &ns, cfg.actions);
    let mut al = plain.clone();
    al.advantage_learning = 0.9;
    al.loss = LossKind::Mse;
    let online = QNet::new(cfg.clone(), 1).unwrap();
    let target = QNet::new(cfg.clone(), 2).unwrap();
    // The logged loss recomputed by hand from the plain targets and the target network's gaps.
    let flat = |net: &QNet, f: &[Vec<u8>]| -> Vec<f32> { net.q_values(&refs(f)).unwrap().concat() };
    let q_next = flat(&target, &ns);
    let mut y = td_targets(
        &q_next,
        &q_next,
        3,
        &al.rewards,
        &al.dones,
        &al.steps,
        al.gamma,
    );
    let q_state = flat(&target, &s);
    advantage_learning(&mut y, &q_state, 3, &al.actions, 0.9);
    let q = flat(&online, &s);
    let want = y
        .iter()
        .zip(&al.actions)
        .enumerate()
        .map(|(i, (y, &a))| (q[i * 3 + a] as f64 - y).powi(2))
        .sum::<f64>()
        / 6.0;
    let got = online.td_loss(&target, &al).unwrap();
    assert!((got - want).abs() < 1e-5 * want.max(1.0), "{got} vs {want}");
    let mut mse = plain.clone();
    mse.loss = LossKind::Mse;
    assert_ne!(online.td_loss(&target, &mse).unwrap(), got);
    // The training step uses the same targets: from the same weights and dropout draws, its
    // loss differs from the plain step's.
    let mut a = online.duplicate().unwrap();
    let mut b = online.duplicate().unwrap();
    let mut oa = a.adam(AdamConfig::default()).unwrap();
    let mut ob = b.adam(AdamConfig::default()).unwrap();
    let mut ra = crate::rng::episode_rng(1, "agent-test-train", 0);
    let mut rb = crate::rng::episode_rng(1, "agent-test-train", 0);
    let la = a.train_step(&target, &al, &mut oa, &mut ra).unwrap().loss;
    let lb = b.train_step(&target, &mse, &mut ob, &mut rb).unwrap().loss;
    assert!(la.is_finite() && la != lb);
}

#[test]
fn dropout_masks_are_seeded_scaled_bernoulli() {
    let cfg = NetConfig {
        dense: [200, 100],
        ..tiny(8)
    };
    let net = QNet::new(cfg, 0).unwrap();
    let mut r1 = crate::rng::episode_rng(2, "agent-test-dropout", 0);
    let mut r2 = crate::rng::episode_rng(2, "agent-test-dropout", 0);
    let m1 = net.dropout_masks(50, &mut r1).unwrap();
    let m2 = net.dropout_masks(50, &mut r2).unwrap();
    assert_eq!(m1.len(), 2);
    assert_eq!(m1[0].dims(), &[50, 200]);
    let v = values(&m1[0]);
    assert_eq!(v, values(&m2[0]));
    assert!(v.iter().all(|&x| x == 0.0 || x == 2.0));
    let kept = v.iter().filter(|&&x| x > 0.0).count() as f64 / v.len() as f64;
    assert!((kept - 0.5).abs() < 0.03, "kept {kept}");
}

#[test]
fn inference_is_eval_mode_and_checks_frames() {
    let cfg = tiny(8);
    let net = QNet::new(cfg.clone(), 5).unwrap();
    let f = frames(&cfg, 3, 40);
    let a = net.q_values(&refs(&f)).unwrap();
    assert_eq!(a, net.q_values(&refs(&f)).unwrap());
    // Row i of a batch is the frame's own value (no cross-talk between samples).
    let single = net.q_values(&[f[1].as_slice()]).unwrap();
    for (u, v) in single[0].iter().zip(&a[1]) {
        assert!((u - v).abs() < 1e-6);
    }
    let short = vec![0u8; cfg.frame_len() - 1];
    assert!(matches!(
        net.q_values(&[short.as_slice()]),
        Err(AgentError::Frame { index: 0, .. })
    ));
    assert!(net.q_values(&[]).unwrap().is_empty());
}

#[test]
fn copy_and_soft_update() {
    let cfg = tiny(8);
    let online = QNet::new(cfg.clone(), 1).unwrap();
    let mut target = QNet::new(cfg.clone(), 2).unwrap();
    let (po, pt) = (flat_params(&online), flat_params(&target));
    assert_ne!(po, pt);
    target.soft_update(&online, 0.0).unwrap();
    assert_eq!(flat_params(&target), pt);
    target.soft_update(&online, 0.25).unwrap();
    for ((t, o), old) in flat_params(&target).iter().zip(&po).zip(&pt) {
        assert!((t - (old + 0.25 * (o - old))).abs() < 1e-6);
    }
    target.copy_from(&online).unwrap();
    assert_eq!(flat_params(&target), po);
    assert!(target.soft_update(&online, 1.5).is_err());
    let other = QNet::new(
        NetConfig {
            dense: [6, 4],
            ..cfg
        },
        1,
    )
    .unwrap();
    assert!(target.copy_from(&other).is_err());
}

/// Mixed precision against fp32 on the same initial weights. Each bf16 operand carries a
/// relative error of at most 2^-8 (8 significant bits), accumulation is fp32, and the Q-value
/// head is fp32, so through three convolutions and two dense layers the Q-values may differ by a
/// few percent of their scale: the stated tolerance is 5% of the largest |Q| (plus 1e-4), and
/// training in bf16 must learn like fp32 (a first loss within 5%, a final one within 20%).
#[test]
fn bf16_network_matches_fp32_within_bf16_tolerance() {
    if let Err(why) = crate::nn::Precision::Bf16.check_available() {
        eprintln!("skipping the bf16 network test: {why}");
        return;
    }
    let cfg32 = NetConfig {
        resolution: 32,
        channels: [16, 32, 32],
        dense: [64, 32],
        actions: 4,
        dropout: 0.0,
        precision: crate::nn::Precision::Fp32,
        dueling: false,
        previous_action: false,
    };
    let cfg16 = NetConfig {
        precision: crate::nn::Precision::Bf16,
        ..cfg32.clone()
    };
    let f = frames(&cfg32, 16, 40);
    let q32 = QNet::new(cfg32.clone(), 6)
        .unwrap()
        .q_values(&refs(&f))
        .unwrap();
    let q16 = QNet::new(cfg16.clone(), 6)
        .unwrap()
        .q_values(&refs(&f))
        .unwrap();
    let scale = q32.iter().flatten().fold(0f32, |m, q| m.max(q.abs()));
    let worst = q32
        .iter()
        .flatten()
        .zip(q16.iter().flatten())
        .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
    assert!(
        worst <= 0.05 * scale + 1e-4,
        "bf16 Q-values differ by {worst} (scale {scale})"
    );
    assert_ne!(q32, q16, "bf16 must actually round the operands");

    let ns = frames(&cfg32, 16, 41);
    let b = batch(&f, &ns, cfg32.actions);
    let losses = |cfg: &NetConfig| {
        let mut online = QNet::new(cfg.clone(), 6).unwrap();
        let mut target = QNet::new(cfg.clone(), 7).unwrap();
        target.copy_from(&online).unwrap();
        let mut opt = online
            .adam(AdamConfig {
                lr: 1e-2,
                ..AdamConfig::default()
            })
            .unwrap();
        let mut rng = crate::rng::episode_rng(1, "agent-test-bf16", 0);
        (0..40)
            .map(|_| {
                online
                    .train_step(&target, &b, &mut opt, &mut rng)
                    .unwrap()
                    .loss
            })
            .collect::<Vec<f32>>()
    };
    let (l32, l16) = (losses(&cfg32), losses(&cfg16));
    assert!(
        (l32[0] - l16[0]).abs() <= 0.05 * l32[0].abs() + 1e-4,
        "first losses {} vs {}",
        l32[0],
        l16[0]
    );
    // Both learn, and bf16 ends where fp32 does (within 20%).
    assert!(
        l32[39] < 0.7 * l32[0],
        "fp32 loss {} -> {}",
        l32[0],
        l32[39]
    );
    assert!(
        l16[39] < 0.7 * l16[0],
        "bf16 loss {} -> {}",
        l16[0],
        l16[39]
    );
    assert!(
        (l16[39] - l32[39]).abs() <= 0.2 * l32[39],
        "final losses fp32 {} vs bf16 {}",
        l32[39],
        l16[39]
    );
}
