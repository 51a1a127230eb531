//! The job schedule of a train pass over the pool: whole members, the left-over members cut
//! in a chain job (forward, head, input gradients) and a weights job, and each member's Adam
//! step once its gradients are done.
use super::*;

/// A cut member: its gradient blocks, which its weights job waits on, and its outputs.
pub(super) struct Cut<'c> {
    e: usize,
    /// dLoss/d(output of layer l): `grad[l]` below the top, the head's at the top.
    blocks: Vec<Block<'c>>,
    ys: RwLock<Vec<&'c mut [f32]>>,
    sig: RwLock<Vec<&'c mut [f32]>>,
}

/// The cut members' [`Cut`]s (the first is member `split_from`) and their gradient pieces.
pub(super) fn cut_members<'v, 'a>(
    cut: &'v mut [MemberView<'a>],
    split_from: usize,
) -> (Vec<Cut<'v>>, Vec<Pieces<'a>>) {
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
    (cuts, cut_grads)
}

/// A job of a train pass.
pub(super) enum Job<'j, 'v, 'c, 'a, S> {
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

/// What a step of a train pass brings: each member's parameters and moments (none without
/// a step), the step's coefficients, and the transposes: whether those found are of the
/// weights (`wt_valid`, with their fingerprints), and where the new ones' go.
pub(super) struct StepParts<'a, S> {
    pub(super) own: Vec<Option<MemberOwn<'a>>>,
    pub(super) coef: Option<simd::AdamCoef>,
    pub(super) decay: &'a [f32],
    pub(super) step_if: Option<&'a (dyn Fn(&S) -> bool + Sync)>,
    pub(super) wt_valid: bool,
    pub(super) wt_found: Vec<u32>,
    pub(super) wt_out: Option<(&'a mut Vec<u32>, &'a mut bool)>,
}

/// What every job of a train pass reads, and each member's Σ W² per layer and transposes'
/// fingerprint from its step.
pub(super) struct Schedule<'s, 'a, S> {
    pub(super) mlp: &'s EnsembleMlp,
    pub(super) pass: &'s TrainPass<'s, S>,
    pub(super) net: &'s [f32],
    pub(super) handed: &'s [Handed<'a>],
    pub(super) wt_valid: bool,
    pub(super) wt_found: &'s [u32],
    pub(super) coef: Option<simd::AdamCoef>,
    pub(super) decay: &'s [f32],
    pub(super) step_if: Option<&'s (dyn Fn(&S) -> bool + Sync)>,
    pub(super) sums: Vec<std::sync::Mutex<(Vec<f64>, u32)>>,
}

