//! The reader: the only code that looks at raw TOML values. It refuses unknown keys, wrong
//! types and missing required keys, fills in defaults and checks each value's range, all
//! from the key's [`KeySpec`]; what it hands back are plain numbers, still in the units the
//! key names. Its errors name the file, the key and the line it is written on.

use std::fmt;
use std::path::{Path, PathBuf};

use toml::{Table, Value};

use crate::extends::Origins;
use crate::schema::{Default, KeySpec, Range, SectionSpec};
use crate::ConfigError;

/// The file being loaded and where each of its values came from; makes the errors.
pub(crate) struct Checker<'a> {
    /// The file being loaded (the one that may extend others).
    pub file: &'a Path,
    /// Which file gave each key.
    pub origins: &'a Origins,
}

impl Checker<'_> {
    /// Where `key` is written: ` (line 12)`, ` (line 12 of base.toml)` for a base's value,
    /// ` (from base.toml)` if the line is unknown, `""` for a default.
    fn location(&self, key: &str) -> String {
        let Some(from) = self.origins.of(key) else {
            return String::new();
        };
        match (self.origins.line_of(key), from == self.file) {
            (Some(l), true) => format!(" (line {l})"),
            (Some(l), false) => format!(" (line {l} of {})", from.display()),
            (None, true) => String::new(),
            (None, false) => format!(" (from {})", from.display()),
        }
    }

    /// An [`ConfigError::Invalid`] for `key`; the reason ends with where the value is written.
    pub fn fail(&self, key: &str, value: impl fmt::Display, reason: &str) -> ConfigError {
        ConfigError::Invalid {
            file: self.file.to_path_buf(),
            key: key.to_string(),
            value: value.to_string(),
            reason: format!("{reason}{}", self.location(key)),
        }
    }

    /// A [`ConfigError::Parse`] about `key` (a type, a missing key, an unknown key); the
    /// message ends with where the key is written.
    pub fn parse(&self, key: &str, message: String) -> ConfigError {
        ConfigError::Parse {
            file: self.file.to_path_buf(),
            message: format!("{message}{}", self.location(key)),
        }
    }

    /// The directory that relative paths in `key`'s value are resolved against: that of the
    /// file that gave it.
    pub fn dir_of(&self, key: &str) -> PathBuf {
        let file = self.origins.of(key).unwrap_or(self.file);
        file.parent().unwrap_or(Path::new(".")).to_path_buf()
    }
}

/// One table of the file opened against its [`SectionSpec`]; its getters return checked
/// values or the default.
pub(crate) struct Section<'a> {
    c: &'a Checker<'a>,
    /// The dotted path of the table in errors (`obstacles[1]`).
    path: String,
    table: Option<&'a Table>,
    spec: &'static SectionSpec,
}

fn type_name(v: &Value) -> &'static str {
    match v {
        Value::String(_) => "a string",
        Value::Integer(_) => "an integer",
        Value::Float(_) => "a float",
        Value::Boolean(_) => "a bool",
        Value::Datetime(_) => "a date",
        Value::Array(_) => "an array",
        Value::Table(_) => "a table",
    }
}

impl<'a> Section<'a> {
    /// Opens `table` (the section's table, or `None` if the file has none) as `spec`.
    /// Refuses a missing required table and keys the spec does not list; `children` are the
    /// names of sub-tables that are sections of their own, `extra` keys read by someone else
    /// (`kind` of `[trajectory]`).
    pub fn open(
        c: &'a Checker<'a>,
        path: String,
        table: Option<&'a Table>,
        spec: &'static SectionSpec,
        extra: &[&str],
    ) -> Result<Self, ConfigError> {
        if table.is_none() && spec.required {
            return Err(c.parse(&path, format!("missing table `[{path}]`")));
        }
        if let Some(t) = table {
            let children = crate::sections::children(spec.name);
            for key in t.keys() {
                let known = spec.key(key).is_some()
                    || extra.contains(&key.as_str())
                    || children.iter().any(|c| c == key);
                if !known {
                    let mut expected: Vec<&str> = spec.keys.iter().map(|k| k.key).collect();
                    expected.extend(extra.iter().copied());
                    expected.extend(children.iter().copied());
                    return Err(c.parse(
                        &join(&path, key),
                        format!(
                            "unknown key `{}` (expected one of {})",
                            join(&path, key),
                            expected
                                .iter()
                                .map(|k| format!("`{k}`"))
                                .collect::<Vec<_>>()
                                .join(", ")
                        ),
                    ));
                }
            }
        }
        Ok(Section {
            c,
            path,
            table,
            spec,
        })
    }

    /// The dotted key of `key` in this section.
    pub fn dotted(&self, key: &str) -> String {
        join(&self.path, key)
    }

