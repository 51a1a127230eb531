//! An ensemble of E multilayer perceptrons evaluated as one batched computation: weights
//! `[E, in, out]`, biases `[E, out]`, one GEMM per member per layer with the bias folded into
//! the product and the activation applied in the same pass. E = 1 is a plain MLP (the actor),
//! E = 2 the twin critics, E = 7 the dynamics ensemble.
//!
//! All parameters live in one flat vector (layer by layer: W then b), so optimisers, Polyak
//! averaging, checkpoints and weight decay all work on slices. Gradients use the same layout.
//! Within a layer, W is `[E, in, out]` row-major (member e's `in × out` block, then e + 1's)
//! and b is `[E, out]`; a member computes y = x·W + b, so PyTorch's `nn.Linear.weight` is the
//! transpose of one block. The safetensors files beside each weight file hold them by name.
use serde::{Deserialize, Serialize};

use super::gemm::{self, Init, gemm_into, matmul_epi};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{RwLock, RwLockReadGuard};

use super::simd;
use crate::rng::Rng;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Activation {
    Relu,
    /// x·sigmoid(x) (MOPO's dynamics model).
    Swish,
}

#[derive(Clone, Debug, PartialEq)]
pub struct EnsembleMlp {
    pub members: usize,
    /// Layer widths `[in, hidden…, out]`.
    pub sizes: Vec<usize>,
    pub activation: Activation,
    pub params: Vec<f32>,
    /// (weight offset, bias offset) of each layer.
    offsets: Vec<(usize, usize)>,
    /// Wᵀ of the weights the last train step left (see [`Transposes`]).
    pub(crate) transposes: Transposes,
}

/// Each member's Wᵀ (`[out, in]`) of the layers above the first, as the last
/// [`EnsembleMlp::train_members_step`] left the weights: its updates write them while the
/// new weights are still in cache, and the next step's input gradients read them instead of
/// transposing W into a scratch of their own (which makes a 2-thread step measurably faster;
/// one thread gains nothing). A cache, not state: a clone starts without one, equality
/// ignores it, and the methods that change the weights drop it. Each member's update compares
/// a fingerprint of the bits of the weights it steps from with that of the ones the
/// transposes were made of, and a mismatch fails the step (the pass panics; nothing is
/// written): weights changed by hand in between without [`EnsembleMlp::forget_transposes`]
/// stop the run instead of training it on stale transposes.
#[derive(Default)]
pub(crate) struct Transposes {
    data: Vec<f32>,
    /// Per member, the XOR of the bits of the weights (layers ≥ 1) the transposes are of.
    fingerprints: Vec<u32>,
    valid: bool,
}

impl Clone for Transposes {
    fn clone(&self) -> Transposes {
        Transposes::default()
    }
}

impl PartialEq for Transposes {
    fn eq(&self, _: &Transposes) -> bool {
        true
    }
}

impl std::fmt::Debug for Transposes {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Transposes {{ valid: {} }}", self.valid)
    }
}

/// Activations kept by [`EnsembleMlp::forward`] for the backward pass, and the number of
/// worker threads the passes through it use. Reused across calls.
#[derive(Clone, Debug, Default)]
pub struct Cache {
    batch: usize,
    shared: bool,
    /// `acts[l]` is the input of layer l (`[B, in]` when shared at l = 0, else `[E, B, in]`);
    /// `acts[L]` is the output `[E, B, out]`.
    acts: Vec<Vec<f32>>,
    /// σ(z) of the hidden layers' pre-activations z (kept for swish only; with the outputs
    /// y = z·σ(z) it is all the backward pass needs).
    sig: Vec<Vec<f32>>,
    /// dLoss/dInput per member, `[E, B, in]`.
    d_in: Vec<f32>,
    /// dLoss/dOutput of each hidden layer in the backward pass, `[E, B, ·]`.
    grad: Vec<Vec<f32>>,
    /// dLoss/dOutput of [`EnsembleMlp::train_members`]'s heads, `[E, B, out]`.
    d_top: Vec<f32>,
    /// Worker threads (0 and 1 both mean one). The work of a pass is cut into units (a
    /// member's block of rows, or of weight rows), each computed the same way whichever
    /// thread takes it, so results do not depend on the count.
    pub threads: usize,
}

impl Cache {
    /// An empty cache whose passes use `threads` workers.
    pub fn with_threads(threads: usize) -> Cache {
        Cache {
            threads,
            ..Cache::default()
        }
    }

    /// The output of the last forward pass, `[E, B, out]`.
    pub fn output(&self) -> &[f32] {
        self.acts.last().map(|v| &v[..]).unwrap_or(&[])
    }
}

/// What [`EnsembleMlp::train_members`] runs between a member's forward and backward:
/// `head(e, its outputs [B, out], its dLoss/dOutput [B, out] to set, its state)`.
pub type MemberHead<'h, S> = dyn Fn(usize, &[f32], &mut [f32], &mut S) + Sync + 'h;

/// Where a pass reads a member's weights: the network's vector, or the member's own pieces
/// (W₀, b₀, W₁, b₁, …) that a train step holds while it updates other members' pieces.
#[derive(Clone, Copy)]
enum Weights<'p> {
    Net(&'p [f32]),
    Member(&'p [&'p mut [f32]]),
}

/// What [`EnsembleMlp::train_members_step`] does after the backward: one Adam step of each
/// member whose state passes `step_if`, with the decay coefficient of each layer's weights
/// added to their gradient.
pub struct MembersStep<'o, S> {
    pub opt: &'o mut super::Adam,
    /// Per layer: c, the gradient of the weights taken as g + c·W.
    pub decay: &'o [f32],
    /// Whether member e, from its state after its head, takes the step.
    pub step_if: &'o (dyn Fn(&S) -> bool + Sync),
}

