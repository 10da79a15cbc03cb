//! `obstacles_file = "..."`: obstacles from a map file beside the config, TOML (`[[obstacles]]`
//! tables with the inline keys, `centre_m = [y_c, z_c]` and `radius_m`) or CSV (a header
//! `centre_y_m,centre_z_m,radius_m`, then one obstacle a line). The path is relative to the
//! directory of the config that names it. The file must be a regular file of at most
//! [`MAX_MAP_BYTES`]; every row is checked (finite numbers, radius > 0) and an error names
//! the map, the row and its line.

use std::io::Read;
use std::path::Path;

use gecko_control::Obstacle;

use crate::extends::{self, Origins};
use crate::read::{table_array, Checker, Section};
use crate::sections::OBSTACLE;
use crate::ConfigError;

/// The largest map file read \[bytes\] (16 MiB: about 400,000 CSV rows).
pub const MAX_MAP_BYTES: u64 = 16 << 20;

/// The CSV header, the inline keys' names with `centre_m` split into its two coordinates
/// on the wall (y sideways, z up; x is the wall's normal).
pub const CSV_HEADER: [&str; 3] = ["centre_y_m", "centre_z_m", "radius_m"];

fn error(file: &Path, map: &Path, reason: impl Into<String>) -> ConfigError {
    ConfigError::Map {
        file: file.to_path_buf(),
        map: map.to_path_buf(),
        reason: reason.into(),
    }
}

/// Reads the map at `map` (already resolved), named by the config `file`.
pub(crate) fn read(file: &Path, map: &Path) -> Result<Vec<Obstacle>, ConfigError> {
    let io = |e: std::io::Error| error(file, map, format!("cannot read: {e}"));
    let meta = std::fs::metadata(map).map_err(io)?;
    if !meta.is_file() {
        return Err(error(file, map, "not a regular file"));
    }
    let handle = std::fs::File::open(map).map_err(io)?;
    let mut bytes = Vec::new();
    handle
        .take(MAX_MAP_BYTES + 1)
        .read_to_end(&mut bytes)
        .map_err(io)?;
    if bytes.len() as u64 > MAX_MAP_BYTES {
        return Err(error(
            file,
            map,
            format!("larger than {MAX_MAP_BYTES} bytes (16 MiB)"),
        ));
    }
    let text = String::from_utf8(bytes).map_err(|e| {
        error(
            file,
            map,
            format!("not UTF-8 text (at byte {})", e.utf8_error().valid_up_to()),
        )
    })?;
    match map.extension().and_then(|e| e.to_str()) {
        Some("csv") => csv(file, map, &text),
        Some("toml") => toml(map, &text),
        _ => Err(error(file, map, "must end in .csv or .toml")),
    }
}

/// The CSV form: a header line, then `y, z, r` a line; blank lines and lines starting with
/// `#` are skipped.
fn csv(file: &Path, map: &Path, text: &str) -> Result<Vec<Obstacle>, ConfigError> {
    let mut lines = text
        .lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty() && !l.starts_with('#'));
    let header_want = CSV_HEADER.join(",");
    match lines.next() {
        Some((_, h)) if h.split(',').map(str::trim).eq(CSV_HEADER) => {}
        Some((n, h)) => {
            return Err(error(
                file,
                map,
                format!("line {n}: header {h:?}, expected {header_want:?}"),
            ))
        }
        None => {
            return Err(error(
                file,
                map,
                format!("empty: expected the header {header_want:?}"),
            ))
        }
    }
    let mut out = Vec::new();
    for (n, line) in lines {
        let fields: Vec<&str> = line.split(',').map(str::trim).collect();
        let [y, z, r] = fields.as_slice() else {
            return Err(error(
                file,
                map,
                format!(
                    "line {n}: {} fields, expected 3 ({header_want})",
                    fields.len()
                ),
            ));
        };
        let mut v = [0.0; 3];
        for ((o, s), name) in v.iter_mut().zip([y, z, r]).zip(CSV_HEADER) {
            *o = s
                .parse::<f64>()
                .ok()
                .filter(|x| x.is_finite())
                .ok_or_else(|| {
                    error(
                        file,
                        map,
                        format!("line {n}: `{name}` = {s:?}: must be a finite number"),
                    )
                })?;
        }
        if v[2] <= 0.0 {
            return Err(error(
                file,
                map,
                format!("line {n}: `radius_m` = {}: must be > 0", v[2]),
            ));
        }
        out.push(Obstacle {
            centre: [v[0], v[1]],
            radius_m: v[2],
        });
    }
    Ok(out)
}

/// The TOML form: only `[[obstacles]]` tables, each read like an inline one (the errors name
/// the map, `obstacles[i].key` and its line).
fn toml(map: &Path, text: &str) -> Result<Vec<Obstacle>, ConfigError> {
    let table = extends::parse(text, map)?;
    if let Some(k) = table.keys().find(|k| *k != OBSTACLE.name) {
        return Err(ConfigError::Parse {
            file: map.to_path_buf(),
            message: format!(
                "unknown key `{k}` in an obstacle map (expected only `[[obstacles]]`)"
            ),
        });
    }
    let origins = Origins::of_file(text, &table, map);
    let c = Checker {
        file: map,
        origins: &origins,
    };
    let mut out = Vec::new();
    for (i, t) in table_array(&c, &table, OBSTACLE.name)?
        .into_iter()
        .enumerate()
    {
        let o = Section::open(&c, format!("obstacles[{i}]"), Some(t), &OBSTACLE, &[])?;
        out.push(Obstacle {
            centre: o.f64s("centre_m")?,
            radius_m: o.f64("radius_m")?,
        });
    }
    Ok(out)
}
