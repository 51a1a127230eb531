//! HalfCheetah with Gymnasium v4/v5 semantics on MuJoCo 2.2 (docs/METHOD.md §1).
//!
//! Observation (17) = qpos[1..9] ++ qvel[0..9]; action (6) clipped to [−1, 1] before stepping
//! (as D4RL's wrapper does); 5 `mj_step`s per env step then `mj_rnePostConstraint`, as
//! Gymnasium; reward = x_velocity − 0.1·Σa²; never terminated, truncated at 1000 steps.
use std::path::Path;
use std::sync::Arc;

use super::mujoco::{Data, Model, MujocoError};
use crate::rng::Rng;

pub const OBS_DIM: usize = 17;
pub const ACT_DIM: usize = 6;
pub const NQ: usize = 9;
pub const NV: usize = 9;
pub(crate) const FRAME_SKIP: usize = 5;
pub(crate) const MAX_EPISODE_STEPS: usize = 1000;
pub(crate) const FORWARD_REWARD_WEIGHT: f64 = 1.0;
pub(crate) const CTRL_COST_WEIGHT: f64 = 0.1;
pub(crate) const RESET_NOISE_SCALE: f64 = 0.1;

/// The model file, compiled into the binary so that no asset path has to be found at run time.
pub(crate) const HALF_CHEETAH_XML: &str = include_str!("../../assets/half_cheetah.xml");

/// D4RL's reference returns for HalfCheetah (random and expert), for normalised scores.
pub(crate) const D4RL_RANDOM_SCORE: f64 = -280.178953;
pub(crate) const D4RL_EXPERT_SCORE: f64 = 12135.0;

/// D4RL-normalised score ×100: 0 = random policy, 100 = expert.
pub(crate) fn d4rl_score(ret: f64) -> f64 {
    100.0 * (ret - D4RL_RANDOM_SCORE) / (D4RL_EXPERT_SCORE - D4RL_RANDOM_SCORE)
}

/// Stream of the initial states of evaluation episodes: episode i of seed s starts from
/// `Rng::derive(s, RESET_STREAM, i)`, in the real env and in learned models alike, so real and
/// model returns of one policy start from the same states.
pub(crate) const RESET_STREAM: u64 = 0xE7A1;

/// HalfCheetah's reward of a transition given only observations: forward velocity of the next
/// state (obs[8] is rootx's velocity) − 0.1·Σa². How a learned model's transitions are scored
/// with the true reward.
pub(crate) fn reward_from_obs(next_obs: &[f32], act: &[f32]) -> f64 {
    let ctrl: f64 = act.iter().map(|&a| (a as f64).powi(2)).sum();
    next_obs[8] as f64 - CTRL_COST_WEIGHT * ctrl
}

/// HalfCheetah never terminates (MOPO's static termination function for it).
pub(crate) fn never_terminates(_obs: &[f32], _act: &[f32], _next_obs: &[f32]) -> bool {
    false
}

pub type Obs = [f64; OBS_DIM];
pub type Action = [f64; ACT_DIM];

/// Gymnasium's `info` dict of one step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepInfo {
    pub x_position: f64,
    pub x_velocity: f64,
    pub reward_forward: f64,
    pub reward_ctrl: f64,
}

/// What one env step returns. `terminated` and `truncated` stay apart: only `terminated`
/// stops bootstrapping.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Step {
    pub obs: Obs,
    pub reward: f64,
    pub terminated: bool,
    pub truncated: bool,
    pub info: StepInfo,
}

pub struct HalfCheetah {
    data: Data,
    init_qpos: [f64; NQ],
    init_qvel: [f64; NV],
    elapsed: usize,
    max_episode_steps: usize,
}

impl HalfCheetah {
    /// The standard cheetah from the embedded model file.
    pub fn new() -> Result<HalfCheetah, MujocoError> {
        Ok(Self::from_model(Arc::new(Self::load_model()?)))
    }

    /// Compiles the embedded model (share one across many envs with [`HalfCheetah::from_model`]).
    pub fn load_model() -> Result<Model, MujocoError> {
        Model::from_xml_str("half_cheetah.xml", HALF_CHEETAH_XML)
    }

    /// A cheetah from another XML file with the same joint layout (nq = nv = 9, nu = 6).
    pub fn from_xml_file(path: &Path) -> Result<HalfCheetah, MujocoError> {
        let model = Model::from_xml_file(path)?;
        if model.nq() != NQ || model.nv() != NV || model.nu() != ACT_DIM {
            return Err(MujocoError::Load {
                name: path.display().to_string(),
                message: format!(
                    "expected nq={NQ}, nv={NV}, nu={ACT_DIM} for HalfCheetah, found nq={}, nv={}, nu={}",
                    model.nq(),
                    model.nv(),
                    model.nu()
                ),
            });
        }
        Ok(Self::from_model(Arc::new(model)))
    }

