use super::*;

#[test]
fn adam_with_sum_of_squares_is_adam_and_sum_squares() {
    for n in [0usize, 5, 8, 13, 16, 24, 29, 1031] {
        for decay in [0.0f32, 1e-4] {
            let p0: Vec<f32> = (0..n).map(|i| (i as f32 * 0.37).sin() * 3.0).collect();
            let g: Vec<f32> = (0..n).map(|i| (i as f32 * 0.11).cos()).collect();
            let m0: Vec<f32> = (0..n).map(|i| (i as f32 * 0.05).sin() * 0.1).collect();
            let v0: Vec<f32> = (0..n)
                .map(|i| (i as f32 * 0.07).cos().abs() * 0.01)
                .collect();
            let (b1, b2, step_size, inv, eps) = (0.9, 0.999, 1e-3, 1.3, 1e-8);
            let (mut p, mut m, mut v) = (p0.clone(), m0.clone(), v0.clone());
            let want_sum = sum_squares_f64(&p);
            let coef = AdamCoef {
                b1,
                b2,
                step_size,
                inv_sqrt_bc2: inv,
                eps,
                decay,
            };
            adam_step(&mut p, &g, &mut m, &mut v, coef);
            let (mut p2, mut m2, mut v2) = (p0.clone(), m0.clone(), v0.clone());
            let (sum, bits) = adam_step_sumsq(&mut p2, &g, &mut m2, &mut v2, coef);
            assert_eq!(sum.to_bits(), want_sum.to_bits(), "n = {n}");
            assert_eq!(bits, bits_xor(&p0), "n = {n}");
            assert_eq!((p2, m2, v2), (p, m, v), "n = {n}");
        }
    }
}

#[test]
fn ln_and_softplus_are_accurate() {
    let mut x = 1e-30f32;
    while x < 1e30 {
        let want = (x as f64).ln();
        assert!(
            (ln(x) as f64 - want).abs() < 2e-7 * want.abs().max(1.0),
            "ln({x})"
        );
        x *= 1.37;
    }
    for i in -400..400 {
        let x = i as f32 * 0.1;
        let want = (1.0 + (x as f64).exp()).ln();
        assert!(
            (softplus(x) as f64 - want).abs() < 1e-6 * want.max(1.0),
            "softplus({x})"
        );
    }
}

/// The hand-written swish kernels agree with the plain formula (odd lengths for the tails,
/// saturated inputs), and keep the σ they used.
#[test]
#[allow(unsafe_code)]
fn swish_kernels_agree_with_the_formula() {
    // Scattered values to ±40, then a dense grid over [−30, 30].
    let z: Vec<f32> = (0..1003)
        .map(|i| (i as f32 * 0.731).sin() * 40.0)
        .chain((0..60_001).map(|i| i as f32 * 1e-3 - 30.0))
        .collect();
    let want: Vec<f32> = z.iter().map(|&v| v * sigmoid(v)).collect();
    let check = |name: &str, run: &dyn Fn(&mut [f32], &mut [f32])| {
        for len in [z.len(), 1003, 16, 7, 0] {
            let (mut y, mut s) = (z[..len].to_vec(), vec![0.0; len]);
            run(&mut y, &mut s);
            for i in 0..len {
                let tol = 2e-7 * (1.0 + want[i].abs());
                assert!(
                    (y[i] - want[i]).abs() <= tol,
                    "{name} {}: {} vs {}",
                    z[i],
                    y[i],
                    want[i]
                );
                assert!((s[i] - sigmoid(z[i])).abs() <= 2e-7, "{name} σ({})", z[i]);
            }
        }
    };
    check("dispatched", &|y, s| swish_forward_keep(y, s));
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: AVX2 and FMA were just detected.
            check("avx2", &|y, s| unsafe { x86::swish256(y, Some(s)) });
        }
        #[cfg(feature = "avx512")]
        if std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: AVX-512F and FMA were just detected.
            check("avx512", &|y, s| unsafe { x86::swish512(y, Some(s)) });
        }
    }
}

#[test]
fn exp_is_accurate() {
    let mut worst = 0.0f64;
    let mut x = -80.0f32;
    while x < 80.0 {
        let want = (x as f64).exp();
        let got = exp(x) as f64;
        worst = worst.max(((got - want) / want).abs());
        x += 0.0137;
    }
    assert!(worst < 5e-7, "relative error {worst}");
    assert_eq!(exp(-200.0), exp(-87.3));
    assert!(sigmoid(-200.0) >= 0.0 && sigmoid(200.0) == 1.0);
}

