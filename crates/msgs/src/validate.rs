//! Semantic checks run on every decoded message, so a node never acts on a NaN, an
//! impossible frame size or a posterior with a negative variance.

use std::fmt;

/// Why a message that decoded cleanly is still unusable.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct InvalidField {
    /// Dotted path of the offending field, e.g. `state.u_frac`.
    pub field: String,
    pub reason: String,
}

impl fmt::Display for InvalidField {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "field `{}`: {}", self.field, self.reason)
    }
}

impl std::error::Error for InvalidField {}

impl InvalidField {
    pub fn new(field: impl Into<String>, reason: impl Into<String>) -> Self {
        Self {
            field: field.into(),
            reason: reason.into(),
        }
    }

    /// Prefixes the field path, used when a nested struct's check fails.
    pub fn within(mut self, parent: &str) -> Self {
        self.field = format!("{parent}.{}", self.field);
        self
    }
}

/// A message or part of one whose values can be checked after decoding.
pub trait Validate {
    fn validate(&self) -> Result<(), InvalidField>;
}

/// Fails unless `value` is a finite number.
pub fn finite(field: &str, value: f64) -> Result<(), InvalidField> {
    if value.is_finite() {
        Ok(())
    } else {
        Err(InvalidField::new(
            field,
            format!("must be finite, got {value}"),
        ))
    }
}

/// Fails unless every element of `values` is finite; names the index that is not.
pub fn all_finite(field: &str, values: &[f64]) -> Result<(), InvalidField> {
    for (i, v) in values.iter().enumerate() {
        finite(&format!("{field}[{i}]"), *v)?;
    }
    Ok(())
}

/// Fails unless `len` is within `min..=max`; bounds what a peer can make us allocate or loop over.
pub fn length_within(field: &str, len: usize, min: usize, max: usize) -> Result<(), InvalidField> {
    if (min..=max).contains(&len) {
        Ok(())
    } else {
        Err(InvalidField::new(
            field,
            format!("length {len} outside {min}..={max}"),
        ))
    }
}
