//! Scratch directories of config files for the tests.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

/// The repo's configs/.
pub fn configs() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../configs")
}

/// A fresh directory `<tmp>/gecko-config-<pid>-<name>` (removed first if it exists).
pub fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("gecko-config-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap_or_else(|e| panic!("{}: {e}", d.display()));
    d
}

/// Writes `text` to `dir/name` and returns the path.
pub fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
    let p = dir.join(name);
    if let Some(parent) = p.parent() {
        std::fs::create_dir_all(parent).unwrap_or_else(|e| panic!("{e}"));
    }
    std::fs::write(&p, text).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    p
}

/// paper.toml copied into `dir`.
pub fn paper_in(dir: &Path) -> PathBuf {
    let text =
        std::fs::read_to_string(configs().join("paper.toml")).unwrap_or_else(|e| panic!("{e}"));
    write(dir, "paper.toml", &text)
}

/// paper.toml's text with `find` replaced by `replace` (once).
pub fn paper_with(find: &str, replace: &str) -> String {
    let text =
        std::fs::read_to_string(configs().join("paper.toml")).unwrap_or_else(|e| panic!("{e}"));
    assert!(text.contains(find), "paper.toml has no {find:?}");
    text.replacen(find, replace, 1)
}
