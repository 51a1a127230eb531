//! Training member by member: the entry points, and what a pass sets up for its jobs (the
//! cache, each member's views of it and of the gradients, the pieces a step updates); the
//! jobs themselves are in `schedule`.
use super::schedule::{Job, Schedule, StepParts, cut_members};
use super::*;

impl EnsembleMlp {
    /// One training pass over per-member inputs `input` (`[E, B, in]`): every member's
    /// forward, then `head(e, its outputs [B, out], its dLoss/dOutput [B, out] to set,
    /// states[e])`, then its backward, the parameters' gradients written into `grads`. The
    /// bits of [`forward`](Self::forward), the heads, and [`backward_set`](Self::backward_set)
    /// on any thread count.
    pub fn train_members<S: Send>(
        &self,
        input: &[f32],
        batch: usize,
        cache: &mut Cache,
        grads: &mut [f32],
        states: &mut [S],
        head: &MemberHead<'_, S>,
    ) {
        let pass = TrainPass { input, batch, head };
        self.train_pass(&pass, cache, grads, states, None);
    }

    /// [`train_members`](Self::train_members) and then, member by member as each one's
    /// gradients are done, `step`'s Adam update of its weights and biases (the bits of
    /// [`Adam::update_decayed`](super::Adam::update_decayed) on them; a member that fails
    /// `step_if` keeps its parameters and moments). Returns each layer's Σ W² before the
    /// step: every member's sum of squares ([`simd::sum_squares_f64`]) added in member order.
    ///
    /// The updates are jobs of the same queue as the members: on 2 threads they fill the
    /// time one thread would wait for the other's last member, which a pass of its own after
    /// the step could not use (a 2-thread step measures faster so).
    #[allow(clippy::too_many_arguments)] // train_members' arguments and the step, as callers read them
    pub fn train_members_step<S: Send>(
        &mut self,
        input: &[f32],
        batch: usize,
        cache: &mut Cache,
        grads: &mut [f32],
        states: &mut [S],
        head: &MemberHead<'_, S>,
        step: MembersStep<'_, S>,
    ) -> Vec<f64> {
        // The parameters go to the jobs piece by piece, mutable where they are updated, so
        // the network itself must not hold them meanwhile (nothing reads `self.params` here).
        let mut params = std::mem::take(&mut self.params);
        let mut wt = std::mem::take(&mut self.transposes);
        let pass = TrainPass { input, batch, head };
        let taken = TakenStep {
            params: &mut params,
            transposes: &mut wt,
            step,
        };
        let sums = self.train_pass(&pass, cache, grads, states, Some(taken));
        self.params = params;
        self.transposes = wt;
        sums
    }

    /// The pass of [`train_members`](Self::train_members), with the step of
    /// [`train_members_step`](Self::train_members_step) when `step` gives the parameters
    /// (and transposes) taken out of this network (then `self.params` is empty and never
    /// read): for a caller whose heads borrow the network's owner.
    ///
    /// Each thread takes whole members from one queue, a member's backward right after its
    /// forward while its activations are still in L2 (forwards of all members first have the
    /// others evict them), in buffers of the thread's own that the next member it takes writes
    /// again while they are still in L2 (rather than a block of the cache per member). Both
    /// choices measure faster on one thread.
    /// The members left over from an even share (E mod threads) are cut in two jobs: one runs
    /// the member's forward, head and input gradients down the layers, first in the queue;
    /// the other its weight gradients, after every whole member, each layer as soon as the
    /// gradient of its output is there. Then each member's optimiser step, in the order the
    /// members finish, waiting for the member where it has to.
    pub(crate) fn train_pass<S: Send>(
        &self,
        pass: &TrainPass<S>,
        cache: &mut Cache,
        grads: &mut [f32],
        states: &mut [S],
        step: Option<TakenStep<'_, S>>,
    ) -> Vec<f64> {
        self.check_pass(pass, grads, states, step.as_ref());
        let &TrainPass { batch, .. } = pass;
        let (e_n, nl) = (self.members, self.n_layers());
        let threads = self.threads_for(batch, cache.threads);
        let split_from = e_n - e_n % threads;
        self.train_cache(cache, batch, e_n - split_from);
        if batch == 0 {
            grads.fill(0.0);
            // No rows: no gradient, so no step either (Adam would still move the weights).
            return step.map_or_else(Vec::new, |t| self.weight_norms(t.params));
        }
        let mut views = self.member_views(cache, grads, batch, split_from);
        let mut parts = self.step_parts(step);
        let stepping = parts.coef.is_some();
        // A member's parameters (with whether it steps) and its gradients, handed over to its
        // update by the jobs that finish with them.
        let handed: Vec<Handed> = (0..e_n)
            .map(|e| Handed {
                left: (if e < split_from { 1 } else { 2 }).into(),
                ..Default::default()
            })
            .collect();
        let (whole, cut) = views.split_at_mut(split_from);
        let (s_whole, s_cut) = states.split_at_mut(split_from);
        let (own_whole, own_cut) = parts.own.split_at_mut(split_from);
        let (cuts, cut_grads) = cut_members(cut, split_from);
        let mut jobs: Vec<Job<S>> = Vec::new();
        for ((c, s), o) in cuts.iter().zip(s_cut.iter_mut()).zip(own_cut.iter_mut()) {
            jobs.push(Job::Chain(c, s, o.take()));
        }
        let members = whole
            .iter_mut()
            .zip(s_whole.iter_mut())
            .zip(own_whole.iter_mut());
        for (e, ((v, s), o)) in members.enumerate() {
            jobs.push(Job::Member(e, v, s, o.take()));
        }
        for (c, g) in cuts.iter().zip(cut_grads) {
            jobs.push(Job::Weights(c, g));
        }
        if stepping {
            jobs.extend((0..e_n).map(Job::Step));
        }
        let schedule = Schedule {
            mlp: self,
            pass,
            net: &self.params,
            handed: &handed,
            wt_valid: parts.wt_valid,
            wt_found: &parts.wt_found,
            coef: parts.coef,
            decay: parts.decay,
            step_if: parts.step_if,
            sums: (0..e_n).map(|_| Default::default()).collect(),
        };
        crate::nn::par::run_on(jobs, threads, |job| schedule.run(job));
        if !stepping {
            return Vec::new();
        }
        let (sums, made): (Vec<Vec<f64>>, Vec<u32>) = schedule
            .sums
            .into_iter()
            .map(|s| s.into_inner().expect("sums"))
            .unzip();
        if let Some((fingerprints, valid)) = parts.wt_out.take() {
            *fingerprints = made;
            *valid = true;
        }
        (0..nl)
            .map(|l| sums.iter().fold(0.0, |acc, s| acc + s[l]))
            .collect()
    }

