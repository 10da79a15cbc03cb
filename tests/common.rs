//! Helpers shared by the end-to-end tests.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

use gecko_config::Scenario;
use gecko_control::FilterMode;

/// A file in the repo's configs/.
pub fn config_path(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("..")
        .join("configs")
        .join(name)
}

/// Loads a shipped config, panicking with the loader's message.
pub fn load(name: &str) -> Scenario {
    Scenario::from_file(config_path(name)).unwrap_or_else(|e| panic!("{e}"))
}

/// Runs a shipped config with the given filter.
pub fn run(name: &str, mode: FilterMode) -> gecko_sim::SimRun {
    let s = gecko_sim::with_filter(load(name), mode);
    gecko_sim::simulate(&s).unwrap_or_else(|e| panic!("{e}"))
}

/// A fresh, empty scratch directory of this test process, `<tmp>/gecko-test-<pid>-<name>`.
/// Dropping it removes it, unless the test is failing: then it stays, for the logs in it, and
/// its path is printed. Declare it before the processes that write into it, so that they
/// are stopped (dropped) first.
pub struct Scratch(PathBuf);

impl std::ops::Deref for Scratch {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.0
    }
}

impl AsRef<Path> for Scratch {
    fn as_ref(&self) -> &Path {
        &self.0
    }
}

impl AsRef<std::ffi::OsStr> for Scratch {
    fn as_ref(&self) -> &std::ffi::OsStr {
        self.0.as_os_str()
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        if std::thread::panicking() {
            eprintln!("kept {} for inspection", self.0.display());
        } else {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }
}

/// See [`Scratch`].
pub fn scratch(name: &str) -> Scratch {
    let d = std::env::temp_dir().join(format!("gecko-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap_or_else(|e| panic!("{e}"));
    Scratch(d)
}

/// configs/paper.toml with another `sim.duration_s`, written into `dir`.
pub fn paper_lasting(dir: &std::path::Path, duration_s: f64) -> PathBuf {
    let text = std::fs::read_to_string(config_path("paper.toml")).unwrap_or_default();
    assert!(text.contains("duration_s = 20.0"), "paper.toml changed");
    let config = dir.join(format!("paper-{duration_s}s.toml"));
    let new = format!("duration_s = {duration_s:.1}");
    std::fs::write(&config, text.replace("duration_s = 20.0", &new))
        .unwrap_or_else(|e| panic!("{e}"));
    config
}

/// The `gecko` binary next to the test binaries (cargo builds it for `cargo test --workspace`).
pub fn gecko_exe() -> PathBuf {
    let mut dir = std::env::current_exe().unwrap_or_else(|e| panic!("{e}"));
    dir.pop();
    if dir.ends_with("deps") {
        dir.pop();
    }
    let exe = dir.join("gecko");
    assert!(
        exe.exists(),
        "{} not built: run `cargo build --release -p gecko-cli` (or cargo test --workspace)",
        exe.display()
    );
    exe
}

/// The `gecko-bridge` binary next to `gecko` (cargo builds it for `cargo build --workspace`
/// and `cargo test --workspace`).
pub fn bridge_exe() -> PathBuf {
    let exe = gecko_exe().with_file_name("gecko-bridge");
    assert!(
        exe.exists(),
        "{} not built: run `cargo build --release -p gecko-bridge` (or cargo test --workspace)",
        exe.display()
    );
    exe
}
