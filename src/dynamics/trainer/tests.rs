use super::*;
use crate::dynamics::ensemble::EnsembleConfig;
use crate::dynamics::objective::{RexConfig, batch_objective, vrex};

fn small_cfg(seed: u64) -> ModelConfig {
    ModelConfig {
        ensemble: EnsembleConfig {
            members: 4,
            elites: 2,
            hidden: vec![32, 32],
            weight_decay: vec![1e-5, 1e-5, 1e-5],
            ..EnsembleConfig::default()
        },
        train: DynTrainConfig {
            batch_size: 64,
            max_epochs: 300,
            seed,
            ..DynTrainConfig::default()
        },
        rex: RexConfig {
            objective: Objective::Erm,
            ..RexConfig::default()
        },
    }
}

/// t = A·x + N(0, σ²) with obs_dim 3, act_dim 1 (targets: 3 Δobs + 1 reward).
fn linear_gaussian(n: usize, sigma: f32, rng: &mut Rng) -> TrainData {
    let mut d = TrainData {
        obs_dim: 3,
        act_dim: 1,
        ..Default::default()
    };
    for _ in 0..n {
        let x: Vec<f32> = (0..4).map(|_| rng.normal() as f32).collect();
        for j in 0..4 {
            let mean: f32 = (0..4)
                .map(|k| ((j * 4 + k) as f32 * 0.7).sin() * x[k])
                .sum();
            d.targets.push(mean + sigma * rng.normal() as f32);
        }
        d.inputs.extend(x);
        d.domains.push(0);
    }
    d
}

#[test]
fn learns_a_linear_gaussian_system_and_its_noise() {
    let data = linear_gaussian(4000, 0.1, &mut Rng::new(1));
    let mut epochs = 0;
    let (model, summary) =
        train_ensemble(&data, &small_cfg(0), BTreeMap::new(), &mut |_| epochs += 1).unwrap();
    assert!(summary.phase1_epochs < 300, "early stopping never stopped");
    assert_eq!(summary.phase1_epochs, epochs);
    assert!(
        summary.elite_holdout_mse < 0.0125,
        "holdout MSE {} vs σ² = 0.01",
        summary.elite_holdout_mse
    );
    // Learned σ on fresh inputs.
    let probe = linear_gaussian(500, 0.1, &mut Rng::new(2));
    let obs: Vec<f32> = probe
        .inputs
        .chunks(4)
        .flat_map(|r| r[..3].to_vec())
        .collect();
    let act: Vec<f32> = probe.inputs.chunks(4).map(|r| r[3]).collect();
    let (_, logvar) = model.predict(&obs, &act, 500);
    let mut s = 0.0;
    for &e in &model.elites {
        s += logvar[e * 500 * 4..(e + 1) * 500 * 4]
            .iter()
            .map(|lv| (0.5 * lv).exp() as f64)
            .sum::<f64>()
            / 2000.0;
    }
    let sigma = s / model.elites.len() as f64;
    assert!((sigma - 0.1).abs() < 0.02, "learned σ {sigma}");
    // Elites are the best members by holdout MSE.
    let mut order: Vec<usize> = (0..4).collect();
    order.sort_by(|&a, &b| summary.holdout_mse[a].total_cmp(&summary.holdout_mse[b]));
    let mut best: Vec<usize> = order[..2].to_vec();
    best.sort_unstable();
    assert_eq!(model.elites, best);
    // Save → load → identical predictions.
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("model.h5");
    model.save(&p, &serde_json::json!({})).unwrap();
    let back = GaussianEnsemble::load(&p).unwrap();
    assert_eq!(
        back.predict(&obs, &act, 500),
        model.predict(&obs, &act, 500)
    );
    assert_eq!(back.elites, model.elites);
}

/// Two domains with different input ranges and noise levels.
fn two_domains(rng: &mut Rng) -> TrainData {
    let mut d = TrainData {
        obs_dim: 1,
        act_dim: 1,
        ..Default::default()
    };
    for i in 0..3000 {
        let dom = i % 2;
        let (lo, hi, sigma) = if dom == 0 {
            (-1.0, 1.0, 0.05)
        } else {
            (2.0, 4.0, 0.3)
        };
        let x = [
            rng.uniform_range(lo, hi) as f32,
            rng.uniform_range(-1.0, 1.0) as f32,
        ];
        d.targets
            .push((x[0] * 1.5).sin() + 0.3 * x[1] + sigma * rng.normal() as f32);
        d.targets.push(x[0] * x[1] + sigma * rng.normal() as f32);
        d.inputs.extend(x);
        d.domains.push(dom);
    }
    d
}

