//! Element-wise kernels compiled for the best instruction set found at run time (AVX-512 /
//! AVX2 through `pulp`'s safe dispatch), so that activations are not left far behind the GEMM.
//! `exp` is a Cephes-style range reduction with a degree-6 polynomial (relative error ≈ 2e-7),
//! branch-free so the compiler vectorises it.
//!
//! The environment variable `MOPO_REX_ISA` (`avx512`, `avx2` or `scalar`) caps the instruction
//! set, so that the AVX2 path can be measured on an AVX-512 machine. The GEMM's own dispatch
//! (gemm 0.19) cannot be steered at run time: building without the crate's default `avx512`
//! feature leaves it only its AVX2/FMA and scalar kernels; see [`super::gemm::isa`].
use std::sync::OnceLock;

/// An instruction-set level of the x86 kernels.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum Isa {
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
pub const ISA_ENV: &str = "MOPO_REX_ISA";

/// The cap `MOPO_REX_ISA` asks for (`None`: unset, use the best); an error names a bad value.
pub fn requested_isa() -> Result<Option<Isa>, String> {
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
pub fn isa() -> Isa {
    match arch() {
        pulp::Arch::Scalar => Isa::Scalar,
        pulp::Arch::V3(_) => Isa::Avx2,
        _ => Isa::Avx512,
    }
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
pub fn ln(x: f32) -> f32 {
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

/// MOPO's soft bounds on rows of raw log-variances (`raw`, rows × d) in place:
/// lv = min + softplus(max − softplus(max − raw) − min).
pub fn soft_bound_rows(raw: &mut [f32], max: &[f32], min: &[f32]) {
    let d = max.len();
    arch().dispatch(
        #[inline(always)]
        || {
            for row in raw.chunks_exact_mut(d) {
                for ((v, &hi), &lo) in row.iter_mut().zip(max).zip(min) {
                    let lv1 = hi - softplus(hi - *v);
                    *v = lo + softplus(lv1 - lo);
                }
            }
        },
    );
}

/// out ← e^{x}.
pub fn exp_into(x: &[f32], out: &mut [f32]) {
    arch().dispatch(
        #[inline(always)]
        || {
            for (o, &v) in out.iter_mut().zip(x) {
                *o = exp(v);
            }
        },
    );
}

#[inline(always)]
pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp(-x))
}

/// y ← swish(y) = y·σ(y).
pub fn swish_forward(y: &mut [f32]) {
    arch().dispatch(
        #[inline(always)]
        || {
            for v in y.iter_mut() {
                *v *= sigmoid(*v);
            }
        },
    );
}

/// y ← swish(y) = y·σ(y), keeping the pre-activation in `pre` and σ(y) in `sig` for
/// [`swish_backward_kept`] (one pass; the same bits as [`swish_forward`]).
pub fn swish_forward_keep(y: &mut [f32], pre: &mut [f32], sig: &mut [f32]) {
    arch().dispatch(
        #[inline(always)]
        || {
            for ((v, p), s) in y.iter_mut().zip(pre.iter_mut()).zip(sig.iter_mut()) {
                *p = *v;
                *s = sigmoid(*v);
                *v *= *s;
            }
        },
    );
}

/// [`swish_backward`] from the σ(z) kept by [`swish_forward_keep`] (no exp; the same bits).
pub fn swish_backward_kept(g: &mut [f32], pre: &[f32], sig: &[f32]) {
    arch().dispatch(
        #[inline(always)]
        || {
            for ((g, &z), &s) in g.iter_mut().zip(pre).zip(sig) {
                *g *= s * (1.0 + z * (1.0 - s));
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

pub fn relu_forward(y: &mut [f32]) {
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
pub fn relu_backward(g: &mut [f32], y: &[f32]) {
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
pub fn add_scaled(g: &mut [f32], w: &[f32], c: f32) {
    arch().dispatch(
        #[inline(always)]
        || {
            for (g, &w) in g.iter_mut().zip(w) {
                *g += c * w;
            }
        },
    );
}

/// Σ x² in f64, in 8 interleaved partial sums (so that it vectorises) added pairwise at the
/// end.
pub fn sum_squares_f64(x: &[f32]) -> f64 {
    arch().dispatch(
        #[inline(always)]
        || {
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
            ((acc[0] + acc[4]) + (acc[2] + acc[6])) + ((acc[1] + acc[5]) + (acc[3] + acc[7]))
        },
    )
}

/// a ← a + b.
pub fn add_assign(a: &mut [f32], b: &[f32]) {
    arch().dispatch(
        #[inline(always)]
        || {
            for (a, &b) in a.iter_mut().zip(b) {
                *a += b;
            }
        },
    );
}

/// One Adam step over slices (PyTorch semantics).
#[allow(clippy::too_many_arguments)]
pub fn adam_step(
    p: &mut [f32],
    g: &[f32],
    m: &mut [f32],
    v: &mut [f32],
    b1: f32,
    b2: f32,
    step_size: f32,
    inv_sqrt_bc2: f32,
    eps: f32,
) {
    arch().dispatch(
        #[inline(always)]
        || {
            for ((p, &g), (m, v)) in p.iter_mut().zip(g).zip(m.iter_mut().zip(v.iter_mut())) {
                *m = b1 * *m + (1.0 - b1) * g;
                *v = b2 * *v + (1.0 - b2) * g * g;
                *p -= step_size * *m / (v.sqrt() * inv_sqrt_bc2 + eps);
            }
        },
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ln_and_softplus_are_accurate() {
        let mut x = 1e-30f32;
        while x < 1e30 {
            let want = (x as f64).ln();
            assert!(
                (ln(x) as f64 - want).abs() < 2e-7 * want.abs().max(1.0),
                "ln({x})"
            );
            x *= 1.37;
        }
        for i in -400..400 {
            let x = i as f32 * 0.1;
            let want = (1.0 + (x as f64).exp()).ln();
            assert!(
                (softplus(x) as f64 - want).abs() < 1e-6 * want.max(1.0),
                "softplus({x})"
            );
        }
    }

    #[test]
    fn exp_is_accurate() {
        let mut worst = 0.0f64;
        let mut x = -80.0f32;
        while x < 80.0 {
            let want = (x as f64).exp();
            let got = exp(x) as f64;
            worst = worst.max(((got - want) / want).abs());
            x += 0.0137;
        }
        assert!(worst < 5e-7, "relative error {worst}");
        assert_eq!(exp(-200.0), exp(-87.3));
        assert!(sigmoid(-200.0) >= 0.0 && sigmoid(200.0) == 1.0);
    }

    /// The one-pass forward that keeps z and σ(z), and the backward from the kept σ, give the
    /// bits of the plain kernels; the fused decay kernels match their scalar forms.
    #[test]
    fn fused_kernels_match_the_plain_ones() {
        let z: Vec<f32> = (0..1003).map(|i| (i as f32 * 0.731).sin() * 9.0).collect();
        let g0: Vec<f32> = (0..1003).map(|i| (i as f32 * 0.277).cos()).collect();
        let mut y1 = z.clone();
        swish_forward(&mut y1);
        let (mut y2, mut p, mut s) = (z.clone(), vec![0.0; 1003], vec![0.0; 1003]);
        swish_forward_keep(&mut y2, &mut p, &mut s);
        assert_eq!(y1, y2);
        assert_eq!(p, z);
        let mut g1 = g0.clone();
        swish_backward(&mut g1, &z);
        let mut g2 = g0.clone();
        swish_backward_kept(&mut g2, &p, &s);
        assert_eq!(g1, g2);
        let mut g3 = g0.clone();
        add_scaled(&mut g3, &z, 0.37);
        let want: Vec<f32> = g0.iter().zip(&z).map(|(g, w)| g + 0.37 * w).collect();
        assert_eq!(g3, want);
        let seq: f64 = z.iter().map(|x| (*x as f64).powi(2)).sum();
        assert!((sum_squares_f64(&z) - seq).abs() < 1e-12 * seq);
    }
}
