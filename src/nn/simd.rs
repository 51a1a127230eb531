//! Element-wise kernels compiled for the best instruction set found at run time (AVX-512 /
//! AVX2, through `pulp`'s safe dispatch, hand-written intrinsics for swish, or `by_isa!`'s
//! target-feature entry points), so that activations are not left far behind the GEMM.
//! `exp` is a Cephes-style range reduction with a degree-6 polynomial (relative error ≈ 2e-7),
//! branch-free so the compiler vectorises it.
//!
//! The environment variable `MOPO_REX_ISA` (`avx512`, `avx2` or `scalar`) caps the instruction
//! set, here and in the GEMM's own kernels, so that the AVX2 path can be measured on an
//! AVX-512 machine. The few shapes the GEMM hands to the `gemm` crate follow that crate's own
//! choice, which only a build without the default `avx512` feature narrows to AVX2; see
//! [`super::gemm::isa`].
use std::sync::OnceLock;

/// An instruction-set level of the x86 kernels.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub(crate) enum Isa {
    Scalar,
    /// AVX2 + FMA (x86-64-v3).
    Avx2,
    /// AVX-512 F/BW/CD/DQ/VL (x86-64-v4).
    Avx512,
}

impl Isa {
    pub fn name(self) -> &'static str {
        match self {
            Isa::Scalar => "scalar",
            Isa::Avx2 => "AVX2",
            Isa::Avx512 => "AVX-512",
        }
    }
}

/// The variable that caps the instruction set.
pub(crate) const ISA_ENV: &str = "MOPO_REX_ISA";

/// The cap `MOPO_REX_ISA` asks for (`None`: unset, use the best); an error names a bad value.
pub(crate) fn requested_isa() -> Result<Option<Isa>, String> {
    match std::env::var(ISA_ENV) {
        Err(_) => Ok(None),
        Ok(v) => match v.trim().to_ascii_lowercase().as_str() {
            "" => Ok(None),
            "avx512" | "avx-512" => Ok(Some(Isa::Avx512)),
            "avx2" => Ok(Some(Isa::Avx2)),
            "scalar" => Ok(Some(Isa::Scalar)),
            _ => Err(format!("{ISA_ENV}={v}: expected avx512, avx2 or scalar")),
        },
    }
}

/// The dispatcher of every kernel here: the best level the CPU has, capped by `MOPO_REX_ISA`
/// (a bad value is reported by the CLI at start-up and ignored here).
fn arch() -> pulp::Arch {
    static ARCH: OnceLock<pulp::Arch> = OnceLock::new();
    *ARCH.get_or_init(|| {
        let cap = requested_isa().ok().flatten().unwrap_or(Isa::Avx512);
        #[cfg(feature = "avx512")]
        if cap >= Isa::Avx512
            && let Some(v4) = pulp::x86::V4::try_new()
        {
            return pulp::Arch::V4(v4);
        }
        if cap >= Isa::Avx2
            && let Some(v3) = pulp::x86::V3::try_new()
        {
            return pulp::Arch::V3(v3);
        }
        pulp::Arch::Scalar
    })
}

/// The level the element-wise kernels run at.
pub(crate) fn isa() -> Isa {
    match arch() {
        pulp::Arch::Scalar => Isa::Scalar,
        pulp::Arch::V3(_) => Isa::Avx2,
        _ => Isa::Avx512,
    }
}

