//! A fixed-capacity FIFO replay buffer (ring) with uniform sampling from an explicit RNG.
use crate::io::store::{StoreError, StoreReader, StoreWriter};
use crate::rng::Rng;

#[derive(Clone, Debug, PartialEq)]
pub struct Replay {
    pub obs_dim: usize,
    pub act_dim: usize,
    pub capacity: usize,
    /// Next slot to write.
    pub ptr: usize,
    pub len: usize,
    pub obs: Vec<f32>,
    pub act: Vec<f32>,
    pub rew: Vec<f32>,
    pub next_obs: Vec<f32>,
    /// `terminated` only: a time-limit truncation still bootstraps.
    pub done: Vec<bool>,
}

/// A sampled minibatch, row-major.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Batch {
    pub len: usize,
    pub obs: Vec<f32>,
    pub act: Vec<f32>,
    pub rew: Vec<f32>,
    pub next_obs: Vec<f32>,
    pub done: Vec<bool>,
}

impl Replay {
    /// Writes the buffer under `prefix/` of a checkpoint (meta, obs, act, rew, next_obs, done).
    pub fn save_into(&self, w: &mut StoreWriter, prefix: &str) {
        w.json(
            &format!("{prefix}/meta"),
            &(self.capacity, self.ptr, self.len),
        )
        .f32(&format!("{prefix}/obs"), &self.obs)
        .f32(&format!("{prefix}/act"), &self.act)
        .f32(&format!("{prefix}/rew"), &self.rew)
        .f32(&format!("{prefix}/next_obs"), &self.next_obs)
        .bools(&format!("{prefix}/done"), &self.done);
    }

    /// Reads a buffer written by [`save_into`](Self::save_into).
    pub fn load_from(
        r: &StoreReader,
        prefix: &str,
        obs_dim: usize,
        act_dim: usize,
    ) -> Result<Replay, StoreError> {
        let meta = format!("{prefix}/meta");
        let (capacity, ptr, len): (usize, usize, usize) = r.json(&meta)?;
        // Indexing later relies on these; a file may hold anything.
        let ptr_ok = if len < capacity {
            ptr == len
        } else {
            ptr < capacity
        };
        if capacity == 0 || len > capacity || !ptr_ok {
            return Err(r.invalid(
                &meta,
                format!("capacity {capacity}, ptr {ptr}, len {len} is no valid ring state"),
            ));
        }
        let mut b = Replay::new(obs_dim, act_dim, capacity);
        b.ptr = ptr;
        b.len = len;
        let rows = |w: usize| {
            len.checked_mul(w)
                .ok_or_else(|| r.invalid(&meta, format!("len {len} overflows")))
        };
        b.obs = r.f32(&format!("{prefix}/obs"), Some(rows(obs_dim)?))?;
        b.act = r.f32(&format!("{prefix}/act"), Some(rows(act_dim)?))?;
        b.rew = r.f32(&format!("{prefix}/rew"), Some(len))?;
        b.next_obs = r.f32(&format!("{prefix}/next_obs"), Some(rows(obs_dim)?))?;
        b.done = r.bools(&format!("{prefix}/done"), len)?;
        Ok(b)
    }
}

impl Batch {
    pub fn clear(&mut self) {
        self.len = 0;
        self.obs.clear();
        self.act.clear();
        self.rew.clear();
        self.next_obs.clear();
        self.done.clear();
    }
}

impl Replay {
    pub fn new(obs_dim: usize, act_dim: usize, capacity: usize) -> Replay {
        assert!(capacity > 0);
        Replay {
            obs_dim,
            act_dim,
            capacity,
            ptr: 0,
            len: 0,
            obs: Vec::new(),
            act: Vec::new(),
            rew: Vec::new(),
            next_obs: Vec::new(),
            done: Vec::new(),
        }
    }

