//! Training member by member: the job schedule over the pool (whole members, the left-over
//! member cut in two, each member's Adam step once its gradients are done) and one member's
//! forward, objective and backward back to back while its activations are in its own L2.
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
        self.train_members_impl(input, batch, cache, grads, states, head, None);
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
    #[allow(clippy::too_many_arguments)]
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
        let sums = self.train_members_taken(
            input,
            batch,
            cache,
            grads,
            states,
            head,
            &mut params,
            &mut wt,
            step,
        );
        self.params = params;
        self.transposes = wt;
        sums
    }

    /// [`train_members_step`](Self::train_members_step) on parameters (and transposes) taken
    /// out of this network (`self.params` empty), for a caller whose heads borrow the
    /// network's owner.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn train_members_taken<S: Send>(
        &self,
        input: &[f32],
        batch: usize,
        cache: &mut Cache,
        grads: &mut [f32],
        states: &mut [S],
        head: &MemberHead<'_, S>,
        params: &mut [f32],
        transposes: &mut Transposes,
        step: MembersStep<'_, S>,
    ) -> Vec<f64> {
        assert!(
            self.params.is_empty(),
            "train_members_taken: the parameters are still in the network"
        );
        let n = param_count(self.members, &self.sizes);
        assert_eq!(
            Some(params.len()),
            n,
            "train_members_taken: parameters of the wrong size"
        );
        self.train_members_impl(
            input,
            batch,
            cache,
            grads,
            states,
            head,
            Some((params, step, transposes)),
        )
    }

    /// The pass of [`train_members`](Self::train_members), with the step of
    /// [`train_members_step`](Self::train_members_step) when `step` gives the parameters
    /// (then `self.params` is empty and never read).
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
    #[allow(clippy::too_many_arguments)]
    fn train_members_impl<S: Send>(
        &self,
        input: &[f32],
        batch: usize,
        cache: &mut Cache,
        grads: &mut [f32],
        states: &mut [S],
        head: &MemberHead<'_, S>,
        step: Option<(&mut [f32], MembersStep<'_, S>, &mut Transposes)>,
    ) -> Vec<f64> {
        let (e_n, nl) = (self.members, self.n_layers());
        let n_params = step.as_ref().map_or(self.params.len(), |(p, ..)| p.len());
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
        let threads = self.threads_for(batch, cache.threads);
        let split_from = e_n - e_n % threads;
        let n_cut = e_n - split_from;
        let swish = self.activation == Activation::Swish;
        // The cache holds the network's outputs, and the hidden layers of the cut members
        // only: a whole member's go to its thread's scratch, which the next member it takes
        // reuses while it is still in L2 (the input is read where it is: a later `backward`
        // on this cache would find none).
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
        if batch == 0 {
            grads.fill(0.0);
            // No rows: no gradient, so no step either (Adam would still move the weights).
            return step.map_or_else(Vec::new, |(p, ..)| {
                (0..nl)
                    .map(|l| {
                        (0..e_n)
                            .map(|e| simd::sum_squares_f64(&p[self.w_member(l, e)]))
                            .sum()
                    })
                    .collect()
            });
        }

        // Each member's blocks of the outputs and of the gradients; the cut members' of the
        // hidden layers.
        let mut views: Vec<MemberView> = (0..e_n).map(|_| MemberView::default()).collect();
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
        // With a step: each member's pieces of the parameters and moments, which its jobs
        // read the weights from and hand over to its update.
        // The transposes are read where the last step made them of these weights (checked by
        // each update); they stay invalid until this pass has written them all.
        let mut wt_valid = false;
        let mut wt_found: Vec<u32> = Vec::new();
        let mut wt_out: Option<(&mut Vec<u32>, &mut bool)> = None;
        let (mut own, coef, decay, step_if): (Vec<Option<MemberOwn>>, _, &[f32], _) = match step {
            Some((
                params,
                MembersStep {
                    opt,
                    decay,
                    step_if,
                },
                wt,
            )) => {
                assert_eq!(decay.len(), nl, "a decay coefficient per layer");
                let coef = opt.next_coef();
                let len: usize = (1..nl)
                    .map(|l| e_n * self.sizes[l] * self.sizes[l + 1])
                    .sum();
                let Transposes {
                    data,
                    fingerprints,
                    valid,
                } = wt;
                wt_valid = *valid && data.len() == len && fingerprints.len() == e_n;
                wt_found = std::mem::take(fingerprints);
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
                wt_out = Some((fingerprints, valid));
                let pieces =
                    [params, &mut opt.m[..], &mut opt.v[..]].map(|x| self.member_pieces(x));
                let [p, m, v] = pieces;
                for ((p, m), v) in p.into_iter().zip(m).zip(v) {
                    for (o, ((p, m), v)) in own.iter_mut().zip(p.into_iter().zip(m).zip(v)) {
                        o.p.push(p);
                        o.m.push(m);
                        o.v.push(v);
                    }
                }
                (
                    own.into_iter().map(Some).collect(),
                    Some(coef),
                    decay,
                    Some(step_if),
                )
            }
            None => ((0..e_n).map(|_| None).collect(), None, &[], None),
        };
        let net: &[f32] = &self.params;
        // A member's parameters (with whether it steps) and its gradients, handed over to its
        // update by the jobs that finish with them.
        let handed: Vec<Handed> = (0..e_n)
            .map(|e| Handed {
                left: (if e < split_from { 1 } else { 2 }).into(),
                ..Default::default()
            })
            .collect();
        let stepping = coef.is_some();

        let (whole, cut) = views.split_at_mut(split_from);
        let (s_whole, s_cut) = states.split_at_mut(split_from);
        let (own_whole, own_cut) = own.split_at_mut(split_from);
        /// A cut member: its gradient blocks, which its weights job waits on, and its outputs.
        struct Cut<'c> {
            e: usize,
            /// dLoss/d(output of layer l): `grad[l]` below the top, the head's at the top.
            blocks: Vec<Block<'c>>,
            ys: RwLock<Vec<&'c mut [f32]>>,
            sig: RwLock<Vec<&'c mut [f32]>>,
        }
        let mut cuts = Vec::new();
        let mut cut_grads = Vec::new();
        for (i, v) in cut.iter_mut().enumerate() {
            let g = grads_of(v);
            let MemberView {
                ys,
                sig,
                grad,
                d_out,
                ..
            } = v;
            let blocks = grad
                .iter_mut()
                .map(|g| &mut **g)
                .chain([&mut **d_out])
                .map(Block::new)
                .collect();
            cuts.push(Cut {
                e: split_from + i,
                blocks,
                ys: RwLock::new(ys.iter_mut().map(|y| &mut **y).collect()),
                sig: RwLock::new(sig.iter_mut().map(|s| &mut **s).collect()),
            });
            cut_grads.push(g);
        }
        enum Job<'j, 'v, 'c, 'a, S> {
            Chain(&'j Cut<'c>, &'j mut S, Option<MemberOwn<'a>>),
            Member(
                usize,
                &'v mut MemberView<'a>,
                &'v mut S,
                Option<MemberOwn<'a>>,
            ),
            Weights(&'j Cut<'c>, Vec<&'a mut [f32]>),
            Step(usize),
        }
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
        let sums: Vec<std::sync::Mutex<(Vec<f64>, u32)>> =
            (0..e_n).map(|_| Default::default()).collect();
        crate::nn::par::run_on(jobs, threads, |job| match job {
            Job::Member(e, v, s, o) => {
                let _ended = Ended(&handed[e].left);
                MEMBER_SCRATCH.with(|m| {
                    let mut m = m.borrow_mut();
                    m.resize_with(3 * (nl - 1), Vec::new);
                    let (ys, rest) = m.split_at_mut(nl - 1);
                    let (sig, grad) = rest.split_at_mut(nl - 1);
                    for (l, ((y, s), g)) in ys
                        .iter_mut()
                        .zip(sig.iter_mut())
                        .zip(grad.iter_mut())
                        .enumerate()
                    {
                        let len = batch * self.sizes[l + 1];
                        y.resize(len, 0.0);
                        s.resize(if swish { len } else { 0 }, 0.0);
                        g.resize(len, 0.0);
                    }
                    let mut mine = MemberView {
                        ys: ys
                            .iter_mut()
                            .map(|y| &mut y[..])
                            .chain(v.ys.iter_mut().map(|y| &mut **y))
                            .collect(),
                        sig: sig.iter_mut().map(|s| &mut s[..]).collect(),
                        grad: grad.iter_mut().map(|g| &mut g[..]).collect(),
                        d_out: &mut *v.d_out,
                        dw: v.dw.iter_mut().map(|w| &mut **w).collect(),
                        db: v.db.iter_mut().map(|b| &mut **b).collect(),
                    };
                    let src = weights_src(net, &o);
                    let wt = transposes_src(&o, wt_valid);
                    self.train_member(e, input, batch, &mut mine, s, head, src, wt);
                });
                if stepping {
                    let o = o.map(|o| (o, step_if.is_some_and(|f| f(s))));
                    handed[e].give(o, Some(grads_of(v)));
                }
            }
            Job::Chain(c, s, o) => {
                let _ended = Ended(&handed[c.e].left);
                let _ready = AllReady(&c.blocks);
                {
                    let mut ys = c.ys.write().expect("outputs");
                    let mut sig = c.sig.write().expect("σ");
                    let ys = ys.iter_mut().map(|y| &mut **y).collect();
                    let mut sigs: Vec<Option<&mut [f32]>> =
                        sig.iter_mut().map(|s| swish.then_some(&mut **s)).collect();
                    sigs.push(None);
                    self.forward_unit(c.e, 0, input, false, batch, ys, sigs, weights_src(net, &o));
                }
                let (ys, sig) = (c.ys.read().expect("outputs"), c.sig.read().expect("σ"));
                {
                    let top = &c.blocks[nl - 1];
                    let _ready = Ready(&top.ready);
                    let mut d = top.rows.write().expect("gradient block");
                    head(c.e, &ys[nl - 1][..], &mut d, s);
                }
                for l in (1..nl).rev() {
                    let de = c.blocks[l].rows.read().expect("gradient block");
                    let below = &c.blocks[l - 1];
                    let _ready = Ready(&below.ready);
                    let mut dx = below.rows.write().expect("gradient block");
                    let at = Some((&ys[l - 1][..], &sig[l - 1][..]));
                    let wt = transposes_src(&o, wt_valid).map(|w| &w[l - 1][..]);
                    self.input_grads(l, c.e, &de, &mut dx, at, weights_src(net, &o), wt);
                }
                if stepping {
                    let o = o.map(|o| (o, step_if.is_some_and(|f| f(s))));
                    handed[c.e].give(o, None);
                }
            }
            Job::Weights(c, mut g) => {
                let _ended = Ended(&handed[c.e].left);
                for l in (0..nl).rev() {
                    let din = self.sizes[l];
                    // Its forward is done: the head's block is ready only after it.
                    let de = c.blocks[l].wait();
                    let ys = c.ys.read().expect("outputs");
                    let x: &[f32] = if l == 0 {
                        &input[c.e * batch * din..(c.e + 1) * batch * din]
                    } else {
                        &ys[l - 1][..]
                    };
                    let (w, b) = g[2 * l..].split_at_mut(1);
                    self.weight_grads(l, x, &de, &mut w[0][..], Some(&mut b[0][..]), true);
                }
                if stepping {
                    handed[c.e].give(None, Some(g));
                }
            }
            Job::Step(e) => {
                let Some(((o, ok), g)) = handed[e].wait() else {
                    return;
                };
                let coef = coef.expect("a step's coefficients");
                let MemberOwn {
                    mut p,
                    mut m,
                    mut v,
                    mut wt,
                } = o;
                let mut layer_sums = Vec::with_capacity(nl);
                // The XOR of the bits of its weights above the first layer before the update.
                let mut found = 0;
                for (i, (((p, g), m), v)) in p
                    .iter_mut()
                    .zip(&g)
                    .zip(m.iter_mut())
                    .zip(v.iter_mut())
                    .enumerate()
                {
                    let (l, bias) = (i / 2, i % 2 == 1);
                    let c = simd::AdamCoef {
                        decay: if bias { 0.0 } else { decay[l] },
                        ..coef
                    };
                    let bits = match (bias, ok) {
                        (false, true) => {
                            let (sum, bits) = simd::adam_step_sumsq(p, g, m, v, c);
                            layer_sums.push(sum);
                            bits
                        }
                        (false, false) => {
                            layer_sums.push(simd::sum_squares_f64(p));
                            simd::bits_xor(p)
                        }
                        (true, true) => {
                            simd::adam_step(p, g, m, v, c);
                            0
                        }
                        (true, false) => 0,
                    };
                    if l > 0 {
                        found ^= bits;
                    }
                }
                // Checked with the update (its pass over the weights computes the fingerprint),
                // so after the backward that read the transposes: a mismatch fails the step.
                if wt_valid {
                    assert_eq!(
                        found, wt_found[e],
                        "EnsembleMlp: member {e}'s weights changed since the last train step \
                         without forget_transposes, and this step's input gradients read \
                         transposes of the old ones"
                    );
                }
                // Wᵀ of the new weights while they are in cache, with their fingerprint.
                let made = (1..nl).fold(0, |acc, l| {
                    let (din, dout) = (self.sizes[l], self.sizes[l + 1]);
                    acc ^ gemm::transpose(p[2 * l], din, dout, wt[l - 1])
                });
                *sums[e].lock().expect("sums") = (layer_sums, made);
            }
        });
        if !stepping {
            return Vec::new();
        }
        let (sums, made): (Vec<Vec<f64>>, Vec<u32>) = sums
            .into_iter()
            .map(|s| s.into_inner().expect("sums"))
            .unzip();
        if let Some((fingerprints, valid)) = wt_out {
            *fingerprints = made;
            *valid = true;
        }
        (0..nl)
            .map(|l| sums.iter().fold(0.0, |acc, s| acc + s[l]))
            .collect()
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

    /// A whole member of [`train_members`](Self::train_members) on this thread: its forward,
    /// its head, its backward from the top.
    #[allow(clippy::too_many_arguments)]
    fn train_member<S>(
        &self,
        e: usize,
        input: &[f32],
        batch: usize,
        v: &mut MemberView,
        s: &mut S,
        head: &MemberHead<'_, S>,
        src: Weights,
        wt: Option<&[&mut [f32]]>,
    ) {
        let nl = self.n_layers();
        let ys = v.ys.iter_mut().map(|y| &mut **y).collect();
        let swish = self.activation == Activation::Swish;
        let mut sigs: Vec<Option<&mut [f32]>> = v
            .sig
            .iter_mut()
            .map(|s| swish.then_some(&mut **s))
            .collect();
        sigs.push(None);
        self.forward_unit(e, 0, input, false, batch, ys, sigs, src);
        head(e, &v.ys[nl - 1][..], &mut v.d_out[..], s);
        for l in (0..nl).rev() {
            let din = self.sizes[l];
            let (lo, hi) = v.grad.split_at_mut(l.min(nl - 1));
            let de: &[f32] = if l + 1 == nl {
                &v.d_out[..]
            } else {
                &hi[0][..]
            };
            let x: &[f32] = if l == 0 {
                &input[e * batch * din..(e + 1) * batch * din]
            } else {
                &v.ys[l - 1][..]
            };
            self.weight_grads(l, x, de, &mut v.dw[l][..], Some(&mut v.db[l][..]), true);
            if l > 0 {
                self.input_grads(
                    l,
                    e,
                    de,
                    &mut lo[l - 1][..],
                    Some((&v.ys[l - 1][..], &v.sig[l - 1][..])),
                    src,
                    wt.map(|w| &w[l - 1][..]),
                );
            }
        }
    }
}
