//! A locomotion task with Gymnasium v5 semantics on MuJoCo 2.2 (docs/METHOD.md §1): one
//! simulator and one step for HalfCheetah, Hopper and Walker2d, told apart by their [`Task`].
//!
//! Observation = qpos[1..] ++ qvel (velocities clipped to ±10 for Hopper and Walker2d); the
//! action is clipped to [−1, 1] before stepping (as D4RL's wrapper does); `frame_skip`
//! `mj_step`s per env step then `mj_rnePostConstraint`, as Gymnasium; reward = forward
//! velocity + healthy reward (only when the step ends healthy) − control cost; an unhealthy
//! state terminates; every task truncates at 1000 steps.
use std::path::Path;
use std::sync::Arc;

use super::mujoco::{Data, Model, MujocoError};
use super::task::{MAX_EPISODE_STEPS, Task};
use crate::rng::Rng;

/// Stream of the initial states of evaluation episodes: episode i of seed s starts from
/// `Rng::derive(s, RESET_STREAM, i)`, in the real env and in learned models alike, so real and
/// model returns of one policy start from the same states.
pub(crate) const RESET_STREAM: u64 = 0xE7A1;

/// Gymnasium's `info` dict of one step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepInfo {
    pub x_position: f64,
    pub x_velocity: f64,
    pub reward_forward: f64,
    pub reward_ctrl: f64,
    /// The healthy reward earned (always 0 for HalfCheetah).
    pub reward_survive: f64,
}

/// What one env step returns. `terminated` and `truncated` stay apart: only `terminated`
/// stops bootstrapping.
#[derive(Clone, Debug, PartialEq)]
pub struct Step {
    pub obs: Vec<f64>,
    pub reward: f64,
    pub terminated: bool,
    pub truncated: bool,
    pub info: StepInfo,
}

pub struct Env {
    task: Task,
    data: Data,
    init_qpos: Vec<f64>,
    init_qvel: Vec<f64>,
    elapsed: usize,
    max_episode_steps: usize,
}

impl Task {
    /// Compiles the task's embedded model (share one across many envs with
    /// [`Env::from_model`]); no asset path is looked up at run time.
    pub fn load_model(self) -> Result<Model, MujocoError> {
        let s = self.spec();
        Model::from_xml_str(s.xml_name, s.xml)
    }

    /// Whether a compiled model has this task's joint and actuator layout.
    fn check_model(self, model: &Model, name: &str) -> Result<(), MujocoError> {
        if (model.nq(), model.nv(), model.nu()) == (self.nq(), self.nv(), self.act_dim()) {
            return Ok(());
        }
        Err(MujocoError::Load {
            name: name.to_string(),
            message: format!(
                "expected nq={}, nv={}, nu={} for {}, found nq={}, nv={}, nu={}",
                self.nq(),
                self.nv(),
                self.act_dim(),
                self,
                model.nq(),
                model.nv(),
                model.nu()
            ),
        })
    }
}

/// A task with its compiled model, shared by the many envs (threads, lockstep episodes) that
/// step it.
#[derive(Clone)]
pub struct Sim {
    pub task: Task,
    pub model: Arc<Model>,
}

impl Sim {
    /// The task's standard model.
    pub fn new(task: Task) -> Result<Sim, MujocoError> {
        Ok(Sim {
            task,
            model: Arc::new(task.load_model()?),
        })
    }

    /// The task on another XML file with the same joint layout.
    pub fn from_xml_file(task: Task, path: &Path) -> Result<Sim, MujocoError> {
        let model = Model::from_xml_file(path)?;
        task.check_model(&model, &path.display().to_string())?;
        Ok(Sim {
            task,
            model: Arc::new(model),
        })
    }

    /// A fresh env on the shared model.
    pub fn env(&self) -> Env {
        Env::from_model(self.task, self.model.clone())
    }
}

impl Env {
    /// The task's standard model from its embedded file.
    pub fn new(task: Task) -> Result<Env, MujocoError> {
        Ok(Self::from_model(task, Arc::new(task.load_model()?)))
    }

    /// The task on another XML file with the same joint layout.
    pub fn from_xml_file(task: Task, path: &Path) -> Result<Env, MujocoError> {
        let model = Model::from_xml_file(path)?;
        task.check_model(&model, &path.display().to_string())?;
        Ok(Self::from_model(task, Arc::new(model)))
    }

