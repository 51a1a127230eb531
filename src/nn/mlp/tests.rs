use super::*;
use crate::nn::Adam;

/// Central finite differences (in f64 around f32 parameters) against backward().
fn grad_check(act: Activation, shared: bool) {
    let mut rng = Rng::new(3);
    let mut net = EnsembleMlp::new(3, &[4, 8, 8, 2], act);
    net.init_glorot_uniform(&mut rng);
    for p in net.params.iter_mut() {
        *p += 0.05 * rng.normal() as f32; // non-zero biases too
    }
    let batch = 5;
    let n_in = if shared { batch * 4 } else { 3 * batch * 4 };
    let input: Vec<f32> = (0..n_in).map(|_| rng.normal() as f32).collect();
    let w: Vec<f32> = (0..3 * batch * 2).map(|_| rng.normal() as f32).collect();
    // loss = Σ w ⊙ output
    let loss = |net: &EnsembleMlp, input: &[f32]| -> f64 {
        let mut c = Cache::default();
        net.forward(input, shared, batch, &mut c);
        c.output()
            .iter()
            .zip(&w)
            .map(|(&a, &b)| a as f64 * b as f64)
            .sum()
    };
    let mut cache = Cache::default();
    net.forward(&input, shared, batch, &mut cache);
    let mut grads = vec![0.0; net.params.len()];
    let mut d_in = vec![0.0; n_in];
    net.backward(&mut cache, &w, Some(&mut grads), Some(&mut d_in));
    // Smaller steps for ReLU, so that few pre-activations cross the kink.
    let h = if act == Activation::Relu {
        1e-3f32
    } else {
        1e-2
    };
    for i in (0..net.params.len()).step_by(7) {
        let mut p = net.clone();
        p.params[i] += h;
        let up = loss(&p, &input);
        p.params[i] -= 2.0 * h;
        let down = loss(&p, &input);
        let num = (up - down) / (2.0 * h as f64);
        assert!(
            (num - grads[i] as f64).abs() < 2e-2 * (1.0 + num.abs()),
            "{act:?} shared={shared} param {i}: numeric {num} vs {}",
            grads[i]
        );
    }
    for i in 0..n_in {
        let mut x = input.clone();
        x[i] += h;
        let up = loss(&net, &x);
        x[i] -= 2.0 * h;
        let down = loss(&net, &x);
        let num = (up - down) / (2.0 * h as f64);
        assert!(
            (num - d_in[i] as f64).abs() < 2e-2 * (1.0 + num.abs()),
            "{act:?} shared={shared} input {i}: numeric {num} vs {}",
            d_in[i]
        );
    }
}

#[test]
fn gradients_match_finite_differences() {
    grad_check(Activation::Swish, true);
    grad_check(Activation::Swish, false);
    grad_check(Activation::Relu, true);
    grad_check(Activation::Relu, false);
}

#[test]
fn members_are_independent_and_predict_matches_forward() {
    let mut rng = Rng::new(1);
    let mut net = EnsembleMlp::new(2, &[3, 6, 2], Activation::Swish);
    net.init_truncated_normal(&mut rng);
    let x: Vec<f32> = (0..2 * 10 * 3).map(|_| rng.normal() as f32).collect();
    let mut c = Cache::default();
    net.forward(&x, false, 10, &mut c);
    let full = c.output().to_vec();
    assert_eq!(net.predict(&x, false, 10, 3), full);
    assert_eq!(net.predict_par(&x, false, 10, 2, 3), full);
    let xs: Vec<f32> = x[..30].to_vec();
    assert_eq!(
        net.predict_par(&xs, true, 10, 2, 2),
        net.predict(&xs, true, 10, 4)
    );
    // Member 1 alone, as a one-member net with the same weights.
    let mut one = EnsembleMlp::new(1, &[3, 6, 2], Activation::Swish);
    for l in 0..2 {
        let src = net.w_member(l, 1);
        let dst = one.weight_range(l);
        one.params[dst].copy_from_slice(&net.params[src]);
        let src = net.b_member(l, 1);
        let dst = one.bias_range(l);
        one.params[dst].copy_from_slice(&net.params[src]);
    }
    one.forward(&x[30..], false, 10, &mut c);
    assert_eq!(c.output(), &full[20..]);
}

