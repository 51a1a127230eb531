//! The backward pass of the whole ensemble, layer by layer, each unit waiting only for its own
//! member's gradient from the layer above.
use super::*;

impl EnsembleMlp {
    /// Backward pass through the last `forward`. `d_out` is dLoss/dOutput `[E, B, out]`.
    /// Parameter gradients are added into `grads` (same layout as `params`) when given;
    /// dLoss/dInput is added into `d_input` (`[B, in]` when the input was shared, summed over
    /// members in member order; else `[E, B, in]`) when given.
    ///
    /// Each member layer by layer from the top (on one thread a member at a time, on more the
    /// layers in turn across members, without a barrier between them; see `backward_impl`).
    pub fn backward(
        &self,
        cache: &mut Cache,
        d_out: &[f32],
        grads: Option<&mut [f32]>,
        d_input: Option<&mut [f32]>,
    ) {
        self.backward_impl(cache, d_out, grads, d_input, false)
    }

    /// [`backward`](Self::backward) that overwrites `grads` instead of adding into it (no
    /// zeroing pass, and the products need not read the old values).
    pub fn backward_set(
        &self,
        cache: &mut Cache,
        d_out: &[f32],
        grads: &mut [f32],
        d_input: Option<&mut [f32]>,
    ) {
        self.backward_impl(cache, d_out, Some(grads), d_input, true)
    }

    fn backward_impl(
        &self,
        cache: &mut Cache,
        d_out: &[f32],
        grads: Option<&mut [f32]>,
        d_input: Option<&mut [f32]>,
        overwrite: bool,
    ) {
        let (e_n, nl, batch) = (self.members, self.n_layers(), cache.batch);
        assert_eq!(
            d_out.len(),
            e_n * batch * self.out_dim(),
            "EnsembleMlp::backward: d_out has the wrong size"
        );
        let want_input = d_input.is_some();
        if batch == 0 {
            return;
        }
        let threads = self.threads_for(batch, cache.threads);
        let din0 = self.in_dim();
        if want_input {
            cache.d_in.resize(e_n * batch * din0, 0.0);
        }
        let layer_grads = self.layer_grad_pieces(grads);
        // dLoss/d(output of layer l) for the hidden layers, a buffer each: units of
        // neighbouring layers run at the same time (below), so two buffers in turn would not do.
        let mut bufs = std::mem::take(&mut cache.grad);
        bufs.resize_with(nl - 1, Vec::new);
        for (l, b) in bufs.iter_mut().enumerate() {
            b.resize(e_n * batch * self.sizes[l + 1], 0.0);
        }
        // Where the weight gradients are one unit (the first layer), the input gradients of a
        // member are cut in two to match it.
        let cuts = if layer_grads[0].is_some() {
            1
        } else {
            threads.min(2)
        };
        let rows_per = batch.div_ceil(cuts);
        let cuts = batch.div_ceil(rows_per);
        // inbox[l][e][p]: rows of cut p of member e in bufs[l], written by one input unit of
        // layer l + 1 and read by layer l's units of member e once `ready`.
        let inbox: Vec<Vec<Vec<Block>>> = bufs
            .iter_mut()
            .enumerate()
            .map(|(l, b)| {
                let w = self.sizes[l + 1];
                b.chunks_mut(batch * w)
                    .map(|m| m.chunks_mut(rows_per * w).map(Block::new).collect())
                    .collect()
            })
            .collect();
        let first_in = want_input.then(|| {
            cache.d_in[..e_n * batch * din0]
                .chunks_mut(batch * din0)
                .flat_map(|m| m.chunks_mut(rows_per * din0))
        });
        let jobs = self.backward_units(layer_grads, first_in, cuts, threads);
        let pass = BackwardPass {
            acts: &cache.acts,
            sig: &cache.sig,
            shared: cache.shared,
            d_out,
            inbox: &inbox,
            batch,
            rows_per,
            overwrite,
        };
        crate::nn::par::run_on(jobs, threads, |unit| pass.run(self, unit));
        drop(inbox);
        cache.grad = bufs;
        if let Some(di) = d_input {
            self.sum_input_grads(cache, di);
        }
    }