    pub fn from_model(model: Arc<Model>) -> HalfCheetah {
        assert_eq!(
            (model.nq(), model.nv(), model.nu()),
            (NQ, NV, ACT_DIM),
            "not a HalfCheetah model"
        );
        let mut init_qpos = [0.0; NQ];
        init_qpos.copy_from_slice(model.qpos0());
        let mut data = Data::new(model);
        data.reset();
        data.forward();
        HalfCheetah {
            data,
            init_qpos,
            init_qvel: [0.0; NV],
            elapsed: 0,
            max_episode_steps: MAX_EPISODE_STEPS,
        }
    }

    pub fn with_max_episode_steps(mut self, n: usize) -> HalfCheetah {
        self.max_episode_steps = n;
        self
    }

    pub fn model(&self) -> &Model {
        self.data.model()
    }

    /// Seconds of simulated time per env step (0.05).
    pub fn dt(&self) -> f64 {
        self.data.model().timestep() * FRAME_SKIP as f64
    }

    /// Starts an episode with reset noise drawn from a generator seeded by `seed`.
    pub fn reset(&mut self, seed: u64) -> Obs {
        self.reset_with(&mut Rng::new(seed))
    }

    /// Starts an episode: qpos = init + U(±0.1), qvel = init + 0.1·N(0, 1).
    pub fn reset_with(&mut self, rng: &mut Rng) -> Obs {
        self.data.reset();
        let mut qpos = self.init_qpos;
        for q in &mut qpos {
            *q += rng.uniform_range(-RESET_NOISE_SCALE, RESET_NOISE_SCALE);
        }
        let mut qvel = self.init_qvel;
        for v in &mut qvel {
            *v += RESET_NOISE_SCALE * rng.normal();
        }
        self.set_state(&qpos, &qvel);
        self.elapsed = 0;
        self.obs()
    }

    /// As Gymnasium's `set_state`: overwrite qpos and qvel, then `mj_forward`. Does not touch
    /// the episode's step counter.
    pub fn set_state(&mut self, qpos: &[f64], qvel: &[f64]) {
        assert_eq!(qpos.len(), NQ, "qpos must have {NQ} values");
        assert_eq!(qvel.len(), NV, "qvel must have {NV} values");
        self.data.qpos_mut().copy_from_slice(qpos);
        self.data.qvel_mut().copy_from_slice(qvel);
        self.data.forward();
    }

    pub fn qpos(&self) -> &[f64] {
        self.data.qpos()
    }

    pub fn qvel(&self) -> &[f64] {
        self.data.qvel()
    }

    /// Puts the simulator in the state an observation describes. HalfCheetah's dynamics do not
    /// depend on rootx, which the observation leaves out, so it is set to 0:
    /// qpos = [0, obs[0..8]], qvel = obs[8..17].
    pub fn set_state_from_obs(&mut self, obs: &[f32]) {
        let mut qpos = [0.0f64; NQ];
        for j in 0..NQ - 1 {
            qpos[j + 1] = obs[j] as f64;
        }
        let qvel: Vec<f64> = obs[NQ - 1..].iter().map(|&x| x as f64).collect();
        self.set_state(&qpos, &qvel);
    }

    pub fn obs(&self) -> Obs {
        let mut o = [0.0; OBS_DIM];
        o[..NQ - 1].copy_from_slice(&self.data.qpos()[1..]);
        o[NQ - 1..].copy_from_slice(self.data.qvel());
        o
    }

