//! Neural-network core: batched ensemble MLPs with hand-written backward passes over a fast
//! GEMM, and Adam. Used by the SAC agents (actor E=1, twin critics E=2) and by the dynamics
//! ensemble (E=7). Gradients are checked against finite differences in the tests.
pub mod adam;
pub mod backend;
pub mod gemm;
pub mod huge_pages;
pub mod mlp;
pub mod par;
pub mod simd;

pub use adam::Adam;
pub use mlp::{Activation, Cache, EnsembleMlp};

/// softplus(x) = ln(1 + eˣ), exact to f32 and without overflow. The scalar form every loss and
/// gradient uses; [`simd::softplus`] is the vectorised kernel of the inference path, tested to
/// agree with it.
#[inline]
pub fn softplus(x: f32) -> f32 {
    if x > 20.0 {
        x
    } else if x < -20.0 {
        x.exp()
    } else {
        x.exp().ln_1p()
    }
}

/// Polyak averaging: target ← τ·online + (1 − τ)·target.
pub(crate) fn polyak(target: &mut [f32], online: &[f32], tau: f32) {
    assert_eq!(target.len(), online.len());
    for (t, &o) in target.iter_mut().zip(online) {
        *t = tau * o + (1.0 - tau) * *t;
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn polyak_extremes() {
        let online = vec![1.0, 2.0, 3.0];
        let mut t = vec![-1.0, 0.5, 7.0];
        super::polyak(&mut t, &online, 0.0);
        assert_eq!(t, vec![-1.0, 0.5, 7.0]);
        super::polyak(&mut t, &online, 1.0);
        assert_eq!(t, online);
        let mut t = vec![0.0; 3];
        super::polyak(&mut t, &online, 0.5);
        assert_eq!(t, vec![0.5, 1.0, 1.5]);
    }
}
