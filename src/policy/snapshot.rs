//! A saved policy: the actor's weights at full precision plus what it is. Loadable by
//! `collect`, `eval` and outside programs (HDF5: `actor/params`, `actor/config`, `meta`).
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::actor::{Actor, ActorConfig};
use crate::io::store::{StoreError, StoreReader, StoreWriter};

pub use crate::run::POLICY_FILE;

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct PolicyMeta {
    /// Demonstrator / run name.
    pub name: String,
    pub algorithm: String,
    pub flavour: String,
    pub training_steps: u64,
    pub seed: u64,
    pub eval_return_mean: f64,
    pub eval_return_std: f64,
}

#[derive(Clone, Debug, PartialEq)]
pub struct PolicySnapshot {
    pub actor: Actor,
    pub meta: PolicyMeta,
}

/// `dir/policy.h5`, or the path itself when it names a file.
pub fn policy_path(p: &Path) -> PathBuf {
    if p.is_dir() {
        p.join(POLICY_FILE)
    } else {
        p.to_path_buf()
    }
}

impl PolicySnapshot {
    pub fn save(&self, dir: &Path) -> Result<(), StoreError> {
        StoreWriter::new()
            .f32("actor/params", &self.actor.net.params)
            .json("actor/config", &self.actor.cfg)
            .json("meta", &self.meta)
            .write(&dir.join(POLICY_FILE))
    }

    pub fn load(path: &Path) -> Result<PolicySnapshot, StoreError> {
        let path = policy_path(path);
        let r = StoreReader::open(&path)?;
        let cfg: ActorConfig = r.json("actor/config")?;
        // Checked before the actor is built: its size comes from the file.
        let needed = cfg.act_dim.checked_mul(2).and_then(|out| {
            crate::nn::mlp::param_count(1, &[&[cfg.obs_dim][..], &cfg.hidden, &[out]].concat())
        });
        r.expect_len("actor/params", needed)?;
        let params = r.f32("actor/params", needed)?;
        Ok(PolicySnapshot {
            actor: Actor::with_params(cfg, params),
            meta: r.json("meta")?,
        })
    }
}
