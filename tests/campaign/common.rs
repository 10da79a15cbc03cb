//! What tests/shard.rs and tests/cluster.rs share: short scenarios, the gecko binary, an
//! unsharded reference run, and the byte-for-byte comparison of two sweeps' outputs.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// The default ranges with 2 s scenarios instead of 20 s, written into `dir`.
pub(crate) fn short_ranges(dir: &Path) -> PathBuf {
    let defaults = gecko_sweep::ranges::DEFAULT_RANGES_TOML;
    let text = defaults.replacen("duration_s = 20.0", "duration_s = 2.0", 1);
    assert_ne!(
        text, defaults,
        "the default ranges no longer set duration_s = 20.0"
    );
    let path = dir.join("ranges-2s.toml");
    std::fs::write(&path, text).unwrap_or_else(|e| panic!("{e}"));
    path
}

/// `gecko ARGS` run in `cwd`, quiet.
pub(crate) fn gecko_in(cwd: &Path, args: &[&str]) -> Output {
    Command::new(gecko_testkit::gecko_exe())
        .args(args)
        .current_dir(cwd)
        .env("RUST_LOG", "warn")
        .output()
        .unwrap_or_else(|e| panic!("{e}"))
}

/// Exit 0 or 1 (a scenario broke a barrier): the run finished.
pub(crate) fn finished(o: &Output, what: &str) {
    assert!(
        matches!(o.status.code(), Some(0 | 1)),
        "{what}: {:?}\n{}\n{}",
        o.status,
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
}

/// Runs the unsharded sweep `args` with `--out out` in `cwd`, then moves its outputs to
/// `keep`, so that a merge can write the same `out` (the rerun commands name it).
pub(crate) fn unsharded(cwd: &Path, args: &[&str], out: &Path, keep: &Path) {
    let out_s = out.to_str().unwrap_or_else(|| panic!("{}", out.display()));
    let mut all = vec!["sweep"];
    all.extend_from_slice(args);
    all.extend_from_slice(&["--out", out_s]);
    finished(&gecko_in(cwd, &all), "the unsharded run");
    std::fs::rename(out, keep).unwrap_or_else(|e| panic!("{e}"));
}

/// sweep.json, scenarios.csv and failures.png of `a` and `b` are the same bytes; sweep.json
/// holds no wall time or thread count (those are in timing.json).
pub(crate) fn assert_same_outputs(a: &Path, b: &Path) {
    for f in ["sweep.json", "scenarios.csv", "failures.png"] {
        let read = |d: &Path| std::fs::read(d.join(f)).unwrap_or_else(|e| panic!("{f}: {e}"));
        let (x, y) = (read(a), read(b));
        assert!(
            x == y,
            "{f} differs between {} and {}",
            a.display(),
            b.display()
        );
    }
    let json = std::fs::read_to_string(a.join("sweep.json")).unwrap_or_else(|e| panic!("{e}"));
    let v: serde_json::Value = serde_json::from_str(&json).unwrap_or_else(|e| panic!("{e}"));
    for key in ["threads", "elapsed_s", "shard"] {
        assert!(v.get(key).is_none(), "sweep.json holds {key}");
    }
    for d in [a, b] {
        assert!(
            d.join("timing.json").exists(),
            "{}: no timing.json",
            d.display()
        );
    }
}
