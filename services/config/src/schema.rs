//! The schema's vocabulary: what a key is ([`KeySpec`]) and what a section is
//! ([`SectionSpec`]). The tables themselves are in `sections.rs` and `mavlink.rs`; `read.rs`
//! takes values out of a parsed file by them.

use std::fmt;

/// The TOML type of a key's value.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    /// A number (an integer is taken as a float).
    Float,
    /// An integer.
    Int,
    /// `true` or `false`.
    Bool,
    /// A string.
    Text,
    /// An array of exactly this many numbers; the range applies to each.
    Floats(usize),
    /// An array of `[y, z]` points.
    Points,
    /// An array of strings (any number, none included).
    Texts,
}

impl fmt::Display for Kind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Kind::Float => write!(f, "float"),
            Kind::Int => write!(f, "integer"),
            Kind::Bool => write!(f, "bool"),
            Kind::Text => write!(f, "string"),
            Kind::Floats(n) => write!(f, "[float; {n}]"),
            Kind::Points => write!(f, "[[y, z], ...]"),
            Kind::Texts => write!(f, "[string, ...]"),
        }
    }
}

/// A key's value when the file does not give it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Default {
    /// The key must be given.
    Required,
    /// Optional with no value: the loader says what its absence means (see the meaning).
    Absent,
    /// A number.
    Float(f64),
    /// An integer.
    Int(i64),
    /// A bool.
    Bool(bool),
    /// A string.
    Text(&'static str),
    /// An array of numbers.
    Floats(&'static [f64]),
    /// An empty array (of strings).
    Empty,
}

impl fmt::Display for Default {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Default::Required => write!(f, "required"),
            Default::Absent => write!(f, "none"),
            Default::Float(x) => write!(f, "{x}"),
            Default::Int(i) => write!(f, "{i}"),
            Default::Bool(b) => write!(f, "{b}"),
            Default::Text(s) => write!(f, "{s:?}"),
            Default::Empty => write!(f, "[]"),
            Default::Floats(v) => {
                let items: Vec<String> = v.iter().map(|x| x.to_string()).collect();
                write!(f, "[{}]", items.join(", "))
            }
        }
    }
}

/// The values a key accepts (numbers must also be finite). Limits that depend on another key
/// are not ranges: they are the checks in `checks.rs`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Range {
    /// Any finite number, any bool, any string.
    Any,
    /// > 0.
    Positive,
    /// >= 0.
    NonNegative,
    /// > the bound.
    Above(f64),
    /// (lo, hi).
    Open(f64, f64),
    /// [lo, hi].
    Closed(f64, f64),
    /// [lo, hi).
    ClosedOpen(f64, f64),
    /// (lo, hi].
    OpenClosed(f64, f64),
    /// An integer in [lo, hi].
    Ints(i64, i64),
    /// An integer >= lo (and small enough for the field it fills).
    IntsFrom(i64),
    /// One of these strings.
    OneOf(&'static [&'static str]),
    /// A string whose syntax the loader checks; the text says which.
    Syntax(&'static str),
}

impl Range {
    /// Whether `v` is in the range (numeric ranges only; others accept every number).
    pub fn contains(&self, v: f64) -> bool {
        match *self {
            Range::Positive => v > 0.0,
            Range::NonNegative => v >= 0.0,
            Range::Above(lo) => v > lo,
            Range::Open(lo, hi) => v > lo && v < hi,
            Range::Closed(lo, hi) => v >= lo && v <= hi,
            Range::ClosedOpen(lo, hi) => v >= lo && v < hi,
            Range::OpenClosed(lo, hi) => v > lo && v <= hi,
            Range::Ints(lo, hi) => v >= lo as f64 && v <= hi as f64,
            Range::IntsFrom(lo) => v >= lo as f64,
            Range::Any | Range::OneOf(_) | Range::Syntax(_) => true,
        }
    }
}

impl Range {
    /// The error's reason for a value outside the range.
    pub fn must(&self) -> String {
        match self {
            Range::Positive | Range::NonNegative | Range::Above(_) | Range::IntsFrom(_) => {
                format!("must be {self}")
            }
            Range::OneOf(_) => format!("must be one of {self}"),
            _ => format!("must be in {self}"),
        }
    }
}

impl fmt::Display for Range {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Range::Any => write!(f, "any"),
            Range::Positive => write!(f, "> 0"),
            Range::NonNegative => write!(f, ">= 0"),
            Range::Above(lo) => write!(f, "> {lo}"),
            Range::Open(lo, hi) => write!(f, "({lo}, {hi})"),
            Range::Closed(lo, hi) => write!(f, "[{lo}, {hi}]"),
            Range::ClosedOpen(lo, hi) => write!(f, "[{lo}, {hi})"),
            Range::OpenClosed(lo, hi) => write!(f, "({lo}, {hi}]"),
            Range::Ints(lo, hi) => write!(f, "{lo}..={hi}"),
            Range::IntsFrom(lo) => write!(f, ">= {lo}"),
            Range::OneOf(names) => {
                let quoted: Vec<String> = names.iter().map(|n| format!("{n:?}")).collect();
                write!(f, "{}", quoted.join(", "))
            }
            Range::Syntax(s) => write!(f, "{s}"),
        }
    }
}

/// One key of a section: everything a reader, the loader and the docs need to know about it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KeySpec {
    /// The key, as written in the file.
    pub key: &'static str,
    /// Its type.
    pub kind: Kind,
    /// Its unit (`""`: none); the key's name ends in it.
    pub unit: &'static str,
    /// Its value when the file leaves it out.
    pub default: Default,
    /// The values it accepts.
    pub range: Range,
    /// What it does, in a sentence or two.
    pub meaning: &'static str,
}

/// A [`KeySpec`], in one line (the schema's tables are long).
pub(crate) const fn k(
    key: &'static str,
    kind: Kind,
    unit: &'static str,
    default: Default,
    range: Range,
    meaning: &'static str,
) -> KeySpec {
    KeySpec {
        key,
        kind,
        unit,
        default,
        range,
        meaning,
    }
}

/// One table of the file (or one kind of `[trajectory]`, or the element of an array of
/// tables).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SectionSpec {
    /// The dotted table name (`""` for the top level, `filter.joint`, `obstacles`).
    pub name: &'static str,
    /// For a table whose keys depend on its `kind`: the kind these keys are for.
    pub variant: Option<&'static str>,
    /// The file must have this table.
    pub required: bool,
    /// An array of tables (`[[obstacles]]`).
    pub array: bool,
    /// What the table is for.
    pub meaning: &'static str,
    /// Its keys.
    pub keys: &'static [KeySpec],
}

impl SectionSpec {
    /// The spec of `key`, if this section has it.
    pub fn key(&self, key: &str) -> Option<&'static KeySpec> {
        self.keys.iter().find(|k| k.key == key)
    }

    /// How the section is written in a file: `[model]`, `[[obstacles]]`, `[trajectory] kind = "line"`.
    pub fn header(&self) -> String {
        match (self.name, self.array, self.variant) {
            ("", _, _) => "top level".to_string(),
            (n, true, _) => format!("[[{n}]]"),
            (n, false, Some(v)) => format!("[{n}] kind = {v:?}"),
            (n, false, None) => format!("[{n}]"),
        }
    }
}
