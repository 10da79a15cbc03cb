//! Every `gecko bench` runs with a tiny N and writes its table, JSON and plot (no timing is
//! asserted: the machines are shared and noisy; `--seconds` also bounds each plan row).

use std::path::PathBuf;
use std::process::Command;

fn gecko() -> Command {
    let mut c = Command::new(gecko_testkit::gecko_exe());
    c.current_dir(PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(".."));
    c
}

#[test]
fn every_benchmark_runs_with_a_tiny_n() {
    let out = gecko_testkit::scratch("bench");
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
    for what in ["ipc", "tick", "loop", "e2e", "plan"] {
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
    // Every plan row is a real plan: each of its plans reached the goal, in legs.
    let plan = std::fs::read_to_string(out.join("plan.json")).unwrap_or_default();
    let plan: serde_json::Value = serde_json::from_str(&plan).unwrap_or_else(|e| panic!("{e}"));
    let rows = plan["rows"].as_array().cloned().unwrap_or_default();
    for (name, obstacles) in [
        ("plan, paper scenario (1 obstacle)", 1.0),
        ("plan, 100 obstacles", 100.0),
        ("plan, facade (1000 obstacles)", 1000.0),
    ] {
        // A loaded machine (CI builds beside it) marks the rows "(disturbed)" and keeps them
        // (gecko_bench::DISTURBED_SUFFIX).
        let r = rows
            .iter()
            .find(|r| {
                r["name"]
                    .as_str()
                    .is_some_and(|n| n.strip_suffix(" (disturbed)").unwrap_or(n) == name)
            })
            .unwrap_or_else(|| panic!("plan.json has no {name}"));
        let extra = |key: &str| {
            r["extra"]
                .as_array()
                .and_then(|e| e.iter().find(|x| x[0] == key))
                .and_then(|x| x[1].as_f64())
                .unwrap_or_else(|| panic!("{name}: no {key} in {r}"))
        };
        assert_eq!(extra("obstacles"), obstacles, "{r}");
        assert_eq!(extra("reachable"), r["n"].as_f64().unwrap_or(-1.0), "{r}");
        assert!(extra("legs") >= 1.0, "{r}");
    }
    // The stack in each of its modes, its state -> command row beside the IPC leg's.
    let e2e = std::fs::read_to_string(out.join("e2e.json")).unwrap_or_default();
    let e2e: serde_json::Value = serde_json::from_str(&e2e).unwrap_or_else(|e| panic!("{e}"));
    let names: Vec<&str> = e2e["rows"]
        .as_array()
        .map(|rows| rows.iter().filter_map(|r| r["name"].as_str()).collect())
        .unwrap_or_default();
    for mode in ["clocked", "state-triggered", "state-triggered, pinned"] {
        for row in [
            mode.to_string(),
            format!("{mode}: command publish -> at the plant"),
        ] {
            assert!(
                names
                    .iter()
                    .any(|n| n.strip_suffix(" (disturbed)").unwrap_or(n) == row),
                "e2e.json has no row {row:?}: {names:?}"
            );
        }
    }
    let report = std::fs::read_to_string(out.join("report.md")).unwrap_or_default();
    assert!(report.contains("gecko bench loop"), "{report}");
    assert!(report.contains("gecko bench plan"), "{report}");
}
