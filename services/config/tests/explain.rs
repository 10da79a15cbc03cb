//! `gecko check-config FILE --explain`: every key of every section, with the file's value.

mod common;

#[test]
fn explain_lists_every_key_with_the_files_value_and_where_it_comes_from() {
    let d = common::scratch("explain");
    common::paper_in(&d);
    let f = common::write(
        &d,
        "x.toml",
        "extends = \"paper.toml\"\nname = \"x\"\n[sim]\nduration_s = 7.5\n",
    );
    let text = gecko_config::explain(&f).unwrap_or_else(|e| panic!("{e}"));
    for s in gecko_config::sections::ALL {
        assert!(text.contains(&s.header()), "{}", s.header());
        for k in s.keys {
            if !s.array {
                let key = if s.name.is_empty() {
                    k.key.to_string()
                } else {
                    format!("{}.{}", s.name, k.key)
                };
                assert!(
                    text.contains(&format!("  {key} = ")),
                    "{key} missing:\n{text}"
                );
            }
        }
    }
    // The file's own value, a base's with its file, a default, an obstacle of the base.
    assert!(text.contains("  sim.duration_s = 7.5\n"), "{text}");
    assert!(text.contains("  model.mass_kg = 0.938  (from "), "{text}");
    assert!(
        text.contains("  sim.max_speed_m_s = (default: 20)"),
        "{text}"
    );
    assert!(
        text.contains("  obstacles[0].radius_m = 0.5  (from "),
        "{text}"
    );
    assert!(text.contains("Keys checked together:"), "{text}");
}

#[test]
fn explain_of_a_missing_file_is_a_read_error() {
    let err = gecko_config::explain(std::path::Path::new("no/such.toml")).err();
    assert!(
        matches!(err, Some(gecko_config::ConfigError::Read { .. })),
        "{err:?}"
    );
}
