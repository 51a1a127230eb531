//! TOML configs: every default is a named field; files and `--set key=value` overrides go
//! through serde with `deny_unknown_fields`, so a typo is an error that names the key.
//! [`Validate`] then checks every value against its allowed range before any work starts, so a
//! bad value fails at once with its key instead of panicking (or running wrong) hours later.
use std::fmt::Display;
use std::path::Path;

use serde::Serialize;
use serde::de::DeserializeOwned;

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("{file}: {problem}")]
    File { file: String, problem: String },
    #[error("--set {arg}: {problem}")]
    Override { arg: String, problem: String },
    #[error("`{key}` = {value}: must be {allowed}")]
    Invalid {
        key: String,
        value: String,
        allowed: String,
    },
}

/// A config whose every value can be checked before it is used.
pub(crate) trait Validate {
    fn validate(&self) -> Result<(), ConfigError>;
}

/// `Ok` when `ok`, else the error naming `key`, `value` and what is `allowed`.
pub fn check(
    ok: bool,
    key: &str,
    value: impl Display,
    allowed: impl Display,
) -> Result<(), ConfigError> {
    if ok {
        Ok(())
    } else {
        Err(ConfigError::Invalid {
            key: key.to_string(),
            value: value.to_string(),
            allowed: allowed.to_string(),
        })
    }
}

pub(crate) fn at_least<T: PartialOrd + Display>(
    key: &str,
    v: T,
    min: T,
) -> Result<(), ConfigError> {
    check(v >= min, key, &v, format!("≥ {min}"))
}

/// `lo ≤ v ≤ hi` (NaN fails).
pub(crate) fn in_range<T: PartialOrd + Display>(
    key: &str,
    v: T,
    lo: T,
    hi: T,
) -> Result<(), ConfigError> {
    check(v >= lo && v <= hi, key, &v, format!("in [{lo}, {hi}]"))
}

pub fn finite<T: Into<f64> + Copy + Display>(key: &str, v: T) -> Result<(), ConfigError> {
    check(v.into().is_finite(), key, v, "finite")
}

/// Finite and ≥ 0.
pub(crate) fn non_negative<T: Into<f64> + Copy + Display>(
    key: &str,
    v: T,
) -> Result<(), ConfigError> {
    finite(key, v)?;
    check(v.into() >= 0.0, key, v, "≥ 0")
}

/// Finite and > 0.
pub(crate) fn positive<T: Into<f64> + Copy + Display>(key: &str, v: T) -> Result<(), ConfigError> {
    finite(key, v)?;
    check(v.into() > 0.0, key, v, "> 0")
}

/// A non-empty list of hidden-layer widths, each ≥ 1.
pub(crate) fn widths(key: &str, hidden: &[usize]) -> Result<(), ConfigError> {
    check(
        !hidden.is_empty(),
        key,
        "[]",
        "a non-empty list of layer widths",
    )?;
    for (i, &w) in hidden.iter().enumerate() {
        at_least(&format!("{key}[{i}]"), w, 1)?;
    }
    Ok(())
}

/// Reads a TOML file into `T` (unknown keys are errors).
pub fn load<T: DeserializeOwned>(path: &Path) -> Result<T, ConfigError> {
    let text = std::fs::read_to_string(path).map_err(|e| ConfigError::File {
        file: path.display().to_string(),
        problem: e.to_string(),
    })?;
    parse(&text, &path.display().to_string())
}

pub fn parse<T: DeserializeOwned>(text: &str, name: &str) -> Result<T, ConfigError> {
    toml::from_str(text).map_err(|e| ConfigError::File {
        file: name.to_string(),
        problem: e.to_string().trim().to_string(),
    })
}

/// Default worker count of every command that takes `--threads`: the machine's cores.
pub(crate) fn default_threads() -> usize {
    std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1)
}

pub fn to_toml<T: Serialize>(cfg: &T) -> String {
    toml::to_string_pretty(cfg).expect("configs serialise to TOML")
}

