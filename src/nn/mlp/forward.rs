//! The forward pass and inference: every member's layers as one batched computation, split over
//! members, rows or units, and the row gathering that feeds a backward pass over some rows.
use super::*;

impl EnsembleMlp {
    /// Forward pass of all members. `input` is `[B, in]` fed to every member when `shared`,
    /// else `[E, B, in]`. The output `[E, B, out]` is `cache.output()`.
    pub fn forward(&self, input: &[f32], shared: bool, batch: usize, cache: &mut Cache) {
        self.forward_impl(input, shared, batch, cache, true)
    }

    /// [`forward`](Self::forward) for inference: nothing is kept for a backward pass.
    pub fn infer(&self, input: &[f32], shared: bool, batch: usize, cache: &mut Cache) {
        self.forward_impl(input, shared, batch, cache, false)
    }

    /// Threads a pass over `batch` rows uses: one for small work (a wake-up would cost more
    /// than it saves).
    pub(super) fn threads_for(&self, batch: usize, threads: usize) -> usize {
        let flops: usize = self.sizes.windows(2).map(|w| w[0] * w[1]).sum();
        let work = flops.saturating_mul(2 * self.members).saturating_mul(batch);
        if work < crate::nn::par::MIN_FLOPS {
            1
        } else {
            threads.max(1)
        }
    }

    /// `keep_pre`: keep swish's σ(z) for a backward pass (inference skips it).
    fn forward_impl(
        &self,
        input: &[f32],
        shared: bool,
        batch: usize,
        cache: &mut Cache,
        keep_pre: bool,
    ) {
        let input = Input {
            data: input,
            shared,
            batch,
        };
        let keep_pre = self.forward_cache(&input, cache, keep_pre);
        if batch == 0 {
            return;
        }
        // Units: whole members, and the members left over from an even share (E mod threads)
        // cut into one block of rows per thread (rows are independent through every layer).
        // Cutting every member measures slower: both cores then stream every member's
        // weights.
        let threads = self.threads_for(batch, cache.threads);
        let split_from = self.members - self.members % threads;
        let rows_per = batch.div_ceil(threads);
        let (x0, outs) = cache.acts.split_at_mut(1);
        let input = Input {
            data: &x0[0][..],
            shared,
            batch,
        };
        let keep = keep_pre.then_some(&mut cache.sig[..]);
        let jobs = self.forward_jobs(outs, keep, batch, split_from, rows_per);
        crate::nn::par::run_on(jobs, threads, |(e, r0, ys, sigs)| {
            self.forward_unit(e, r0, &input, ys, sigs, Weights::Net(&self.params))
        });
    }

    /// Sizes `cache` for a forward of `input` and copies it there; returns whether σ(z) is
    /// kept (asked for, and swish).
    fn forward_cache(&self, input: &Input, cache: &mut Cache, keep_pre: bool) -> bool {
        let &Input {
            data: input,
            shared,
            batch,
        } = input;
        let (e_n, nl) = (self.members, self.n_layers());
        let in_len = if shared {
            batch * self.in_dim()
        } else {
            e_n * batch * self.in_dim()
        };
        assert_eq!(
            input.len(),
            in_len,
            "EnsembleMlp::forward: input is not {}×{batch}×{}",
            if shared { 1 } else { e_n },
            self.in_dim()
        );
        cache.batch = batch;
        cache.shared = shared;
        cache.acts.resize_with(nl + 1, Vec::new);
        cache.sig.resize_with(nl, Vec::new);
        cache.acts[0].clear();
        cache.acts[0].extend_from_slice(input);
        let keep_pre = keep_pre && self.activation == Activation::Swish;
        for l in 0..nl {
            let len = e_n * batch * self.sizes[l + 1];
            cache.acts[l + 1].resize(len, 0.0);
            if keep_pre && l + 1 < nl {
                cache.sig[l].resize(len, 0.0);
            }
        }
        keep_pre
    }