    /// Each layer's pieces of `grads` (W then b), or none for every layer.
    fn layer_grad_pieces<'g>(&self, grads: Option<&'g mut [f32]>) -> Vec<LayerGrads<'g>> {
        let (e_n, nl) = (self.members, self.n_layers());
        let mut layer_grads: Vec<LayerGrads> = Vec::new();
        match grads {
            Some(g) => {
                assert_eq!(g.len(), self.params.len(), "grads has the wrong size");
                let mut rest = g;
                for l in 0..nl {
                    let (din, dout) = (self.sizes[l], self.sizes[l + 1]);
                    let (w, r) = rest.split_at_mut(e_n * din * dout);
                    let (b, r) = r.split_at_mut(e_n * dout);
                    rest = r;
                    layer_grads.push(Some((w, b)));
                }
            }
            None => layer_grads.resize_with(nl, || None),
        }
        layer_grads
    }

    /// A member's weight gradients (each element one chain over the batch) and its input
    /// gradients through the activation below, layer by layer from the top, `cuts` input
    /// units a member and layer; the first layer's input units write `first_in`'s blocks
    /// where given. A unit waits only for its own member's gradient from the layer above,
    /// not for a whole layer: no barrier between layers.
    fn backward_units<'a>(
        &self,
        layer_grads: Vec<LayerGrads<'a>>,
        mut first_in: Option<impl Iterator<Item = &'a mut [f32]>>,
        cuts: usize,
        threads: usize,
    ) -> Vec<Unit<'a>> {
        let want_input = first_in.is_some();
        let mut jobs = Vec::new();
        for (l, lg) in layer_grads.into_iter().enumerate().rev() {
            if let Some((w, b)) = lg {
                let (din, dout) = (self.sizes[l], self.sizes[l + 1]);
                for (e, (we, be)) in w.chunks_mut(din * dout).zip(b.chunks_mut(dout)).enumerate() {
                    jobs.push((e, Unit::Weights(l, e, we, be)));
                }
            }
            if l > 0 || want_input {
                for e in 0..self.members {
                    for p in 0..cuts {
                        let dx = match (l, first_in.as_mut()) {
                            (0, Some(it)) => Some(it.next().expect("input gradient block")),
                            _ => None,
                        };
                        jobs.push((e, Unit::Input(l, e, p, dx)));
                    }
                }
            }
        }
        // One thread takes a member's layers one after another (a stable sort keeps each
        // member's units top down, the order its gradients need): the gradient a unit writes,
        // and the activations a member's weight and input units share, are then still in L2
        // (measured faster on one thread). More threads keep the layer-major order: taking that
        // many members side by side gains little even on a quiet host, and a thread whose core
        // is taken away for a while then soon stalls the other on its member's next unit, where
        // layer-major leaves the other members' units to go on with.
        if threads <= 1 {
            jobs.sort_by_key(|(e, _)| *e);
        }
        jobs.into_iter().map(|(_, u)| u).collect()
    }

    /// Adds the input gradients of the last backward into `di` (summed over members in member
    /// order where the input was shared).
    fn sum_input_grads(&self, cache: &Cache, di: &mut [f32]) {
        let (e_n, n) = (self.members, cache.batch * self.in_dim());
        let dx = &cache.d_in;
        if cache.shared {
            assert_eq!(di.len(), n);
            for e in 0..e_n {
                for (a, &b) in di.iter_mut().zip(&dx[e * n..(e + 1) * n]) {
                    *a += b;
                }
            }
        } else {
            assert_eq!(di.len(), e_n * n);
            for (a, &b) in di.iter_mut().zip(&dx[..e_n * n]) {
                *a += b;
            }
        }
    }

    /// Gradients of layer l's weights of one member from the layer's input `x` (`[B, in]`) and
    /// dLoss/d(its output) `de` (`[B, out]`), each weight one chain over the rows; the biases'
    /// where `db` is given. `overwrite`: set the gradients instead of adding to them.
    pub(super) fn weight_grads(
        &self,
        l: usize,
        x: &[f32],
        de: &[f32],
        dw: &mut [f32],
        db: Option<&mut [f32]>,
        overwrite: bool,
    ) {
        let (din, dout) = (self.sizes[l], self.sizes[l + 1]);
        let rows = de.len() / dout;
        let op = Operands {
            a: x,
            a_rs: 1,
            a_cs: din,
            b: de,
            m: din,
            n: dout,
            k: rows,
            init: if overwrite { Init::Zero } else { Init::Dst },
        };
        gemm_into(dw, &op, &mut |_, _| {});
        if let Some(db) = db {
            if overwrite {
                db.fill(0.0);
            }
            simd::add_rows(db, de);
        }
    }

    /// dLoss/d(input of layer l) of member e's rows whose dLoss/d(output) is `de`, into `dx`;
    /// through the activation of layer l − 1 when `below` gives that layer's outputs and
    /// kept σ (empty for ReLU) for the same rows. `wt`: Wᵀ where the caller has it, else W
    /// is transposed into a scratch of this thread's.
    pub(super) fn input_grads(
        &self,
        w: LayerWeights,
        de: &[f32],
        dx: &mut [f32],
        below: Option<(&[f32], &[f32])>,
    ) {
        let LayerWeights { l, e, src, wt } = w;
        let (din, dout) = (self.sizes[l], self.sizes[l + 1]);
        let act = self.activation;
        let op = MatMul {
            a: de,
            a_t: false,
            b: wt.unwrap_or_else(|| self.weights_of(src, l, e, false)),
            b_t: wt.is_none(),
            m: de.len() / dout,
            n: din,
            k: dout,
            accumulate: false,
        };
        matmul_epi(dx, &op, &mut |i0, rows| {
            let Some((y, sig)) = below else { return };
            let r = i0 * din..i0 * din + rows.len();
            match act {
                Activation::Relu => simd::relu_backward(rows, &y[r]),
                Activation::Swish => simd::swish_backward_kept(rows, &y[r.clone()], &sig[r]),
            }
        });
    }
}