/// The one-pass forward that keeps σ(z) gives the bits of the plain one, and the backward
/// from the kept σ and output agrees with the one from z; the fused decay kernels match
/// their scalar forms.
#[test]
fn fused_kernels_match_the_plain_ones() {
    let z: Vec<f32> = (0..1003).map(|i| (i as f32 * 0.731).sin() * 9.0).collect();
    let g0: Vec<f32> = (0..1003).map(|i| (i as f32 * 0.277).cos()).collect();
    let mut y1 = z.clone();
    swish_forward(&mut y1);
    let (mut y2, mut s) = (z.clone(), vec![0.0; 1003]);
    swish_forward_keep(&mut y2, &mut s);
    assert_eq!(y1, y2);
    let mut g1 = g0.clone();
    swish_backward(&mut g1, &z);
    let mut g2 = g0.clone();
    swish_backward_kept(&mut g2, &y2, &s);
    for (a, b) in g1.iter().zip(&g2) {
        assert!((a - b).abs() <= 1e-6 * (1.0 + a.abs()), "{a} vs {b}");
    }
    let mut g3 = g0.clone();
    add_scaled(&mut g3, &z, 0.37);
    let want: Vec<f32> = g0.iter().zip(&z).map(|(g, w)| g + 0.37 * w).collect();
    assert_eq!(g3, want);
    let seq: f64 = z.iter().map(|x| (*x as f64).powi(2)).sum();
    assert!((sum_squares_f64(&z) - seq).abs() < 1e-12 * seq);
}

/// The NLL kernel (chunks of lanes side by side, and the elements after the last chunk),
/// the head's gradients and the bounds' sums give, on the dispatched instruction set, the
/// bits of their formulas taken one element at a time.
#[test]
fn nll_and_head_kernels_give_the_bits_of_the_formulas() {
    let n = 2 * NLL_LANES + 17;
    let wave = |f: f32, a: f32| -> Vec<f32> { (0..n).map(|i| (i as f32 * f).sin() * a).collect() };
    let (mu, raw, target) = (wave(0.37, 2.0), wave(0.71, 12.0), wave(1.13, 2.0));
    let max: Vec<f32> = (0..n).map(|i| 0.5 - (i % 3) as f32 * 0.25).collect();
    let min: Vec<f32> = (0..n).map(|i| -10.0 + (i % 5) as f32).collect();
    let mut o: Vec<Vec<f32>> = (0..6).map(|_| vec![0.0; n]).collect();
    let [term, d_mu, d_lv, g_raw, g_max, g_min] = &mut o[..] else {
        unreachable!()
    };
    let scale = 1.0 / 18.0;
    gaussian_nll(
        NllBlock {
            mu: &mu,
            raw: &raw,
            target: &target,
            max: &max,
            min: &min,
            term,
            d_mu,
            d_lv,
            g_raw,
            g_max,
            g_min,
        },
        scale,
    );
    for i in 0..n {
        let (sp1, a) = softplus_sigmoid(max[i] - raw[i]);
        let (sp2, s) = softplus_sigmoid((max[i] - sp1) - min[i]);
        let lv = min[i] + sp2;
        let inv = exp(-lv);
        let diff = mu[i] - target[i];
        let q = diff * diff * inv;
        let want = [
            q + lv,
            2.0 * diff * inv * scale,
            (1.0 - q) * scale,
            s * a,
            s * (1.0 - a),
            1.0 - s,
        ];
        let got = [term[i], d_mu[i], d_lv[i], g_raw[i], g_max[i], g_min[i]];
        assert_eq!(got.map(f32::to_bits), want.map(f32::to_bits), "element {i}");
    }

    let (rows, d) = (n / 9, 9);
    let w: Vec<f32> = (0..rows)
        .map(|i| {
            if i % 4 == 1 {
                0.0
            } else {
                0.3 + i as f32 * 0.01
            }
        })
        .collect();
    let (dm, dl, gr) = (&mu[..rows * d], &raw[..rows * d], &target[..rows * d]);
    let mut out = vec![f32::NAN; rows * 2 * d];
    head_grads(&mut out, &w, dm, dl, gr);
    let (mut gx, mut gn) = (vec![0.5f32; d], vec![-0.25f32; d]);
    bound_grads(&mut gx, &mut gn, &w, dl, &max[..rows * d], &min[..rows * d]);
    let (mut wx, mut wn) = (vec![0.5f32; d], vec![-0.25f32; d]);
    for (i, &w) in w.iter().enumerate() {
        for j in 0..d {
            let k = i * d + j;
            let (m, l) = if w == 0.0 {
                (0.0, 0.0)
            } else {
                (w * dm[k], w * dl[k] * gr[k])
            };
            assert_eq!(
                out[i * 2 * d + j].to_bits(),
                m.to_bits(),
                "row {i}, mean {j}"
            );
            assert_eq!(
                out[i * 2 * d + d + j].to_bits(),
                l.to_bits(),
                "row {i}, lv {j}"
            );
            if w != 0.0 {
                let dlv = w * dl[k];
                wx[j] += dlv * max[k];
                wn[j] += dlv * min[k];
            }
        }
    }
    assert_eq!(gx, wx);
    assert_eq!(gn, wn);
}