#[test]
fn truncated_normal_init_has_the_right_spread() {
    let mut rng = Rng::new(2);
    let mut net = EnsembleMlp::new(7, &[200, 200], Activation::Swish);
    net.init_truncated_normal(&mut rng);
    let w = &net.params[net.weight_range(0)];
    let std = (w.iter().map(|x| (*x as f64).powi(2)).sum::<f64>() / w.len() as f64).sqrt();
    let sigma = 1.0 / (2.0 * 200f64.sqrt());
    // Truncation at ±2σ shrinks the spread to ≈ 0.88σ.
    assert!((std / sigma - 0.88).abs() < 0.02, "{}", std / sigma);
    assert!(w.iter().all(|x| (x.abs() as f64) <= 2.0 * sigma + 1e-7));
}

/// Forward, backward (weights and inputs) and Adam with 1, 2 and 3 worker threads give the
/// same bits: members are split across threads, each computed as one thread computes it.
/// One member alone (what chunked inference runs) gives the bits of that member's rows
/// of the whole ensemble's pass.
#[test]
fn one_member_inference_is_its_rows_of_the_ensembles() {
    let mut rng = Rng::new(6);
    let (e_n, batch) = (7, 37);
    let mut net = EnsembleMlp::new(e_n, &[23, 200, 200, 36], Activation::Swish);
    net.init_truncated_normal(&mut rng);
    let x: Vec<f32> = (0..batch * 23).map(|_| rng.normal() as f32).collect();
    let mut c = Cache::default();
    net.infer(&x, true, batch, &mut c);
    let mut bufs = Vec::new();
    for e in 0..e_n {
        let y = net.infer_member(e, &x, batch, &mut bufs);
        assert!(
            y == &c.output()[e * batch * 36..(e + 1) * batch * 36],
            "member {e}"
        );
    }
}

/// The twin critics' shape and larger hidden layers (the products then take the `gemm`
/// crate's path), shared and per-member input, ReLU and swish.
#[test]
fn a_backward_over_gathered_rows_gives_those_rows_input_gradients() {
    let mut rng = Rng::new(8);
    for (act, sizes, shared) in [
        (Activation::Relu, [23, 256, 256, 1], true),
        (Activation::Swish, [9, 40, 40, 3], false),
    ] {
        let (e_n, batch, din, dout) = (2, 67, sizes[0], sizes[3]);
        let mut net = EnsembleMlp::new(e_n, &sizes, act);
        net.init_glorot_uniform(&mut rng);
        let n_in = if shared { batch } else { e_n * batch } * din;
        let x: Vec<f32> = (0..n_in).map(|_| rng.normal() as f32).collect();
        let mut full = Cache::default();
        net.forward(&x, shared, batch, &mut full);
        // Each row's gradient through one member, picked at random.
        let mut mine: [Vec<usize>; 2] = [Vec::new(), Vec::new()];
        let mut d_out = vec![0.0f32; e_n * batch * dout];
        for i in 0..batch {
            let e = usize::from(rng.uniform() < 0.4);
            mine[e].push(i);
            for o in 0..dout {
                d_out[(e * batch + i) * dout + o] = rng.normal() as f32;
            }
        }
        let mut d_full = vec![0.0f32; n_in];
        net.backward(&mut full, &d_out, None, Some(&mut d_full));
        let mut part = Cache::default();
        let m = net.gather_rows(&full, &[&mine[0], &mine[1]], &mut part);
        assert_eq!(m, mine[0].len().max(mine[1].len()));
        let mut d_part = vec![0.0f32; e_n * m * dout];
        for (e, r) in mine.iter().enumerate() {
            for (j, &i) in r.iter().enumerate() {
                let (to, from) = ((e * m + j) * dout, (e * batch + i) * dout);
                d_part[to..to + dout].copy_from_slice(&d_out[from..from + dout]);
            }
        }
        let mut d_in = vec![0.0f32; e_n * m * din];
        net.backward(&mut part, &d_part, None, Some(&mut d_in));
        for (e, r) in mine.iter().enumerate() {
            for (j, &i) in r.iter().enumerate() {
                let got = &d_in[(e * m + j) * din..(e * m + j + 1) * din];
                let row = if shared { i } else { e * batch + i };
                let want = &d_full[row * din..(row + 1) * din];
                assert!(
                    got.iter()
                        .zip(want)
                        .all(|(a, b)| a.to_bits() == b.to_bits()),
                    "{act:?}: member {e}, row {i}: {got:?} vs {want:?}"
                );
            }
        }
    }
}