    /// The shapes a train pass needs, checked before any job starts.
    fn check_pass<S>(
        &self,
        pass: &TrainPass<S>,
        grads: &[f32],
        states: &[S],
        step: Option<&TakenStep<'_, S>>,
    ) {
        if let Some(taken) = step {
            assert!(
                self.params.is_empty(),
                "train_members_taken: the parameters are still in the network"
            );
            let n = param_count(self.members, &self.sizes);
            assert_eq!(
                Some(taken.params.len()),
                n,
                "train_members_taken: parameters of the wrong size"
            );
        }
        let &TrainPass { input, batch, .. } = pass;
        let e_n = self.members;
        let n_params = step.map_or(self.params.len(), |t| t.params.len());
        assert_eq!(
            input.len(),
            e_n * batch * self.in_dim(),
            "EnsembleMlp::train_members: input is not {e_n}×{batch}×{}",
            self.in_dim()
        );
        assert!(
            states.len() == e_n || batch == 0,
            "train_members: a state per member"
        );
        assert_eq!(grads.len(), n_params, "grads has the wrong size");
    }

    /// Each layer's Σ W² over the members of `params`, added in member order.
    fn weight_norms(&self, params: &[f32]) -> Vec<f64> {
        (0..self.n_layers())
            .map(|l| {
                (0..self.members)
                    .map(|e| simd::sum_squares_f64(&params[self.w_member(l, e)]))
                    .sum()
            })
            .collect()
    }

    /// Sizes `cache` for a train pass over `batch` rows with `n_cut` cut members. The cache
    /// holds the network's outputs, and the hidden layers of the cut members only: a whole
    /// member's go to its thread's scratch, which the next member it takes reuses while it is
    /// still in L2 (the input is read where it is: a later `backward` on this cache would
    /// find none).
    fn train_cache(&self, cache: &mut Cache, batch: usize, n_cut: usize) {
        let (e_n, nl) = (self.members, self.n_layers());
        let swish = self.activation == Activation::Swish;
        cache.batch = batch;
        cache.shared = false;
        cache.acts.resize_with(nl + 1, Vec::new);
        cache.acts[0].clear();
        cache.sig.resize_with(nl, Vec::new);
        cache.grad.resize_with(nl - 1, Vec::new);
        for l in 0..nl {
            if l + 1 < nl {
                let len = n_cut * batch * self.sizes[l + 1];
                cache.acts[l + 1].resize(len, 0.0);
                cache.sig[l].resize(if swish { len } else { 0 }, 0.0);
                cache.grad[l].resize(len, 0.0);
            } else {
                cache.acts[nl].resize(e_n * batch * self.out_dim(), 0.0);
            }
        }
        cache.d_top.resize(e_n * batch * self.out_dim(), 0.0);
    }