/// A member's pieces of a vector in the parameters' layout (see [`Weights::Member`]).
type Pieces<'a> = Vec<&'a mut [f32]>;

/// A member's parameters and moments, and whether it steps.
type Stepping<'a> = (MemberOwn<'a>, bool);

/// Where a member's jobs leave its parameters (with whether it steps) and its gradients for
/// its update, and how many of those jobs have not ended yet.
#[derive(Default)]
struct Handed<'a> {
    slot: std::sync::Mutex<(Option<Stepping<'a>>, Option<Pieces<'a>>)>,
    left: std::sync::atomic::AtomicUsize,
}

impl<'a> Handed<'a> {
    fn give(&self, own: Option<Stepping<'a>>, grads: Option<Pieces<'a>>) {
        let mut h = self.slot.lock().expect("hand-over slot");
        if own.is_some() {
            h.0 = own;
        }
        if grads.is_some() {
            h.1 = grads;
        }
    }

    /// What the member's jobs left, once they have all ended; `None` when one of them ended
    /// without handing over (it panicked: the pass then panics too).
    fn wait(&self) -> Option<(Stepping<'a>, Pieces<'a>)> {
        while self.left.load(Ordering::Acquire) != 0 {
            std::hint::spin_loop();
        }
        let mut h = self.slot.lock().ok()?;
        Some((h.0.take()?, h.1.take()?))
    }
}

/// Counts one of a member's jobs as ended when dropped, also when it panics, so that its
/// update stops waiting.
struct Ended<'h>(&'h std::sync::atomic::AtomicUsize);

impl Drop for Ended<'_> {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::AcqRel);
    }
}

/// Sets every block's flag when dropped: a cut member's chain job holds it, so that its
/// weights job stops waiting whatever the chain did (each block is also set as it is done).
struct AllReady<'b, 'c>(&'b [Block<'c>]);

impl Drop for AllReady<'_, '_> {
    fn drop(&mut self) {
        for b in self.0 {
            b.ready.store(true, Ordering::Release);
        }
    }
}

/// A member's gradient pieces out of its view, in the layout of [`Weights::Member`].
fn grads_of<'a>(v: &mut MemberView<'a>) -> Vec<&'a mut [f32]> {
    let (dw, db) = (std::mem::take(&mut v.dw), std::mem::take(&mut v.db));
    dw.into_iter().zip(db).flat_map(|(w, b)| [w, b]).collect()
}

/// The weights a member's jobs read: its own pieces in a step, else the network's vector.
fn weights_src<'p>(net: &'p [f32], own: &'p Option<MemberOwn<'_>>) -> Weights<'p> {
    match own {
        Some(o) => Weights::Member(&o.p),
        None => Weights::Net(net),
    }
}

/// One member's pieces of the parameters and of Adam's moments, in the layout of
/// [`Weights::Member`].
struct MemberOwn<'p> {
    p: Vec<&'p mut [f32]>,
    m: Vec<&'p mut [f32]>,
    v: Vec<&'p mut [f32]>,
    /// Its Wᵀ of layers 1.. ([`Transposes`]): read by its input gradients where they are
    /// those of its weights, written by its update.
    wt: Vec<&'p mut [f32]>,
}

/// The transposes a member's input gradients read: its own in a step whose transposes are
/// of the weights it found, else none (W is transposed where it is needed).
fn transposes_src<'p>(own: &'p Option<MemberOwn<'_>>, valid: bool) -> Option<&'p [&'p mut [f32]]> {
    own.as_ref().filter(|_| valid).map(|o| &o.wt[..])
}

thread_local! {
    /// A whole member's hidden-layer outputs, kept σ and gradients in
    /// [`EnsembleMlp::train_members`], reused by every member this thread takes.
    static MEMBER_SCRATCH: std::cell::RefCell<Vec<Vec<f32>>> =
        const { std::cell::RefCell::new(Vec::new()) };
}

/// A block of gradients one unit of a pass writes and others read once it is `ready`.
struct Block<'a> {
    rows: RwLock<&'a mut [f32]>,
    ready: AtomicBool,
}

impl<'a> Block<'a> {
    fn new(rows: &'a mut [f32]) -> Block<'a> {
        Block {
            rows: RwLock::new(rows),
            ready: AtomicBool::new(false),
        }
    }

    /// The rows, once their writer is done.
    fn wait(&self) -> RwLockReadGuard<'_, &'a mut [f32]> {
        while !self.ready.load(Ordering::Acquire) {
            std::hint::spin_loop();
        }
        self.rows.read().expect("gradient block")
    }
}

/// Sets a block's flag when dropped: also when its writer panics, so that its readers stop
/// waiting (and then meet the poisoned lock).
struct Ready<'b>(&'b AtomicBool);

impl Drop for Ready<'_> {
    fn drop(&mut self) {
        self.0.store(true, Ordering::Release);
    }
}

/// One member's blocks of a [`Cache`] and of the gradients, for
/// [`EnsembleMlp::train_members`]: per layer its outputs, kept σ (empty for ReLU) and
/// dLoss/d(output) of the hidden layers, dLoss/dOutput of the network, and its weights' and
/// biases' gradients.
#[derive(Default)]
struct MemberView<'a> {
    ys: Vec<&'a mut [f32]>,
    sig: Vec<&'a mut [f32]>,
    grad: Vec<&'a mut [f32]>,
    d_out: &'a mut [f32],
    dw: Vec<&'a mut [f32]>,
    db: Vec<&'a mut [f32]>,
}

/// Length of the flat parameter vector of `members` MLPs with layer widths `sizes`; `None` when
/// it is no architecture (no members, fewer than two layers, a zero width) or overflows. Loaders
/// compare it with the stored length before building a network from a file's config.
pub fn param_count(members: usize, sizes: &[usize]) -> Option<usize> {
    if members == 0 || sizes.len() < 2 || sizes.contains(&0) {
        return None;
    }
    sizes.windows(2).try_fold(0usize, |acc, w| {
        let per_member = w[0].checked_mul(w[1])?.checked_add(w[1])?;
        acc.checked_add(members.checked_mul(per_member)?)
    })
}

