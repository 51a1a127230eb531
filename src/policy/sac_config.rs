//! SAC's configuration: the study's two implementations ([`Flavour`]), their hyperparameters
//! ([`SacConfig`]) and temperature rules, and [`SacView`], the parameters a gradient pass reads
//! (so a second backend computes gradients without depending on the optimiser's state).
use serde::{Deserialize, Serialize};

use super::actor::Actor;
use super::critic::TwinCritic;
use crate::config::{self, ConfigError, Validate, at_least, check, finite, positive};
use crate::nn::EnsembleMlp;
use crate::nn::backend::Backend;

/// The study's two SAC implementations.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Flavour {
    /// softlearning: actor and α updated on every critic step.
    Softlearning,
    /// Delayed actor/α updates: every 2nd critic step (twice, as CleanRL).
    Delayed,
    /// The author's d3rlpy 1.1 fork as he ran it (the study's second implementation).
    D3rlpy,
}

impl Flavour {
    pub fn name(self) -> &'static str {
        match self {
            Flavour::Softlearning => "softlearning",
            Flavour::Delayed => "delayed",
            Flavour::D3rlpy => "d3rlpy",
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SacConfig {
    /// Hidden widths of actor and critics (softlearning: 256×256 ReLU).
    pub hidden: Vec<usize>,
    pub actor_lr: f32,
    pub critic_lr: f32,
    pub alpha_lr: f32,
    pub gamma: f32,
    /// Polyak coefficient of the target critics.
    pub tau: f32,
    pub batch_size: usize,
    /// Target entropy of the temperature loss (softlearning: −|A| = −6; MOPO uses −3).
    pub target_entropy: f32,
    pub init_log_alpha: f32,
    pub log_std_min: f32,
    pub log_std_max: f32,
    /// Critic loss = q_loss_scale · MSE (softlearning: 0.5).
    pub q_loss_scale: f32,
    pub reward_scale: f32,
    /// Actor and α are updated every `policy_delay` critic updates (1 = every update).
    pub policy_delay: usize,
    /// When and how the temperature is learned.
    pub temperature: TemperatureRule,
    /// The actor's step sees the critics after this update's critic step (CleanRL, d3rlpy:
    /// one optimiser step after the other). When false (softlearning, as MOPO runs it), every
    /// loss of an update comes from the same parameters: `_do_training` runs the Q, policy
    /// and α training ops in one `session.run`. Further actor steps of a delayed update
    /// (`policy_delay` > 1) always see the updated critics.
    pub actor_after_critic: bool,
    /// Who computes the gradients (`--backend`): native (src/nn) or burn (autodiff, needs a
    /// build with `--features burn`). The noise, Adam and the targets are native either way.
    pub backend: Backend,
}

/// The temperature update.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TemperatureRule {
    /// softlearning: after the actor, on the actor's sample: −mean(log α·(log π + H̄)).
    AfterActor,
    /// d3rlpy: before the critics, on a fresh sample: −mean(α·(log π + H̄)), so its gradient in
    /// log α carries a factor α.
    FirstScaled,
}

impl Default for SacConfig {
    fn default() -> SacConfig {
        SacConfig {
            hidden: vec![256, 256],
            actor_lr: 3e-4,
            critic_lr: 3e-4,
            alpha_lr: 3e-4,
            gamma: 0.99,
            tau: 0.005,
            batch_size: 256,
            target_entropy: -6.0,
            init_log_alpha: 0.0,
            log_std_min: -20.0,
            log_std_max: 2.0,
            q_loss_scale: 0.5,
            reward_scale: 1.0,
            policy_delay: 1,
            temperature: TemperatureRule::AfterActor,
            actor_after_critic: false,
            backend: Backend::Native,
        }
    }
}

impl SacConfig {
    pub fn for_flavour(flavour: Flavour) -> SacConfig {
        let mut c = SacConfig::default();
        c.apply_flavour(flavour);
        c
    }

