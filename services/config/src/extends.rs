//! `extends = "base.toml"`: a config that lists only what differs from another.
//!
//! The base is read first (its own `extends` too, so chains work), then the extending file is
//! merged over it: a table merges key by key, recursively; any other value (a number, a
//! string, an array, an array of tables such as `[[obstacles]]`) replaces the base's
//! wholesale; a table whose `kind` differs from the base's (`[trajectory]`) replaces it too,
//! since its keys belong to another kind. `name` and `extends` are the file's own and are not
//! inherited. The merged table remembers which file gave each value, so that an error can
//! say where a bad value was written.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use toml::{Table, Value};

use crate::ConfigError;

/// The line of each dotted key (`obstacles[1].radius_m`, `filter.joint`) in one file.
type Lines = BTreeMap<String, usize>;

/// Which file gave each value of a merged config, by dotted key (`filter.joint.max_iter`,
/// `obstacles` for a whole array), and the line of each key in each file.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Origins {
    files: BTreeMap<String, PathBuf>,
    lines: BTreeMap<PathBuf, Lines>,
}

/// The value of `key`, or of the longest prefix of it that `map` has (`obstacles[0].radius_m`
/// comes with `obstacles`, and a missing key is placed at its table).
fn longest<'m, V>(map: &'m BTreeMap<String, V>, key: &str) -> Option<&'m V> {
    let mut k = key;
    loop {
        if let Some(v) = map.get(k) {
            return Some(v);
        }
        let cut = k.rfind(['.', '['])?;
        k = &k[..cut];
    }
}

impl Origins {
    /// The file that gave `key`, or gave the value it is part of.
    pub fn of(&self, key: &str) -> Option<&Path> {
        longest(&self.files, key).map(PathBuf::as_path)
    }

    /// The line where `key` (or the table or array it is part of) is written in the file
    /// that gave it.
    pub fn line_of(&self, key: &str) -> Option<usize> {
        longest(self.lines.get(self.of(key)?)?, key).copied()
    }

    fn record(&mut self, path: &str, v: &Value, file: &Path) {
        if let Value::Table(t) = v {
            for (k, v) in t {
                self.record(&crate::read::join(path, k), v, file);
            }
        } else {
            self.files.insert(path.to_string(), file.to_path_buf());
        }
    }

    /// The origins of one file on its own, `table` parsed from `text` (an obstacle map).
    pub(crate) fn of_file(text: &str, table: &Table, file: &Path) -> Origins {
        let mut o = Origins::default();
        o.lines.insert(file.to_path_buf(), lines(text));
        for (k, v) in table {
            o.record(k, v, file);
        }
        o
    }

    fn forget(&mut self, path: &str) {
        let dot = format!("{path}.");
        let bracket = format!("{path}[");
        self.files
            .retain(|k, _| k != path && !k.starts_with(&dot) && !k.starts_with(&bracket));
    }
}

/// A config with its bases merged in.
#[derive(Debug, Clone)]
pub(crate) struct Merged {
    /// The merged table.
    pub table: Table,
    /// Which file gave each value.
    pub origins: Origins,
}

/// The keys a file keeps to itself.
const OWN_KEYS: [&str; 2] = ["name", "extends"];

pub(crate) fn parse(text: &str, file: &Path) -> Result<Table, ConfigError> {
    text.parse::<Table>().map_err(|e| ConfigError::Parse {
        file: file.to_path_buf(),
        message: e.to_string().trim_end().replace('\n', " | "),
    })
}

/// The line of each key of `text` (which has parsed).
fn lines(text: &str) -> Lines {
    fn line(text: &str, at: usize) -> usize {
        text.get(..at).map_or(0, |t| t.matches('\n').count()) + 1
    }
    fn walk(text: &str, t: &toml::de::DeTable<'_>, prefix: &str, out: &mut Lines) {
        for (k, v) in t {
            let path = crate::read::join(prefix, k.get_ref());
            out.insert(path.clone(), line(text, k.span().start));
            match v.get_ref() {
                toml::de::DeValue::Table(t) => walk(text, t, &path, out),
                toml::de::DeValue::Array(items) => {
                    for (i, item) in items.iter().enumerate() {
                        if let toml::de::DeValue::Table(t) = item.get_ref() {
                            let p = format!("{path}[{i}]");
                            out.insert(p.clone(), line(text, item.span().start));
                            walk(text, t, &p, out);
                        }
                    }
                }
                _ => {}
            }
        }
    }
    let mut out = Lines::new();
    if let Ok(t) = toml::de::DeTable::parse(text) {
        walk(text, t.get_ref(), "", &mut out);
    }
    out
}