    pub fn from_model(task: Task, model: Arc<Model>) -> Env {
        assert!(
            task.check_model(&model, "model").is_ok(),
            "not a {task} model"
        );
        let init_qpos = model.qpos0().to_vec();
        let init_qvel = vec![0.0; task.nv()];
        let mut data = Data::new(model);
        data.reset();
        data.forward();
        Env {
            task,
            data,
            init_qpos,
            init_qvel,
            elapsed: 0,
            max_episode_steps: MAX_EPISODE_STEPS,
        }
    }

    pub fn with_max_episode_steps(mut self, n: usize) -> Env {
        self.max_episode_steps = n;
        self
    }

    pub fn task(&self) -> Task {
        self.task
    }

    pub fn model(&self) -> &Model {
        self.data.model()
    }

    /// Seconds of simulated time per env step (timestep × frame skip).
    pub fn dt(&self) -> f64 {
        self.data.model().timestep() * self.task.spec().frame_skip as f64
    }

    /// Starts an episode with reset noise drawn from a generator seeded by `seed`.
    pub fn reset(&mut self, seed: u64) -> Vec<f64> {
        self.reset_with(&mut Rng::new(seed))
    }

    /// Starts an episode: qpos = init + U(±scale); qvel = init + U(±scale), or
    /// init + scale·N(0, 1) for HalfCheetah (Gymnasium v5's `reset_model`s).
    pub fn reset_with(&mut self, rng: &mut Rng) -> Vec<f64> {
        let noise = self.task.spec().reset;
        self.data.reset();
        let mut qpos = self.init_qpos.clone();
        for q in &mut qpos {
            *q += rng.uniform_range(-noise.scale, noise.scale);
        }
        let mut qvel = self.init_qvel.clone();
        for v in &mut qvel {
            *v += if noise.qvel_normal {
                noise.scale * rng.normal()
            } else {
                rng.uniform_range(-noise.scale, noise.scale)
            };
        }
        self.set_state(&qpos, &qvel);
        self.elapsed = 0;
        self.obs()
    }

    /// As Gymnasium's `set_state`: overwrite qpos and qvel, then `mj_forward`. Does not touch
    /// the episode's step counter.
    pub fn set_state(&mut self, qpos: &[f64], qvel: &[f64]) {
        let (nq, nv) = (self.task.nq(), self.task.nv());
        assert_eq!(qpos.len(), nq, "qpos must have {nq} values");
        assert_eq!(qvel.len(), nv, "qvel must have {nv} values");
        self.data.qpos_mut().copy_from_slice(qpos);
        self.data.qvel_mut().copy_from_slice(qvel);
        self.data.forward();
    }

    /// [`Env::set_state`] from a fresh simulator: everything a step reads from the steps before
    /// it (the constraint solver's warm start, time, actuator state) is reset first, so the
    /// step that follows is a function of (qpos, qvel, action) alone — the same on any worker,
    /// after any history, and after a resume.
    pub fn restart_at(&mut self, qpos: &[f64], qvel: &[f64]) {
        self.data.reset();
        self.set_state(qpos, qvel);
    }

    pub fn qpos(&self) -> &[f64] {
        self.data.qpos()
    }

    pub fn qvel(&self) -> &[f64] {
        self.data.qvel()
    }

    /// Puts the simulator in the state an observation describes. No task's dynamics depend on
    /// rootx, which the observation leaves out, so it is set to 0: qpos = [0, obs[..nq−1]],
    /// qvel = obs[nq−1..]. Where the observation clips velocities (Hopper, Walker2d) a clipped
    /// velocity is taken as it is. Starts from a fresh simulator ([`Env::restart_at`]).
    pub fn set_state_from_obs(&mut self, obs: &[f32]) {
        let nq = self.task.nq();
        let mut qpos = vec![0.0f64; nq];
        for j in 0..nq - 1 {
            qpos[j + 1] = obs[j] as f64;
        }
        let qvel: Vec<f64> = obs[nq - 1..].iter().map(|&x| x as f64).collect();
        self.restart_at(&qpos, &qvel);
    }

    pub fn obs(&self) -> Vec<f64> {
        let mut o = Vec::with_capacity(self.task.obs_dim());
        o.extend_from_slice(&self.data.qpos()[1..]);
        match self.task.spec().qvel_clip {
            None => o.extend_from_slice(self.data.qvel()),
            Some(c) => o.extend(self.data.qvel().iter().map(|v| v.clamp(-c, c))),
        }
        o
    }

    /// Gymnasium v5's `is_healthy` of the current state (always true for HalfCheetah).
    pub fn is_healthy(&self) -> bool {
        self.task.is_healthy(self.data.qpos(), self.data.qvel())
    }

