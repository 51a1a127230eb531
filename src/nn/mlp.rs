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
//!
//! This file holds the layout, initialisation and the shared state of a pass (caches, the
//! transposes kept between steps, the blocks a thread hands to another); `forward` the forward
//! pass and inference, `backward` the backward pass and its gradient kernels, `train` the
//! training entry points and what a pass sets up, `schedule` its member-by-member jobs with
//! their Adam steps.
use serde::{Deserialize, Serialize};

use super::gemm::{self, Init, MatMul, Operands, gemm_into, matmul_epi};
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
pub(crate) type MemberHead<'h, S> = dyn Fn(usize, &[f32], &mut [f32], &mut S) + Sync + 'h;

/// The input of a forward: `[B, in]` fed to every member when `shared`, else `[E, B, in]`.
#[derive(Clone, Copy)]
struct Input<'a> {
    data: &'a [f32],
    shared: bool,
    batch: usize,
}

/// Where a pass reads a member's weights: the network's vector, or the member's own pieces
/// (W₀, b₀, W₁, b₁, …) that a train step holds while it updates other members' pieces.
#[derive(Clone, Copy)]
enum Weights<'p> {
    Net(&'p [f32]),
    Member(&'p [&'p mut [f32]]),
}

/// One training pass: per-member inputs `input` (`[E, B, in]`), and the head run between
/// each member's forward and backward.
pub(crate) struct TrainPass<'p, S> {
    pub(crate) input: &'p [f32],
    pub(crate) batch: usize,
    pub(crate) head: &'p MemberHead<'p, S>,
}

/// A train step on parameters and transposes taken out of the network.
pub(crate) struct TakenStep<'p, S> {
    pub(crate) params: &'p mut [f32],
    pub(crate) transposes: &'p mut Transposes,
    pub(crate) step: MembersStep<'p, S>,
}

/// Where a product reads layer l's weights of member e: Wᵀ in `wt` where the caller has it,
/// else W in `src`.
#[derive(Clone, Copy)]
struct LayerWeights<'p> {
    l: usize,
    e: usize,
    src: Weights<'p>,
    wt: Option<&'p [f32]>,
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
pub(crate) fn param_count(members: usize, sizes: &[usize]) -> Option<usize> {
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
}

mod backward;
mod forward;
mod schedule;
mod train;

#[cfg(test)]
mod tests;
