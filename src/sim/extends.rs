//! Scenario files that extend another: `extends = "NAME_OR_PATH"` merges the file's tables into
//! the base's (key by key; any other value replaces the base's), so a variant states only what
//! differs.

use super::scenario::{Scenario, BUILTIN};
use toml::{Table, Value};

/// Bases may extend bases, this deep.
const MAX_DEPTH: usize = 8;

#[derive(Debug, thiserror::Error)]
pub enum ExtendsError {
    #[error("scenario '{name}': not built in ({builtin}) and not readable: {source}")]
    Unreadable {
        name: String,
        builtin: String,
        source: std::io::Error,
    },
    #[error("scenario '{name}': {source}")]
    Toml {
        name: String,
        source: toml::de::Error,
    },
    #[error("scenario '{name}': `extends` must be a string")]
    ExtendsNotString { name: String },
    #[error("scenario '{name}': `extends` chain deeper than {MAX_DEPTH} (a cycle?)")]
    TooDeep { name: String },
}

/// The scenario's TOML table with its `extends` chain resolved.
pub fn load_value(name_or_path: &str, depth: usize) -> Result<Value, ExtendsError> {
    resolve(name_or_path, depth)
}

fn resolve(name_or_path: &str, depth: usize) -> Result<Value, ExtendsError> {
    let name = name_or_path.to_string();
    if depth > MAX_DEPTH {
        return Err(ExtendsError::TooDeep { name });
    }
    let text = match Scenario::builtin_text(name_or_path) {
        Some(t) => t.to_string(),
        None => {
            std::fs::read_to_string(name_or_path).map_err(|source| ExtendsError::Unreadable {
                name: name.clone(),
                builtin: BUILTIN.map(|b| b.0).join(", "),
                source,
            })?
        }
    };
    let mut table: Table = toml::from_str(&text).map_err(|source| ExtendsError::Toml {
        name: name.clone(),
        source,
    })?;
    let Some(base) = table.remove("extends") else {
        return Ok(Value::Table(table));
    };
    let Value::String(base) = base else {
        return Err(ExtendsError::ExtendsNotString { name });
    };
    let base = relative_to(name_or_path, &base);
    let mut merged = resolve(&base, depth + 1)?;
    merge(&mut merged, Value::Table(table));
    Ok(merged)
}

/// A base path relative to the extending file (built-in names stay names).
fn relative_to(file: &str, base: &str) -> String {
    if Scenario::builtin_text(base).is_some() || std::path::Path::new(base).is_absolute() {
        return base.to_string();
    }
    match std::path::Path::new(file).parent() {
        Some(dir) if Scenario::builtin_text(file).is_none() => {
            dir.join(base).to_string_lossy().into_owned()
        }
        _ => base.to_string(),
    }
}

fn merge(base: &mut Value, over: Value) {
    match (base, over) {
        (Value::Table(b), Value::Table(o)) => {
            for (k, v) in o {
                match b.get_mut(&k) {
                    Some(bv) if bv.is_table() && v.is_table() => merge(bv, v),
                    _ => {
                        b.insert(k, v);
                    }
                }
            }
        }
        (b, o) => *b = o,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::scenario::ScenarioError;

    /// The road variant is urban-canyon with its own name, one more LIDAR and road planes.
    #[test]
    fn a_variant_extends_its_base() {
        let base = Scenario::load("urban-canyon").unwrap();
        let v = Scenario::load("urban-canyon-road").unwrap();
        assert_eq!(v.name, "urban-canyon-road");
        assert_eq!(v.drive, base.drive);
        assert_eq!(v.lidar.len(), base.lidar.len() + 1);
        assert_eq!(v.lidar[..2], base.lidar[..]);
        assert_eq!(v.imu, base.imu);
    }

    #[test]
    fn cycles_and_bad_extends_are_refused() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path();
        let a = dir.join("a.toml");
        std::fs::write(&a, "extends = \"a.toml\"\n").unwrap();
        let e = Scenario::load(a.to_str().unwrap()).unwrap_err();
        assert!(
            matches!(e, ScenarioError::Extends(ExtendsError::TooDeep { .. })),
            "{e}"
        );
        assert!(e.to_string().contains("deeper"), "{e}");
        std::fs::write(&a, "extends = 3\n").unwrap();
        let e = Scenario::load(a.to_str().unwrap()).unwrap_err();
        assert!(matches!(
            e,
            ScenarioError::Extends(ExtendsError::ExtendsNotString { .. })
        ));
        assert!(e.to_string().contains("must be a string"), "{e}");
    }
}