#[test]
fn thread_count_does_not_change_a_bit() {
    let mut rng = Rng::new(5);
    let batch = 64;
    // The dynamics ensemble (its odd member's rows split), the actor (one member, split)
    // and the twin critics, each large enough that the passes do use the threads.
    for (e_n, act) in [
        (7, Activation::Swish),
        (1, Activation::Relu),
        (2, Activation::Relu),
    ] {
        let width = if e_n == 7 { 200 } else { 256 };
        let mut net = EnsembleMlp::new(e_n, &[23, width, width, 36], act);
        net.init_truncated_normal(&mut rng);
        for shared in [false, true] {
            let n_in = if shared { batch * 23 } else { e_n * batch * 23 };
            let x: Vec<f32> = (0..n_in).map(|_| rng.normal() as f32).collect();
            let w: Vec<f32> = (0..e_n * batch * 36).map(|_| rng.normal() as f32).collect();
            let run = |threads: usize| {
                let mut net = net.clone();
                let mut opt = Adam::new(net.params.len(), 1e-3);
                let mut c = Cache::with_threads(threads);
                let mut outs = Vec::new();
                for _ in 0..3 {
                    net.forward(&x, shared, batch, &mut c);
                    outs.push(c.output().to_vec());
                    let mut g = vec![0.0; net.params.len()];
                    let mut d_in = vec![0.0; n_in];
                    net.backward(&mut c, &w, Some(&mut g), Some(&mut d_in));
                    outs.push(d_in);
                    opt.update_threads(&mut net.params, &g, threads);
                }
                (net.params, outs)
            };
            let one = run(1);
            assert_eq!(run(2), one, "E = {e_n}, shared = {shared}");
            assert_eq!(run(3), one, "E = {e_n}, shared = {shared}");
        }
    }
}

/// Training member by member ([`EnsembleMlp::train_members`]: members side by side, each
/// backward right after its forward, the members left over cut by rows and weight rows)
/// gives the bits of the passes over all members, on 1, 2 and 3 threads; every head runs
/// once and every gradient is written. The two- and one-member networks are all cut
/// members on 3 threads (and the second uses ReLU, which keeps no σ).
#[test]
fn member_by_member_training_gives_the_bits_of_whole_passes() {
    let mut rng = Rng::new(8);
    for (e_n, width, batch, act) in [
        (7, 200, 64, Activation::Swish),
        (2, 200, 50, Activation::Relu),
        (1, 256, 260, Activation::Swish),
    ] {
        let mut net = EnsembleMlp::new(e_n, &[23, width, width, 36], act);
        net.init_truncated_normal(&mut rng);
        let x: Vec<f32> = (0..e_n * batch * 23).map(|_| rng.normal() as f32).collect();
        let t: Vec<f32> = (0..e_n * batch * 36).map(|_| rng.normal() as f32).collect();
        let mut c = Cache::with_threads(1);
        net.forward(&x, false, batch, &mut c);
        let out = c.output().to_vec();
        let d: Vec<f32> = out.iter().zip(&t).map(|(y, t)| y - t).collect();
        let mut g = vec![f32::NAN; net.params.len()];
        net.backward_set(&mut c, &d, &mut g, None);
        let head = |e: usize, y: &[f32], d_out: &mut [f32], calls: &mut usize| {
            *calls += 1;
            let t = &t[e * batch * 36..(e + 1) * batch * 36];
            for ((d, y), t) in d_out.iter_mut().zip(y).zip(t) {
                *d = y - t;
            }
        };
        for threads in [1, 2, 3] {
            let mut c1 = Cache::with_threads(threads);
            let mut g1 = vec![f32::NAN; net.params.len()];
            let mut calls = vec![0usize; e_n];
            net.train_members(&x, batch, &mut c1, &mut g1, &mut calls, &head);
            let at = format!("E = {e_n}, {threads} thread(s)");
            assert!(c1.output() == &out[..], "outputs, {at}");
            assert!(g1 == g, "gradients, {at}");
            assert!(calls.iter().all(|&n| n == 1), "heads {calls:?}, {at}");
        }
    }
}