    /// One env step. The action is clipped to [−1, 1]; the control cost uses the clipped action.
    pub fn step(&mut self, action: &[f64]) -> Step {
        assert_eq!(
            action.len(),
            ACT_DIM,
            "HalfCheetah actions have {ACT_DIM} values"
        );
        let mut a = [0.0; ACT_DIM];
        for (dst, &src) in a.iter_mut().zip(action) {
            *dst = src.clamp(-1.0, 1.0);
        }
        let x_before = self.data.qpos()[0];
        self.data.ctrl_mut().copy_from_slice(&a);
        for _ in 0..FRAME_SKIP {
            self.data.step();
        }
        self.data.rne_post_constraint();
        let x_after = self.data.qpos()[0];
        let x_velocity = (x_after - x_before) / self.dt();
        let reward_forward = FORWARD_REWARD_WEIGHT * x_velocity;
        let reward_ctrl = -CTRL_COST_WEIGHT * a.iter().map(|v| v * v).sum::<f64>();
        self.elapsed += 1;
        Step {
            obs: self.obs(),
            reward: reward_forward + reward_ctrl,
            terminated: false,
            truncated: self.elapsed >= self.max_episode_steps,
            info: StepInfo {
                x_position: x_after,
                x_velocity,
                reward_forward,
                reward_ctrl,
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn random_action(rng: &mut Rng) -> Action {
        std::array::from_fn(|_| rng.uniform_range(-1.0, 1.0))
    }

    #[test]
    fn model_matches_the_gym_cheetah() {
        let m = HalfCheetah::load_model().unwrap();
        assert_eq!((m.nq(), m.nv(), m.nu()), (9, 9, 6));
        // world + torso + 3 back-leg + 3 front-leg bodies
        assert_eq!(m.nbody(), 8);
        assert_eq!(m.njnt(), 9);
        assert!((m.total_mass() - 14.0).abs() < 1e-9, "{}", m.total_mass());
        assert_eq!(
            m.actuator_gear(),
            vec![120.0, 90.0, 60.0, 120.0, 60.0, 30.0]
        );
        assert_eq!(m.timestep(), 0.01);
        assert_eq!(m.qpos0(), &[0.0; 9]);
    }

    #[test]
    fn dims_and_determinism() {
        let mut a = HalfCheetah::new().unwrap();
        let mut b = HalfCheetah::new().unwrap();
        let mut c = HalfCheetah::new().unwrap();
        assert_eq!(a.reset(3), b.reset(3));
        assert_ne!(a.reset(3), c.reset(4));
        b.reset(3);
        c.reset(4);
        let mut rng = Rng::new(0);
        for _ in 0..200 {
            let act = random_action(&mut rng);
            let (sa, sb, sc) = (a.step(&act), b.step(&act), c.step(&act));
            assert_eq!(sa.obs.len(), OBS_DIM);
            assert_eq!(sa, sb);
            assert_ne!(sa.obs, sc.obs);
        }
    }

    #[test]
    fn reward_identity_and_truncation() {
        let mut env = HalfCheetah::new().unwrap();
        env.reset(11);
        let mut rng = Rng::new(5);
        let mut steps = 0;
        loop {
            let x_before = env.qpos()[0];
            let act = random_action(&mut rng);
            let s = env.step(&act);
            steps += 1;
            let ctrl: f64 = act.iter().map(|v| v * v).sum();
            let xv = (env.qpos()[0] - x_before) / 0.05;
            assert!((s.reward - (xv - 0.1 * ctrl)).abs() < 1e-9);
            assert!((s.info.x_velocity - xv).abs() < 1e-9);
            assert!((s.info.reward_forward + s.info.reward_ctrl - s.reward).abs() < 1e-12);
            assert!(!s.terminated);
            if s.truncated {
                break;
            }
        }
        assert_eq!(steps, 1000);
    }

    #[test]
    fn clipped_actions_cost_as_clipped() {
        let mut a = HalfCheetah::new().unwrap();
        let mut b = HalfCheetah::new().unwrap();
        a.reset(1);
        b.reset(1);
        let sa = a.step(&[5.0, -5.0, 1.0, -1.0, 2.0, -2.0]);
        let sb = b.step(&[1.0, -1.0, 1.0, -1.0, 1.0, -1.0]);
        assert_eq!(sa, sb);
        assert!((sa.info.reward_ctrl + 0.6).abs() < 1e-12);
    }

    #[test]
    fn set_state_round_trips_and_reproduces_steps() {
        let mut env = HalfCheetah::new().unwrap();
        env.reset(2);
        let mut rng = Rng::new(9);
        for _ in 0..50 {
            env.step(&random_action(&mut rng));
        }
        let (qpos, qvel) = (env.qpos().to_vec(), env.qvel().to_vec());
        let mut other = HalfCheetah::new().unwrap();
        other.reset(77);
        other.set_state(&qpos, &qvel);
        assert_eq!(other.qpos(), &qpos[..]);
        assert_eq!(other.qvel(), &qvel[..]);
        assert_eq!(other.obs(), env.obs());
        let act = random_action(&mut rng);
        let (s1, s2) = (env.step(&act), other.step(&act));
        for (x, y) in s1.obs.iter().zip(&s2.obs) {
            assert!((x - y).abs() < 1e-6, "{x} vs {y}");
        }
    }

    #[test]
    fn random_policy_return_is_d4rl_like() {
        let model = Arc::new(HalfCheetah::load_model().unwrap());
        let mut env = HalfCheetah::from_model(model);
        let mut rng = Rng::new(123);
        let mut returns = Vec::new();
        for ep in 0..50 {
            env.reset(1000 + ep);
            let mut ret = 0.0;
            loop {
                let s = env.step(&random_action(&mut rng));
                ret += s.reward;
                if s.truncated {
                    break;
                }
            }
            returns.push(ret);
        }
        let mean = returns.iter().sum::<f64>() / returns.len() as f64;
        assert!(
            (-380.0..=-180.0).contains(&mean),
            "random mean return {mean}"
        );
    }
}
