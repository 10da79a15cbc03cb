//! `extends`: a config that lists only what differs from its base.

mod common;

use gecko_config::{ConfigError, Scenario};

fn load(p: &std::path::Path) -> Scenario {
    Scenario::from_file(p).unwrap_or_else(|e| panic!("{e}"))
}

#[test]
fn an_empty_extension_is_its_base_but_for_name_and_source() {
    let d = common::scratch("empty");
    let base = load(&common::paper_in(&d));
    let child = load(&common::write(
        &d,
        "child.toml",
        "extends = \"paper.toml\"\n",
    ));
    assert_eq!(child.name, "child", "the name is not inherited");
    assert_eq!(child.source, d.join("child.toml"));
    let child = Scenario {
        name: base.name.clone(),
        source: base.source.clone(),
        ..child
    };
    assert_eq!(child, base);
}

#[test]
fn tables_merge_key_by_key_through_a_chain() {
    let d = common::scratch("chain");
    common::paper_in(&d);
    common::write(
        &d,
        "sub/a.toml",
        "extends = \"../paper.toml\"\n[filter.joint]\nmax_iter = 7\n[sim]\nduration_s = 9.0\n",
    );
    let b = load(&common::write(
        &d,
        "b.toml",
        "extends = \"sub/a.toml\"\nname = \"b\"\n[sim]\nsubsteps = 3\n",
    ));
    assert_eq!(b.name, "b");
    assert_eq!(b.controller.filter.joint_max_iter, 7);
    assert_eq!(b.duration_s, 9.0);
    assert_eq!(b.plant.substeps, 3);
    // Untouched keys of a merged table stay the base's.
    assert_eq!(b.controller.filter.max_speed_m_s, 0.35);
    assert_eq!(b.plant.mu_static, 0.5);
}

#[test]
fn arrays_replace_wholesale_and_an_empty_one_removes_the_obstacles() {
    let d = common::scratch("arrays");
    common::paper_in(&d);
    let none = load(&common::write(
        &d,
        "none.toml",
        "extends = \"paper.toml\"\nobstacles = []\n",
    ));
    assert!(none.controller.obstacles.is_empty());
    let two = load(&common::write(
        &d,
        "two.toml",
        "extends = \"paper.toml\"\n[[obstacles]]\ncentre_m = [1.0, 2.0]\nradius_m = 0.1\n\
         [[obstacles]]\ncentre_m = [3.0, 4.0]\nradius_m = 0.2\n",
    ));
    assert_eq!(two.controller.obstacles.len(), 2);
    assert_eq!(two.controller.obstacles[0].centre, [1.0, 2.0]);
}

#[test]
fn a_trajectory_of_another_kind_replaces_the_base_table() {
    let d = common::scratch("kind");
    common::paper_in(&d);
    let s = load(&common::write(
        &d,
        "line.toml",
        "extends = \"paper.toml\"\n[trajectory]\nkind = \"line\"\nstart_m = [0.0, 0.0]\nvelocity_m_s = [0.1, 0.2]\n",
    ));
    assert!(matches!(
        s.controller.trajectory,
        gecko_control::Trajectory::Line { .. }
    ));
    // The same kind merges: only the climb changes.
    let s = load(&common::write(
        &d,
        "climb.toml",
        "extends = \"paper.toml\"\n[trajectory]\nclimb_m_s = 0.1\n",
    ));
    match s.controller.trajectory {
        gecko_control::Trajectory::Paper {
            climb_m_s,
            amplitude_m,
            ..
        } => {
            assert_eq!((climb_m_s, amplitude_m), (0.1, 0.2));
        }
        t => panic!("{t:?}"),
    }
}

#[test]
fn a_cycle_is_an_error_naming_the_files() {
    let d = common::scratch("cycle");
    common::write(&d, "a.toml", "extends = \"b.toml\"\n");
    common::write(&d, "b.toml", "extends = \"a.toml\"\n");
    let err = Scenario::from_file(d.join("a.toml"))
        .err()
        .unwrap_or_else(|| panic!("loaded"));
    assert!(matches!(err, ConfigError::Cycle { .. }), "{err}");
    let msg = err.to_string();
    assert!(
        msg.contains("a.toml") && msg.contains("b.toml") && msg.contains("cycle"),
        "{msg}"
    );
    let err = Scenario::from_file(common::write(&d, "self.toml", "extends = \"self.toml\"\n"))
        .err()
        .unwrap_or_else(|| panic!("loaded"));
    assert!(matches!(err, ConfigError::Cycle { .. }), "{err}");
}