    /// Sets the fields in which the flavours differ.
    pub fn apply_flavour(&mut self, flavour: Flavour) {
        let d = SacConfig::default();
        self.policy_delay = d.policy_delay;
        self.q_loss_scale = d.q_loss_scale;
        self.temperature = d.temperature;
        self.actor_after_critic = true;
        match flavour {
            Flavour::Softlearning => self.actor_after_critic = false,
            Flavour::Delayed => self.policy_delay = 2,
            Flavour::D3rlpy => {
                // d3rlpy's `EnsembleQFunction.compute_error` sums the critics' plain MSEs.
                self.q_loss_scale = 1.0;
                self.temperature = TemperatureRule::FirstScaled;
            }
        }
    }
}

/// Keys are under `sac.`, the section every config holding a `SacConfig` gives it.
impl Validate for SacConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        config::widths("sac.hidden", &self.hidden)?;
        positive("sac.actor_lr", self.actor_lr)?;
        positive("sac.critic_lr", self.critic_lr)?;
        positive("sac.alpha_lr", self.alpha_lr)?;
        check(
            self.gamma > 0.0 && self.gamma <= 1.0,
            "sac.gamma",
            self.gamma,
            "in (0, 1]",
        )?;
        check(
            self.tau > 0.0 && self.tau <= 1.0,
            "sac.tau",
            self.tau,
            "in (0, 1]",
        )?;
        at_least("sac.batch_size", self.batch_size, 1)?;
        finite("sac.target_entropy", self.target_entropy)?;
        finite("sac.init_log_alpha", self.init_log_alpha)?;
        finite("sac.log_std_min", self.log_std_min)?;
        finite("sac.log_std_max", self.log_std_max)?;
        check(
            self.log_std_min < self.log_std_max,
            "sac.log_std_min",
            self.log_std_min,
            format!("< sac.log_std_max = {}", self.log_std_max),
        )?;
        positive("sac.q_loss_scale", self.q_loss_scale)?;
        finite("sac.reward_scale", self.reward_scale)?;
        check(
            self.backend.available(),
            "sac.backend",
            self.backend,
            Backend::MISSING_BURN,
        )?;
        at_least("sac.policy_delay", self.policy_delay, 1)
    }
}

/// The parameters one update's gradient passes read: the networks, the targets and log α.
pub struct SacView<'a> {
    pub cfg: &'a SacConfig,
    pub actor: &'a Actor,
    pub critic: &'a TwinCritic,
    pub target: &'a EnsembleMlp,
    pub log_alpha: f32,
}

impl SacView<'_> {
    /// α = e^{log α}, as [`crate::policy::sac::Sac::alpha`].
    pub fn alpha(&self) -> f32 {
        self.log_alpha.exp()
    }
}

#[cfg(test)]
mod validate_tests {
    use super::*;

    fn err(f: impl FnOnce(&mut SacConfig)) -> String {
        let mut c = SacConfig::default();
        f(&mut c);
        c.validate().unwrap_err().to_string()
    }

    #[test]
    fn every_rule_names_its_key_and_value() {
        for f in [Flavour::Softlearning, Flavour::Delayed, Flavour::D3rlpy] {
            SacConfig::for_flavour(f).validate().unwrap();
        }
        let e = err(|c| c.hidden.clear());
        assert!(e.contains("`sac.hidden` = []"), "{e}");
        let e = err(|c| c.hidden = vec![0]);
        assert!(e.contains("`sac.hidden[0]` = 0"), "{e}");
        let e = err(|c| c.actor_lr = 0.0);
        assert!(e.contains("`sac.actor_lr` = 0") && e.contains("> 0"), "{e}");
        let e = err(|c| c.critic_lr = -1.0);
        assert!(e.contains("`sac.critic_lr` = -1"), "{e}");
        let e = err(|c| c.alpha_lr = f32::NAN);
        assert!(e.contains("`sac.alpha_lr` = NaN"), "{e}");
        let e = err(|c| c.gamma = 1.5);
        assert_eq!(e, "`sac.gamma` = 1.5: must be in (0, 1]");
        assert!(
            SacConfig {
                gamma: 1.0,
                ..SacConfig::default()
            }
            .validate()
            .is_ok()
        );
        let e = err(|c| c.tau = 0.0);
        assert!(e.contains("`sac.tau` = 0"), "{e}");
        let e = err(|c| c.batch_size = 0);
        assert!(e.contains("`sac.batch_size` = 0"), "{e}");
        let e = err(|c| c.log_std_min = 3.0);
        assert!(
            e.contains("`sac.log_std_min` = 3") && e.contains("< sac.log_std_max = 2"),
            "{e}"
        );
        let e = err(|c| c.q_loss_scale = 0.0);
        assert!(e.contains("`sac.q_loss_scale` = 0"), "{e}");
        let e = err(|c| c.reward_scale = f32::INFINITY);
        assert!(e.contains("`sac.reward_scale` = inf"), "{e}");
        let e = err(|c| c.policy_delay = 0);
        assert!(e.contains("`sac.policy_delay` = 0"), "{e}");
    }
}
