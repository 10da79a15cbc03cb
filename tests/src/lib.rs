//! Test-only crate: see the files beside it.