#[test]
fn rex_phase_lowers_the_variance_of_domain_risks() {
    let data = two_domains(&mut Rng::new(3));
    let run = |beta: f64| {
        let mut cfg = small_cfg(5);
        cfg.train.max_epochs = 15;
        cfg.rex = RexConfig {
            objective: Objective::Vrex,
            beta,
            ..RexConfig::default()
        };
        let mut last = EpochMetrics::default();
        let (_, s) =
            train_ensemble(&data, &cfg, BTreeMap::new(), &mut |m| last = m.clone()).unwrap();
        (s, last)
    };
    let (s0, erm) = run(0.0);
    let (s10, rex) = run(10.0);
    assert_eq!(s0.phase1_epochs, s10.phase1_epochs);
    assert_eq!(s0.phase2_epochs, s10.phase2_epochs);
    assert!(s10.phase2_epochs > 0);
    assert_eq!((erm.phase, rex.phase), (2, 2));
    assert!(
        rex.var_risks < 0.5 * erm.var_risks,
        "Var(R_e): β=10 {} vs β=0 {}",
        rex.var_risks,
        erm.var_risks
    );
}

#[test]
fn stratified_batches_and_other_objectives_run() {
    let data = two_domains(&mut Rng::new(4));
    for obj in [Objective::Mmrex, Objective::Groupdro] {
        let mut cfg = small_cfg(1);
        cfg.train.max_epochs = 2;
        cfg.rex = RexConfig {
            objective: obj,
            stratified: true,
            penalty_warmup_epochs: 2,
            ..RexConfig::default()
        };
        let mut phases = Vec::new();
        let (m, s) =
            train_ensemble(&data, &cfg, BTreeMap::new(), &mut |e| phases.push(e.phase)).unwrap();
        assert_eq!(phases, vec![1, 1, 2, 2]);
        assert!(s.holdout_mse.iter().all(|x| x.is_finite()));
        assert_eq!(m.elites.len(), 2);
    }
}

#[test]
fn vrex_is_taken_per_member_with_the_hand_computed_loss_and_gradient() {
    // Member 0: domains [0, 0, 1, 1], ℓ = [1, 3, 2, 6] → R = (2, 4), Σ 6, Var 1.
    // Member 1: domains [0, 1, 1, 1], ℓ = [5, 1, 2, 3] → R = (5, 2), Σ 7, Var 2.25.
    let ell = [1.0f32, 3.0, 2.0, 6.0, 5.0, 1.0, 2.0, 3.0];
    let doms = vec![vec![0, 0, 1, 1], vec![0, 1, 1, 1]];
    let plan = EpochPlan {
        phase: 2,
        objective: Objective::Vrex,
        strength: 10.0,
        tau: 1.0,
    };
    let rex = RexConfig::default();
    let mut q = vec![BTreeMap::new(); 2];
    let (loss, w, risks) = batch_objective(&ell, &doms, plan, &rex, &mut q);
    assert!(
        (loss - ((6.0 + 10.0) + (7.0 + 22.5))).abs() < 1e-9,
        "{loss}"
    );
    assert_eq!(risks[1][&0], 5.0);
    // ∂L_m/∂ℓ_i = (1 + β·2(R_e − R̄)/M) / n_e for row i of domain e.
    let want = [
        -4.5,
        -4.5,
        5.5,
        5.5,
        16.0,
        -14.0 / 3.0,
        -14.0 / 3.0,
        -14.0 / 3.0,
    ];
    for (g, w) in w.iter().zip(want) {
        assert!((*g as f64 - w).abs() < 1e-5, "{g} vs {w}");
    }
    // The same against finite differences of the loss in each ℓ.
    for k in 0..ell.len() {
        let mut up = ell;
        up[k] += 1e-3;
        let (l2, ..) = batch_objective(&up, &doms, plan, &rex, &mut q);
        assert!(((l2 - loss) / 1e-3 - w[k] as f64).abs() < 1e-2);
    }
    // Risks summed over members, with one variance over them, make a different loss.
    let summed: BTreeMap<i32, f64> = [(0, 2.0 + 5.0), (1, 4.0 + 2.0)].into();
    let (old, _) = vrex(&summed, 10.0);
    assert!((old - 15.5).abs() < 1e-12);
    assert!((old - loss).abs() > 1.0);
    // τ scales every row's weight.
    let (_, w2, _) = batch_objective(&ell, &doms, EpochPlan { tau: 0.5, ..plan }, &rex, &mut q);
    assert!((w2[0] - 0.5 * w[0]).abs() < 1e-6);
}