/// Parses `text` (the contents of `file`) and merges it over its chain of bases.
pub(crate) fn load(text: &str, file: &Path) -> Result<Merged, ConfigError> {
    let mut chain = vec![file.to_path_buf()];
    let mut seen = vec![canonical(file)];
    let own = parse(text, file)?;
    let mut origins = Origins::default();
    origins.lines.insert(file.to_path_buf(), lines(text));
    let mut layers = vec![(file.to_path_buf(), own)];
    // Read the bases, newest last, refusing cycles.
    loop {
        let (from, top) = &layers[layers.len() - 1];
        let base = match top.get("extends") {
            None => break,
            Some(Value::String(b)) => from.parent().unwrap_or(Path::new(".")).join(b),
            Some(v) => {
                return Err(ConfigError::Parse {
                    file: from.clone(),
                    message: format!("`extends`: expected a file name (a string), found {v}"),
                })
            }
        };
        let text = std::fs::read_to_string(&base).map_err(|source| ConfigError::Base {
            file: from.clone(),
            base: base.clone(),
            source,
        })?;
        let id = canonical(&base);
        chain.push(base.clone());
        if seen.contains(&id) {
            return Err(ConfigError::Cycle {
                file: file.to_path_buf(),
                chain: chain
                    .iter()
                    .map(|p| p.display().to_string())
                    .collect::<Vec<_>>()
                    .join(" -> "),
            });
        }
        seen.push(id);
        let table = parse(&text, &base)?;
        origins.lines.insert(base.clone(), lines(&text));
        layers.push((base, table));
    }
    // Merge from the deepest base up.
    let mut merged = Table::new();
    let n = layers.len();
    for (i, (from, mut table)) in layers.into_iter().rev().enumerate() {
        if i + 1 < n {
            for k in OWN_KEYS {
                table.remove(k);
            }
        }
        merge(&mut merged, table, "", &from, &mut origins);
    }
    Ok(Merged {
        table: merged,
        origins,
    })
}

fn canonical(p: &Path) -> PathBuf {
    std::fs::canonicalize(p).unwrap_or_else(|_| p.to_path_buf())
}

/// Merges `over` into `base`, recording where each value came from.
fn merge(base: &mut Table, over: Table, prefix: &str, file: &Path, origins: &mut Origins) {
    for (k, v) in over {
        let path = crate::read::join(prefix, &k);
        match (base.get_mut(&k), v) {
            (Some(Value::Table(b)), Value::Table(o))
                if b.get("kind") == o.get("kind") || !o.contains_key("kind") =>
            {
                merge(b, o, &path, file, origins);
            }
            (_, v) => {
                origins.forget(&path);
                origins.record(&path, &v, file);
                base.insert(k, v);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn table(s: &str) -> Table {
        s.parse().unwrap_or_default()
    }

    #[test]
    fn tables_merge_key_by_key_and_arrays_replace() {
        let mut base =
            table("a = 1\n[t]\nx = 1\ny = 2\n[t.u]\nz = 3\n[[o]]\nr = 1\n[[o]]\nr = 2\n");
        let over = table("[t]\ny = 5\n[t.u]\nw = 4\n[[o]]\nr = 9\n");
        let mut origins = Origins::default();
        merge(&mut base, over, "", Path::new("over.toml"), &mut origins);
        assert_eq!(
            base,
            table("a = 1\n[t]\nx = 1\ny = 5\n[t.u]\nz = 3\nw = 4\n[[o]]\nr = 9\n")
        );
        assert_eq!(origins.of("o[0].r"), Some(Path::new("over.toml")));
        assert_eq!(origins.of("t.x"), None);
    }

    #[test]
    fn a_table_of_another_kind_replaces_the_base() {
        let mut base = table("[tr]\nkind = \"paper\"\namplitude_m = 0.2\n");
        let over = table("[tr]\nkind = \"line\"\nstart_m = [0.0, 0.0]\n");
        merge(
            &mut base,
            over,
            "",
            Path::new("o.toml"),
            &mut Origins::default(),
        );
        assert_eq!(base, table("[tr]\nkind = \"line\"\nstart_m = [0.0, 0.0]\n"));
    }
}
