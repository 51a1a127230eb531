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

#[inline(always)]
pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp(-x))
}

/// y ← swish(y) = y·σ(y); the pre-activation is copied into `pre` first when given.
pub fn swish_forward(y: &mut [f32], pre: Option<&mut Vec<f32>>) {
    if let Some(p) = pre {
        p.clear();
        p.extend_from_slice(y);
    }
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