impl<'a, S> Schedule<'_, 'a, S> {
    pub(super) fn run(&self, job: Job<'_, '_, '_, 'a, S>) {
        match job {
            Job::Member(e, v, s, o) => self.member(e, v, s, o),
            Job::Chain(c, s, o) => self.chain(c, s, o),
            Job::Weights(c, g) => self.weights(c, g),
            Job::Step(e) => self.step(e),
        }
    }

    fn stepping(&self) -> bool {
        self.coef.is_some()
    }

    /// A whole member on this thread's scratch.
    fn member(&self, e: usize, v: &mut MemberView<'a>, s: &mut S, o: Option<MemberOwn<'a>>) {
        let (mlp, nl) = (self.mlp, self.mlp.n_layers());
        let (batch, swish) = (self.pass.batch, mlp.activation == Activation::Swish);
        let _ended = Ended(&self.handed[e].left);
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
                let len = batch * mlp.sizes[l + 1];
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
            let src = weights_src(self.net, &o);
            let wt = transposes_src(&o, self.wt_valid);
            mlp.train_member(e, self.pass, &mut mine, s, src, wt);
        });
        if self.stepping() {
            let o = o.map(|o| (o, self.step_if.is_some_and(|f| f(s))));
            self.handed[e].give(o, Some(grads_of(v)));
        }
    }

    /// A cut member's forward, head and input gradients down the layers.
    fn chain(&self, c: &Cut, s: &mut S, o: Option<MemberOwn<'a>>) {
        let (mlp, nl) = (self.mlp, self.mlp.n_layers());
        let swish = mlp.activation == Activation::Swish;
        let net = self.net;
        let _ended = Ended(&self.handed[c.e].left);
        let _ready = AllReady(&c.blocks);
        {
            let mut ys = c.ys.write().expect("outputs");
            let mut sig = c.sig.write().expect("σ");
            let ys = ys.iter_mut().map(|y| &mut **y).collect();
            let mut sigs: Vec<Option<&mut [f32]>> =
                sig.iter_mut().map(|s| swish.then_some(&mut **s)).collect();
            sigs.push(None);
            let x = Input {
                data: self.pass.input,
                shared: false,
                batch: self.pass.batch,
            };
            mlp.forward_unit(c.e, 0, &x, ys, sigs, weights_src(net, &o));
        }
        let (ys, sig) = (c.ys.read().expect("outputs"), c.sig.read().expect("σ"));
        {
            let top = &c.blocks[nl - 1];
            let _ready = Ready(&top.ready);
            let mut d = top.rows.write().expect("gradient block");
            (self.pass.head)(c.e, &ys[nl - 1][..], &mut d, s);
        }
        for l in (1..nl).rev() {
            let de = c.blocks[l].rows.read().expect("gradient block");
            let below = &c.blocks[l - 1];
            let _ready = Ready(&below.ready);
            let mut dx = below.rows.write().expect("gradient block");
            let at = Some((&ys[l - 1][..], &sig[l - 1][..]));
            let w = LayerWeights {
                l,
                e: c.e,
                src: weights_src(net, &o),
                wt: transposes_src(&o, self.wt_valid).map(|w| &w[l - 1][..]),
            };
            mlp.input_grads(w, &de, &mut dx, at);
        }
        if self.stepping() {
            let o = o.map(|o| (o, self.step_if.is_some_and(|f| f(s))));
            self.handed[c.e].give(o, None);
        }
    }

    /// A cut member's weight gradients, each layer as soon as the gradient of its output is
    /// there.
    fn weights(&self, c: &Cut, mut g: Vec<&'a mut [f32]>) {
        let (mlp, nl) = (self.mlp, self.mlp.n_layers());
        let (input, batch) = (self.pass.input, self.pass.batch);
        let _ended = Ended(&self.handed[c.e].left);
        for l in (0..nl).rev() {
            let din = mlp.sizes[l];
            // Its forward is done: the head's block is ready only after it.
            let de = c.blocks[l].wait();
            let ys = c.ys.read().expect("outputs");
            let x: &[f32] = if l == 0 {
                &input[c.e * batch * din..(c.e + 1) * batch * din]
            } else {
                &ys[l - 1][..]
            };
            let (w, b) = g[2 * l..].split_at_mut(1);
            mlp.weight_grads(l, x, &de, &mut w[0][..], Some(&mut b[0][..]), true);
        }
        if self.stepping() {
            self.handed[c.e].give(None, Some(g));
        }
    }

    /// Member e's optimiser step, once its jobs have handed over its parameters and
    /// gradients.
    fn step(&self, e: usize) {
        let nl = self.mlp.n_layers();
        let Some(((o, ok), g)) = self.handed[e].wait() else {
            return;
        };
        let coef = self.coef.expect("a step's coefficients");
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
                decay: if bias { 0.0 } else { self.decay[l] },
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
        if self.wt_valid {
            assert_eq!(
                found, self.wt_found[e],
                "EnsembleMlp: member {e}'s weights changed since the last train step \
                 without forget_transposes, and this step's input gradients read \
                 transposes of the old ones"
            );
        }
        // Wᵀ of the new weights while they are in cache, with their fingerprint.
        let made = (1..nl).fold(0, |acc, l| {
            let (din, dout) = (self.mlp.sizes[l], self.mlp.sizes[l + 1]);
            acc ^ gemm::transpose(p[2 * l], din, dout, wt[l - 1])
        });
        *self.sums[e].lock().expect("sums") = (layer_sums, made);
    }
}

impl EnsembleMlp {
    /// A whole member of [`EnsembleMlp::train_members`] on this thread: its forward,
    /// its head, its backward from the top.
    fn train_member<S>(
        &self,
        e: usize,
        pass: &TrainPass<S>,
        v: &mut MemberView,
        s: &mut S,
        src: Weights,
        wt: Option<&[&mut [f32]]>,
    ) {
        let &TrainPass { input, batch, head } = pass;
        let nl = self.n_layers();
        let ys = v.ys.iter_mut().map(|y| &mut **y).collect();
        let swish = self.activation == Activation::Swish;
        let mut sigs: Vec<Option<&mut [f32]>> = v
            .sig
            .iter_mut()
            .map(|s| swish.then_some(&mut **s))
            .collect();
        sigs.push(None);
        let x = Input {
            data: input,
            shared: false,
            batch,
        };
        self.forward_unit(e, 0, &x, ys, sigs, src);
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
                let w = LayerWeights {
                    l,
                    e,
                    src,
                    wt: wt.map(|w| &w[l - 1][..]),
                };
                let below = Some((&v.ys[l - 1][..], &v.sig[l - 1][..]));
                self.input_grads(w, de, &mut lo[l - 1][..], below);
            }
        }
    }
}
