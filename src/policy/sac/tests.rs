use super::*;
use crate::policy::replay::Replay;

fn toy_batch(rng: &mut Rng, n: usize) -> Batch {
    let mut r = Replay::new(3, 2, 1000);
    for _ in 0..200 {
        let o: Vec<f32> = (0..3).map(|_| rng.normal() as f32).collect();
        let a: Vec<f32> = (0..2)
            .map(|_| rng.uniform_range(-1.0, 1.0) as f32)
            .collect();
        let no: Vec<f32> = o.iter().map(|x| x * 0.9).collect();
        r.push(&o, &a, o[0] - a[0] * a[0], &no, false);
    }
    let mut b = Batch::default();
    r.sample_into(n, rng, &mut b);
    b
}

#[test]
fn update_is_deterministic_and_reduces_critic_loss() {
    let mut cfg = SacConfig {
        hidden: vec![32, 32],
        target_entropy: -2.0,
        ..SacConfig::default()
    };
    cfg.critic_lr = 1e-3;
    let mut rng = Rng::new(1);
    let b = toy_batch(&mut rng, 64);
    let mut a = Sac::new(cfg.clone(), 3, 2, &mut Rng::new(7));
    let mut c = Sac::new(cfg, 3, 2, &mut Rng::new(7));
    let (mut ra, mut rc) = (Rng::new(2), Rng::new(2));
    let first = a.update(&b, &mut ra);
    c.update(&b, &mut rc);
    let mut last = first;
    for _ in 0..300 {
        last = a.update(&b, &mut ra);
        c.update(&b, &mut rc);
    }
    assert!(last.is_finite());
    assert_eq!(a.actor.net.params, c.actor.net.params);
    assert_eq!(a.target.params, c.target.params);
    assert!(
        last.critic_loss < first.critic_loss,
        "{} → {}",
        first.critic_loss,
        last.critic_loss
    );
    // α moves toward the entropy target.
    assert!(a.alpha() != 1.0);
}

/// softlearning's actor step comes from the parameters the critic step started from (one
/// `session.run` of every training op); CleanRL's and d3rlpy's order sees the new critics.
#[test]
fn softlearning_takes_every_gradient_from_the_same_parameters() {
    let base = SacConfig {
        hidden: vec![32, 32],
        target_entropy: -2.0,
        ..SacConfig::default()
    };
    let b = toy_batch(&mut Rng::new(1), 64);
    for after in [false, true] {
        let cfg = SacConfig {
            actor_after_critic: after,
            ..base.clone()
        };
        for threads in [1, 2] {
            let mut sac = Sac::new(cfg.clone(), 3, 2, &mut Rng::new(7));
            sac.threads = threads;
            let mut probe = Sac::new(cfg.clone(), 3, 2, &mut Rng::new(7));
            let mut r = Rng::new(2);
            let eps_next = probe.actor.noise(64, &mut r);
            let eps = probe.actor.noise(64, &mut r);
            let g = probe.gradients(Backend::Native, &b, &[], &eps_next, &eps);
            let mut want = probe.actor.net.params.clone();
            probe.actor_opt.update(&mut want, &g.actor);
            let st = sac.update(&b, &mut Rng::new(2));
            assert_eq!(st.actor_loss == g.actor_loss, !after, "after {after}");
            assert_eq!(sac.actor.net.params == want, !after, "after {after}");
        }
    }
    assert!(!SacConfig::for_flavour(Flavour::Softlearning).actor_after_critic);
    assert!(SacConfig::for_flavour(Flavour::Delayed).actor_after_critic);
    assert!(SacConfig::for_flavour(Flavour::D3rlpy).actor_after_critic);
}

/// N updates at the default sizes (256×256, batch 256: large enough that the twin critics
/// really run on two threads) give the same bits — weights of actor, critics and targets,
/// α, every optimiser moment and every update's losses — for 1, 2 and 3 threads, in all
/// three flavours.
#[test]
fn updates_do_not_depend_on_the_thread_count() {
    let mut rng = Rng::new(4);
    let mut r = Replay::new(17, 6, 2000);
    for _ in 0..2000 {
        let o: Vec<f32> = (0..17).map(|_| rng.normal() as f32).collect();
        let a: Vec<f32> = (0..6)
            .map(|_| rng.uniform_range(-1.0, 1.0) as f32)
            .collect();
        let no: Vec<f32> = o.iter().map(|x| x * 0.9 + 0.1).collect();
        r.push(&o, &a, o[0] - a[0] * a[0], &no, rng.uniform() < 0.05);
    }
    for flavour in [Flavour::Softlearning, Flavour::Delayed, Flavour::D3rlpy] {
        let run = |threads: usize| {
            let mut sac = Sac::new(SacConfig::for_flavour(flavour), 17, 6, &mut Rng::new(9));
            sac.threads = threads;
            let mut rng = Rng::new(10);
            let mut b = Batch::default();
            let mut stats = Vec::new();
            for _ in 0..6 {
                b.clear();
                r.sample_into(256, &mut rng, &mut b);
                stats.push(format!("{:?}", sac.update(&b, &mut rng)));
            }
            (
                sac.actor.net.params,
                sac.critic.net.params,
                sac.target.params,
                sac.log_alpha,
                [sac.actor_opt, sac.critic_opt, sac.alpha_opt],
                stats,
            )
        };
        let one = run(1);
        assert_eq!(run(2), one, "{flavour:?}");
        assert_eq!(run(3), one, "{flavour:?}");
    }
}