    fn spec_of(&self, key: &str) -> Result<&'static KeySpec, ConfigError> {
        self.spec
            .key(key)
            .ok_or_else(|| ConfigError::Schema(self.dotted(key)))
    }

    /// The value the file gives `key`, if any.
    fn given(&self, key: &str) -> Option<&'a Value> {
        self.table.and_then(|t| t.get(key))
    }

    fn wrong_type(&self, key: &str, v: &Value, expected: &str) -> ConfigError {
        self.c.parse(
            &self.dotted(key),
            format!(
                "`{}`: expected {expected}, found {} ({v})",
                self.dotted(key),
                type_name(v)
            ),
        )
    }

    fn missing(&self, key: &str) -> ConfigError {
        self.c
            .parse(&self.path, format!("missing key `{}`", self.dotted(key)))
    }

    fn check(&self, key: &str, spec: &KeySpec, v: f64) -> Result<f64, ConfigError> {
        if !v.is_finite() {
            return Err(self.c.fail(key, v, "must be a finite number"));
        }
        if !spec.range.contains(v) {
            return Err(self.c.fail(key, v, &spec.range.must()));
        }
        Ok(v)
    }

    fn number(&self, key: &str, v: &Value) -> Result<f64, ConfigError> {
        match v {
            Value::Float(x) => Ok(*x),
            Value::Integer(i) => Ok(*i as f64),
            _ => Err(self.wrong_type(key, v, "a number")),
        }
    }

    /// An optional number: `None` if absent and the default is [`Default::Absent`].
    pub fn opt_f64(&self, key: &str) -> Result<Option<f64>, ConfigError> {
        let spec = self.spec_of(key)?;
        let v = match (self.given(key), spec.default) {
            (Some(v), _) => self.number(key, v)?,
            (None, Default::Float(d)) => d,
            (None, Default::Absent) => return Ok(None),
            (None, _) => return Err(self.missing(key)),
        };
        self.check(&self.dotted(key), spec, v).map(Some)
    }

    /// A number.
    pub fn f64(&self, key: &str) -> Result<f64, ConfigError> {
        self.opt_f64(key)?.ok_or_else(|| self.missing(key))
    }

    /// An optional integer, range-checked.
    pub fn opt_int(&self, key: &str) -> Result<Option<i64>, ConfigError> {
        let spec = self.spec_of(key)?;
        let v = match (self.given(key), spec.default) {
            (Some(Value::Integer(i)), _) => *i,
            (Some(v), _) => return Err(self.wrong_type(key, v, "an integer")),
            (None, Default::Int(d)) => d,
            (None, Default::Absent) => return Ok(None),
            (None, _) => return Err(self.missing(key)),
        };
        let dotted = self.dotted(key);
        if !spec.range.contains(v as f64) {
            return Err(self.c.fail(&dotted, v, &spec.range.must()));
        }
        Ok(Some(v))
    }

    /// An integer that fits `T` (the range in the table keeps it so).
    pub fn int<T: TryFrom<i64>>(&self, key: &str) -> Result<T, ConfigError> {
        let v = self.opt_int(key)?.ok_or_else(|| self.missing(key))?;
        self.fit(key, v)
    }

    /// An optional integer that fits `T`.
    pub fn opt_int_as<T: TryFrom<i64>>(&self, key: &str) -> Result<Option<T>, ConfigError> {
        self.opt_int(key)?.map(|v| self.fit(key, v)).transpose()
    }

    fn fit<T: TryFrom<i64>>(&self, key: &str, v: i64) -> Result<T, ConfigError> {
        T::try_from(v).map_err(|_| self.c.fail(&self.dotted(key), v, "too large"))
    }

    /// A bool.
    pub fn bool(&self, key: &str) -> Result<bool, ConfigError> {
        let spec = self.spec_of(key)?;
        match (self.given(key), spec.default) {
            (Some(Value::Boolean(b)), _) => Ok(*b),
            (Some(v), _) => Err(self.wrong_type(key, v, "true or false")),
            (None, Default::Bool(d)) => Ok(d),
            (None, _) => Err(self.missing(key)),
        }
    }

    /// An optional string; a [`Range::OneOf`] is checked.
    pub fn opt_str(&self, key: &str) -> Result<Option<&'a str>, ConfigError> {
        let spec = self.spec_of(key)?;
        let s = match (self.given(key), spec.default) {
            (Some(Value::String(s)), _) => s.as_str(),
            (Some(v), _) => return Err(self.wrong_type(key, v, "a string")),
            (None, Default::Text(d)) => d,
            (None, Default::Absent) => return Ok(None),
            (None, _) => return Err(self.missing(key)),
        };
        if let Range::OneOf(names) = spec.range {
            if !names.contains(&s) {
                return Err(self
                    .c
                    .fail(&self.dotted(key), format!("{s:?}"), &spec.range.must()));
            }
        }
        Ok(Some(s))
    }

    /// A string.
    pub fn str(&self, key: &str) -> Result<&'a str, ConfigError> {
        self.opt_str(key)?.ok_or_else(|| self.missing(key))
    }

    /// An array of `N` numbers, each range-checked (errors name `key[i]`).
    pub fn f64s<const N: usize>(&self, key: &str) -> Result<[f64; N], ConfigError> {
        let spec = self.spec_of(key)?;
        let mut out = [0.0; N];
        match (self.given(key), spec.default) {
            (Some(v @ Value::Array(items)), _) => {
                if items.len() != N {
                    return Err(self.wrong_type(key, v, &format!("an array of {N} numbers")));
                }
                for (o, item) in out.iter_mut().zip(items) {
                    *o = self.number(key, item)?;
                }
            }
            (Some(v), _) => {
                return Err(self.wrong_type(key, v, &format!("an array of {N} numbers")))
            }
            (None, Default::Floats(d)) if d.len() == N => out.copy_from_slice(d),
            (None, _) => return Err(self.missing(key)),
        }
        let dotted = self.dotted(key);
        for (i, x) in out.iter().enumerate() {
            self.check(&format!("{dotted}[{i}]"), spec, *x)?;
        }
        Ok(out)
    }

    /// An array of strings ([`Default::Empty`]: none when the file leaves it out).
    pub fn strs(&self, key: &str) -> Result<Vec<&'a str>, ConfigError> {
        let spec = self.spec_of(key)?;
        let items = match (self.given(key), spec.default) {
            (Some(Value::Array(items)), _) => items,
            (Some(v), _) => return Err(self.wrong_type(key, v, "an array of strings")),
            (None, Default::Empty) => return Ok(Vec::new()),
            (None, _) => return Err(self.missing(key)),
        };
        items
            .iter()
            .map(|item| match item {
                Value::String(s) => Ok(s.as_str()),
                v => Err(self.wrong_type(key, v, "an array of strings")),
            })
            .collect()
    }

    /// An array of `[y, z]` points, each coordinate range-checked (errors name `key[i][j]`).
    pub fn points(&self, key: &str) -> Result<Vec<[f64; 2]>, ConfigError> {
        let spec = self.spec_of(key)?;
        let items = match self.given(key) {
            Some(Value::Array(items)) => items,
            Some(v) => return Err(self.wrong_type(key, v, "an array of [y, z] points")),
            None => return Err(self.missing(key)),
        };
        let dotted = self.dotted(key);
        let mut out = Vec::with_capacity(items.len());
        for (i, item) in items.iter().enumerate() {
            let pair = match item {
                Value::Array(p) if p.len() == 2 => p,
                v => return Err(self.wrong_type(key, v, "[y, z] points")),
            };
            let y = self.number(key, &pair[0])?;
            let z = self.number(key, &pair[1])?;
            for (j, x) in [y, z].into_iter().enumerate() {
                self.check(&format!("{dotted}[{i}][{j}]"), spec, x)?;
            }
            out.push([y, z]);
        }
        Ok(out)
    }
}

