//! Element-wise kernels compiled for the best instruction set found at run time (AVX-512 /
//! AVX2 through `pulp`'s safe dispatch), so that activations are not left far behind the GEMM.
//! `exp` is a Cephes-style range reduction with a degree-6 polynomial (relative error ≈ 2e-7),
//! branch-free so the compiler vectorises it.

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
    pulp::Arch::new().dispatch(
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
    pulp::Arch::new().dispatch(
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
    pulp::Arch::new().dispatch(
        #[inline(always)]
        || {
            for v in y.iter_mut() {
                *v *= sigmoid(*v);
            }
        },
    );
}

/// g ← g·swish′(z) = g·σ(z)(1 + z(1 − σ(z))).
pub fn swish_backward(g: &mut [f32], pre: &[f32]) {
    pulp::Arch::new().dispatch(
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
    pulp::Arch::new().dispatch(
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
    pulp::Arch::new().dispatch(
        #[inline(always)]
        || {
            for (g, &y) in g.iter_mut().zip(y) {
                *g = if y <= 0.0 { 0.0 } else { *g };
            }
        },
    );
}

/// a ← a + b.
pub fn add_assign(a: &mut [f32], b: &[f32]) {
    pulp::Arch::new().dispatch(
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
    pulp::Arch::new().dispatch(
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
}