/// A layer's gradient pieces of every member (W then b), where the pass computes them.
type LayerGrads<'g> = Option<(&'g mut [f32], &'g mut [f32])>;

/// A unit of a backward: a member's weight gradients of a layer (layer, member, dW, db), or
/// the input gradients of one cut of its rows (layer, member, cut, the block of dLoss/dInput
/// it writes at the first layer).
enum Unit<'a> {
    Weights(usize, usize, &'a mut [f32], &'a mut [f32]),
    Input(usize, usize, usize, Option<&'a mut [f32]>),
}

/// dLoss/d(output of a layer) as a unit reads it: the caller's at the top, else a block of
/// the layer above's units.
enum Src<'s, 'a> {
    Out(&'s [f32]),
    Buf(RwLockReadGuard<'s, &'a mut [f32]>),
}

impl std::ops::Deref for Src<'_, '_> {
    type Target = [f32];
    fn deref(&self) -> &[f32] {
        match self {
            Src::Out(s) => s,
            Src::Buf(g) => g,
        }
    }
}

/// What every unit of a backward reads: the forward's activations and kept σ, the caller's
/// dLoss/dOutput and the blocks units hand each other (`inbox[l][e][p]`), cut in blocks of
/// `rows_per` rows.
struct BackwardPass<'s, 'a> {
    acts: &'s [Vec<f32>],
    sig: &'s [Vec<f32>],
    shared: bool,
    d_out: &'s [f32],
    inbox: &'s [Vec<Vec<Block<'a>>>],
    batch: usize,
    rows_per: usize,
    overwrite: bool,
}

impl BackwardPass<'_, '_> {
    /// dLoss/d(output of layer l), rows of cut p of member e (all of them where there is
    /// one cut), once the unit that writes them is done. That unit comes earlier in the
    /// order units are taken in, so it has been taken, and it waits on nothing later.
    fn read(&self, net: &EnsembleMlp, l: usize, e: usize, p: usize) -> Src<'_, '_> {
        let (batch, rows_per) = (self.batch, self.rows_per);
        if l + 1 == net.n_layers() {
            let (w, r0) = (net.out_dim(), p * rows_per);
            let r1 = (r0 + rows_per).min(batch);
            Src::Out(&self.d_out[(e * batch + r0) * w..(e * batch + r1) * w])
        } else {
            Src::Buf(self.inbox[l][e][p].wait())
        }
    }

    fn run(&self, net: &EnsembleMlp, unit: Unit) {
        let batch = self.batch;
        match unit {
            Unit::Weights(l, e, dw, db) => {
                let din = net.sizes[l];
                let x = &self.acts[l];
                let xe = if l == 0 && self.shared {
                    &x[..]
                } else {
                    &x[e * batch * din..(e + 1) * batch * din]
                };
                let de = self.read(net, l, e, 0);
                net.weight_grads(l, xe, &de, dw, Some(db), self.overwrite);
            }
            Unit::Input(l, e, p, first) => {
                let de = self.read(net, l, e, p);
                let base = (e * batch + p * self.rows_per) * net.sizes[l];
                let (_ready, mut guard);
                let dx: &mut [f32] = match first {
                    Some(dx) => dx,
                    None => {
                        let b = &self.inbox[l - 1][e][p];
                        _ready = Ready(&b.ready);
                        guard = b.rows.write().expect("gradient block");
                        &mut guard
                    }
                };
                let span = base..base + dx.len();
                let below = (l > 0).then(|| {
                    let s = if net.activation == Activation::Swish {
                        &self.sig[l - 1][span.clone()]
                    } else {
                        &[][..]
                    };
                    (&self.acts[l][span], s)
                });
                let w = LayerWeights {
                    l,
                    e,
                    src: Weights::Net(&net.params),
                    wt: None,
                };
                net.input_grads(w, &de, dx, below);
            }
        }
    }
}
