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

/// The device burn runs on (`MOPO_REX_BURN_DEVICE`, read once per call; default `flex`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BurnDevice {
    /// burn's Flex CPU backend.
    Flex,
    /// wgpu (Vulkan, Metal, DirectX, OpenGL): `--features burn-wgpu`.
    Wgpu,
    /// CUDA: no build of this project has it (see Cargo.toml's `burn-wgpu` note).
    Cuda,
}

impl BurnDevice {
    pub fn name(self) -> &'static str {
        match self {
            BurnDevice::Flex => "flex",
            BurnDevice::Wgpu => "wgpu",
            BurnDevice::Cuda => "cuda",
        }
    }

    /// Whether this binary was built with the device.
    pub fn available(self) -> bool {
        match self {
            BurnDevice::Flex => cfg!(feature = "burn"),
            BurnDevice::Wgpu => cfg!(feature = "burn-wgpu"),
            BurnDevice::Cuda => false,
        }
    }
}

/// A burn device asked for that this binary was built without.
#[derive(Debug)]
pub(crate) struct DeviceUnavailable(pub BurnDevice);

impl std::fmt::Display for DeviceUnavailable {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.0 {
            BurnDevice::Cuda => write!(
                f,
                "MOPO_REX_BURN_DEVICE=cuda: no build of mopo-rex has it (burn's cuda build \
                 downloads LLVM from outside crates.io); use `wgpu` (`--features burn-wgpu`), \
                 which reaches NVIDIA GPUs through Vulkan"
            ),
            d => write!(
                f,
                "MOPO_REX_BURN_DEVICE={0}: this binary was built without it; rebuild with \
                 `cargo build --release --features burn-{0}`",
                d.name()
            ),
        }
    }
}

impl std::error::Error for DeviceUnavailable {}

/// The device `MOPO_REX_BURN_DEVICE` names (`flex`, `wgpu`, `cuda`; unset or empty: `flex`).
fn requested_burn_device() -> Result<BurnDevice, String> {
    match std::env::var("MOPO_REX_BURN_DEVICE").as_deref() {
        Err(_) | Ok("") | Ok("flex") => Ok(BurnDevice::Flex),
        Ok("wgpu") => Ok(BurnDevice::Wgpu),
        Ok("cuda") => Ok(BurnDevice::Cuda),
        Ok(other) => Err(format!(
            "MOPO_REX_BURN_DEVICE={other}: expected flex, wgpu or cuda"
        )),
    }
}

/// The device burn runs on; a bad name was refused at start-up by [`check_burn_device`].
pub fn burn_device() -> BurnDevice {
    requested_burn_device().unwrap_or(BurnDevice::Flex)
}

/// Checks `MOPO_REX_BURN_DEVICE` before any work starts: an unknown name or a device this binary
/// lacks is an error that says what to do.
pub(crate) fn check_burn_device() -> Result<(), String> {
    let d = requested_burn_device()?;
    if d.available() || d == BurnDevice::Flex {
        Ok(())
    } else {
        Err(DeviceUnavailable(d).to_string())
    }
}