/// `a.b` (or `b` at the top level).
pub(crate) fn join(path: &str, key: &str) -> String {
    if path.is_empty() {
        key.to_string()
    } else {
        format!("{path}.{key}")
    }
}

/// The sub-table `name` of `t`, refusing a non-table value.
pub(crate) fn sub_table<'a>(
    c: &Checker<'_>,
    t: &'a Table,
    path: &str,
    name: &str,
) -> Result<Option<&'a Table>, ConfigError> {
    match t.get(name) {
        None => Ok(None),
        Some(Value::Table(s)) => Ok(Some(s)),
        Some(v) => Err(c.parse(
            &join(path, name),
            format!(
                "`{}`: expected a table, found {}",
                join(path, name),
                type_name(v)
            ),
        )),
    }
}

/// The array of tables `name` of `t` (empty if absent).
pub(crate) fn table_array<'a>(
    c: &Checker<'_>,
    t: &'a Table,
    name: &str,
) -> Result<Vec<&'a Table>, ConfigError> {
    match t.get(name) {
        None => Ok(Vec::new()),
        Some(Value::Array(items)) => items
            .iter()
            .enumerate()
            .map(|(i, v)| match v {
                Value::Table(t) => Ok(t),
                v => Err(c.parse(
                    &format!("{name}[{i}]"),
                    format!("`{name}[{i}]`: expected a table, found {}", type_name(v)),
                )),
            })
            .collect(),
        Some(v) => Err(c.parse(
            name,
            format!(
                "`{name}`: expected an array of tables, found {}",
                type_name(v)
            ),
        )),
    }
}
