use super::*;

/// A model step of a rollout's size: predictions, penalties (blocks of rows on the
/// threads, each row's max of norms checked by hand) and samples are the same bits on 1,
/// 2 and 3 threads.
#[test]
fn model_steps_do_not_depend_on_the_thread_count() {
    let mut rng = Rng::new(3);
    let mut model = GaussianEnsemble::new(EnsembleConfig::default(), 17, 6, &mut rng);
    let batch = 5_000;
    let obs: Vec<f32> = (0..batch * 17).map(|_| rng.normal() as f32).collect();
    let act: Vec<f32> = (0..batch * 6)
        .map(|_| rng.uniform_range(-1.0, 1.0) as f32)
        .collect();
    let run = |model: &GaussianEnsemble| {
        let s = model.step(&obs, &act, batch, &mut Rng::new(8));
        (s.next_obs, s.reward, s.penalty, s.member)
    };
    let one = run(&model);
    let (_, logvar) = model.predict(&obs, &act, batch);
    let d = model.out_dim();
    for b in [0, 2047, 2048, 4999] {
        let want = (0..model.cfg.members)
            .map(|e| {
                let row = &logvar[(e * batch + b) * d..(e * batch + b + 1) * d];
                row.iter().map(|lv| lv.exp() as f64).sum::<f64>().sqrt()
            })
            .fold(0.0f64, f64::max);
        assert!((one.2[b] as f64 - want).abs() < 1e-5 * want, "row {b}");
    }
    for threads in [2, 3] {
        model.threads = threads;
        assert!(run(&model) == one, "{threads} threads");
    }
}

#[test]
fn soft_bounds_and_their_derivatives() {
    // Far inside the bounds lv ≈ raw; far outside it saturates at the bound.
    let (lv, ..) = soft_bound(-3.0, 0.5, -10.0);
    assert!((lv + 3.0).abs() < 0.05, "{lv}");
    let (hi, ..) = soft_bound(50.0, 0.5, -10.0);
    assert!((hi - 0.5).abs() < 1e-4, "{hi}");
    let (lo, ..) = soft_bound(-80.0, 0.5, -10.0);
    assert!((lo + 10.0).abs() < 1e-4, "{lo}");
    // Hand value: raw = 0, max = 0.5, min = −10: lv1 = 0.5 − ln(1 + e^0.5) = −0.47408;
    // lv = −10 + ln(1 + e^{9.52592}) = −0.47401.
    let (lv, ..) = soft_bound(0.0, 0.5, -10.0);
    assert!((lv + 0.474_01).abs() < 1e-4, "{lv}");
    // Derivatives by finite differences.
    for &(raw, mx, mn) in &[
        (0.3f32, 0.5f32, -10.0f32),
        (1.0, 0.5, -2.0),
        (-9.0, 0.5, -10.0),
    ] {
        let (_, g_raw, g_max, g_min) = soft_bound(raw, mx, mn);
        let h = 1e-3;
        let num = |f: &dyn Fn(f32) -> f32| (f(h) - f(-h)) / (2.0 * h);
        assert!((num(&|e| soft_bound(raw + e, mx, mn).0) - g_raw).abs() < 1e-3);
        assert!((num(&|e| soft_bound(raw, mx + e, mn).0) - g_max).abs() < 1e-3);
        assert!((num(&|e| soft_bound(raw, mx, mn + e).0) - g_min).abs() < 1e-3);
    }
}

#[test]
fn nll_term_matches_hand_computation() {
    // One member, one row, out = 2 (obs_dim 1): ℓ = mean_d [(μ − t)² e^{−lv} + lv].
    let cfg = EnsembleConfig {
        members: 1,
        elites: 1,
        hidden: vec![],
        weight_decay: vec![0.0],
        max_logvar_init: 50.0,
        min_logvar_init: -50.0,
        logvar_bound_coef: 0.0,
    };
    let mut m = GaussianEnsemble::new(cfg, 1, 1, &mut Rng::new(0));
    // Output = bias only: μ = (0.5, −1), raw lv = (0.2, −0.4).
    m.net.params.iter_mut().for_each(|p| *p = 0.0);
    let b = m.net.bias_range(0);
    m.net.params[b].copy_from_slice(&[0.5, -1.0, 0.2, -0.4]);
    let x = vec![0.0, 0.0];
    let t = vec![1.5, 0.0];
    let mut c = Cache::default();
    let mut k = RowCache::default();
    let ell = m.forward_rows(&x, &t, 1, &mut c, &mut k);
    let lv0 = soft_bound(0.2, 50.0, -50.0).0;
    let lv1 = soft_bound(-0.4, 50.0, -50.0).0;
    let want = 0.5 * ((1.0f32).powi(2) * (-lv0).exp() + lv0 + 1.0 * (-lv1).exp() + lv1);
    assert!((ell[0] - want).abs() < 1e-5, "{} vs {want}", ell[0]);
    assert!((lv0 - 0.2).abs() < 1e-5);
}

#[test]
fn penalty_is_max_over_all_members_and_samples_come_from_elites() {
    let cfg = EnsembleConfig {
        members: 3,
        elites: 2,
        hidden: vec![4],
        weight_decay: vec![0.0, 0.0],
        ..Default::default()
    };
    let mut m = GaussianEnsemble::new(cfg, 2, 1, &mut Rng::new(1));
    m.elites = vec![0, 2];
    let (b, d) = (5, 3);
    let obs = vec![0.1f32; b * 2];
    let mean = vec![0.0f32; 3 * b * d];
    // Member 1 (not an elite) has the largest variance: it must set the penalty.
    let mut logvar = vec![(0.01f32).ln(); 3 * b * d];
    for v in &mut logvar[b * d..2 * b * d] {
        *v = (4.0f32).ln();
    }
    let s = m.step_from(&obs, &mean, &logvar, b, &mut Rng::new(2));
    for &p in &s.penalty {
        assert!((p - (3.0f32 * 4.0).sqrt()).abs() < 1e-4, "{p}");
    }
    assert!(s.member.iter().all(|e| [0, 2].contains(e)));
    assert_eq!(s.next_obs.len(), b * 2);
    assert_eq!(s.reward.len(), b);
}
