//! `obstacles_file`: obstacles from a CSV or TOML map beside the config, added to the inline
//! ones; every way the file can be wrong is an error naming the map (and the line).

mod common;

use gecko_config::{ConfigError, Scenario};
use gecko_control::Obstacle;

/// A config in `d` that extends paper.toml (one inline obstacle) and names `map`.
fn config(d: &std::path::Path, map: &str) -> std::path::PathBuf {
    common::paper_in(d);
    common::write(
        d,
        "case.toml",
        &format!("extends = \"paper.toml\"\nobstacles_file = \"{map}\"\n"),
    )
}

fn map_error(d: &std::path::Path, map: &str) -> String {
    match Scenario::from_file(config(d, map)) {
        Err(
            e @ (ConfigError::Map { .. } | ConfigError::Invalid { .. } | ConfigError::Parse { .. }),
        ) => e.to_string(),
        other => panic!("{map}: expected a map error, got {other:?}"),
    }
}

#[test]
fn csv_and_toml_maps_add_their_obstacles_after_the_inline_ones() {
    let d = common::scratch("map-ok");
    common::write(
        &d,
        "maps/wall.csv",
        "# two windows\ncentre_y_m,centre_z_m,radius_m\n3.0, 20.0, 0.6\n\n-3,20.5,0.5\n",
    );
    let s = Scenario::from_file(config(&d, "maps/wall.csv")).unwrap_or_else(|e| panic!("{e}"));
    let o = &s.controller.obstacles;
    assert_eq!(o.len(), 3);
    assert_eq!(o[0].centre, [-0.2, 1.0], "the inline obstacle first");
    assert_eq!(
        o[1..],
        [
            Obstacle {
                centre: [3.0, 20.0],
                radius_m: 0.6
            },
            Obstacle {
                centre: [-3.0, 20.5],
                radius_m: 0.5
            },
        ]
    );
    common::write(
        &d,
        "wall.toml",
        "[[obstacles]]\ncentre_m = [3.0, 20.0]\nradius_m = 0.6\n[[obstacles]]\ncentre_m = [-3, 20.5]\nradius_m = 0.5\n",
    );
    let t = Scenario::from_file(config(&d, "wall.toml")).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(t.controller.obstacles, s.controller.obstacles);
}

#[test]
fn a_map_named_in_a_base_is_found_beside_the_base() {
    let d = common::scratch("map-base");
    common::write(
        &d,
        "base/w.csv",
        "centre_y_m,centre_z_m,radius_m\n1,2,0.3\n",
    );
    common::write(
        &d,
        "base/base.toml",
        &common::paper_with(
            "name = \"paper\"",
            "name = \"base\"\nobstacles_file = \"w.csv\"",
        ),
    );
    let child = common::write(&d, "child.toml", "extends = \"base/base.toml\"\n");
    let s = Scenario::from_file(child).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(s.controller.obstacles.len(), 2);
}

#[test]
fn a_bad_map_is_refused_with_the_map_and_the_line() {
    let d = common::scratch("map-bad");
    let cases: &[(&str, &str, &str)] = &[
        (
            "bad-row.csv",
            "centre_y_m,centre_z_m,radius_m\n1,2,0.3\n1,2\n",
            "line 3: 2 fields",
        ),
        (
            "nan.csv",
            "centre_y_m,centre_z_m,radius_m\n1,NaN,0.3\n",
            "line 2: `centre_z_m` = \"NaN\": must be a finite number",
        ),
        (
            "inf.csv",
            "centre_y_m,centre_z_m,radius_m\ninf,1,0.3\n",
            "line 2: `centre_y_m`",
        ),
        (
            "text.csv",
            "centre_y_m,centre_z_m,radius_m\n1,two,0.3\n",
            "line 2: `centre_z_m` = \"two\"",
        ),
        (
            "zero.csv",
            "centre_y_m,centre_z_m,radius_m\n1,2,0.3\n\n1,2,0\n",
            "line 4: `radius_m` = 0: must be > 0",
        ),
        (
            "negative.csv",
            "centre_y_m,centre_z_m,radius_m\n1,2,-1\n",
            "line 2: `radius_m` = -1",
        ),
        (
            "header.csv",
            "x,y,radius\n1,2,0.3\n",
            "line 1: header \"x,y,radius\"",
        ),
        ("empty.csv", "# nothing\n", "empty"),
        (
            "map.txt",
            "centre_y_m,centre_z_m,radius_m\n",
            "must end in .csv or .toml",
        ),
        (
            "radius.toml",
            "[[obstacles]]\ncentre_m = [1, 2]\n\nradius_m = -0.5\n",
            "must be > 0 (line 4",
        ),
        (
            "key.toml",
            "[[obstacles]]\ncentre_m = [1, 2]\nradius = 0.5\n",
            "unknown key `obstacles[0].radius`",
        ),
        (
            "top.toml",
            "extends = \"paper.toml\"\n",
            "unknown key `extends` in an obstacle map",
        ),
    ];
    for (name, text, want) in cases {
        common::write(&d, name, text);
        let e = map_error(&d, name);
        assert!(e.contains(want), "{name}: {e:?} does not say {want:?}");
        assert!(e.contains(name), "{name}: {e:?} does not name the map");
    }
}

#[test]
fn a_missing_oversized_or_non_regular_map_is_refused() {
    let d = common::scratch("map-file");
    let e = map_error(&d, "missing.csv");
    assert!(
        e.contains("missing.csv") && e.contains("cannot read"),
        "{e}"
    );
    std::fs::create_dir_all(d.join("dir.csv")).unwrap_or_else(|e| panic!("{e}"));
    let e = map_error(&d, "dir.csv");
    assert!(e.contains("not a regular file"), "{e}");
    // One byte over the limit: the header and then a comment line that long.
    let mut big = String::from("centre_y_m,centre_z_m,radius_m\n#");
    big.push_str(&"x".repeat(gecko_config::map::MAX_MAP_BYTES as usize - big.len() + 1));
    assert_eq!(big.len() as u64, gecko_config::map::MAX_MAP_BYTES + 1);
    common::write(&d, "big.csv", &big);
    let e = map_error(&d, "big.csv");
    assert!(e.contains("larger than"), "{e}");
    // At the limit it loads.
    big.pop();
    common::write(&d, "big.csv", &big);
    let s = Scenario::from_file(config(&d, "big.csv")).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(s.controller.obstacles.len(), 1);
}

#[test]
fn the_facade_has_1000_obstacles_none_near_the_papers_path() {
    let s = Scenario::from_file(common::configs().join("facade.toml"))
        .unwrap_or_else(|e| panic!("{e}"));
    let paper =
        Scenario::from_file(common::configs().join("paper.toml")).unwrap_or_else(|e| panic!("{e}"));
    let o = &s.controller.obstacles;
    assert_eq!(o.len(), 1000);
    assert_eq!(o[0], paper.controller.obstacles[0]);
    // The paper's path stays in y in [-1, 1], z in [-0.5, 4.5]; the windows 15 m above.
    for w in &o[1..] {
        assert!(w.centre[1] - w.radius_m > 4.5 + 14.5, "{w:?}");
    }
    let rest = Scenario {
        name: paper.name.clone(),
        source: paper.source.clone(),
        controller: gecko_control::ControllerParams {
            obstacles: paper.controller.obstacles.clone(),
            ..s.controller.clone()
        },
        ..s
    };
    assert_eq!(rest, paper, "the facade is paper.toml but for its windows");
}