#[test]
fn one_domain_trains_erm_by_default() {
    assert_eq!(Objective::Auto.resolve(1), Objective::Erm);
    assert_eq!(Objective::Auto.resolve(2), Objective::Vrex);
    let data = linear_gaussian(600, 0.1, &mut Rng::new(7));
    let mut cfg = small_cfg(0);
    cfg.rex = RexConfig::default();
    cfg.train.max_epochs = 3;
    let (_, s) = train_ensemble(&data, &cfg, BTreeMap::new(), &mut |_| {}).unwrap();
    assert_eq!((s.phase1_epochs, s.phase2_epochs), (3, 0));
}

#[test]
fn members_keep_their_best_snapshot_across_both_phases() {
    let data = two_domains(&mut Rng::new(3));
    let run = |beta: f64, selection: Selection| {
        let mut cfg = small_cfg(5);
        cfg.train.max_epochs = 6;
        cfg.rex = RexConfig {
            objective: Objective::Vrex,
            beta,
            selection,
            ..RexConfig::default()
        };
        let mut rows = Vec::new();
        let (m, s) =
            train_ensemble(&data, &cfg, BTreeMap::new(), &mut |e| rows.push(e.clone())).unwrap();
        (m, s, rows)
    };
    // A phase-2 metric Σ + β·Var with a huge β never beats the phase-1 best Σ: every member
    // ends on phase-1 weights, at the epoch of its best phase-1 metric.
    let (_, s, rows) = run(1e9, Selection::Best);
    assert_eq!(s.phase2_epochs, 6);
    assert!(
        s.weight_source.iter().all(|w| w.phase == 1),
        "{:?}",
        s.weight_source
    );
    for (e, w) in s.weight_source.iter().enumerate() {
        let best = rows[..6]
            .iter()
            .map(|r| r.holdout_metric[e])
            .fold(f64::INFINITY, f64::min);
        assert!(rows[w.epoch].holdout_metric[e] <= best * 1.0101);
    }
    // Phase 2 rows carry the phase-2 form of the metric; phase 1 rows Σ_e MSE_e.
    assert!(rows[6].holdout_metric[0] > 1e3 && rows[0].holdout_metric[0] < 1e3);
    // With β = 0 phase 2 keeps improving some members; "last" takes phase 2's last epoch.
    let (_, s0, _) = run(0.0, Selection::Best);
    assert!(s0.weight_source.iter().any(|w| w.phase == 2));
    let (_, sl, _) = run(0.0, Selection::Last);
    assert!(
        sl.weight_source
            .iter()
            .all(|w| (w.phase, w.epoch) == (2, 11))
    );
    // Elites are the best members on the final metric.
    assert_eq!(s0.elites, select_elites(&s0.holdout_metric, 2));
}

/// The train step is bit-identical for 1, 2 and 3 threads: a default-sized 7-member
/// ensemble (large enough that its members really are split across threads) trained for
/// two epochs — one ERM/phase-1, one V-REx with β = 10, whose penalty couples the members'
/// minibatch risks through scalars — gives the same weights, log-variance bounds,
/// optimiser state and epoch metrics.
#[test]
fn train_step_does_not_depend_on_the_thread_count() {
    let mut rng = Rng::new(11);
    let mut data = linear_gaussian(700, 0.1, &mut rng);
    data.domains = (0..700).map(|i| i % 2).collect();
    let cfg = ModelConfig {
        ensemble: EnsembleConfig::default(),
        train: DynTrainConfig {
            batch_size: 256,
            ..DynTrainConfig::default()
        },
        rex: RexConfig {
            objective: Objective::Vrex,
            beta: 10.0,
            ..RexConfig::default()
        },
    };
    let run = |threads: usize| {
        let mut t = Trainer::new(&data, &cfg, BTreeMap::new()).unwrap();
        t.set_threads(threads);
        let p1 = t.plan();
        let mut m1 = t.train_epoch(p1).unwrap();
        t.evaluate(&mut m1).unwrap();
        let p2 = EpochPlan {
            phase: 2,
            objective: Objective::Vrex,
            strength: 10.0,
            tau: 1.0,
        };
        let m2 = t.train_epoch(p2).unwrap();
        (
            t.model.net.params.clone(),
            t.model.max_logvar.clone(),
            t.model.min_logvar.clone(),
            t.opt_net.clone(),
            m1,
            m2,
        )
    };
    let one = run(1);
    assert!(one.0.iter().all(|x| x.is_finite()));
    assert!(one.5.var_risks > 0.0, "the V-REx penalty was exercised");
    assert_eq!(run(2), one);
    assert_eq!(run(3), one);
}