/// The optimiser step inside the pass gives the bits of the pass followed by Adam's own
/// update (with each layer's decay), on any thread count; a member that fails `step_if`
/// keeps its parameters and moments; the sums of squares are each member's in order. Three
/// steps in a row, so that the later ones read the transposes the one before left.
#[test]
fn the_step_in_the_pass_is_the_pass_then_adam() {
    let mut rng = Rng::new(9);
    for (e_n, batch) in [(7, 64), (2, 50), (1, 40)] {
        let mut net = EnsembleMlp::new(e_n, &[23, 200, 200, 36], Activation::Swish);
        net.init_truncated_normal(&mut rng);
        let x: Vec<f32> = (0..e_n * batch * 23).map(|_| rng.normal() as f32).collect();
        let t: Vec<f32> = (0..e_n * batch * 36).map(|_| rng.normal() as f32).collect();
        let head = |e: usize, y: &[f32], d_out: &mut [f32], _: &mut usize| {
            let t = &t[e * batch * 36..(e + 1) * batch * 36];
            for ((d, y), t) in d_out.iter_mut().zip(y).zip(t) {
                *d = y - t;
            }
        };
        let decay = [2.5e-5f32, 5e-5, 1e-4];
        let mut opt0 = super::super::Adam::new(net.params.len(), 1e-3);
        opt0.m
            .iter_mut()
            .enumerate()
            .for_each(|(i, m)| *m = (i % 7) as f32 * 1e-4);
        opt0.v
            .iter_mut()
            .enumerate()
            .for_each(|(i, v)| *v = (i % 5) as f32 * 1e-6);
        let skip = e_n / 2;
        // The reference: the pass, then Adam on the members that step, three times (the
        // second and third steps' input gradients read the transposes the step before
        // left).
        let mut want = net.clone();
        let mut opt_w = opt0.clone();
        let mut wants = Vec::new();
        for _ in 0..3 {
            let mut g = vec![0.0; net.params.len()];
            let mut states = vec![0usize; e_n];
            want.train_members(
                &x,
                batch,
                &mut Cache::with_threads(1),
                &mut g,
                &mut states,
                &head,
            );
            let coef = opt_w.next_coef();
            let mut sums = [0.0f64; 3];
            for l in 0..3 {
                for e in 0..e_n {
                    let (rw, rb) = (want.w_member(l, e), want.b_member(l, e));
                    for (r, c, is_w) in [(rw, decay[l], true), (rb, 0.0, false)] {
                        let c = simd::AdamCoef { decay: c, ..coef };
                        let p = &mut want.params[r.clone()];
                        let (m, v) = (&mut opt_w.m[r.clone()], &mut opt_w.v[r.clone()]);
                        if e == skip {
                            if is_w {
                                sums[l] += simd::sum_squares_f64(p);
                            }
                        } else if is_w {
                            sums[l] += simd::adam_step_sumsq(p, &g[r], m, v, c).0;
                        } else {
                            simd::adam_step(p, &g[r], m, v, c);
                        }
                    }
                }
            }
            wants.push((g, want.params.clone(), opt_w.clone(), sums));
        }
        for threads in [1, 2, 3] {
            let mut got = net.clone();
            let mut opt = opt0.clone();
            let mut c = Cache::with_threads(threads);
            for (i, (g, params, opt_w, sums)) in wants.iter().enumerate() {
                let mut g1 = vec![f32::NAN; net.params.len()];
                let mut states: Vec<usize> = (0..e_n).collect();
                let step = MembersStep {
                    opt: &mut opt,
                    decay: &decay,
                    step_if: &|&e: &usize| e != skip,
                };
                let s =
                    got.train_members_step(&x, batch, &mut c, &mut g1, &mut states, &head, step);
                let at = format!("E = {e_n}, {threads} thread(s), step {}", i + 1);
                assert!(g1 == *g, "gradients, {at}");
                assert!(got.params == *params, "parameters, {at}");
                assert!(opt.m == opt_w.m && opt.v == opt_w.v, "moments, {at}");
                assert_eq!(opt.step, i as u64 + 1, "{at}");
                assert_eq!(
                    s.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
                    sums.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
                    "sums of squares, {at}"
                );
                assert!(got.transposes.valid, "transposes kept, {at}");
            }
        }
    }
}