#[test]
fn checkpoints_keep_adam_as_arrays_and_old_json_ones_still_load() {
    let cfg = SacConfig {
        hidden: vec![8],
        ..SacConfig::default()
    };
    let mut rng = Rng::new(1);
    let b = toy_batch(&mut rng, 16);
    let mut sac = Sac::new(cfg, 3, 2, &mut Rng::new(3));
    for _ in 0..3 {
        sac.update(&b, &mut rng);
    }
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("c.h5");
    let mut w = StoreWriter::new();
    sac.save_into(&mut w, "sac");
    w.write(&p).unwrap();
    let r = StoreReader::open(&p).unwrap();
    assert!(!r.has("sac/actor_opt"));
    assert_eq!(
        r.f32("sac/tensors/target.q2.2.bias", Some(1)).unwrap(),
        sac.target.member_biases(1, 1)
    );
    assert_eq!(r.u64("sac/optim/critic/step").unwrap(), 3);
    assert_eq!(r.f32("sac/optim/actor/v", None).unwrap(), sac.actor_opt.v);
    let back = Sac::load_from(&r, "sac", 3, 2).unwrap();
    for (a, b) in sac.optimisers().iter().zip(back.optimisers()) {
        assert_eq!(a.1, b.1, "{}", a.0);
    }
    assert_eq!(back.actor.net.params, sac.actor.net.params);

    // The format without the arrays, which loading still reads: every Adam as JSON text.
    let old = dir.path().join("old.h5");
    let mut w = StoreWriter::new();
    w.f32("sac/actor", &sac.actor.net.params)
        .f32("sac/critic", &sac.critic.net.params)
        .f32("sac/target", &sac.target.params)
        .json("sac/actor_opt", &sac.actor_opt)
        .json("sac/critic_opt", &sac.critic_opt)
        .json("sac/alpha_opt", &sac.alpha_opt)
        .json("sac/log_alpha", &sac.log_alpha)
        .json("sac/updates", &sac.updates)
        .json("sac/config", &sac.cfg);
    w.write(&old).unwrap();
    let back = Sac::load_from(&StoreReader::open(&old).unwrap(), "sac", 3, 2).unwrap();
    for (a, b) in sac.optimisers().iter().zip(back.optimisers()) {
        assert_eq!(a.1, b.1, "{}", a.0);
    }
    assert_eq!(back.updates, sac.updates);
}

#[test]
fn delayed_flavour_updates_actor_every_second_step() {
    let cfg = SacConfig {
        hidden: vec![16],
        policy_delay: 2,
        ..SacConfig::default()
    };
    let mut rng = Rng::new(1);
    let b = toy_batch(&mut rng, 16);
    let mut sac = Sac::new(cfg, 3, 2, &mut Rng::new(3));
    let s0 = sac.update(&b, &mut rng);
    let before = sac.actor.net.params.clone();
    let s1 = sac.update(&b, &mut rng);
    assert!(s0.actor_loss.is_finite() && s1.actor_loss.is_nan());
    assert_eq!(before, sac.actor.net.params);
    assert_eq!(sac.actor_opt.step, 2); // two actor steps on update 0
}

#[test]
fn d3rlpy_updates_the_temperature_first_with_the_alpha_scaled_loss() {
    let cfg = SacConfig {
        hidden: vec![16],
        target_entropy: -2.0,
        ..SacConfig::for_flavour(Flavour::D3rlpy)
    };
    assert_eq!((cfg.q_loss_scale, cfg.policy_delay), (1.0, 1));
    let b = toy_batch(&mut Rng::new(1), 32);
    let mut sac = Sac::new(cfg.clone(), 3, 2, &mut Rng::new(7));
    let before = sac.log_alpha;
    let st = sac.update(&b, &mut Rng::new(2));
    // The critics and actor already used the new α.
    assert_eq!(st.alpha, sac.alpha());
    assert_ne!(sac.log_alpha, before);
    // Its loss is −α·(log π + H̄) at α = 1 on a fresh sample; Adam's first step moves log α
    // by lr against the sign of that gradient.
    let mut probe = Sac::new(cfg, 3, 2, &mut Rng::new(7));
    let mut r = Rng::new(2);
    probe.actor.sample(
        &b.obs,
        32,
        &mut r,
        &mut probe.scratch.actor.actor_cache,
        &mut probe.scratch.actor.sample,
    );
    let lp: f32 = probe.scratch.actor.sample.log_probs.iter().sum::<f32>() / 32.0;
    assert!((st.alpha_loss - (-(lp - 2.0))).abs() < 1e-4);
    let want = before - 3e-4 * (-(lp - 2.0)).signum();
    assert!(
        (sac.log_alpha - want).abs() < 1e-6,
        "{} vs {want}",
        sac.log_alpha
    );
    // softlearning records the α its update started from.
    let mut soft = Sac::new(
        SacConfig {
            hidden: vec![16],
            ..SacConfig::default()
        },
        3,
        2,
        &mut Rng::new(7),
    );
    let a0 = soft.alpha();
    let st = soft.update(&b, &mut Rng::new(2));
    assert_eq!(st.alpha, a0);
    assert_ne!(soft.alpha(), a0);
}
