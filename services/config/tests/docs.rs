//! docs/config.md is the schema's own text: regenerated here, and compared.

use std::path::PathBuf;

#[test]
fn docs_config_md_is_generated_from_the_schema() {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../docs/config.md");
    let generated = gecko_config::markdown();
    if std::env::var_os("GECKO_BLESS").is_some() {
        std::fs::write(&path, &generated).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        return;
    }
    let on_disk = std::fs::read_to_string(&path).unwrap_or_default();
    assert!(
        on_disk == generated,
        "{} is not what the schema generates; regenerate it with \
         `GECKO_BLESS=1 cargo test -p gecko-config --test docs` and commit it",
        path.display()
    );
}

#[test]
fn the_docs_list_every_key_of_every_section() {
    let md = gecko_config::markdown();
    for s in gecko_config::sections::ALL {
        if !s.name.is_empty() {
            let title = format!("## `{}`", s.header());
            assert!(md.contains(&title), "{title}");
        }
        for k in s.keys {
            assert!(
                md.contains(&format!("| `{}` |", k.key)),
                "{}.{}",
                s.name,
                k.key
            );
        }
    }
    for p in gecko_config::PAIRS {
        assert!(md.contains(&p.rule.replace('|', "\\|")), "{}", p.rule);
    }
}

#[test]
fn the_waypoint_limit_in_the_docs_is_the_controls() {
    let max = gecko_control::trajectory::MAX_WAYPOINTS;
    let spec = gecko_config::sections::TRAJECTORY_WAYPOINTS.key("points_m");
    let meaning = spec.map(|k| k.meaning).unwrap_or_default();
    assert!(meaning.contains(&format!("2 to {max} points")), "{meaning}");
}

#[test]
fn every_default_is_in_its_own_range() {
    use gecko_config::schema::Default as D;
    for s in gecko_config::sections::ALL {
        for k in s.keys {
            let ok = match k.default {
                D::Float(v) => k.range.contains(v),
                D::Int(v) => k.range.contains(v as f64),
                D::Floats(v) => v.iter().all(|x| k.range.contains(*x)),
                D::Required | D::Absent | D::Bool(_) | D::Text(_) | D::Empty => true,
            };
            assert!(
                ok,
                "{}.{}: default {} outside {}",
                s.name, k.key, k.default, k.range
            );
        }
    }
}