/// Weights changed between two train steps: through the network's methods (or with
/// `forget_transposes`) the next step reads them, with the bits of a fresh network's
/// step; by hand, without it, the step fails instead of training on stale transposes.
#[test]
fn weights_changed_between_steps_are_not_trained_on_stale_transposes() {
    let mut rng = Rng::new(11);
    let (e_n, batch) = (3, 32);
    let mut net = EnsembleMlp::new(e_n, &[5, 24, 24, 4], Activation::Swish);
    net.init_truncated_normal(&mut rng);
    let mut other = net.clone();
    other.init_truncated_normal(&mut rng);
    let x: Vec<f32> = (0..e_n * batch * 5).map(|_| rng.normal() as f32).collect();
    let head = |_: usize, y: &[f32], d_out: &mut [f32], _: &mut ()| {
        d_out.iter_mut().zip(y).for_each(|(d, y)| *d = y - 0.5);
    };
    let decay = [1e-4f32; 3];
    let step = |net: &mut EnsembleMlp, opt: &mut super::super::Adam| {
        let mut g = vec![0.0; net.params.len()];
        let step = MembersStep {
            opt,
            decay: &decay,
            step_if: &|_: &()| true,
        };
        let mut c = Cache::with_threads(2);
        net.train_members_step(&x, batch, &mut c, &mut g, &mut [(); 3], &head, step);
    };
    let opt0 = super::super::Adam::new(net.params.len(), 1e-3);
    type Change = fn(&mut EnsembleMlp, &EnsembleMlp);
    let changes: [(&str, Change); 3] = [
        ("copy_member_from", |n, o| n.copy_member_from(o, 1)),
        ("forget_transposes", |n, o| {
            n.params.copy_from_slice(&o.params);
            n.forget_transposes();
        }),
        ("init", |n, _| n.init_glorot_uniform(&mut Rng::new(3))),
    ];
    for (name, change) in changes {
        let (mut a, mut opt_a) = (net.clone(), opt0.clone());
        step(&mut a, &mut opt_a);
        change(&mut a, &other);
        // The same weights and moments in a network without transposes.
        let (mut b, mut opt_b) = (a.clone(), opt_a.clone());
        step(&mut a, &mut opt_a);
        step(&mut b, &mut opt_b);
        assert!(a.params == b.params, "{name}");
    }
    let (mut a, mut opt_a) = (net.clone(), opt0.clone());
    step(&mut a, &mut opt_a);
    let at = a.w_member(1, 2).start + 3;
    a.params[at] += 0.25;
    let stale = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        step(&mut a, &mut opt_a);
    }));
    assert!(stale.is_err(), "a step on stale transposes");
}

/// A head that panics, in a whole member or in the one cut on 2 threads, makes the pass
/// with its step panic rather than leave the step's jobs waiting.
#[test]
fn a_panicking_head_ends_the_pass_with_its_step() {
    let mut rng = Rng::new(10);
    let (e_n, batch) = (7, 64);
    let mut net = EnsembleMlp::new(e_n, &[23, 200, 200, 36], Activation::Swish);
    net.init_truncated_normal(&mut rng);
    let x: Vec<f32> = (0..e_n * batch * 23).map(|_| rng.normal() as f32).collect();
    for bad in [2, 6] {
        let head = |e: usize, _: &[f32], d_out: &mut [f32], _: &mut ()| {
            assert!(e != bad, "head of member {e}");
            d_out.fill(0.1);
        };
        let mut opt = super::super::Adam::new(net.params.len(), 1e-3);
        let mut g = vec![0.0; net.params.len()];
        let mut states = vec![(); e_n];
        let mut c = Cache::with_threads(2);
        let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            let step = MembersStep {
                opt: &mut opt,
                decay: &[0.0; 3],
                step_if: &|_: &()| true,
            };
            net.clone()
                .train_members_step(&x, batch, &mut c, &mut g, &mut states, &head, step)
        }));
        assert!(r.is_err(), "member {bad}'s head panicked: so must the pass");
    }
}
