//! The schema as text: beside a file's values (`gecko check-config FILE --explain`) and as
//! docs/config.md. Both walk the same tables the loader reads.

use std::fmt::Write as _;
use std::path::Path;

use toml::{Table, Value};

use crate::extends::{self, Merged};
use crate::schema::{Default, KeySpec, SectionSpec};
use crate::sections::ALL;
use crate::{checks::PAIRS, ConfigError};

/// The table at the dotted `path` of `root`, if there is one.
fn table_at<'a>(root: &'a Table, path: &str) -> Option<&'a Table> {
    let mut t = root;
    for part in path.split('.').filter(|p| !p.is_empty()) {
        t = t.get(part)?.as_table()?;
    }
    Some(t)
}

/// Every key of every section with its type, unit, default, range and meaning, and the value
/// the file at `path` gives it (after its `extends`), with the file it comes from if that is
/// a base. It does not validate: [`crate::Scenario::from_file`] does.
pub fn explain(path: &Path) -> Result<String, ConfigError> {
    let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
        file: path.to_path_buf(),
        source,
    })?;
    let merged = extends::load(&text, path)?;
    Ok(explain_merged(&merged, path))
}

fn explain_merged(m: &Merged, file: &Path) -> String {
    let mut out = String::new();
    let kind = table_at(&m.table, "trajectory").and_then(|t| t.get("kind"));
    for s in ALL {
        let _ = writeln!(out, "{}  {}", s.header(), s.meaning);
        if s.array {
            let items = m.table.get(s.name).and_then(Value::as_array);
            let tables: Vec<&Table> = items
                .map(|a| a.iter().filter_map(Value::as_table).collect())
                .unwrap_or_default();
            if tables.is_empty() {
                let _ = writeln!(out, "  (none in this file)");
            }
            for (i, t) in tables.iter().enumerate() {
                for k in s.keys {
                    let key = format!("{}[{i}].{}", s.name, k.key);
                    key_line(&mut out, &key, k, t.get(k.key), false, m, file);
                }
            }
        } else {
            let other_kind = s
                .variant
                .is_some_and(|v| kind.and_then(Value::as_str) != Some(v));
            let t = table_at(&m.table, s.name);
            for k in s.keys {
                let key = crate::read::join(s.name, k.key);
                let value = t.and_then(|t| t.get(k.key));
                key_line(&mut out, &key, k, value, other_kind, m, file);
            }
        }
        out.push('\n');
    }
    out.push_str("Keys checked together:\n");
    for p in PAIRS {
        let _ = writeln!(out, "  - {}", p.rule);
    }
    out
}

fn key_line(
    out: &mut String,
    key: &str,
    k: &KeySpec,
    v: Option<&Value>,
    unused: bool,
    m: &Merged,
    file: &Path,
) {
    let value = match (v, k.default) {
        _ if unused => "(not used: another kind of trajectory)".to_string(),
        (Some(v), _) => match m.origins.of(key).filter(|f| *f != file) {
            Some(f) => format!("{v}  (from {})", f.display()),
            None => v.to_string(),
        },
        (None, Default::Required) => "(missing: required)".to_string(),
        (None, Default::Absent) => "(not set)".to_string(),
        (None, d) => format!("(default: {d})"),
    };
    let unit = if k.unit.is_empty() { "-" } else { k.unit };
    let _ = writeln!(
        out,
        "  {key} = {value}\n      {}, unit {unit}, default {}, range {}\n      {}",
        k.kind, k.default, k.range, k.meaning
    );
}

fn cell(s: &str) -> String {
    s.replace('|', "\\|")
}

fn section_md(out: &mut String, s: &SectionSpec) {
    let title = if s.name.is_empty() {
        "Top-level keys".to_string()
    } else {
        format!("`{}`", s.header())
    };
    let _ = writeln!(out, "## {title}\n\n{}\n", s.meaning);
    out.push_str("| key | type | unit | default | range | meaning |\n");
    out.push_str("|---|---|---|---|---|---|\n");
    for k in s.keys {
        let _ = writeln!(
            out,
            "| `{}` | {} | {} | {} | {} | {} |",
            k.key,
            cell(&k.kind.to_string()),
            cell(k.unit),
            cell(&k.default.to_string()),
            cell(&k.range.to_string()),
            cell(k.meaning)
        );
    }
    out.push('\n');
}

/// docs/config.md: the schema as a reference page, generated from the tables.
pub fn markdown() -> String {
    let mut out = String::from(
        "# Config reference\n\n\
         <!-- Generated from the schema in services/config/src (sections.rs, mavlink.rs, checks.rs); \
         do not edit. `GECKO_BLESS=1 cargo test -p gecko-config` regenerates it. -->\n\n\
         A scenario config is a TOML file (configs/paper.toml is the reference). Every key below \
         is checked when a config is loaded: unknown keys, wrong types and missing required keys \
         are errors, numbers must be finite and in range, and the keys at the end are checked \
         together. Each error names the file and the key. Units are in the key names; degrees \
         become radians when the file is loaded. `gecko check-config FILE --explain` prints this \
         table with the value FILE gives each key.\n\n\
         A file may start with `extends = \"base.toml\"` (relative to its own directory) and list \
         only what differs from the base: tables merge key by key (recursively), any other \
         value replaces the base's, including arrays such as `[[obstacles]]` (`obstacles = []` \
         removes them), and a table whose `kind` differs from the base's (`[trajectory]`) \
         replaces it. `name` and `extends` are not inherited. Bases may extend others; a cycle, \
         or a base that cannot be read, is an error naming the files.\n\n",
    );
    for s in ALL {
        section_md(&mut out, s);
    }
    out.push_str("## Keys checked together\n\n");
    for p in PAIRS {
        let _ = writeln!(out, "- {}", cell(p.rule));
    }
    out
}