/// Defines `fn $name(args) -> ret` running `$body(args)` compiled for the level [`isa`] found
/// (AVX-512, AVX2 + FMA, or baseline). Used instead of pulp's dispatch for bodies with `exp` or
/// `ln`: pulp calls a closure through its `FnOnce` shim, which LLVM leaves out of line,
/// compiled for baseline SSE2, once the body is large (the NLL, the soft bounds and the sum of
/// squares would run scalar that way).
macro_rules! by_isa {
    ($(#[$m:meta])* $vis:vis fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $(-> $ret:ty)? => $body:ident) => {
        $(#[$m])*
        #[allow(unsafe_code)]
        $vis fn $name($($arg: $ty),*) $(-> $ret)? {
            by_isa!(@dispatch $body, ($($arg: $ty),*), ($($ret)?))
        }
    };
    // The body written in place: `fn $name(args) -> ret { … }`.
    ($(#[$m:meta])* $vis:vis fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $(-> $ret:ty)? $block:block) => {
        $(#[$m])*
        #[allow(unsafe_code)]
        $vis fn $name($($arg: $ty),*) $(-> $ret)? {
            #[inline(always)]
            fn body($($arg: $ty),*) $(-> $ret)? $block
            by_isa!(@dispatch body, ($($arg: $ty),*), ($($ret)?))
        }
    };
    (@dispatch $body:ident, ($($arg:ident: $ty:ty),*), ($($ret:ty)?)) => {{
        #[cfg(all(target_arch = "x86_64", feature = "avx512"))]
        #[target_feature(enable = "avx512f,avx512bw,avx512cd,avx512dq,avx512vl,avx2,fma")]
        unsafe fn v4($($arg: $ty),*) $(-> $ret)? {
            $body($($arg),*)
        }
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx2,fma")]
        unsafe fn v3($($arg: $ty),*) $(-> $ret)? {
            $body($($arg),*)
        }
        match isa() {
            #[cfg(all(target_arch = "x86_64", feature = "avx512"))]
            // SAFETY: isa() is AVX-512 only where pulp found F/BW/CD/DQ/VL (and FMA).
            Isa::Avx512 => unsafe { v4($($arg),*) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: isa() is AVX2 only where pulp found AVX2 and FMA.
            Isa::Avx2 => unsafe { v3($($arg),*) },
            _ => $body($($arg),*),
        }
    }};
}

const LOG2E: f32 = std::f32::consts::LOG2_E;
const LN2_HI: f32 = 0.693_359_4;
const LN2_LO: f32 = -2.121_944_4e-4;

#[inline(always)]
pub fn exp(x: f32) -> f32 {
    // 1.5·2^23: adding it rounds to an integer held in the low mantissa bits, which keeps the
    // float → int step in vector registers (an `as i32` cast would be scalarised).
    const MAGIC: f32 = 12_582_912.0;
    let x = x.clamp(-87.3, 88.3);
    let t = x * LOG2E + MAGIC;
    let k = t - MAGIC;
    let ki = t.to_bits().wrapping_sub(MAGIC.to_bits());
    let r = x - k * LN2_HI - k * LN2_LO;
    let p = 1.987_569_1e-4f32;
    let p = p * r + 1.398_199_9e-3;
    let p = p * r + 8.333_452e-3;
    let p = p * r + 4.166_579_6e-2;
    let p = p * r + 1.666_666_5e-1;
    let p = p * r + 0.5;
    let p = p * r * r + r + 1.0;
    p * f32::from_bits(ki.wrapping_add(127) << 23)
}

/// Natural logarithm for x > 0 (Cephes `logf`: mantissa in [√½, √2), degree-8 polynomial),
/// branch-free so that it vectorises.
#[inline(always)]
pub(crate) fn ln(x: f32) -> f32 {
    let bits = x.to_bits();
    let mut e = ((bits >> 23) & 0xff) as i32 as f32 - 127.0;
    let mut m = f32::from_bits((bits & 0x007f_ffff) | 0x3f80_0000);
    let big = m > std::f32::consts::SQRT_2;
    m = if big { m * 0.5 } else { m };
    e = if big { e + 1.0 } else { e };
    let f = m - 1.0;
    let z = f * f;
    let mut y = 7.037_683_6e-2f32;
    y = y * f - 1.151_461e-1;
    y = y * f + 1.167_699_9e-1;
    y = y * f - 1.242_014_1e-1;
    y = y * f + 1.424_932_3e-1;
    y = y * f - 1.666_805_8e-1;
    y = y * f + 2.000_071_4e-1;
    y = y * f - 2.499_999_4e-1;
    y = y * f + 3.333_333e-1;
    y = y * f * z;
    y += -2.121_944_4e-4 * e;
    y += -0.5 * z;
    f + y + 0.693_359_4 * e
}

/// softplus(x) = max(x, 0) + ln(1 + e^{−|x|}).
#[inline(always)]
pub fn softplus(x: f32) -> f32 {
    x.max(0.0) + ln(1.0 + exp(-x.abs()))
}

by_isa!(
    /// MOPO's soft bounds on rows of raw log-variances (`raw`, rows × d) in place:
    /// lv = min + softplus(max − softplus(max − raw) − min).
    pub fn soft_bound_rows(raw: &mut [f32], max: &[f32], min: &[f32]) => soft_bound_body
);

/// The bounds are repeated for 16 rows so that the loop runs over whole vectors however small
/// d is.
#[inline(always)]
fn soft_bound_body(raw: &mut [f32], max: &[f32], min: &[f32]) {
    const ROWS: usize = 16;
    let d = max.len();
    assert_eq!(min.len(), d);
    if d == 0 {
        return;
    }
    let hi: Vec<f32> = max.iter().copied().cycle().take(ROWS * d).collect();
    let lo: Vec<f32> = min.iter().copied().cycle().take(ROWS * d).collect();
    for block in raw.chunks_mut(ROWS * d) {
        for ((v, &hi), &lo) in block.iter_mut().zip(&hi).zip(&lo) {
            let lv1 = hi - softplus(hi - *v);
            *v = lo + softplus(lv1 - lo);
        }
    }
}

/// softplus(x) and σ(x) from one exponential: e = e^{−|x|}, softplus = max(x, 0) + ln(1 + e),
/// σ = 1/(1 + e) for x ≥ 0 and e/(1 + e) below.
#[inline(always)]
fn softplus_sigmoid(x: f32) -> (f32, f32) {
    let e = exp(-x.abs());
    let s = 1.0 / (1.0 + e);
    (x.max(0.0) + ln(1.0 + e), if x >= 0.0 { s } else { e * s })
}

/// Slices of one block of Gaussian NLL terms (all the same length; see [`gaussian_nll`]).
pub struct NllBlock<'a> {
    /// Predicted mean, raw (unbounded) log-variance, target, and the bounds at each element.
    pub mu: &'a [f32],
    pub raw: &'a [f32],
    pub target: &'a [f32],
    pub max: &'a [f32],
    pub min: &'a [f32],
    /// (μ − t)²·e^{−lv} + lv per element.
    pub term: &'a mut [f32],
    /// ∂term/∂μ and ∂term/∂lv, each times `scale`.
    pub d_mu: &'a mut [f32],
    pub d_lv: &'a mut [f32],
    /// ∂lv/∂raw, ∂lv/∂max, ∂lv/∂min.
    pub g_raw: &'a mut [f32],
    pub g_max: &'a mut [f32],
    pub g_min: &'a mut [f32],
}

/// MOPO's Gaussian NLL per element with its derivatives, the log-variance soft-bounded as
/// lv = min + softplus(max − softplus(max − raw) − min).
pub fn gaussian_nll(b: NllBlock, scale: f32) {
    let n = b.mu.len();
    for s in [b.raw.len(), b.target.len(), b.max.len(), b.min.len()] {
        assert_eq!(s, n, "gaussian_nll: inputs of different lengths");
    }
    for s in [&b.term, &b.d_mu, &b.d_lv, &b.g_raw, &b.g_max, &b.g_min] {
        assert_eq!(s.len(), n, "gaussian_nll: outputs of different lengths");
    }
    nll_isa(b, scale)
}

by_isa!(fn nll_isa(b: NllBlock, scale: f32) => nll_body);

/// The loop of [`gaussian_nll`] (lengths checked there); plain IEEE operations without fused
/// multiply-adds, so every instruction set gives the same bits.
#[inline(always)]
fn nll_body(b: NllBlock, scale: f32) {
    // Each slice its own argument: a reference argument is `noalias` to the compiler, fields
    // of a struct are not, and with eleven streams to check against each other at run time
    // it would leave the loop scalar.
    nll_slices(
        [b.mu, b.raw, b.target, b.max, b.min],
        b.term,
        b.d_mu,
        b.d_lv,
        b.g_raw,
        b.g_max,
        b.g_min,
        scale,
    )
}

/// Elements per chunk of [`nll_slices`]: each step of the formula runs over a whole chunk
/// before the next, so the chunk's vectors are independent chains side by side. One element
/// after another, a vector's chain through two softplus and an exponential (~220
/// instructions) is longer than the core's reorder window holds twice, and such a loop runs at
/// about one instruction a cycle: no faster than the scalar loop.
const NLL_LANES: usize = 96;

#[inline(always)]
#[allow(clippy::too_many_arguments)] // each slice its own argument, so noalias (see nll_body)
fn nll_slices(
    [mu, raw, target, max, min]: [&[f32]; 5],
    term: &mut [f32],
    d_mu: &mut [f32],
    d_lv: &mut [f32],
    g_raw: &mut [f32],
    g_max: &mut [f32],
    g_min: &mut [f32],
    scale: f32,
) {
    let n = mu.len();
    let (mu, raw, target, max, min) = (&mu[..n], &raw[..n], &target[..n], &max[..n], &min[..n]);
    let (term, d_mu, d_lv) = (&mut term[..n], &mut d_mu[..n], &mut d_lv[..n]);
    let (g_raw, g_max, g_min) = (&mut g_raw[..n], &mut g_max[..n], &mut g_min[..n]);
    const L: usize = NLL_LANES;
    let lanes =
        |x: &[f32], at: usize| -> [f32; L] { x[at..at + L].try_into().expect("a chunk of lanes") };
    let full = n / L * L;
    for at in (0..full).step_by(L) {
        let (hi, lo) = (lanes(max, at), lanes(min, at));
        let (raw, mu, target) = (lanes(raw, at), lanes(mu, at), lanes(target, at));
        let x1: [f32; L] = std::array::from_fn(|j| hi[j] - raw[j]);
        let (sp1, a) = softplus_sigmoid_lanes(&x1);
        let x2: [f32; L] = std::array::from_fn(|j| (hi[j] - sp1[j]) - lo[j]);
        let (sp2, s) = softplus_sigmoid_lanes(&x2);
        let lv: [f32; L] = std::array::from_fn(|j| lo[j] + sp2[j]);
        let inv: [f32; L] = exp_lanes(&std::array::from_fn(|j| -lv[j]));
        let r = at..at + L;
        let outs = term[r.clone()]
            .iter_mut()
            .zip(&mut d_mu[r.clone()])
            .zip(&mut d_lv[r.clone()]);
        let gs = g_raw[r.clone()]
            .iter_mut()
            .zip(&mut g_max[r.clone()])
            .zip(&mut g_min[r]);
        for (j, (((term, d_mu), d_lv), ((g_raw, g_max), g_min))) in outs.zip(gs).enumerate() {
            let diff = mu[j] - target[j];
            let q = diff * diff * inv[j];
            *term = q + lv[j];
            *d_mu = 2.0 * diff * inv[j] * scale;
            *d_lv = (1.0 - q) * scale;
            *g_raw = s[j] * a[j];
            *g_max = s[j] * (1.0 - a[j]);
            *g_min = 1.0 - s[j];
        }
    }
    for i in full..n {
        let (hi, lo) = (max[i], min[i]);
        let (sp1, a) = softplus_sigmoid(hi - raw[i]);
        let lv1 = hi - sp1;
        let (sp2, s) = softplus_sigmoid(lv1 - lo);
        let lv = lo + sp2;
        let inv = exp(-lv);
        let diff = mu[i] - target[i];
        let q = diff * diff * inv;
        term[i] = q + lv;
        d_mu[i] = 2.0 * diff * inv * scale;
        d_lv[i] = (1.0 - q) * scale;
        g_raw[i] = s * a;
        g_max[i] = s * (1.0 - a);
        g_min[i] = 1.0 - s;
    }
}

/// [`exp`] of every lane.
#[inline(always)]
fn exp_lanes<const L: usize>(x: &[f32; L]) -> [f32; L] {
    std::array::from_fn(|j| exp(x[j]))
}

/// [`softplus_sigmoid`] of every lane, step by step over the lanes (the same operations).
#[inline(always)]
fn softplus_sigmoid_lanes<const L: usize>(x: &[f32; L]) -> ([f32; L], [f32; L]) {
    let e: [f32; L] = exp_lanes(&std::array::from_fn(|j| -x[j].abs()));
    let l: [f32; L] = std::array::from_fn(|j| ln(1.0 + e[j]));
    let sp = std::array::from_fn(|j| x[j].max(0.0) + l[j]);
    let sig = std::array::from_fn(|j| {
        let s = 1.0 / (1.0 + e[j]);
        if x[j] >= 0.0 { s } else { e[j] * s }
    });
    (sp, sig)
}

by_isa!(
    /// out ← e^{x}.
    pub fn exp_into(x: &[f32], out: &mut [f32]) => exp_body
);

#[inline(always)]
fn exp_body(x: &[f32], out: &mut [f32]) {
    for (o, &v) in out.iter_mut().zip(x) {
        *o = exp(v);
    }
}

#[inline(always)]
pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp(-x))
}

/// y ← swish(y) = y·σ(y).
pub(crate) fn swish_forward(y: &mut [f32]) {
    swish(y, None)
}

/// y ← swish(y) = y·σ(y), keeping σ(y) in `sig` for [`swish_backward_kept`] (one pass; the
/// same bits as [`swish_forward`]).
pub(crate) fn swish_forward_keep(y: &mut [f32], sig: &mut [f32]) {
    assert_eq!(y.len(), sig.len(), "swish_forward_keep: lengths differ");
    swish(y, Some(sig))
}

/// The swish of the hot paths. On AVX-512 and AVX2 it runs hand-written kernels whose σ takes
/// the reciprocal estimate and one Newton step instead of a division (the division's
/// throughput, not the exponential, bounds the plain loop); elsewhere the plain formula.
#[allow(unsafe_code)]
fn swish(y: &mut [f32], sig: Option<&mut [f32]>) {
    match isa() {
        #[cfg(all(target_arch = "x86_64", feature = "avx512"))]
        // SAFETY: isa() is AVX-512 only where the CPU has AVX-512F (and FMA, checked there).
        Isa::Avx512 => unsafe { x86::swish512(y, sig) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: isa() is AVX2 only where the CPU has AVX2 and FMA.
        Isa::Avx2 => unsafe { x86::swish256(y, sig) },
        _ => arch().dispatch(
            #[inline(always)]
            || match sig {
                Some(sig) => {
                    for (v, s) in y.iter_mut().zip(sig.iter_mut()) {
                        *s = sigmoid(*v);
                        *v *= *s;
                    }
                }
                None => {
                    for v in y.iter_mut() {
                        *v *= sigmoid(*v);
                    }
                }
            },
        ),
    }
}

/// The swish kernels: e^{−x} = 2^t reduced to 2^k·2^f in base 2 (k = round(t), one fewer
/// step than [`exp`]'s reduction in base e, and a polynomial of degree 6 in place of 7), and
/// σ = 1/(1 + e^{−x}) from the reciprocal estimate refined by one Newton step (σ within
/// ≈ 1e-7 of the plain formula's either way; swish is a large share of the inference pass,
/// which measures faster so).
#[cfg(target_arch = "x86_64")]
#[allow(unsafe_code)]
mod x86 {
    use std::arch::x86_64::*;

    /// 2^f for f ∈ [−½, ½]: a degree-6 fit of least relative error (7.9e-8 in f32 Horner with
    /// fused multiply-adds), whose constant term is 1.
    const Q: [f32; 6] = [
        1.534_581_2e-4,
        1.339_993_1e-3,
        9.618_489e-3,
        5.550_328_6e-2,
        2.402_264_6e-1,
        6.931_472e-1,
    ];
    /// log2 e as the f32 nearest it and the rest, so that f = −x·log2 e − k comes out of two
    /// fused multiply-adds with the rounding of f alone, not the larger one of t (Cody–Waite).
    const LOG2E_HI: f32 = std::f32::consts::LOG2_E;
    const LOG2E_LO: f32 = 1.925_963e-8;

    /// What σ needs of a vector ISA; AVX-512 and AVX2 differ only here.
    trait Lanes {
        type V: Copy;
        /// # Safety
        /// The CPU has the ISA (so for every method).
        unsafe fn splat(x: f32) -> Self::V;
        unsafe fn min(a: Self::V, b: Self::V) -> Self::V;
        unsafe fn max(a: Self::V, b: Self::V) -> Self::V;
        unsafe fn mul(a: Self::V, b: Self::V) -> Self::V;
        /// To the nearest integer, ties to even.
        unsafe fn round(a: Self::V) -> Self::V;
        /// a·b + c, −(a·b) − c, −(a·b) + c, one rounding each.
        unsafe fn fmadd(a: Self::V, b: Self::V, c: Self::V) -> Self::V;
        unsafe fn fnmsub(a: Self::V, b: Self::V, c: Self::V) -> Self::V;
        unsafe fn fnmadd(a: Self::V, b: Self::V, c: Self::V) -> Self::V;
        /// p·2^k + 1 for integer k ∈ [−127, 128).
        unsafe fn scaled_plus_one(p: Self::V, k: Self::V) -> Self::V;
        /// The reciprocal estimate.
        unsafe fn rcp(a: Self::V) -> Self::V;
    }

    /// An impl of [`Lanes`] from one ISA's intrinsics.
    macro_rules! lanes_impl {
        ($isa:ident, $v:ty, splat: $splat:path, min: $min:path, max: $max:path, mul: $mul:path,
         fmadd: $fmadd:path, fnmsub: $fnmsub:path, fnmadd: $fnmadd:path,
         round: |$r:ident| $round:expr, scaled_plus_one: |$p:ident, $k:ident| $scaled:expr,
         rcp: $rcp:path) => {
            struct $isa;

            impl Lanes for $isa {
                type V = $v;
                #[inline(always)]
                unsafe fn splat(x: f32) -> $v {
                    // SAFETY: the caller's (so for every method).
                    unsafe { $splat(x) }
                }
                #[inline(always)]
                unsafe fn min(a: $v, b: $v) -> $v {
                    unsafe { $min(a, b) }
                }
                #[inline(always)]
                unsafe fn max(a: $v, b: $v) -> $v {
                    unsafe { $max(a, b) }
                }
                #[inline(always)]
                unsafe fn mul(a: $v, b: $v) -> $v {
                    unsafe { $mul(a, b) }
                }
                #[inline(always)]
                unsafe fn round($r: $v) -> $v {
                    unsafe { $round }
                }
                #[inline(always)]
                unsafe fn fmadd(a: $v, b: $v, c: $v) -> $v {
                    unsafe { $fmadd(a, b, c) }
                }
                #[inline(always)]
                unsafe fn fnmsub(a: $v, b: $v, c: $v) -> $v {
                    unsafe { $fnmsub(a, b, c) }
                }
                #[inline(always)]
                unsafe fn fnmadd(a: $v, b: $v, c: $v) -> $v {
                    unsafe { $fnmadd(a, b, c) }
                }
                #[inline(always)]
                unsafe fn scaled_plus_one($p: $v, $k: $v) -> $v {
                    unsafe { $scaled }
                }
                #[inline(always)]
                unsafe fn rcp(a: $v) -> $v {
                    unsafe { $rcp(a) }
                }
            }
        };
    }

    #[cfg(feature = "avx512")]
    lanes_impl!(Z16, __m512, splat: _mm512_set1_ps, min: _mm512_min_ps, max: _mm512_max_ps,
        mul: _mm512_mul_ps, fmadd: _mm512_fmadd_ps, fnmsub: _mm512_fnmsub_ps,
        fnmadd: _mm512_fnmadd_ps,
        round: |t| _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(t),
        scaled_plus_one: |p, k| _mm512_add_ps(_mm512_scalef_ps(p, k), _mm512_set1_ps(1.0)),
        rcp: _mm512_rcp14_ps);

    lanes_impl!(Y8, __m256, splat: _mm256_set1_ps, min: _mm256_min_ps, max: _mm256_max_ps,
        mul: _mm256_mul_ps, fmadd: _mm256_fmadd_ps, fnmsub: _mm256_fnmsub_ps,
        fnmadd: _mm256_fnmadd_ps,
        round: |t| _mm256_round_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(t),
        // 2^k by building the exponent bits (k ∈ [−127, 128) after the clamp).
        scaled_plus_one: |p, k| {
            let ki = _mm256_cvtps_epi32(k);
            let two_k = _mm256_castsi256_ps(_mm256_slli_epi32::<23>(_mm256_add_epi32(
                ki,
                _mm256_set1_epi32(127),
            )));
            _mm256_fmadd_ps(p, two_k, _mm256_set1_ps(1.0))
        },
        rcp: _mm256_rcp_ps);

    /// σ(x) on the lanes of `L`.
    ///
    /// # Safety
    /// The CPU has `L`'s ISA.
    #[inline(always)]
    unsafe fn sigmoid<L: Lanes>(x: L::V) -> L::V {
        // SAFETY: the caller's.
        unsafe {
            let x = L::min(L::max(x, L::splat(-88.3)), L::splat(87.3));
            // e^{−x} = 2^t, t = −x·log2 e = k + f with k = round(t), |f| ≤ ½.
            let t = L::mul(x, L::splat(-LOG2E_HI));
            let k = L::round(t);
            let f = L::fnmsub(x, L::splat(LOG2E_HI), k);
            let f = L::fnmadd(x, L::splat(LOG2E_LO), f);
            let mut p = L::splat(Q[0]);
            for &c in &Q[1..] {
                p = L::fmadd(p, f, L::splat(c));
            }
            let p = L::fmadd(p, f, L::splat(1.0));
            let d = L::scaled_plus_one(p, k);
            let s = L::rcp(d);
            L::mul(s, L::fnmadd(d, s, L::splat(2.0)))
        }
    }

    #[cfg(feature = "avx512")]
    #[target_feature(enable = "avx512f,fma")]
    fn sigmoid512(x: __m512) -> __m512 {
        // SAFETY: this function's features are Z16's.
        unsafe { sigmoid::<Z16>(x) }
    }

    #[cfg(feature = "avx512")]
    #[target_feature(enable = "avx512f,fma")]
    pub unsafe fn swish512(y: &mut [f32], mut sig: Option<&mut [f32]>) {
        let n = y.len();
        let mut i = 0;
        while i < n {
            let m: __mmask16 = if n - i >= 16 {
                0xffff
            } else {
                ((1u32 << (n - i)) - 1) as u16
            };
            // SAFETY: lanes i..i+16 masked to the slice's length; `sig` has y's length
            // (asserted by the caller).
            unsafe {
                let v = _mm512_maskz_loadu_ps(m, y.as_ptr().add(i));
                let s = sigmoid512(v);
                _mm512_mask_storeu_ps(y.as_mut_ptr().add(i), m, _mm512_mul_ps(v, s));
                if let Some(sig) = sig.as_deref_mut() {
                    _mm512_mask_storeu_ps(sig.as_mut_ptr().add(i), m, s);
                }
            }
            i += 16;
        }
    }

    #[target_feature(enable = "avx2,fma")]
    fn sigmoid256(x: __m256) -> __m256 {
        // SAFETY: this function's features are Y8's.
        unsafe { sigmoid::<Y8>(x) }
    }

    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn swish256(y: &mut [f32], mut sig: Option<&mut [f32]>) {
        let n = y.len();
        let mut i = 0;
        while i + 8 <= n {
            // SAFETY: lanes i..i+8 lie inside y (and sig, of y's length).
            unsafe {
                let v = _mm256_loadu_ps(y.as_ptr().add(i));
                let s = sigmoid256(v);
                _mm256_storeu_ps(y.as_mut_ptr().add(i), _mm256_mul_ps(v, s));
                if let Some(sig) = sig.as_deref_mut() {
                    _mm256_storeu_ps(sig.as_mut_ptr().add(i), s);
                }
            }
            i += 8;
        }
        if i < n {
            let (mut tv, mut ts) = ([0.0f32; 8], [0.0f32; 8]);
            tv[..n - i].copy_from_slice(&y[i..]);
            // SAFETY: local 8-lane arrays.
            unsafe {
                let v = _mm256_loadu_ps(tv.as_ptr());
                let s = sigmoid256(v);
                _mm256_storeu_ps(tv.as_mut_ptr(), _mm256_mul_ps(v, s));
                _mm256_storeu_ps(ts.as_mut_ptr(), s);
            }
            y[i..].copy_from_slice(&tv[..n - i]);
            if let Some(sig) = sig {
                sig[i..].copy_from_slice(&ts[..n - i]);
            }
        }
    }
}

/// g ← g·swish′(z) from the output y = z·σ(z) and the σ(z) kept by [`swish_forward_keep`]:
/// swish′(z) = σ + zσ(1 − σ) = σ + y(1 − σ), so z itself need not be kept.
pub(crate) fn swish_backward_kept(g: &mut [f32], y: &[f32], sig: &[f32]) {
    arch().dispatch(
        #[inline(always)]
        || {
            for ((g, &y), &s) in g.iter_mut().zip(y).zip(sig) {
                *g *= s + y * (1.0 - s);
            }
        },
    );
}

/// g ← g·swish′(z) = g·σ(z)(1 + z(1 − σ(z))).
pub fn swish_backward(g: &mut [f32], pre: &[f32]) {
    arch().dispatch(
        #[inline(always)]
        || {
            for (g, &z) in g.iter_mut().zip(pre) {
                let s = sigmoid(z);
                *g *= s * (1.0 + z * (1.0 - s));
            }
        },
    );
}

pub(crate) fn relu_forward(y: &mut [f32]) {
    arch().dispatch(
        #[inline(always)]
        || {
            // Written so that NaN passes through (f32::max would turn it into 0 and hide a
            // diverged network).
            for v in y.iter_mut() {
                *v = if *v < 0.0 { 0.0 } else { *v };
            }
        },
    );
}

/// g ← g where the ReLU output y > 0 (or NaN), else 0.
pub(crate) fn relu_backward(g: &mut [f32], y: &[f32]) {
    arch().dispatch(
        #[inline(always)]
        || {
            for (g, &y) in g.iter_mut().zip(y) {
                *g = if y <= 0.0 { 0.0 } else { *g };
            }
        },
    );
}

/// g ← g + c·w.
pub(crate) fn add_scaled(g: &mut [f32], w: &[f32], c: f32) {
    arch().dispatch(
        #[inline(always)]
        || {
            for (g, &w) in g.iter_mut().zip(w) {
                *g += c * w;
            }
        },
    );
}

by_isa!(
    /// Σ x² in f64, in 8 interleaved partial sums (so that it vectorises) added pairwise at
    /// the end; the same bits on every instruction set.
    pub fn sum_squares_f64(x: &[f32]) -> f64 => sum_squares_body
);

#[inline(always)]
fn sum_squares_body(x: &[f32]) -> f64 {
    let mut acc = [0.0f64; 8];
    let mut it = x.chunks_exact(8);
    for c in &mut it {
        for (a, &v) in acc.iter_mut().zip(c) {
            *a += v as f64 * v as f64;
        }
    }
    for (a, &v) in acc.iter_mut().zip(it.remainder()) {
        *a += v as f64 * v as f64;
    }
    fold8(acc)
}

/// The 8 partial sums of [`sum_squares_f64`] added pairwise.
#[inline(always)]
fn fold8(acc: [f64; 8]) -> f64 {
    ((acc[0] + acc[4]) + (acc[2] + acc[6])) + ((acc[1] + acc[5]) + (acc[3] + acc[7]))
}

/// a ← a + each row of `rows` (row-major, rows of a's length), row by row in order: a bias
/// gradient's column sums in one dispatch rather than one per row.
pub(crate) fn add_rows(a: &mut [f32], rows: &[f32]) {
    let n = a.len();
    if n == 0 {
        return;
    }
    assert_eq!(rows.len() % n, 0, "add_rows: rows are not of a's length");
    arch().dispatch(
        #[inline(always)]
        || {
            for row in rows.chunks_exact(n) {
                for (a, &b) in a.iter_mut().zip(row) {
                    *a += b;
                }
            }
        },
    );
}

by_isa!(
    /// The Gaussian head's ∂L/∂(network output) of rows of `d` outputs each, weighted per
    /// row by `w`: for row i, `d_out[i]` = (w·d_mu, w·d_lv·g_raw) of its `d` values, zeros for
    /// a row of weight 0 (out of the objective, whatever its terms).
    pub fn head_grads(d_out: &mut [f32], w: &[f32], d_mu: &[f32], d_lv: &[f32], g_raw: &[f32])
        => head_grads_body
);

#[inline(always)]
fn head_grads_body(d_out: &mut [f32], w: &[f32], d_mu: &[f32], d_lv: &[f32], g_raw: &[f32]) {
    let rows = w.len();
    if rows == 0 {
        return;
    }
    let d = d_mu.len() / rows;
    assert!(
        d_mu.len() == rows * d && d_lv.len() == rows * d && g_raw.len() == rows * d,
        "head_grads: the kept terms are not rows × d"
    );
    assert_eq!(
        d_out.len(),
        rows * 2 * d,
        "head_grads: d_out is not rows × 2d"
    );
    for (i, &w) in w.iter().enumerate() {
        let (mu_o, lv_o) = d_out[i * 2 * d..(i + 1) * 2 * d].split_at_mut(d);
        if w == 0.0 {
            mu_o.fill(0.0);
            lv_o.fill(0.0);
            continue;
        }
        let r = i * d..(i + 1) * d;
        for (o, &m) in mu_o.iter_mut().zip(&d_mu[r.clone()]) {
            *o = w * m;
        }
        for ((o, &l), &g) in lv_o.iter_mut().zip(&d_lv[r.clone()]).zip(&g_raw[r]) {
            *o = w * l * g;
        }
    }
}

by_isa!(
    /// The log-variance bounds' gradients over rows of `d` values, one sum per element in row
    /// order: gx += (w·d_lv)·g_max and gn += (w·d_lv)·g_min for each row of nonzero weight.
    pub fn bound_grads(
        gx: &mut [f32],
        gn: &mut [f32],
        w: &[f32],
        d_lv: &[f32],
        g_max: &[f32],
        g_min: &[f32],
    ) {
        let d = gx.len();
        assert_eq!(gn.len(), d, "bound_grads: gx and gn differ in length");
        let n = w.len() * d;
        assert!(
            d_lv.len() == n && g_max.len() == n && g_min.len() == n,
            "bound_grads: the kept terms are not rows × d"
        );
        for (i, &w) in w.iter().enumerate() {
            if w == 0.0 {
                continue;
            }
            let r = i * d..(i + 1) * d;
            let rows = d_lv[r.clone()].iter().zip(&g_max[r.clone()]).zip(&g_min[r]);
            for ((gx, gn), ((&dlv, &x), &m)) in gx.iter_mut().zip(gn.iter_mut()).zip(rows) {
                let dlv = w * dlv;
                *gx += dlv * x;
                *gn += dlv * m;
            }
        }
    }
);

/// The scalars of one Adam step (see [`adam_step`]).
#[derive(Clone, Copy, Debug)]
pub struct AdamCoef {
    pub b1: f32,
    pub b2: f32,
    pub step_size: f32,
    pub inv_sqrt_bc2: f32,
    pub eps: f32,
    pub decay: f32,
}

/// One Adam step over slices (PyTorch semantics), on the gradient g + decay·p (L2 weight
/// decay added here rather than in a pass of its own; decay = 0 leaves g as it is).
pub(crate) fn adam_step(p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32], c: AdamCoef) {
    arch().dispatch(
        #[inline(always)]
        || adam_body(p, g, m, v, c),
    );
}

by_isa!(
    /// The XOR of the bits of every element: a fingerprint of a vector's exact contents.
    pub fn bits_xor(x: &[f32]) -> u32 => bits_xor_body
);

#[inline(always)]
fn bits_xor_body(x: &[f32]) -> u32 {
    x.iter().fold(0, |acc, v| acc ^ v.to_bits())
}

/// The loop of [`adam_step`] and [`adam_step_sumsq`]: one expression for both, so the same
/// bits.
#[inline(always)]
fn adam_body(p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32], c: AdamCoef) {
    let AdamCoef {
        b1,
        b2,
        step_size,
        inv_sqrt_bc2,
        eps,
        decay,
    } = c;
    for ((p, &g), (m, v)) in p.iter_mut().zip(g).zip(m.iter_mut().zip(v.iter_mut())) {
        let g = if decay == 0.0 { g } else { g + decay * *p };
        *m = b1 * *m + (1.0 - b1) * g;
        *v = b2 * *v + (1.0 - b2) * g * g;
        *p -= step_size * *m / (v.sqrt() * inv_sqrt_bc2 + eps);
    }
}

by_isa!(
    /// [`adam_step`] that also returns Σ p² of the parameters before the step, the bits of
    /// [`sum_squares_f64`] on them: the weight-decay term's value without a pass of its own
    /// over p (which comes from L3 in a train step); and their [`bits_xor`].
    pub fn adam_step_sumsq(
        p: &mut [f32],
        g: &[f32],
        m: &mut [f32],
        v: &mut [f32],
        c: AdamCoef,
    ) -> (f64, u32) => adam_sumsq_body
);

#[inline(always)]
fn adam_sumsq_body(
    p: &mut [f32],
    g: &[f32],
    m: &mut [f32],
    v: &mut [f32],
    c: AdamCoef,
) -> (f64, u32) {
    let n = p.len();
    assert!(
        g.len() == n && m.len() == n && v.len() == n,
        "adam_step_sumsq: lengths differ"
    );
    // sum_squares_body's order: lane j of every chunk of 8 into partial sum j, the tail's
    // element j into sum j. Chunks of 16 are two chunks of 8 in turn.
    let mut acc = [0.0f64; 8];
    let mut bits = [0u32; 16];
    let full = n / 16 * 16;
    {
        let (p16, g16, m16, v16) = (&mut p[..full], &g[..full], &mut m[..full], &mut v[..full]);
        for (((p, g), m), v) in p16
            .chunks_exact_mut(16)
            .zip(g16.chunks_exact(16))
            .zip(m16.chunks_exact_mut(16))
            .zip(v16.chunks_exact_mut(16))
        {
            // p, g, m and v come from L3 in a train step (the kernels' operands pushed them
            // out of L2), where the hardware prefetchers keep too few of four streams in
            // flight: fetching 2 KiB ahead makes a 1-thread ensemble step measurably faster.
            #[cfg(target_arch = "x86_64")]
            #[allow(unsafe_code)]
            // SAFETY: a prefetch does not fault, whatever the address.
            unsafe {
                use std::arch::x86_64::{_MM_HINT_T0, _mm_prefetch};
                const AHEAD: usize = 512;
                for s in [p.as_ptr(), g.as_ptr(), m.as_ptr(), v.as_ptr()] {
                    _mm_prefetch::<_MM_HINT_T0>(s.wrapping_add(AHEAD) as *const i8);
                }
            }
            for half in p.chunks_exact(8) {
                for (a, &x) in acc.iter_mut().zip(half) {
                    *a += x as f64 * x as f64;
                }
            }
            for (b, &x) in bits.iter_mut().zip(p.iter()) {
                *b ^= x.to_bits();
            }
            adam_body(p, g, m, v, c);
        }
    }
    let mut rest = full;
    if n - rest >= 8 {
        for (a, &x) in acc.iter_mut().zip(&p[rest..rest + 8]) {
            *a += x as f64 * x as f64;
        }
        rest += 8;
    }
    for (a, &x) in acc.iter_mut().zip(&p[rest..]) {
        *a += x as f64 * x as f64;
    }
    let bits = bits.iter().fold(bits_xor_body(&p[full..]), |a, &b| a ^ b);
    adam_body(
        &mut p[full..],
        &g[full..],
        &mut m[full..],
        &mut v[full..],
        c,
    );
    (fold8(acc), bits)
}

#[cfg(test)]
mod tests;