impl EnsembleMlp {
    /// All-zero parameters; call an `init_*` method.
    pub fn new(members: usize, sizes: &[usize], activation: Activation) -> EnsembleMlp {
        assert!(sizes.len() >= 2 && members >= 1);
        let mut offsets = Vec::new();
        let mut off = 0;
        for w in sizes.windows(2) {
            let w_off = off;
            off += members * w[0] * w[1];
            offsets.push((w_off, off));
            off += members * w[1];
        }
        EnsembleMlp {
            members,
            sizes: sizes.to_vec(),
            activation,
            params: vec![0.0; off],
            offsets,
            transposes: Transposes::default(),
        }
    }

    pub fn n_layers(&self) -> usize {
        self.sizes.len() - 1
    }
    pub fn in_dim(&self) -> usize {
        self.sizes[0]
    }
    pub fn out_dim(&self) -> usize {
        *self.sizes.last().unwrap()
    }

    /// Range of layer l's weights (all members) in `params`.
    pub fn weight_range(&self, l: usize) -> std::ops::Range<usize> {
        self.offsets[l].0..self.offsets[l].1
    }
    /// Range of layer l's biases (all members) in `params`.
    pub fn bias_range(&self, l: usize) -> std::ops::Range<usize> {
        let b = self.offsets[l].1;
        b..b + self.members * self.sizes[l + 1]
    }
    /// Member e's weights of layer l, `[in, out]` row-major (y = x·W + b).
    pub fn member_weights(&self, l: usize, e: usize) -> &[f32] {
        &self.params[self.w_member(l, e)]
    }
    /// Member e's biases of layer l, `[out]`.
    pub fn member_biases(&self, l: usize, e: usize) -> &[f32] {
        &self.params[self.b_member(l, e)]
    }
    /// Member e's weights (`biases`: its biases) of layer l from `src`.
    fn weights_of<'p>(&self, src: Weights<'p>, l: usize, e: usize, biases: bool) -> &'p [f32] {
        match src {
            Weights::Net(p) if biases => &p[self.b_member(l, e)],
            Weights::Net(p) => &p[self.w_member(l, e)],
            Weights::Member(pieces) => &pieces[2 * l + usize::from(biases)][..],
        }
    }

    /// Range of member e's weights of layer l.
    fn w_member(&self, l: usize, e: usize) -> std::ops::Range<usize> {
        let n = self.sizes[l] * self.sizes[l + 1];
        let s = self.offsets[l].0 + e * n;
        s..s + n
    }
    fn b_member(&self, l: usize, e: usize) -> std::ops::Range<usize> {
        let n = self.sizes[l + 1];
        let s = self.offsets[l].1 + e * n;
        s..s + n
    }

    /// Drops the transposes the last train step left ([`Transposes`]): to be called after
    /// changing `params` other than by a train step (the methods here that change them do).
    pub fn forget_transposes(&mut self) {
        self.transposes.valid = false;
    }

    /// Copies member `e`'s weights and biases from `src` (same architecture).
    pub fn copy_member_from(&mut self, src: &EnsembleMlp, e: usize) {
        self.forget_transposes();
        assert_eq!(self.sizes, src.sizes);
        assert_eq!(self.members, src.members);
        for l in 0..self.n_layers() {
            let w = self.w_member(l, e);
            self.params[w.clone()].copy_from_slice(&src.params[w]);
            let b = self.b_member(l, e);
            self.params[b.clone()].copy_from_slice(&src.params[b]);
        }
    }

    /// Glorot-uniform weights, zero biases (Keras Dense defaults, as softlearning).
    pub fn init_glorot_uniform(&mut self, rng: &mut Rng) {
        self.forget_transposes();
        for l in 0..self.n_layers() {
            let limit = (6.0 / (self.sizes[l] + self.sizes[l + 1]) as f64).sqrt();
            for i in self.weight_range(l) {
                self.params[i] = rng.uniform_range(-limit, limit) as f32;
            }
            for i in self.bias_range(l) {
                self.params[i] = 0.0;
            }
        }
    }

    /// Truncated normal (±2σ) with σ = 1/(2√fan_in), zero biases (MOPO's dynamics init).
    pub fn init_truncated_normal(&mut self, rng: &mut Rng) {
        self.forget_transposes();
        for l in 0..self.n_layers() {
            let std = 1.0 / (2.0 * (self.sizes[l] as f64).sqrt());
            for i in self.weight_range(l) {
                let z = loop {
                    let z = rng.normal();
                    if z.abs() <= 2.0 {
                        break z;
                    }
                };
                self.params[i] = (z * std) as f32;
            }
            for i in self.bias_range(l) {
                self.params[i] = 0.0;
            }
        }
    }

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
    fn threads_for(&self, batch: usize, threads: usize) -> usize {
        let flops: usize = self.sizes.windows(2).map(|w| w[0] * w[1]).sum();
        let work = flops.saturating_mul(2 * self.members).saturating_mul(batch);
        if work < super::par::MIN_FLOPS {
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
        if batch == 0 {
            return;
        }
        // Units: whole members, and the members left over from an even share (E mod threads)
        // cut into one block of rows per thread (rows are independent through every layer).
        // Cutting every member measures slower: both cores then stream every member's
        // weights.
        let threads = self.threads_for(batch, cache.threads);
        let split_from = e_n - e_n % threads;
        let rows_per = batch.div_ceil(threads);
        fn cut(
            v: &mut [f32],
            width: usize,
            batch: usize,
            split_from: usize,
            rows_per: usize,
        ) -> std::vec::IntoIter<&mut [f32]> {
            let mut out: Vec<&mut [f32]> = Vec::new();
            for (e, m) in v.chunks_mut(batch * width).enumerate() {
                if e < split_from {
                    out.push(m);
                } else {
                    out.extend(m.chunks_mut(rows_per * width));
                }
            }
            out.into_iter()
        }
        let (x0, outs) = cache.acts.split_at_mut(1);
        let x0 = &x0[0][..];
        let mut ys: Vec<_> = outs
            .iter_mut()
            .enumerate()
            .map(|(l, v)| cut(v, self.sizes[l + 1], batch, split_from, rows_per))
            .collect();
        let mut sigs: Vec<_> = cache
            .sig
            .iter_mut()
            .enumerate()
            .map(|(l, v)| {
                (keep_pre && l + 1 < nl)
                    .then(|| cut(v, self.sizes[l + 1], batch, split_from, rows_per))
            })
            .collect();
        type Job<'a> = (usize, usize, Vec<&'a mut [f32]>, Vec<Option<&'a mut [f32]>>);
        let mut jobs: Vec<Job> = Vec::new();
        for e in 0..e_n {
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
        super::par::run_on(jobs, threads, |(e, r0, ys, sigs)| {
            self.forward_unit(
                e,
                r0,
                x0,
                shared,
                batch,
                ys,
                sigs,
                Weights::Net(&self.params),
            )
        });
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
            self.forward_unit(
                e,
                0,
                input,
                true,
                rows,
                ys,
                sigs,
                Weights::Net(&self.params),
            );
        }
        &bufs[nl - 1]
    }

    /// Forward of member e's rows r0.. whose outputs are `ys[l]` (`[rows, out_l]`), keeping
    /// swish's σ(z) in `sigs[l]` where given. The bias starts each product; the activation runs
    /// on each block of rows as the product finishes it.
    #[allow(clippy::too_many_arguments)]
    fn forward_unit(
        &self,
        e: usize,
        r0: usize,
        input: &[f32],
        shared: bool,
        batch: usize,
        mut ys: Vec<&mut [f32]>,
        mut sigs: Vec<Option<&mut [f32]>>,
        src: Weights,
    ) {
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
            gemm_into(
                y,
                x,
                din,
                1,
                self.weights_of(src, l, e, false),
                rows,
                dout,
                din,
                Init::Bias(self.weights_of(src, l, e, true)),
                &mut |i0, blk| {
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
                },
            );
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
        // Per-layer gradient blocks (W then b, layer by layer).
        let mut layer_grads: Vec<Option<(&mut [f32], &mut [f32])>> = Vec::new();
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
        // dLoss/d(output of layer l) for the hidden layers, a buffer each: units of
        // neighbouring layers run at the same time (below), so two buffers in turn would not do.
        let mut bufs = std::mem::take(&mut cache.grad);
        bufs.resize_with(nl - 1, Vec::new);
        for (l, b) in bufs.iter_mut().enumerate() {
            b.resize(e_n * batch * self.sizes[l + 1], 0.0);
        }
        let (acts, sig, shared) = (&cache.acts, &cache.sig, cache.shared);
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
        // dLoss/d(output of layer l), rows of cut p of member e (all of them where there is
        // one cut), once the unit that writes them is done. That unit comes earlier in the
        // order units are taken in, so it has been taken, and it waits on nothing later.
        let read = |l: usize, e: usize, p: usize| -> Src {
            if l + 1 == nl {
                let (w, r0) = (self.out_dim(), p * rows_per);
                let r1 = (r0 + rows_per).min(batch);
                Src::Out(&d_out[(e * batch + r0) * w..(e * batch + r1) * w])
            } else {
                Src::Buf(inbox[l][e][p].wait())
            }
        };
        // A member's weight gradients (each element one chain over the batch) and its input
        // gradients through the activation below, layer by layer from the top. A unit waits
        // only for its own member's gradient from the layer above, not for a whole layer:
        // no barrier between layers.
        enum Unit<'a> {
            Weights(usize, usize, &'a mut [f32], &'a mut [f32]),
            Input(usize, usize, usize, Option<&'a mut [f32]>),
        }
        let mut first_in = want_input.then(|| {
            cache.d_in[..e_n * batch * din0]
                .chunks_mut(batch * din0)
                .flat_map(|m| m.chunks_mut(rows_per * din0))
        });
        let mut jobs = Vec::new();
        for (l, lg) in layer_grads.into_iter().enumerate().rev() {
            if let Some((w, b)) = lg {
                let (din, dout) = (self.sizes[l], self.sizes[l + 1]);
                for (e, (we, be)) in w.chunks_mut(din * dout).zip(b.chunks_mut(dout)).enumerate() {
                    jobs.push((e, Unit::Weights(l, e, we, be)));
                }
            }
            if l > 0 || want_input {
                for e in 0..e_n {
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
        let jobs: Vec<Unit> = jobs.into_iter().map(|(_, u)| u).collect();
        let act = self.activation;
        super::par::run_on(jobs, threads, |unit| match unit {
            Unit::Weights(l, e, dw, db) => {
                let din = self.sizes[l];
                let x = &acts[l];
                let xe = if l == 0 && shared {
                    &x[..]
                } else {
                    &x[e * batch * din..(e + 1) * batch * din]
                };
                self.weight_grads(l, xe, &read(l, e, 0), dw, Some(db), overwrite);
            }
            Unit::Input(l, e, p, first) => {
                let de = read(l, e, p);
                let base = (e * batch + p * rows_per) * self.sizes[l];
                let (_ready, mut guard);
                let dx: &mut [f32] = match first {
                    Some(dx) => dx,
                    None => {
                        let b = &inbox[l - 1][e][p];
                        _ready = Ready(&b.ready);
                        guard = b.rows.write().expect("gradient block");
                        &mut guard
                    }
                };
                let span = base..base + dx.len();
                let below = (l > 0).then(|| {
                    let s = if act == Activation::Swish {
                        &sig[l - 1][span.clone()]
                    } else {
                        &[][..]
                    };
                    (&acts[l][span], s)
                });
                self.input_grads(l, e, &de, dx, below, Weights::Net(&self.params), None);
            }
        });
        drop(inbox);
        cache.grad = bufs;
        if let Some(di) = d_input {
            let n = batch * din0;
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
    }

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
        super::par::run_on(jobs, threads, |job| match job {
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

    /// Gradients of layer l's weights of one member from the layer's input `x` (`[B, in]`) and
    /// dLoss/d(its output) `de` (`[B, out]`), each weight one chain over the rows; the biases'
    /// where `db` is given. `overwrite`: set the gradients instead of adding to them.
    fn weight_grads(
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
        gemm_into(
            dw,
            x,
            1,
            din,
            de,
            din,
            dout,
            rows,
            if overwrite { Init::Zero } else { Init::Dst },
            &mut |_, _| {},
        );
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
    #[allow(clippy::too_many_arguments)]
    fn input_grads(
        &self,
        l: usize,
        e: usize,
        de: &[f32],
        dx: &mut [f32],
        below: Option<(&[f32], &[f32])>,
        src: Weights,
        wt: Option<&[f32]>,
    ) {
        let (din, dout) = (self.sizes[l], self.sizes[l + 1]);
        let act = self.activation;
        matmul_epi(
            dx,
            de,
            false,
            wt.unwrap_or_else(|| self.weights_of(src, l, e, false)),
            wt.is_none(),
            de.len() / dout,
            din,
            dout,
            false,
            &mut |i0, rows| {
                let Some((y, sig)) = below else { return };
                let r = i0 * din..i0 * din + rows.len();
                match act {
                    Activation::Relu => simd::relu_backward(rows, &y[r]),
                    Activation::Swish => simd::swish_backward_kept(rows, &y[r.clone()], &sig[r]),
                }
            },
        );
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::Adam;

    /// Central finite differences (in f64 around f32 parameters) against backward().
    fn grad_check(act: Activation, shared: bool) {
        let mut rng = Rng::new(3);
        let mut net = EnsembleMlp::new(3, &[4, 8, 8, 2], act);
        net.init_glorot_uniform(&mut rng);
        for p in net.params.iter_mut() {
            *p += 0.05 * rng.normal() as f32; // non-zero biases too
        }
        let batch = 5;
        let n_in = if shared { batch * 4 } else { 3 * batch * 4 };
        let input: Vec<f32> = (0..n_in).map(|_| rng.normal() as f32).collect();
        let w: Vec<f32> = (0..3 * batch * 2).map(|_| rng.normal() as f32).collect();
        // loss = Σ w ⊙ output
        let loss = |net: &EnsembleMlp, input: &[f32]| -> f64 {
            let mut c = Cache::default();
            net.forward(input, shared, batch, &mut c);
            c.output()
                .iter()
                .zip(&w)
                .map(|(&a, &b)| a as f64 * b as f64)
                .sum()
        };
        let mut cache = Cache::default();
        net.forward(&input, shared, batch, &mut cache);
        let mut grads = vec![0.0; net.params.len()];
        let mut d_in = vec![0.0; n_in];
        net.backward(&mut cache, &w, Some(&mut grads), Some(&mut d_in));
        // Smaller steps for ReLU, so that few pre-activations cross the kink.
        let h = if act == Activation::Relu {
            1e-3f32
        } else {
            1e-2
        };
        for i in (0..net.params.len()).step_by(7) {
            let mut p = net.clone();
            p.params[i] += h;
            let up = loss(&p, &input);
            p.params[i] -= 2.0 * h;
            let down = loss(&p, &input);
            let num = (up - down) / (2.0 * h as f64);
            assert!(
                (num - grads[i] as f64).abs() < 2e-2 * (1.0 + num.abs()),
                "{act:?} shared={shared} param {i}: numeric {num} vs {}",
                grads[i]
            );
        }
        for i in 0..n_in {
            let mut x = input.clone();
            x[i] += h;
            let up = loss(&net, &x);
            x[i] -= 2.0 * h;
            let down = loss(&net, &x);
            let num = (up - down) / (2.0 * h as f64);
            assert!(
                (num - d_in[i] as f64).abs() < 2e-2 * (1.0 + num.abs()),
                "{act:?} shared={shared} input {i}: numeric {num} vs {}",
                d_in[i]
            );
        }
    }

    #[test]
    fn gradients_match_finite_differences() {
        grad_check(Activation::Swish, true);
        grad_check(Activation::Swish, false);
        grad_check(Activation::Relu, true);
        grad_check(Activation::Relu, false);
    }

    #[test]
    fn members_are_independent_and_predict_matches_forward() {
        let mut rng = Rng::new(1);
        let mut net = EnsembleMlp::new(2, &[3, 6, 2], Activation::Swish);
        net.init_truncated_normal(&mut rng);
        let x: Vec<f32> = (0..2 * 10 * 3).map(|_| rng.normal() as f32).collect();
        let mut c = Cache::default();
        net.forward(&x, false, 10, &mut c);
        let full = c.output().to_vec();
        assert_eq!(net.predict(&x, false, 10, 3), full);
        assert_eq!(net.predict_par(&x, false, 10, 2, 3), full);
        let xs: Vec<f32> = x[..30].to_vec();
        assert_eq!(
            net.predict_par(&xs, true, 10, 2, 2),
            net.predict(&xs, true, 10, 4)
        );
        // Member 1 alone, as a one-member net with the same weights.
        let mut one = EnsembleMlp::new(1, &[3, 6, 2], Activation::Swish);
        for l in 0..2 {
            let src = net.w_member(l, 1);
            let dst = one.weight_range(l);
            one.params[dst].copy_from_slice(&net.params[src]);
            let src = net.b_member(l, 1);
            let dst = one.bias_range(l);
            one.params[dst].copy_from_slice(&net.params[src]);
        }
        one.forward(&x[30..], false, 10, &mut c);
        assert_eq!(c.output(), &full[20..]);
    }

    #[test]
    fn truncated_normal_init_has_the_right_spread() {
        let mut rng = Rng::new(2);
        let mut net = EnsembleMlp::new(7, &[200, 200], Activation::Swish);
        net.init_truncated_normal(&mut rng);
        let w = &net.params[net.weight_range(0)];
        let std = (w.iter().map(|x| (*x as f64).powi(2)).sum::<f64>() / w.len() as f64).sqrt();
        let sigma = 1.0 / (2.0 * 200f64.sqrt());
        // Truncation at ±2σ shrinks the spread to ≈ 0.88σ.
        assert!((std / sigma - 0.88).abs() < 0.02, "{}", std / sigma);
        assert!(w.iter().all(|x| (x.abs() as f64) <= 2.0 * sigma + 1e-7));
    }

    /// Forward, backward (weights and inputs) and Adam with 1, 2 and 3 worker threads give the
    /// same bits: members are split across threads, each computed as one thread computes it.
    /// One member alone (what chunked inference runs) gives the bits of that member's rows
    /// of the whole ensemble's pass.
    #[test]
    fn one_member_inference_is_its_rows_of_the_ensembles() {
        let mut rng = Rng::new(6);
        let (e_n, batch) = (7, 37);
        let mut net = EnsembleMlp::new(e_n, &[23, 200, 200, 36], Activation::Swish);
        net.init_truncated_normal(&mut rng);
        let x: Vec<f32> = (0..batch * 23).map(|_| rng.normal() as f32).collect();
        let mut c = Cache::default();
        net.infer(&x, true, batch, &mut c);
        let mut bufs = Vec::new();
        for e in 0..e_n {
            let y = net.infer_member(e, &x, batch, &mut bufs);
            assert!(
                y == &c.output()[e * batch * 36..(e + 1) * batch * 36],
                "member {e}"
            );
        }
    }

    /// The twin critics' shape and larger hidden layers (the products then take the `gemm`
    /// crate's path), shared and per-member input, ReLU and swish.
    #[test]
    fn a_backward_over_gathered_rows_gives_those_rows_input_gradients() {
        let mut rng = Rng::new(8);
        for (act, sizes, shared) in [
            (Activation::Relu, [23, 256, 256, 1], true),
            (Activation::Swish, [9, 40, 40, 3], false),
        ] {
            let (e_n, batch, din, dout) = (2, 67, sizes[0], sizes[3]);
            let mut net = EnsembleMlp::new(e_n, &sizes, act);
            net.init_glorot_uniform(&mut rng);
            let n_in = if shared { batch } else { e_n * batch } * din;
            let x: Vec<f32> = (0..n_in).map(|_| rng.normal() as f32).collect();
            let mut full = Cache::default();
            net.forward(&x, shared, batch, &mut full);
            // Each row's gradient through one member, picked at random.
            let mut mine: [Vec<usize>; 2] = [Vec::new(), Vec::new()];
            let mut d_out = vec![0.0f32; e_n * batch * dout];
            for i in 0..batch {
                let e = usize::from(rng.uniform() < 0.4);
                mine[e].push(i);
                for o in 0..dout {
                    d_out[(e * batch + i) * dout + o] = rng.normal() as f32;
                }
            }
            let mut d_full = vec![0.0f32; n_in];
            net.backward(&mut full, &d_out, None, Some(&mut d_full));
            let mut part = Cache::default();
            let m = net.gather_rows(&full, &[&mine[0], &mine[1]], &mut part);
            assert_eq!(m, mine[0].len().max(mine[1].len()));
            let mut d_part = vec![0.0f32; e_n * m * dout];
            for (e, r) in mine.iter().enumerate() {
                for (j, &i) in r.iter().enumerate() {
                    let (to, from) = ((e * m + j) * dout, (e * batch + i) * dout);
                    d_part[to..to + dout].copy_from_slice(&d_out[from..from + dout]);
                }
            }
            let mut d_in = vec![0.0f32; e_n * m * din];
            net.backward(&mut part, &d_part, None, Some(&mut d_in));
            for (e, r) in mine.iter().enumerate() {
                for (j, &i) in r.iter().enumerate() {
                    let got = &d_in[(e * m + j) * din..(e * m + j + 1) * din];
                    let row = if shared { i } else { e * batch + i };
                    let want = &d_full[row * din..(row + 1) * din];
                    assert!(
                        got.iter()
                            .zip(want)
                            .all(|(a, b)| a.to_bits() == b.to_bits()),
                        "{act:?}: member {e}, row {i}: {got:?} vs {want:?}"
                    );
                }
            }
        }
    }

    #[test]
    fn thread_count_does_not_change_a_bit() {
        let mut rng = Rng::new(5);
        let batch = 64;
        // The dynamics ensemble (its odd member's rows split), the actor (one member, split)
        // and the twin critics, each large enough that the passes do use the threads.
        for (e_n, act) in [
            (7, Activation::Swish),
            (1, Activation::Relu),
            (2, Activation::Relu),
        ] {
            let width = if e_n == 7 { 200 } else { 256 };
            let mut net = EnsembleMlp::new(e_n, &[23, width, width, 36], act);
            net.init_truncated_normal(&mut rng);
            for shared in [false, true] {
                let n_in = if shared { batch * 23 } else { e_n * batch * 23 };
                let x: Vec<f32> = (0..n_in).map(|_| rng.normal() as f32).collect();
                let w: Vec<f32> = (0..e_n * batch * 36).map(|_| rng.normal() as f32).collect();
                let run = |threads: usize| {
                    let mut net = net.clone();
                    let mut opt = Adam::new(net.params.len(), 1e-3);
                    let mut c = Cache::with_threads(threads);
                    let mut outs = Vec::new();
                    for _ in 0..3 {
                        net.forward(&x, shared, batch, &mut c);
                        outs.push(c.output().to_vec());
                        let mut g = vec![0.0; net.params.len()];
                        let mut d_in = vec![0.0; n_in];
                        net.backward(&mut c, &w, Some(&mut g), Some(&mut d_in));
                        outs.push(d_in);
                        opt.update_threads(&mut net.params, &g, threads);
                    }
                    (net.params, outs)
                };
                let one = run(1);
                assert_eq!(run(2), one, "E = {e_n}, shared = {shared}");
                assert_eq!(run(3), one, "E = {e_n}, shared = {shared}");
            }
        }
    }

    /// Training member by member ([`EnsembleMlp::train_members`]: members side by side, each
    /// backward right after its forward, the members left over cut by rows and weight rows)
    /// gives the bits of the passes over all members, on 1, 2 and 3 threads; every head runs
    /// once and every gradient is written. The two- and one-member networks are all cut
    /// members on 3 threads (and the second uses ReLU, which keeps no σ).
    #[test]
    fn member_by_member_training_gives_the_bits_of_whole_passes() {
        let mut rng = Rng::new(8);
        for (e_n, width, batch, act) in [
            (7, 200, 64, Activation::Swish),
            (2, 200, 50, Activation::Relu),
            (1, 256, 260, Activation::Swish),
        ] {
            let mut net = EnsembleMlp::new(e_n, &[23, width, width, 36], act);
            net.init_truncated_normal(&mut rng);
            let x: Vec<f32> = (0..e_n * batch * 23).map(|_| rng.normal() as f32).collect();
            let t: Vec<f32> = (0..e_n * batch * 36).map(|_| rng.normal() as f32).collect();
            let mut c = Cache::with_threads(1);
            net.forward(&x, false, batch, &mut c);
            let out = c.output().to_vec();
            let d: Vec<f32> = out.iter().zip(&t).map(|(y, t)| y - t).collect();
            let mut g = vec![f32::NAN; net.params.len()];
            net.backward_set(&mut c, &d, &mut g, None);
            let head = |e: usize, y: &[f32], d_out: &mut [f32], calls: &mut usize| {
                *calls += 1;
                let t = &t[e * batch * 36..(e + 1) * batch * 36];
                for ((d, y), t) in d_out.iter_mut().zip(y).zip(t) {
                    *d = y - t;
                }
            };
            for threads in [1, 2, 3] {
                let mut c1 = Cache::with_threads(threads);
                let mut g1 = vec![f32::NAN; net.params.len()];
                let mut calls = vec![0usize; e_n];
                net.train_members(&x, batch, &mut c1, &mut g1, &mut calls, &head);
                let at = format!("E = {e_n}, {threads} thread(s)");
                assert!(c1.output() == &out[..], "outputs, {at}");
                assert!(g1 == g, "gradients, {at}");
                assert!(calls.iter().all(|&n| n == 1), "heads {calls:?}, {at}");
            }
        }
    }

    /// The optimiser step inside the pass gives the bits of the pass followed by Adam's own
    /// update (with each layer's decay), on any thread count; a member that fails `step_if`
    /// keeps its parameters and moments; the sums of squares are each member's in order. Three
    /// steps in a row, so that the later ones read the transposes the one before left.
    #[test]
    fn the_step_in_the_pass_is_the_pass_then_adam() {
        let mut rng = Rng::new(9);
        for (e_n, batch) in [(7, 64), (2, 50), (1, 40)] {
            let mut net = EnsembleMlp::new(e_n, &[23, 200, 200, 36], Activation::Swish);
            net.init_truncated_normal(&mut rng);
            let x: Vec<f32> = (0..e_n * batch * 23).map(|_| rng.normal() as f32).collect();
            let t: Vec<f32> = (0..e_n * batch * 36).map(|_| rng.normal() as f32).collect();
            let head = |e: usize, y: &[f32], d_out: &mut [f32], _: &mut usize| {
                let t = &t[e * batch * 36..(e + 1) * batch * 36];
                for ((d, y), t) in d_out.iter_mut().zip(y).zip(t) {
                    *d = y - t;
                }
            };
            let decay = [2.5e-5f32, 5e-5, 1e-4];
            let mut opt0 = super::super::Adam::new(net.params.len(), 1e-3);
            opt0.m
                .iter_mut()
                .enumerate()
                .for_each(|(i, m)| *m = (i % 7) as f32 * 1e-4);
            opt0.v
                .iter_mut()
                .enumerate()
                .for_each(|(i, v)| *v = (i % 5) as f32 * 1e-6);
            let skip = e_n / 2;
            // The reference: the pass, then Adam on the members that step, three times (the
            // second and third steps' input gradients read the transposes the step before
            // left).
            let mut want = net.clone();
            let mut opt_w = opt0.clone();
            let mut wants = Vec::new();
            for _ in 0..3 {
                let mut g = vec![0.0; net.params.len()];
                let mut states = vec![0usize; e_n];
                want.train_members(
                    &x,
                    batch,
                    &mut Cache::with_threads(1),
                    &mut g,
                    &mut states,
                    &head,
                );
                let coef = opt_w.next_coef();
                let mut sums = [0.0f64; 3];
                for l in 0..3 {
                    for e in 0..e_n {
                        let (rw, rb) = (want.w_member(l, e), want.b_member(l, e));
                        for (r, c, is_w) in [(rw, decay[l], true), (rb, 0.0, false)] {
                            let c = simd::AdamCoef { decay: c, ..coef };
                            let p = &mut want.params[r.clone()];
                            let (m, v) = (&mut opt_w.m[r.clone()], &mut opt_w.v[r.clone()]);
                            if e == skip {
                                if is_w {
                                    sums[l] += simd::sum_squares_f64(p);
                                }
                            } else if is_w {
                                sums[l] += simd::adam_step_sumsq(p, &g[r], m, v, c).0;
                            } else {
                                simd::adam_step(p, &g[r], m, v, c);
                            }
                        }
                    }
                }
                wants.push((g, want.params.clone(), opt_w.clone(), sums));
            }
            for threads in [1, 2, 3] {
                let mut got = net.clone();
                let mut opt = opt0.clone();
                let mut c = Cache::with_threads(threads);
                for (i, (g, params, opt_w, sums)) in wants.iter().enumerate() {
                    let mut g1 = vec![f32::NAN; net.params.len()];
                    let mut states: Vec<usize> = (0..e_n).collect();
                    let step = MembersStep {
                        opt: &mut opt,
                        decay: &decay,
                        step_if: &|&e: &usize| e != skip,
                    };
                    let s = got.train_members_step(
                        &x,
                        batch,
                        &mut c,
                        &mut g1,
                        &mut states,
                        &head,
                        step,
                    );
                    let at = format!("E = {e_n}, {threads} thread(s), step {}", i + 1);
                    assert!(g1 == *g, "gradients, {at}");
                    assert!(got.params == *params, "parameters, {at}");
                    assert!(opt.m == opt_w.m && opt.v == opt_w.v, "moments, {at}");
                    assert_eq!(opt.step, i as u64 + 1, "{at}");
                    assert_eq!(
                        s.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
                        sums.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
                        "sums of squares, {at}"
                    );
                    assert!(got.transposes.valid, "transposes kept, {at}");
                }
            }
        }
    }

    /// Weights changed between two train steps: through the network's methods (or with
    /// `forget_transposes`) the next step reads them, with the bits of a fresh network's
    /// step; by hand, without it, the step fails instead of training on stale transposes.
    #[test]
    fn weights_changed_between_steps_are_not_trained_on_stale_transposes() {
        let mut rng = Rng::new(11);
        let (e_n, batch) = (3, 32);
        let mut net = EnsembleMlp::new(e_n, &[5, 24, 24, 4], Activation::Swish);
        net.init_truncated_normal(&mut rng);
        let mut other = net.clone();
        other.init_truncated_normal(&mut rng);
        let x: Vec<f32> = (0..e_n * batch * 5).map(|_| rng.normal() as f32).collect();
        let head = |_: usize, y: &[f32], d_out: &mut [f32], _: &mut ()| {
            d_out.iter_mut().zip(y).for_each(|(d, y)| *d = y - 0.5);
        };
        let decay = [1e-4f32; 3];
        let step = |net: &mut EnsembleMlp, opt: &mut super::super::Adam| {
            let mut g = vec![0.0; net.params.len()];
            let step = MembersStep {
                opt,
                decay: &decay,
                step_if: &|_: &()| true,
            };
            let mut c = Cache::with_threads(2);
            net.train_members_step(&x, batch, &mut c, &mut g, &mut [(); 3], &head, step);
        };
        let opt0 = super::super::Adam::new(net.params.len(), 1e-3);
        type Change = fn(&mut EnsembleMlp, &EnsembleMlp);
        let changes: [(&str, Change); 3] = [
            ("copy_member_from", |n, o| n.copy_member_from(o, 1)),
            ("forget_transposes", |n, o| {
                n.params.copy_from_slice(&o.params);
                n.forget_transposes();
            }),
            ("init", |n, _| n.init_glorot_uniform(&mut Rng::new(3))),
        ];
        for (name, change) in changes {
            let (mut a, mut opt_a) = (net.clone(), opt0.clone());
            step(&mut a, &mut opt_a);
            change(&mut a, &other);
            // The same weights and moments in a network without transposes.
            let (mut b, mut opt_b) = (a.clone(), opt_a.clone());
            step(&mut a, &mut opt_a);
            step(&mut b, &mut opt_b);
            assert!(a.params == b.params, "{name}");
        }
        let (mut a, mut opt_a) = (net.clone(), opt0.clone());
        step(&mut a, &mut opt_a);
        let at = a.w_member(1, 2).start + 3;
        a.params[at] += 0.25;
        let stale = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            step(&mut a, &mut opt_a);
        }));
        assert!(stale.is_err(), "a step on stale transposes");
    }

    /// A head that panics, in a whole member or in the one cut on 2 threads, makes the pass
    /// with its step panic rather than leave the step's jobs waiting.
    #[test]
    fn a_panicking_head_ends_the_pass_with_its_step() {
        let mut rng = Rng::new(10);
        let (e_n, batch) = (7, 64);
        let mut net = EnsembleMlp::new(e_n, &[23, 200, 200, 36], Activation::Swish);
        net.init_truncated_normal(&mut rng);
        let x: Vec<f32> = (0..e_n * batch * 23).map(|_| rng.normal() as f32).collect();
        for bad in [2, 6] {
            let head = |e: usize, _: &[f32], d_out: &mut [f32], _: &mut ()| {
                assert!(e != bad, "head of member {e}");
                d_out.fill(0.1);
            };
            let mut opt = super::super::Adam::new(net.params.len(), 1e-3);
            let mut g = vec![0.0; net.params.len()];
            let mut states = vec![(); e_n];
            let mut c = Cache::with_threads(2);
            let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                let step = MembersStep {
                    opt: &mut opt,
                    decay: &[0.0; 3],
                    step_if: &|_: &()| true,
                };
                net.clone()
                    .train_members_step(&x, batch, &mut c, &mut g, &mut states, &head, step)
            }));
            assert!(r.is_err(), "member {bad}'s head panicked: so must the pass");
        }
    }
}