#[test]
fn a_missing_base_is_an_error_naming_both_files() {
    let d = common::scratch("missing");
    let err = Scenario::from_file(common::write(&d, "x.toml", "extends = \"gone.toml\"\n"))
        .err()
        .unwrap_or_else(|| panic!("loaded"));
    assert!(matches!(err, ConfigError::Base { .. }), "{err}");
    let msg = err.to_string();
    assert!(msg.contains("x.toml") && msg.contains("gone.toml"), "{msg}");
}

#[test]
fn a_bad_value_in_a_base_names_the_key_and_the_file_it_is_written_in() {
    let d = common::scratch("origin");
    common::write(
        &d,
        "base.toml",
        &common::paper_with("k3 = 10.0", "k3 = -1.0"),
    );
    let err = Scenario::from_file(common::write(&d, "top.toml", "extends = \"base.toml\"\n"))
        .err()
        .unwrap_or_else(|| panic!("loaded"));
    let msg = err.to_string();
    assert!(
        msg.contains("top.toml") && msg.contains("controller.k3"),
        "{msg}"
    );
    assert!(msg.contains("base.toml"), "{msg}");
    // base.toml is paper.toml with k3 changed: the error has paper.toml's line of k3.
    let paper = std::fs::read_to_string(common::configs().join("paper.toml")).unwrap_or_default();
    let line = paper
        .lines()
        .position(|l| l.starts_with("k3 ="))
        .map_or(0, |i| i + 1);
    assert!(msg.contains(&format!("line {line} of ")), "{msg}");
}

#[test]
fn unknown_keys_in_an_extending_file_are_errors() {
    let d = common::scratch("unknown");
    common::paper_in(&d);
    for (text, key) in [
        ("[model]\nmass_g = 938\n", "model.mass_g"),
        ("[filter.joint]\nmax_iters = 3\n", "filter.joint.max_iters"),
        ("colour = \"green\"\n", "colour"),
    ] {
        let f = common::write(&d, "u.toml", &format!("extends = \"paper.toml\"\n{text}"));
        let msg = Scenario::from_file(&f)
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(
            msg.contains(key) && msg.contains("u.toml"),
            "{text:?}: {msg:?}"
        );
    }
}

#[test]
fn a_relative_signing_key_is_resolved_against_the_file_that_names_it() {
    let d = common::scratch("key");
    let hil_udp = common::configs().join("hil-udp.toml");
    let hil = format!(
        "extends = {:?}\n\n[mavlink]\nsigning_key_file = \"hil.key\"\n",
        hil_udp.display().to_string()
    );
    common::write(&d, "base/hil.toml", &hil);
    let s = load(&common::write(
        &d,
        "top.toml",
        "extends = \"base/hil.toml\"\n",
    ));
    let m = s.mavlink.unwrap_or_else(|| panic!("no [mavlink]"));
    assert_eq!(m.signing_key_file, Some(d.join("base").join("hil.key")));
}

#[test]
fn a_file_choosing_unsigned_overrides_its_signed_base_and_the_other_way_round() {
    let d = common::scratch("unsigned-over-signed");
    let hil_udp = common::configs().join("hil-udp.toml");
    let base = hil_udp.display().to_string();
    // hil-udp.toml signs; a test config extending it runs unsigned by saying so.
    let unsigned = load(&common::write(
        &d,
        "unsigned.toml",
        &format!("extends = {base:?}\n\n[mavlink]\ninsecure_unsigned = true\n"),
    ));
    let m = unsigned.mavlink.unwrap_or_else(|| panic!("no [mavlink]"));
    assert_eq!((m.signing_key_file, m.insecure_unsigned), (None, true));
    // And a file signing over an unsigned base signs.
    common::write(
        &d,
        "base.toml",
        &format!("extends = {base:?}\n\n[mavlink]\ninsecure_unsigned = true\n"),
    );
    let signed = load(&common::write(
        &d,
        "signed.toml",
        "extends = \"base.toml\"\n\n[mavlink]\nsigning_key_file = \"k\"\n",
    ));
    let m = signed.mavlink.unwrap_or_else(|| panic!("no [mavlink]"));
    assert_eq!(
        (m.signing_key_file.clone(), m.insecure_unsigned),
        (Some(d.join("k")), false)
    );
    assert_eq!(m.signing_state_dir(), Some(d.clone()));
}