/// Applies `section.key=value` overrides; values are TOML literals (`1e-3`, `true`, `"x"`,
/// `[1, 2]`); a bare word is taken as a string.
pub(crate) fn apply_overrides<T: Serialize + DeserializeOwned>(
    cfg: &T,
    sets: &[String],
) -> Result<T, ConfigError> {
    if sets.is_empty() {
        return Ok(toml::from_str(&to_toml(cfg)).expect("round trip"));
    }
    let mut root: toml::Table = toml::from_str(&to_toml(cfg)).expect("round trip");
    for arg in sets {
        let bad = |problem: String| ConfigError::Override {
            arg: arg.clone(),
            problem,
        };
        let (key, raw) = arg
            .split_once('=')
            .ok_or_else(|| bad("expected key=value".into()))?;
        let value: toml::Value = match toml::from_str::<toml::Table>(&format!("v = {raw}")) {
            Ok(mut t) => t.remove("v").expect("parsed"),
            Err(_) => toml::Value::String(raw.to_string()),
        };
        let parts: Vec<&str> = key.trim().split('.').collect();
        let mut table = &mut root;
        for p in &parts[..parts.len() - 1] {
            table = table
                .get_mut(*p)
                .and_then(|v| v.as_table_mut())
                .ok_or_else(|| bad(format!("unknown section `{p}`")))?;
        }
        let leaf = parts[parts.len() - 1];
        if !table.contains_key(leaf) {
            let known: Vec<&String> = table.keys().collect();
            return Err(bad(format!("unknown key `{key}` (known here: {known:?})")));
        }
        table.insert(leaf.to_string(), value);
    }
    toml::Value::Table(root)
        .try_into()
        .map_err(|e: toml::de::Error| ConfigError::Override {
            arg: sets.join(" "),
            problem: e.to_string().trim().to_string(),
        })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::online::DemoConfig;

    #[test]
    fn unknown_keys_are_named() {
        let e = parse::<DemoConfig>("[sac]\nactor_lrr = 1.0\n", "c.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("c.toml") && e.contains("actor_lrr"), "{e}");
        let e = apply_overrides(&DemoConfig::default(), &["sac.gama=0.5".into()])
            .unwrap_err()
            .to_string();
        assert!(e.contains("sac.gama"), "{e}");
    }

    #[test]
    fn invalid_values_name_key_value_and_range() {
        let e = at_least("train.batch_size", 0usize, 1)
            .unwrap_err()
            .to_string();
        assert_eq!(e, "`train.batch_size` = 0: must be ≥ 1");
        let e = in_range("mopo.real_ratio", 2.0, 0.0, 1.0)
            .unwrap_err()
            .to_string();
        assert_eq!(e, "`mopo.real_ratio` = 2: must be in [0, 1]");
        assert!(in_range("x", f64::NAN, 0.0, 1.0).is_err());
        let e = non_negative("rex.beta", -1.0).unwrap_err().to_string();
        assert_eq!(e, "`rex.beta` = -1: must be ≥ 0");
        let e = positive("train.lr", f32::INFINITY).unwrap_err().to_string();
        assert_eq!(e, "`train.lr` = inf: must be finite");
        assert!(positive("train.lr", 0.0f32).is_err() && positive("train.lr", 1e-3f32).is_ok());
        assert!(finite("rex.lambda_min", -5.0).is_ok());
        let e = widths("sac.hidden", &[]).unwrap_err().to_string();
        assert!(e.contains("`sac.hidden` = []"), "{e}");
        let e = widths("sac.hidden", &[8, 0]).unwrap_err().to_string();
        assert!(e.contains("`sac.hidden[1]` = 0"), "{e}");
    }

    #[test]
    fn overrides_apply_and_round_trip() {
        let c = apply_overrides(
            &DemoConfig::default(),
            &["sac.actor_lr=1e-3".into(), "train.snapshots=[5, 10]".into()],
        )
        .unwrap();
        assert_eq!(c.sac.actor_lr, 1e-3);
        assert_eq!(c.train.snapshots, vec![5, 10]);
        let back: DemoConfig = parse(&to_toml(&c), "x").unwrap();
        assert_eq!(back, c);
    }
}