    /// Raises the capacity of a buffer that has never dropped a row (its rows are still in the
    /// order they came) to `capacity`; a buffer that has wrapped keeps its own.
    pub fn grow(&mut self, capacity: usize) {
        if capacity > self.capacity && (self.len < self.capacity || self.ptr == 0) {
            self.ptr = self.len;
            self.capacity = capacity;
        }
    }

    pub fn push(&mut self, obs: &[f32], act: &[f32], rew: f32, next_obs: &[f32], done: bool) {
        let (o, a) = (self.obs_dim, self.act_dim);
        if self.len < self.capacity {
            // Grow lazily: a 1M buffer that only ever sees 10k rows stays small.
            self.obs.extend_from_slice(obs);
            self.act.extend_from_slice(act);
            self.rew.push(rew);
            self.next_obs.extend_from_slice(next_obs);
            self.done.push(done);
            self.len += 1;
        } else {
            let i = self.ptr;
            self.obs[i * o..(i + 1) * o].copy_from_slice(obs);
            self.act[i * a..(i + 1) * a].copy_from_slice(act);
            self.rew[i] = rew;
            self.next_obs[i * o..(i + 1) * o].copy_from_slice(next_obs);
            self.done[i] = done;
        }
        self.ptr = (self.ptr + 1) % self.capacity;
    }

    /// Appends `n` uniformly drawn rows (with replacement) to `out`.
    pub fn sample_into(&self, n: usize, rng: &mut Rng, out: &mut Batch) {
        assert!(self.len > 0, "sampling from an empty replay buffer");
        let (o, a) = (self.obs_dim, self.act_dim);
        for _ in 0..n {
            let i = rng.below(self.len);
            out.obs.extend_from_slice(&self.obs[i * o..(i + 1) * o]);
            out.act.extend_from_slice(&self.act[i * a..(i + 1) * a]);
            out.rew.push(self.rew[i]);
            out.next_obs
                .extend_from_slice(&self.next_obs[i * o..(i + 1) * o]);
            out.done.push(self.done[i]);
        }
        out.len += n;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_buffer_that_never_dropped_a_row_grows_and_keeps_every_row() {
        let mut b = Replay::new(1, 1, 3);
        for i in 0..3 {
            b.push(&[i as f32], &[0.0], 0.0, &[0.0], false);
        }
        b.grow(5);
        for i in 3..5 {
            b.push(&[i as f32], &[0.0], 0.0, &[0.0], false);
        }
        assert_eq!((b.len, b.capacity), (5, 5));
        assert_eq!(b.obs, [0.0, 1.0, 2.0, 3.0, 4.0]);
        // One that wrapped keeps its capacity: its rows are no longer in order.
        b.push(&[5.0], &[0.0], 0.0, &[0.0], false);
        let mut w = Replay::new(1, 1, 2);
        for i in 0..3 {
            w.push(&[i as f32], &[0.0], 0.0, &[0.0], false);
        }
        w.grow(10);
        assert_eq!(w.capacity, 2);
    }

    #[test]
    fn wraps_around_overwriting_the_oldest() {
        let mut r = Replay::new(1, 1, 3);
        for i in 0..5 {
            let x = i as f32;
            r.push(&[x], &[x], x, &[x + 1.0], i == 4);
        }
        assert_eq!(r.len, 3);
        assert_eq!(r.ptr, 2);
        // Slots hold rows 3, 4, 2 (rows 0 and 1 were overwritten).
        assert_eq!(r.rew, vec![3.0, 4.0, 2.0]);
        assert_eq!(r.done, vec![false, true, false]);
        let mut b = Batch::default();
        r.sample_into(200, &mut Rng::new(1), &mut b);
        assert!(b.rew.iter().all(|&x| x >= 2.0));
        for v in [2.0, 3.0, 4.0] {
            assert!(b.rew.contains(&v));
        }
        for i in 0..b.len {
            assert_eq!(b.next_obs[i], b.obs[i] + 1.0);
        }
    }
}