    /// The units of a forward: (member, first row, its blocks of each layer's outputs `outs`,
    /// and of the kept σ `sig` where given), whole members before `split_from`, blocks of
    /// `rows_per` rows from there.
    fn forward_jobs<'a>(
        &self,
        outs: &'a mut [Vec<f32>],
        sig: Option<&'a mut [Vec<f32>]>,
        batch: usize,
        split_from: usize,
        rows_per: usize,
    ) -> Vec<ForwardJob<'a>> {
        let nl = self.n_layers();
        let cut = |v: &'a mut Vec<f32>, width: usize| {
            let mut out: Vec<&mut [f32]> = Vec::new();
            for (e, m) in v.chunks_mut(batch * width).enumerate() {
                if e < split_from {
                    out.push(m);
                } else {
                    out.extend(m.chunks_mut(rows_per * width));
                }
            }
            out.into_iter()
        };
        let mut ys: Vec<_> = outs
            .iter_mut()
            .enumerate()
            .map(|(l, v)| cut(v, self.sizes[l + 1]))
            .collect();
        let mut sigs: Vec<_> = match sig {
            Some(sig) => sig
                .iter_mut()
                .enumerate()
                .map(|(l, v)| (l + 1 < nl).then(|| cut(v, self.sizes[l + 1])))
                .collect(),
            None => (0..nl).map(|_| None).collect(),
        };
        let mut jobs: Vec<ForwardJob> = Vec::new();
        for e in 0..self.members {
            let step = if e < split_from { batch } else { rows_per };
            for r0 in (0..batch).step_by(step) {
                let y = ys
                    .iter_mut()
                    .map(|it| it.next().expect("row block"))
                    .collect();
                let s = sigs
                    .iter_mut()
                    .map(|it| it.as_mut().map(|it| it.next().expect("σ block")))
                    .collect();
                jobs.push((e, r0, y, s));
            }
        }
        jobs
    }

    /// Inference of member `e` alone on `rows` rows of a shared input `[rows, in]`, one thread:
    /// returns its output `[rows, out]`, each layer's activations in `bufs` (reused across
    /// calls). The same bits as that member's rows of [`infer`](Self::infer).
    pub fn infer_member<'b>(
        &self,
        e: usize,
        input: &[f32],
        rows: usize,
        bufs: &'b mut Vec<Vec<f32>>,
    ) -> &'b [f32] {
        let nl = self.n_layers();
        assert!(e < self.members, "member {e} of {}", self.members);
        assert_eq!(
            input.len(),
            rows * self.in_dim(),
            "infer_member: input shape"
        );
        bufs.resize_with(nl, Vec::new);
        for (l, b) in bufs.iter_mut().enumerate() {
            b.resize(rows * self.sizes[l + 1], 0.0);
        }
        if rows > 0 {
            let ys = bufs.iter_mut().map(|b| &mut b[..]).collect();
            let sigs = (0..nl).map(|_| None).collect();
            let input = Input {
                data: input,
                shared: true,
                batch: rows,
            };
            self.forward_unit(e, 0, &input, ys, sigs, Weights::Net(&self.params));
        }
        &bufs[nl - 1]
    }

    /// Forward of member e's rows r0.. whose outputs are `ys[l]` (`[rows, out_l]`), keeping
    /// swish's σ(z) in `sigs[l]` where given. The bias starts each product; the activation runs
    /// on each block of rows as the product finishes it.
    pub(super) fn forward_unit(
        &self,
        e: usize,
        r0: usize,
        input: &Input,
        mut ys: Vec<&mut [f32]>,
        mut sigs: Vec<Option<&mut [f32]>>,
        src: Weights,
    ) {
        let &Input {
            data: input,
            shared,
            batch,
        } = input;
        let nl = self.n_layers();
        for l in 0..nl {
            let (din, dout) = (self.sizes[l], self.sizes[l + 1]);
            let (done, todo) = ys.split_at_mut(l);
            let y = &mut *todo[0];
            let rows = y.len() / dout;
            let x = if l == 0 {
                let first = if shared { r0 } else { e * batch + r0 };
                &input[first * din..(first + rows) * din]
            } else {
                &done[l - 1][..]
            };
            let hidden = l + 1 < nl;
            let act = self.activation;
            let mut kept = sigs[l].as_deref_mut();
            let op = Operands {
                a: x,
                a_rs: din,
                a_cs: 1,
                b: self.weights_of(src, l, e, false),
                m: rows,
                n: dout,
                k: din,
                init: Init::Bias(self.weights_of(src, l, e, true)),
            };
            gemm_into(y, &op, &mut |i0, blk| {
                if !hidden {
                    return;
                }
                match (act, kept.as_deref_mut()) {
                    (Activation::Relu, _) => simd::relu_forward(blk),
                    (Activation::Swish, Some(s)) => {
                        simd::swish_forward_keep(blk, &mut s[i0 * dout..i0 * dout + blk.len()])
                    }
                    (Activation::Swish, None) => simd::swish_forward(blk),
                }
            });
        }
    }

    /// A cache for a backward pass over some rows only: member e's rows `rows[e]` of the
    /// forward in `src`, in that order, every member's list padded with zero rows to the
    /// longest; returns that length, the batch of `dst`, whose input is per member (not
    /// shared). A row whose dLoss/dOutput is zero adds exact zeros to every gradient below
    /// it, so a backward through `dst` that leaves out such rows gives the other rows the
    /// input gradients a backward through `src` would (the actor's step through the twin
    /// critics: only the smaller Q of a row carries gradient).
    pub fn gather_rows(&self, src: &Cache, rows: &[&[usize]], dst: &mut Cache) -> usize {
        assert_eq!(
            rows.len(),
            self.members,
            "gather_rows: one row list per member"
        );
        let b = rows.iter().map(|r| r.len()).max().unwrap_or(0);
        let nl = self.n_layers();
        assert_eq!(
            src.acts.len(),
            nl + 1,
            "gather_rows: no forward in the cache"
        );
        dst.batch = b;
        dst.shared = false;
        dst.acts.resize_with(nl + 1, Vec::new);
        dst.sig.resize_with(nl, Vec::new);
        let gather = |from: &[f32], to: &mut Vec<f32>, w: usize, shared: bool| {
            to.clear();
            to.resize(self.members * b * w, 0.0);
            for (e, r) in rows.iter().enumerate() {
                let base = if shared { 0 } else { e * src.batch };
                for (j, &i) in r.iter().enumerate() {
                    assert!(i < src.batch, "gather_rows: row {i} of {}", src.batch);
                    let at = (e * b + j) * w;
                    to[at..at + w].copy_from_slice(&from[(base + i) * w..(base + i + 1) * w]);
                }
            }
        };
        for l in 0..=nl {
            gather(
                &src.acts[l],
                &mut dst.acts[l],
                self.sizes[l],
                l == 0 && src.shared,
            );
        }
        for l in 0..nl {
            if src.sig[l].is_empty() {
                dst.sig[l].clear();
            } else {
                gather(&src.sig[l], &mut dst.sig[l], self.sizes[l + 1], false);
            }
        }
        b
    }

    /// [`predict`](Self::predict) with the rows split into `threads` contiguous blocks run in
    /// parallel. Every row's result is the same as with one thread.
    pub fn predict_par(
        &self,
        input: &[f32],
        shared: bool,
        batch: usize,
        chunk: usize,
        threads: usize,
    ) -> Vec<f32> {
        let threads = threads.clamp(1, batch.max(1));
        if threads == 1 || batch < 2 * chunk {
            return self.predict(input, shared, batch, chunk);
        }
        let (e_n, din, dout) = (self.members, self.in_dim(), self.out_dim());
        let block = batch.div_ceil(threads);
        let parts: Vec<(usize, usize, Vec<f32>)> = std::thread::scope(|s| {
            let hs: Vec<_> = (0..batch)
                .step_by(block)
                .map(|r0| {
                    let r1 = (r0 + block).min(batch);
                    s.spawn(move || {
                        let sub: Vec<f32> = if shared {
                            input[r0 * din..r1 * din].to_vec()
                        } else {
                            (0..e_n)
                                .flat_map(|e| {
                                    input[(e * batch + r0) * din..(e * batch + r1) * din]
                                        .iter()
                                        .copied()
                                })
                                .collect()
                        };
                        (r0, r1, self.predict(&sub, shared, r1 - r0, chunk))
                    })
                })
                .collect();
            hs.into_iter()
                .map(|h| h.join().expect("inference worker panicked"))
                .collect()
        });
        let mut out = vec![0.0; e_n * batch * dout];
        for (r0, r1, y) in parts {
            let rows = r1 - r0;
            for e in 0..e_n {
                out[(e * batch + r0) * dout..(e * batch + r1) * dout]
                    .copy_from_slice(&y[e * rows * dout..(e + 1) * rows * dout]);
            }
        }
        out
    }

    /// Inference over many rows without keeping a graph: rows are processed in chunks so
    /// memory stays bounded. `input` as in [`forward`](Self::forward); returns `[E, B, out]`.
    pub fn predict(&self, input: &[f32], shared: bool, batch: usize, chunk: usize) -> Vec<f32> {
        let (e_n, din, dout) = (self.members, self.in_dim(), self.out_dim());
        let chunk = chunk.max(1);
        let mut out = vec![0.0; e_n * batch * dout];
        let mut cache = Cache::default();
        let mut gathered = Vec::new();
        let mut r0 = 0;
        while r0 < batch {
            let r1 = (r0 + chunk).min(batch);
            let rows = r1 - r0;
            if shared {
                self.forward_impl(&input[r0 * din..r1 * din], true, rows, &mut cache, false);
            } else {
                gathered.clear();
                for e in 0..e_n {
                    gathered
                        .extend_from_slice(&input[(e * batch + r0) * din..(e * batch + r1) * din]);
                }
                self.forward_impl(&gathered, false, rows, &mut cache, false);
            }
            let y = cache.output();
            for e in 0..e_n {
                out[(e * batch + r0) * dout..(e * batch + r1) * dout]
                    .copy_from_slice(&y[e * rows * dout..(e + 1) * rows * dout]);
            }
            r0 = r1;
        }
        out
    }
}

/// A unit of a forward: (member, first row, its block of each layer's outputs, of each kept σ).
type ForwardJob<'a> = (usize, usize, Vec<&'a mut [f32]>, Vec<Option<&'a mut [f32]>>);
