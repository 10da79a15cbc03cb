//! The `gecko` binary, run as a user would.

use std::path::{Path, PathBuf};
use std::process::Command;

fn gecko() -> Command {
    Command::new(env!("CARGO_BIN_EXE_gecko"))
}

fn repo(p: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..").join(p)
}

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("gecko-cli-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

#[test]
fn sim_writes_trace_summary_and_plots() {
    let out = scratch("sim");
    let o = gecko()
        .args(["sim", "--config"])
        .arg(repo("configs/paper.toml"))
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap_or_else(|e| panic!("{e}"));
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "exit {:?}: {stdout} {}",
        o.status,
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(stdout.contains("min h_obst"), "{stdout}");

    let csv = std::fs::read_to_string(out.join("trace.csv")).unwrap_or_else(|e| panic!("{e}"));
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap_or_default().split(',').collect();
    for col in [
        "t_s",
        "y_m",
        "z_m",
        "yd_m",
        "zd_m",
        "beta_rad",
        "gamma_rad",
        "V_m_s",
        "f_n",
        "tau_beta_rad_s2",
        "tau_gamma_rad_s2",
        "tau_b1_nm",
        "h_obst_m2",
        "h_slip_n",
        "lambda1_n",
        "lambda2_n",
        "slipping",
        "filter_active",
    ] {
        assert!(header.contains(&col), "trace.csv has no column {col}");
    }
    assert_eq!(
        lines.clone().count(),
        20_000,
        "one row per 1 ms step of a 20 s run"
    );
    assert!(lines.all(|l| l.split(',').count() == header.len()));

    let summary: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(out.join("summary.json")).unwrap_or_default(),
    )
    .unwrap_or_else(|e| panic!("{e}"));
    let mut keys: Vec<&str> = summary
        .as_object()
        .map(|m| m.keys().map(String::as_str).collect())
        .unwrap_or_default();
    keys.sort_unstable();
    let mut expected = vec![
        "duration_s",
        "ticks",
        "filter",
        "min_h_obst",
        "min_h_slip",
        "max_slip_ratio",
        "slip_distance_m",
        "detached",
        "diverged",
        "diverged_at_s",
        "final_tracking_error_m",
        "rms_tracking_error_m",
        "peak_thrust_n",
        "peak_torque_nm",
        "filter_active_ticks",
        "qp_slack_ticks",
        "planner",
        "goal_reached",
        "time_to_goal_s",
        "final_goal_distance_m",
        "reachable",
        "unreachable_reason",
        "nearest_safe_point",
        "nearest_safe_distance_m",
        "final_safe_point_distance_m",
        "at_nearest_safe_point",
        "target_on_time",
        "planned_arrival_s",
        "reachable_in_time",
        "longest_stall_s",
        "replans",
    ];
    expected.sort_unstable();
    assert_eq!(keys, expected);
    assert_eq!(summary["filter"], "joint");
    assert!(summary["diverged_at_s"].is_null());

    for png in [
        "position.png",
        "attitude.png",
        "thrust.png",
        "torque.png",
        "path.png",
        "h_obst.png",
        "h_slip.png",
    ] {
        let bytes = std::fs::read(out.join(png)).unwrap_or_else(|e| panic!("{png}: {e}"));
        assert!(
            bytes.starts_with(b"\x89PNG") && bytes.len() > 5_000,
            "{png} is not a real plot"
        );
    }
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn sim_exits_1_and_says_so_when_a_barrier_breaks() {
    let out = scratch("none");
    let o = gecko()
        .args(["sim", "--filter", "none", "--no-plots", "--config"])
        .arg(repo("configs/paper.toml"))
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stdout).contains("OBSTACLE BARRIER BROKEN"));
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn check_config_names_the_bad_key_and_exits_2() {
    let dir = scratch("bad");
    std::fs::create_dir_all(&dir).unwrap_or_else(|e| panic!("{e}"));
    let text = std::fs::read_to_string(repo("configs/paper.toml")).unwrap_or_default();
    let bad = dir.join("bad.toml");
    std::fs::write(&bad, text.replace("mass_kg = 0.938", "mass_kg = -0.938"))
        .unwrap_or_else(|e| panic!("{e}"));
    let o = gecko()
        .arg("check-config")
        .arg(&bad)
        .output()
        .unwrap_or_else(|e| panic!("{e}"));
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("model.mass_kg") && err.contains("bad.toml"),
        "{err}"
    );
    let ok = gecko()
        .arg("check-config")
        .arg(repo("configs/paper.toml"))
        .output()
        .unwrap_or_else(|e| panic!("{e}"));
    assert!(ok.status.success());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn help_lists_the_commands() {
    let o = gecko()
        .arg("--help")
        .output()
        .unwrap_or_else(|e| panic!("{e}"));
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(
        text.contains("sim") && text.contains("check-config"),
        "{text}"
    );
}