    /// Each member's blocks of the outputs and of the gradients; the cut members' (from
    /// `split_from`) of the hidden layers.
    fn member_views<'c>(
        &self,
        cache: &'c mut Cache,
        grads: &'c mut [f32],
        batch: usize,
        split_from: usize,
    ) -> Vec<MemberView<'c>> {
        let nl = self.n_layers();
        let swish = self.activation == Activation::Swish;
        let mut views: Vec<MemberView> = (0..self.members).map(|_| MemberView::default()).collect();
        let (hidden, top) = cache.acts[1..].split_at_mut(nl - 1);
        for (l, ((a, s), g)) in hidden
            .iter_mut()
            .zip(cache.sig.iter_mut())
            .zip(cache.grad.iter_mut())
            .enumerate()
        {
            let w = batch * self.sizes[l + 1];
            let sig = s.chunks_mut(if swish { w } else { 1 });
            let sig = sig.chain(std::iter::repeat_with(|| &mut [][..]));
            let cut = views[split_from..].iter_mut();
            for (((v, y), s), g) in cut.zip(a.chunks_mut(w)).zip(sig).zip(g.chunks_mut(w)) {
                v.ys.push(y);
                v.sig.push(s);
                v.grad.push(g);
            }
        }
        let out = self.out_dim();
        let tops = top[0]
            .chunks_mut(batch * out)
            .zip(cache.d_top.chunks_mut(batch * out));
        for (v, (y, d)) in views.iter_mut().zip(tops) {
            v.ys.push(y);
            v.d_out = d;
        }
        for (l, chunks) in self.member_pieces(grads).into_iter().enumerate() {
            for (v, c) in views.iter_mut().zip(chunks) {
                if l % 2 == 0 {
                    v.dw.push(c);
                } else {
                    v.db.push(c);
                }
            }
        }
        views
    }

    /// With a step: each member's pieces of the parameters and moments, which its jobs read
    /// the weights from and hand over to its update, and the step's coefficients. The
    /// transposes are read where the last step made them of these weights (checked by each
    /// update); they stay invalid until this pass has written them all.
    fn step_parts<'a, S>(&self, step: Option<TakenStep<'a, S>>) -> StepParts<'a, S> {
        let (e_n, nl) = (self.members, self.n_layers());
        let Some(TakenStep {
            params,
            transposes,
            step:
                MembersStep {
                    opt,
                    decay,
                    step_if,
                },
        }) = step
        else {
            return StepParts {
                own: (0..e_n).map(|_| None).collect(),
                coef: None,
                decay: &[],
                step_if: None,
                wt_valid: false,
                wt_found: Vec::new(),
                wt_out: None,
            };
        };
        assert_eq!(decay.len(), nl, "a decay coefficient per layer");
        let coef = opt.next_coef();
        let len: usize = (1..nl)
            .map(|l| e_n * self.sizes[l] * self.sizes[l + 1])
            .sum();
        let Transposes {
            data,
            fingerprints,
            valid,
        } = transposes;
        let wt_valid = *valid && data.len() == len && fingerprints.len() == e_n;
        let wt_found = std::mem::take(fingerprints);
        *valid = false;
        data.resize(len, 0.0);
        let mut own: Vec<MemberOwn> = (0..e_n)
            .map(|_| MemberOwn {
                p: Vec::new(),
                m: Vec::new(),
                v: Vec::new(),
                wt: Vec::new(),
            })
            .collect();
        let mut rest = &mut data[..];
        for l in 1..nl {
            for o in own.iter_mut() {
                let (piece, r) = rest.split_at_mut(self.sizes[l] * self.sizes[l + 1]);
                o.wt.push(piece);
                rest = r;
            }
        }
        let pieces = [params, &mut opt.m[..], &mut opt.v[..]].map(|x| self.member_pieces(x));
        let [p, m, v] = pieces;
        for ((p, m), v) in p.into_iter().zip(m).zip(v) {
            for (o, ((p, m), v)) in own.iter_mut().zip(p.into_iter().zip(m).zip(v)) {
                o.p.push(p);
                o.m.push(m);
                o.v.push(v);
            }
        }
        StepParts {
            own: own.into_iter().map(Some).collect(),
            coef: Some(coef),
            decay,
            step_if: Some(step_if),
            wt_valid,
            wt_found,
            wt_out: Some((fingerprints, valid)),
        }
    }

    /// `x` (in the layout of the parameters) cut into each member's pieces: per layer its
    /// weights, then per layer its biases, as `[W₀ pieces, b₀ pieces, W₁ pieces, …]`, each a
    /// piece per member in member order.
    fn member_pieces<'x>(&self, x: &'x mut [f32]) -> Vec<Vec<&'x mut [f32]>> {
        let mut rest = x;
        let mut out = Vec::with_capacity(2 * self.n_layers());
        for l in 0..self.n_layers() {
            let (din, dout) = (self.sizes[l], self.sizes[l + 1]);
            let (w, r) = std::mem::take(&mut rest).split_at_mut(self.members * din * dout);
            let (b, r) = r.split_at_mut(self.members * dout);
            rest = r;
            out.push(w.chunks_mut(din * dout).collect());
            out.push(b.chunks_mut(dout).collect());
        }
        out
    }
}
