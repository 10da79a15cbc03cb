//! Every `gecko bench` runs with a tiny N and writes its table, JSON and plot (no timing is
//! asserted: the machines are shared and noisy).

use std::path::PathBuf;
use std::process::Command;

mod common;

fn gecko() -> Command {
    let mut c = Command::new(common::gecko_exe());
    c.current_dir(PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(".."));
    c
}

#[test]
fn every_benchmark_runs_with_a_tiny_n() {
    let out = common::scratch("bench");
    let o = gecko()
        .args([
            "bench",
            "all",
            "--n",
            "300",
            "--sizes",
            "64,4096",
            "--seconds",
            "0.5",
            "--out",
        ])
        .arg(&out)
        .output()
        .unwrap_or_else(|e| panic!("{e}"));
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(stdout.contains("Machine:"), "{stdout}");
    for what in ["ipc", "tick", "loop", "e2e"] {
        let json = std::fs::read_to_string(out.join(format!("{what}.json")))
            .unwrap_or_else(|e| panic!("{what}: {e}"));
        let v: serde_json::Value = serde_json::from_str(&json).unwrap_or_else(|e| panic!("{e}"));
        let rows = v["rows"].as_array().cloned().unwrap_or_default();
        assert!(!rows.is_empty(), "{what}: no rows");
        for r in rows {
            assert!(
                r["n"].as_u64().is_some_and(|n| n > 0),
                "{what}: empty row {r}"
            );
            for q in ["p50_us", "p90_us", "p99_us", "p999_us", "max_us"] {
                assert!(
                    r[q].as_f64().is_some_and(|x| x >= 0.0),
                    "{what}: {q} in {r}"
                );
            }
        }
        let png = std::fs::read(out.join(format!("{what}.png"))).unwrap_or_default();
        assert!(png.starts_with(b"\x89PNG"), "{what}.png");
    }
    let ipc = std::fs::read_to_string(out.join("ipc.json")).unwrap_or_default();
    for transport in [
        "iceoryx2 (polling)",
        "iceoryx2 (event",
        "UDP",
        "Unix datagram",
        "crossbeam",
        "atomic",
    ] {
        assert!(ipc.contains(transport), "ipc.json has no {transport}");
    }
    let tick = std::fs::read_to_string(out.join("tick.json")).unwrap_or_default();
    for part in ["joint: safety filter", "paper: controller", "none: publish"] {
        assert!(tick.contains(part), "tick.json has no {part}");
    }
    assert!(std::fs::read_to_string(out.join("report.md"))
        .is_ok_and(|r| r.contains("gecko bench loop")));
}
