//! Which network backend computes the dynamics ensemble's forward and backward passes: the
//! crate's own core (`src/nn`, hand-written gradients, the CPU default because it is the
//! fastest here) or burn with autodiff (`--features burn`). Both read and write the same
//! weights, so the choice changes speed and float rounding, never the file formats.
use serde::{Deserialize, Serialize};

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Backend {
    #[default]
    Native,
    /// burn 0.22 on its Flex CPU backend, gradients by autodiff.
    Burn,
}

impl Backend {
    pub fn name(self) -> &'static str {
        match self {
            Backend::Native => "native",
            Backend::Burn => "burn",
        }
    }

    /// Whether this binary was built with the backend.
    pub fn available(self) -> bool {
        match self {
            Backend::Native => true,
            Backend::Burn => cfg!(feature = "burn"),
        }
    }

    /// `Err` naming the rebuild to make when this binary lacks the backend.
    pub fn require(self) -> Result<(), Unavailable> {
        if self.available() {
            Ok(())
        } else {
            Err(Unavailable(self))
        }
    }

    /// What config validation says of `train.backend = "burn"` in a build without it.
    pub const MISSING_BURN: &str = "native in this build: the burn backend needs a binary built with \
         `cargo build --release --features burn`";
}

/// A backend asked for that this binary was built without.
#[derive(Debug, thiserror::Error)]
#[error(
    "--backend {0}: this binary was built without it; rebuild with `cargo build --release --features {0}`"
)]
pub struct Unavailable(pub Backend);

impl std::fmt::Display for Backend {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}