    /// One env step. The action is clipped to [−1, 1]; the control cost uses the clipped action.
    pub fn step(&mut self, action: &[f64]) -> Step {
        let spec = self.task.spec();
        assert_eq!(
            action.len(),
            spec.act_dim,
            "{} actions have {} values",
            self.task,
            spec.act_dim
        );
        let a: Vec<f64> = action.iter().map(|v| v.clamp(-1.0, 1.0)).collect();
        let x_before = self.data.qpos()[0];
        self.data.ctrl_mut().copy_from_slice(&a);
        for _ in 0..spec.frame_skip {
            self.data.step();
        }
        self.data.rne_post_constraint();
        let x_after = self.data.qpos()[0];
        let x_velocity = (x_after - x_before) / self.dt();
        let reward_forward = spec.forward_reward_weight * x_velocity;
        let ctrl_cost = spec.ctrl_cost_weight * a.iter().map(|v| v * v).sum::<f64>();
        let healthy = self.is_healthy();
        let reward_survive = if healthy { spec.healthy_reward } else { 0.0 };
        let reward = if spec.health.is_some() {
            reward_forward + reward_survive - ctrl_cost
        } else {
            reward_forward + -ctrl_cost
        };
        self.elapsed += 1;
        let terminated = !healthy;
        Step {
            obs: self.obs(),
            reward,
            terminated,
            truncated: self.elapsed >= self.max_episode_steps,
            info: StepInfo {
                x_position: x_after,
                x_velocity,
                reward_forward,
                reward_ctrl: -ctrl_cost,
                reward_survive,
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn random_action(rng: &mut Rng, task: Task) -> Vec<f64> {
        (0..task.act_dim())
            .map(|_| rng.uniform_range(-1.0, 1.0))
            .collect()
    }

    fn cheetah() -> Env {
        Env::new(Task::HalfCheetah).unwrap()
    }

    #[test]
    fn model_matches_the_gym_cheetah() {
        let m = Task::HalfCheetah.load_model().unwrap();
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
        let mut a = cheetah();
        let mut b = cheetah();
        let mut c = cheetah();
        assert_eq!(a.reset(3), b.reset(3));
        assert_ne!(a.reset(3), c.reset(4));
        b.reset(3);
        c.reset(4);
        let mut rng = Rng::new(0);
        for _ in 0..200 {
            let act = random_action(&mut rng, Task::HalfCheetah);
            let (sa, sb, sc) = (a.step(&act), b.step(&act), c.step(&act));
            assert_eq!(sa.obs.len(), 17);
            assert_eq!(sa, sb);
            assert_ne!(sa.obs, sc.obs);
        }
    }

    #[test]
    fn reward_identity_and_truncation() {
        let mut env = cheetah();
        env.reset(11);
        let mut rng = Rng::new(5);
        let mut steps = 0;
        loop {
            let x_before = env.qpos()[0];
            let act = random_action(&mut rng, Task::HalfCheetah);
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
        let mut a = cheetah();
        let mut b = cheetah();
        a.reset(1);
        b.reset(1);
        let sa = a.step(&[5.0, -5.0, 1.0, -1.0, 2.0, -2.0]);
        let sb = b.step(&[1.0, -1.0, 1.0, -1.0, 1.0, -1.0]);
        assert_eq!(sa, sb);
        assert!((sa.info.reward_ctrl + 0.6).abs() < 1e-12);
    }

    #[test]
    fn a_step_after_restart_at_does_not_depend_on_the_steps_before() {
        for task in [Task::HalfCheetah, Task::Hopper, Task::Walker2d] {
            let mut rng = Rng::new(4);
            let mut used = Env::new(task).unwrap();
            used.reset(3);
            for _ in 0..200 {
                if used.step(&random_action(&mut rng, task)).terminated {
                    used.reset(5);
                }
            }
            let (qpos, qvel) = (used.qpos().to_vec(), used.qvel().to_vec());
            let act = random_action(&mut rng, task);
            used.restart_at(&qpos, &qvel);
            let a = used.step(&act);
            let mut fresh = Env::new(task).unwrap();
            fresh.restart_at(&qpos, &qvel);
            assert_eq!(a, fresh.step(&act), "{task:?}");
        }
    }

    #[test]
    fn set_state_round_trips_and_reproduces_steps() {
        let mut env = cheetah();
        env.reset(2);
        let mut rng = Rng::new(9);
        for _ in 0..50 {
            env.step(&random_action(&mut rng, Task::HalfCheetah));
        }
        let (qpos, qvel) = (env.qpos().to_vec(), env.qvel().to_vec());
        let mut other = cheetah();
        other.reset(77);
        other.set_state(&qpos, &qvel);
        assert_eq!(other.qpos(), &qpos[..]);
        assert_eq!(other.qvel(), &qvel[..]);
        assert_eq!(other.obs(), env.obs());
        let act = random_action(&mut rng, Task::HalfCheetah);
        let (s1, s2) = (env.step(&act), other.step(&act));
        for (x, y) in s1.obs.iter().zip(&s2.obs) {
            assert!((x - y).abs() < 1e-6, "{x} vs {y}");
        }
    }

    #[test]
    fn random_policy_return_is_d4rl_like() {
        let model = Arc::new(Task::HalfCheetah.load_model().unwrap());
        let mut env = Env::from_model(Task::HalfCheetah, model);
        let mut rng = Rng::new(123);
        let mut returns = Vec::new();
        for ep in 0..50 {
            env.reset(1000 + ep);
            let mut ret = 0.0;
            loop {
                let s = env.step(&random_action(&mut rng, Task::HalfCheetah));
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

    #[test]
    fn models_match_gymnasium_v5() {
        // (nq, nv, nu, nbody, timestep, gears)
        let hopper = Task::Hopper.load_model().unwrap();
        assert_eq!((hopper.nq(), hopper.nv(), hopper.nu()), (6, 6, 3));
        assert_eq!(hopper.nbody(), 5);
        assert_eq!(hopper.timestep(), 0.002);
        assert_eq!(hopper.actuator_gear(), vec![200.0; 3]);
        assert_eq!(hopper.qpos0(), &[0.0, 1.25, 0.0, 0.0, 0.0, 0.0]);
        let walker = Task::Walker2d.load_model().unwrap();
        assert_eq!((walker.nq(), walker.nv(), walker.nu()), (9, 9, 6));
        assert_eq!(walker.nbody(), 8);
        assert_eq!(walker.timestep(), 0.002);
        assert_eq!(walker.actuator_gear(), vec![100.0; 6]);
        for task in [Task::Hopper, Task::Walker2d] {
            let env = Env::new(task).unwrap();
            assert!((env.dt() - 0.008).abs() < 1e-15);
            assert_eq!(env.obs().len(), task.obs_dim());
        }
    }

    #[test]
    fn falling_ends_the_episode_without_the_healthy_reward() {
        for task in [Task::Hopper, Task::Walker2d] {
            let mut env = Env::new(task).unwrap();
            env.reset(4);
            let mut rng = Rng::new(8);
            let mut steps = 0;
            let last = loop {
                let act = random_action(&mut rng, task);
                let ctrl: f64 = act.iter().map(|v| v * v).sum();
                let x_before = env.qpos()[0];
                let s = env.step(&act);
                steps += 1;
                let xv = (env.qpos()[0] - x_before) / env.dt();
                let expect = xv + s.info.reward_survive - 1e-3 * ctrl;
                assert!((s.reward - expect).abs() < 1e-9, "{task}");
                assert_eq!(s.terminated, !env.is_healthy());
                if s.terminated || s.truncated {
                    break s;
                }
                assert_eq!(s.info.reward_survive, 1.0);
            };
            assert!(
                last.terminated,
                "{task}: random actions fall within 1000 steps"
            );
            assert!(steps < 1000, "{task}");
            assert_eq!(last.info.reward_survive, 0.0, "{task}");
            // The terminal state is unhealthy by the model's termination function too.
            let next: Vec<f32> = last.obs.iter().map(|&x| x as f32).collect();
            assert!(task.model_terminal(&next), "{task}");
        }
    }

    #[test]
    fn velocities_are_clipped_in_the_observation() {
        let mut env = Env::new(Task::Hopper).unwrap();
        let mut qvel = vec![0.0; 6];
        qvel[3] = 25.0;
        qvel[4] = -12.0;
        env.set_state(&[0.0, 1.25, 0.0, 0.0, 0.0, 0.0], &qvel);
        let o = env.obs();
        assert_eq!(&o[5..], &[0.0, 0.0, 0.0, 10.0, -10.0, 0.0]);
        // The health check reads the unclipped velocities, which are inside ±100.
        assert!(env.is_healthy());
        qvel[3] = 101.0;
        env.set_state(&[0.0, 1.25, 0.0, 0.0, 0.0, 0.0], &qvel);
        assert!(!env.is_healthy());
    }
}
